"""Timing and memory measurements for the time-per-iteration, FPS and memory tables.

One API on CPU and CUDA: on a CUDA device a block is timed with CUDA events (GPU time of the work
queued inside it, no synchronisation per iteration; results are resolved when read), on CPU with
`time.perf_counter`. Memory figures are MiB (2^20 bytes).
"""

from __future__ import annotations

import platform
import resource
import statistics
import sys
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

import torch

__all__ = [
    "StageTimer",
    "Timer",
    "cpu_model",
    "module_mb",
    "peak_memory_mb",
    "peak_rss_mb",
    "throughput",
]

_MIB = float(2**20)


def _device(device: torch.device | str | torch.Tensor) -> torch.device:
    return device.device if isinstance(device, torch.Tensor) else torch.device(device)


class Timer:
    """Times one block: `with Timer(device) as t: ...`, then `t.ms` (milliseconds).

    device: where the timed work runs (a device, its name, or a tensor living there).
    """

    def __init__(self, device: torch.device | str | torch.Tensor = "cpu"):
        self.cuda = _device(device).type == "cuda"
        self._ms: float | None = None
        self._events: tuple | None = None

    def __enter__(self) -> Timer:
        if self.cuda:
            self._events = (
                torch.cuda.Event(enable_timing=True),
                torch.cuda.Event(enable_timing=True),
            )
            self._events[0].record()
        else:
            self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc) -> None:
        if self.cuda:
            self._events[1].record()
        else:
            self._ms = (time.perf_counter() - self._t0) * 1000.0

    @property
    def ms(self) -> float:
        """Elapsed milliseconds (waits for the GPU work of the block on CUDA)."""
        if self._ms is None:
            if self._events is None:
                raise RuntimeError("Timer.ms read before the timed block ran")
            self._events[1].synchronize()
            self._ms = float(self._events[0].elapsed_time(self._events[1]))
        return self._ms


class StageTimer:
    """Accumulates per-stage times, one entry per iteration: `with timer.stage("tracking"): ...`.

    summary() gives, per stage: count, total_ms, mean_ms, median_ms, min_ms, max_ms. A block that
    raises is still recorded (its time was spent).
    """

    def __init__(self, device: torch.device | str | torch.Tensor = "cpu"):
        self.device = _device(device)
        self._timers: dict[str, list[Timer]] = {}

    @contextmanager
    def stage(self, name: str) -> Iterator[Timer]:
        timer = Timer(self.device)
        self._timers.setdefault(name, []).append(timer)
        with timer:
            yield timer

    def times_ms(self, name: str) -> list[float]:
        """Per-iteration milliseconds of one stage, in order."""
        if name not in self._timers:
            raise KeyError(f"no stage {name!r}; timed stages: {sorted(self._timers)}")
        return [t.ms for t in self._timers[name]]

    def summary(self) -> dict[str, dict[str, float]]:
        out = {}
        for name in self._timers:
            ms = self.times_ms(name)
            out[name] = {
                "count": len(ms),
                "total_ms": sum(ms),
                "mean_ms": sum(ms) / len(ms),
                "median_ms": statistics.median(ms),
                "min_ms": min(ms),
                "max_ms": max(ms),
            }
        return out


def throughput(n_frames: int, wall_s: float, tracking_s: float | None = None) -> dict:
    """FPS = frames / total wall-clock seconds; tracking-only FPS only if given, labelled as such."""
    if n_frames < 0 or not wall_s > 0:
        raise ValueError(f"need n_frames >= 0 and wall_s > 0, got {n_frames} and {wall_s}")
    out = {"n_frames": int(n_frames), "wall_s": float(wall_s), "fps": n_frames / wall_s}
    if tracking_s is not None:
        if not tracking_s > 0:
            raise ValueError(f"tracking_s must be > 0, got {tracking_s}")
        out["tracking_only_fps"] = n_frames / tracking_s
    out["protocol"] = (
        "fps = frames / total wall-clock time of the run (tracking + mapping + everything else)"
        + (
            "; tracking_only_fps = frames / time spent in tracking"
            if tracking_s is not None
            else ""
        )
    )
    return out


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, MiB (getrusage; children not included)."""
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    # ru_maxrss is in bytes on macOS, in KiB on Linux.
    return peak / _MIB if sys.platform == "darwin" else peak / 1024.0


def peak_memory_mb(device: torch.device | str | torch.Tensor = "cpu") -> dict[str, float]:
    """peak_rss_mb, plus cuda_max_allocated_mb (torch.cuda.max_memory_allocated) on CUDA."""
    out = {"peak_rss_mb": peak_rss_mb()}
    dev = _device(device)
    if dev.type == "cuda":
        out["cuda_max_allocated_mb"] = torch.cuda.max_memory_allocated(dev) / _MIB
    return out


def module_mb(obj: torch.nn.Module | torch.Tensor | Iterable | dict) -> float:
    """MiB held by a module's parameters and buffers, a tensor, or a (nested) list/dict of them.

    A tensor reached twice (e.g. a shared parameter) is counted once; a view counts its own size.
    """
    seen: dict[int, int] = {}

    def visit(x) -> None:
        if isinstance(x, torch.Tensor):
            seen[id(x)] = x.numel() * x.element_size()
        elif isinstance(x, torch.nn.Module):
            for t in (*x.parameters(), *x.buffers()):
                visit(t)
        elif isinstance(x, dict):
            for v in x.values():
                visit(v)
        elif isinstance(x, Iterable) and not isinstance(x, (str, bytes)):
            for v in x:
                visit(v)
        else:
            raise ValueError(f"module_mb: cannot measure a {type(x).__name__}")

    visit(obj)
    return sum(seen.values()) / _MIB


def cpu_model() -> str:
    """The CPU's model name (for benchmark records), from /proc/cpuinfo where there is one."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"
