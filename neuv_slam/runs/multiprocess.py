"""Tracking and mapping as two torch.multiprocessing processes (spawn) sharing the map.

Processes. The parent starts a tracker and a mapper with the spawn start method (fork is unsafe with
CUDA and with torch's thread pools) and only supervises: it relays their progress to log.txt and the
progress bar, and writes the run folder from the state the mapper hands back at the end. The
children's code is in neuv_slam/runs/workers.py.

Sharing. The mapper owns the map. It sends the whole map once (version 0), then after each mapping
step only what changed (NeuralMap.delta: the voxels and vertices added, the field rows the
optimiser changed, the small decoder) with the next version number, on a queue; torch.multiprocessing
moves the tensors into shared memory (CPU) or passes CUDA IPC handles (GPU), so the data is not
pickled. The tracker applies every delta in order (NeuralMap.apply_delta) to its own copy, which
then equals the mapper's map of that version: the cost per frame follows the changes, not the map's
size, and the tracker never sees a half-updated or half-grown map. With dense vertex gradients
(`mapping.vertex_optimizer: adam`) every row may change, and a delta holds the whole field. Messages the other way (tracked poses) and
the final state are plain pickled data, so that no tensor's lifetime depends on a process that
may already have exited (a CPU tensor sent through a queue is fetched from its sender on receipt).

Frames. The tracker reads the frames (data.prefetch) and hands each to the mapper with its pose,
so that a frame is read and decoded once; the tracker's copies skip the Canny edges, which only
integration reads.

Sync policy. Frame i is tracked against the map as the mapper left it after frame i - `slam.max_lag`
(sequential mode: after frame i - 1); the first frames, against the map of frame 0. The tracker
blocks, polling, until the mapper is that far, and holds back versions of later frames that arrive
early, so that the trajectory does not depend on the two processes' timing. The mapper maps every
`mapping.every`-th frame it receives, as the sequential mode does. The lags (i minus the last frame
in the map used) go to metrics.json ("sync").

Failure. A child that raises reports its traceback to the parent and exits non-zero; a child that
dies without one (segfault, out-of-memory kill) is seen through its exit code. Either way the
parent sets the abort event, joins the other child (terminating it after a few seconds) and raises
ProcessFailed with the cause. Every wait in every process is a poll with a timeout that checks
those conditions, so nothing hangs. A blocked read does not return to those checks (a queue
message whose writer died halfway is waited for for ever), so the parent reads the children's
events in a thread of its own, and children leave if the parent disappears: a thread in each
watches its parent and ends the process.

Ctrl-C. Children are started with SIGINT ignored (inherited from the start), so a terminal's
Ctrl-C reaches only the parent, which sets the stop event: the tracker stops, the mapper finishes
its current frame and hands over its state (frames tracked but not yet mapped are dropped), and the
run writes the outputs so far plus a checkpoint and raises Interrupted. `--resume` works in either
mode. A second Ctrl-C aborts at once.

Failure injection for tests: NEUV_SLAM_FAIL_MAPPER_AT=<i> / NEUV_SLAM_FAIL_TRACKER_AT=<i> make that
process fail when it reaches dataset frame i: by raising, with NEUV_SLAM_FAIL_KIND=kill by
SIGKILL-ing itself (a crash without a traceback), with NEUV_SLAM_FAIL_KIND=block by blocking for
good in a read, or with NEUV_SLAM_FAIL_KIND=half by SIGKILL-ing itself halfway through writing an
event to the parent. The time of the failure is printed to stderr.

Threads. The parent's torch thread budget (torch.get_num_threads()) is split between the two
children (`split_threads`); the mapper gets the larger half.
"""

from __future__ import annotations

import importlib
import logging
import os
import queue
import signal
import threading
import time
from contextlib import contextmanager
from pathlib import Path

import torch
import torch.multiprocessing as mp
from tqdm import tqdm

from neuv_slam.config import Config, ConfigError
from neuv_slam.datasets.base import RGBDDataset
from neuv_slam.runs.folder import CHECKPOINT, Interrupted, load_checkpoint, merge_metrics
from neuv_slam.runs.outputs import write_run_outputs
from neuv_slam.runs.signals import StopFlag
from neuv_slam.runs.workers import (
    FAIL_ENV,
    FAIL_KIND_ENV,
    POLL_S,
    Link,
    child_main,
    map_loop,
    track_loop,
)
from neuv_slam.slam.system import SlamSystem

__all__ = ["FAIL_ENV", "FAIL_KIND_ENV", "ProcessFailed", "run_multiprocess", "split_threads"]

_GRACE_S = 3.0  # for a dying child's traceback to arrive, and for a child to leave when told
_STOP_S = 600.0  # at most this long for the mapper to finish its frame after Ctrl-C
log = logging.getLogger("neuv_slam")


class ProcessFailed(RuntimeError):
    """The tracker or mapper process failed; the message holds its traceback or exit status."""


def split_threads(total: int) -> tuple[int, int]:
    """Torch intra-op threads (tracker, mapper) from a budget of `total`; the mapper does more work."""
    tracker = max(1, total // 2)
    return tracker, max(1, total - tracker)


# -- parent --------------------------------------------------------------------------------------


@contextmanager
def _sigint_sets(event):
    """SIGINT or SIGTERM sets `event` (a second one raises KeyboardInterrupt); no-op off the main
    thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        if event.is_set():
            raise KeyboardInterrupt
        event.set()
        name = signal.Signals(signum).name
        log.warning("%s: stopping after the mapper's current frame, then writing outputs", name)

    old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler_before in old.items():
            signal.signal(s, handler_before)


def _start_ignoring_sigint(procs: dict) -> None:
    """Start the children with SIGINT ignored: the disposition survives exec and Python keeps it
    (a handler would not: exec resets it). The parent ignores SIGINT only while each start call
    runs (milliseconds); a Ctrl-C in that window is lost, the next one is not."""
    main = threading.current_thread() is threading.main_thread()
    for p in procs.values():
        old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            p.start()
        finally:
            if main:
                signal.signal(signal.SIGINT, old)
    log.info("started %s", ", ".join(f"the {name} (pid {p.pid})" for name, p in procs.items()))


def _exit_status(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


class _Supervisor:
    """Relays the children's events and watches their exit codes until the mapper's state arrives."""

    def __init__(self, procs: dict, link: Link, total: int, initial: int, name: str) -> None:
        self.procs = procs
        self.link = link
        self.tracked: list[dict] = []
        self.bar = tqdm(total=total, initial=initial, desc=name, unit="frame")
        self.t0 = time.perf_counter()
        self.initial = initial
        self.inbox: queue.Queue = queue.Queue()
        self._closed = threading.Event()
        threading.Thread(target=self._relay, name="neuv_slam-events", daemon=True).start()

    def _relay(self) -> None:
        """Move the children's events to `inbox`, in a thread of its own: an event whose writer
        was killed halfway blocks its read for good (the parent holds the pipe's write end too,
        so no end of file comes), and the supervisor must still see the dead child's exit code.
        An exception of the read is handed on to be raised there."""
        while not self._closed.is_set():
            try:
                self.inbox.put(self.link.events.get(timeout=POLL_S))
            except queue.Empty:
                continue
            except BaseException as e:
                self.inbox.put(e)
                return

    def wait_result(self) -> dict:
        stop_deadline = None
        exited: tuple[str, int, float] | None = None  # (child, exit code, when to give up on it)
        while True:
            now = time.monotonic()
            if self.link.stop.is_set() and stop_deadline is None:
                stop_deadline = now + _STOP_S
            if stop_deadline is not None and now > stop_deadline:
                self._fail(
                    "mapper", f"did not hand over its state within {_STOP_S:.0f} s of SIGINT"
                )
            if exited is None:
                exited = self._exited(now)
            elif now > exited[2]:
                what = "exited without handing over its state" if exited[1] == 0 else "died"
                self._fail(exited[0], f"{what} ({_exit_status(exited[1])}), no traceback")
            try:
                event = self.inbox.get(timeout=POLL_S)
            except queue.Empty:
                continue
            if isinstance(event, BaseException):
                raise event
            if event[0] == "result":
                return event[1]
            self._handle(event)

    def _exited(self, now: float) -> tuple[str, int, float] | None:
        """A child that ended abnormally, and until when to wait for what it may have sent: exit
        code 1 follows a traceback already in the pipe, 0 the mapper's state; others send nothing."""
        for name, p in self.procs.items():
            code = p.exitcode
            if code is None or (code == 0 and name == "tracker"):
                continue
            return name, code, now + (_GRACE_S if code in (0, 1) else 0.0)
        return None

    def _handle(self, event: tuple) -> None:
        kind = event[0]
        if kind == "error":
            who, detail = event[1], event[2]
            for name, p in self.procs.items():
                # A child killed outright breaks the other's transfers: blame the dead one.
                if name != who and p.exitcode not in (None, 0, 1):
                    last = detail.rstrip().splitlines()[-1]
                    self._fail(
                        name,
                        f"died ({_exit_status(p.exitcode)}), no traceback\n"
                        f"(then the {who} failed too: {last})",
                    )
            self._fail(who, detail)
        elif kind == "tracked":
            info = event[1]
            if not self.tracked:
                _warm_import("torch._dynamo")
            self.tracked.append(info)
            log.info(
                "frame %d: tracked against map v%d (lag %d, %d vertices)",
                info["index"],
                info["version"],
                info["lag"],
                info["vertices"],
            )
        elif kind == "mapped":
            info = event[1]
            log.info(
                "frame %d: %d sparse / %d dense voxels, %d keyframes%s",
                info["index"],
                info["sparse"],
                info["dense"],
                info["keyframes"],
                "" if info["mapped"] else " (not mapped: mapping.every)",
            )
            done = info["index"] + 1 - self.initial
            self.bar.set_postfix(fps=f"{done / (time.perf_counter() - self.t0):.2f}")
            self.bar.update(1)

    def _fail(self, who: str, detail: str) -> None:
        self.link.abort.set()
        raise ProcessFailed(f"the {who} process failed:\n{detail.rstrip()}")

    def close(self) -> None:
        self._closed.set()
        self.bar.close()


def _warm_import(module: str) -> None:
    """Import `module` in a background thread. For torch._dynamo: the first optimiser a process
    builds imports it (1.1 s), and the parent builds the handed-over system's optimisers on the
    run's critical path, where during the frames it idles."""
    threading.Thread(target=importlib.import_module, args=(module,), daemon=True).start()


def _join(procs: dict) -> None:
    started = [p for p in procs.values() if p.pid is not None]
    for p in started:
        p.join(timeout=_GRACE_S)
    for p in started:
        if p.is_alive():
            p.terminate()
            p.join(timeout=_GRACE_S)
        if p.is_alive():
            p.kill()
            p.join(timeout=_GRACE_S)


def _processes(ctx, link: Link, cfg: Config, checkpoint: str | None) -> dict:
    """The tracker and mapper processes (not started), with their share of the thread budget."""
    tracker_dev = cfg.tracking.device or cfg.device
    mapper_dev = cfg.mapping.device or cfg.device
    tracker_threads, mapper_threads = split_threads(torch.get_num_threads())
    log.info(
        "multiprocess: tracker on %s (%d threads), mapper on %s (%d threads), max_lag %d",
        tracker_dev,
        tracker_threads,
        mapper_dev,
        mapper_threads,
        cfg.slam.max_lag,
    )
    return {
        "tracker": ctx.Process(
            target=child_main,
            args=("tracker", track_loop, tracker_threads, link, cfg, tracker_dev),
            name="neuv_slam-tracker",
        ),
        "mapper": ctx.Process(
            target=child_main,
            args=("mapper", map_loop, mapper_threads, link, cfg, mapper_dev, checkpoint),
            name="neuv_slam-mapper",
        ),
    }


def _sync_metrics(cfg: Config, tracked: list[dict]) -> dict:
    lags = [t["lag"] for t in tracked]
    return {
        "policy": "frame i is tracked against the map as the mapper left it after frame "
        "i - max_lag; lag = i - the last frame in that map",
        "max_lag": cfg.slam.max_lag,
        "lag_max": max(lags, default=None),
        "lag_mean": sum(lags) / len(lags) if lags else None,
        "frames": [t["index"] for t in tracked],
        "lags": lags,
        "map_versions": [t["version"] for t in tracked],
        "map_vertices": [t["vertices"] for t in tracked],
        # the tracker's time applying map versions before each frame (NeuralMap.apply_delta)
        "apply_ms": [t["sync_ms"] for t in tracked],
        "apply_ms_mean": sum(t["sync_ms"] for t in tracked) / len(tracked) if tracked else None,
    }


def _handed_over(cfg: Config, result: dict, n_frames: int, stopped: bool) -> SlamSystem:
    """The system rebuilt from the state the mapper handed over (all frames, or fewer after Ctrl-C)."""
    mapper_dev = cfg.mapping.device or cfg.device
    system = SlamSystem(cfg, mapper_dev)
    system.load_state_dict(load_checkpoint(result["state"], mapper_dev))
    if system.frames_done < n_frames and not stopped:
        raise ProcessFailed(
            f"the mapper handed over {system.frames_done} of {n_frames} frames without a stop"
        )
    return system


def run_multiprocess(cfg: Config, dataset: RGBDDataset, out_dir: Path, resume: bool) -> dict:
    """Run the sequence with a tracker and a mapper process (module docstring); write `out_dir`.

    Returns metrics.json's content. Raises ProcessFailed if a child fails, Interrupted after Ctrl-C.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    checkpoint = str(out_dir / CHECKPOINT) if resume else None
    initial = 0
    if resume:
        if not Path(checkpoint).is_file():
            raise ConfigError(f"--resume {out_dir}: no {CHECKPOINT} there to continue from")
        initial = int(load_checkpoint(checkpoint)["frames_done"])
    ctx = mp.get_context("spawn")
    link = Link(
        events=ctx.Queue(),
        track=ctx.Queue(),
        maps=ctx.Queue(),
        progress=ctx.Array("q", [-1, -1]),
        stop=ctx.Event(),
        abort=ctx.Event(),
        parent_pid=os.getpid(),
    )
    procs = _processes(ctx, link, cfg, checkpoint)
    t0 = time.perf_counter()
    sup = _Supervisor(procs, link, len(dataset), initial, cfg.name)
    try:
        with _sigint_sets(link.stop):
            _start_ignoring_sigint(procs)
            result = sup.wait_result()
            # before the join: the mapper's exit takes some 0.6 s, in parallel with this
            system = _handed_over(cfg, result, len(dataset), link.stop.is_set())
    except BaseException:
        link.abort.set()
        raise
    finally:
        sup.close()
        _join(procs)
    interrupted = system.frames_done < len(dataset)
    reason = "interrupted (SIGINT or SIGTERM) during the frames"
    if not interrupted:
        with StopFlag() as stop:
            interrupted = not system.finish(stop)
        reason = f"interrupted ({stop.signal_name}) during the final refinement"
    wall_s = result["wall_before"] + time.perf_counter() - t0
    merge_metrics(out_dir, {"sync": _sync_metrics(cfg, sup.tracked)})
    stopped = {"reason": reason, "frame": None} if interrupted else None
    metrics = write_run_outputs(
        system, dataset, cfg, out_dir, wall_s, not interrupted, stopped=stopped
    )
    if interrupted:
        raise Interrupted(
            f"{reason}, {system.frames_done} of {len(dataset)} frames done; "
            f"continue with --resume {out_dir}"
        )
    return metrics
