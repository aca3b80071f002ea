"""Tracking and mapping as two torch.multiprocessing processes (spawn) sharing the map.

Processes. The parent starts a tracker and a mapper with the spawn start method (fork is unsafe with
CUDA and with torch's thread pools) and only supervises: it relays their progress to log.txt and the
progress bar, and writes the run folder from the state the mapper hands back at the end.

Sharing. The mapper owns the map. After each mapping step it publishes a snapshot (a clone of the
hashMV arrays and VDF parameters) with a version number on a queue; torch.multiprocessing moves the
snapshot into shared memory (CPU) or passes CUDA IPC handles (GPU), so the data is not pickled. A
fresh snapshot per version is also what makes map growth work across processes: grown tensors are
simply new tensors, and the tracker never sees a half-updated or half-grown map. The tracker loads
the newest version it has received before each frame. Messages the other way (tracked poses) and
the final state are plain pickled data, so that no tensor's lifetime depends on a process that
may already have exited (a CPU tensor sent through a queue is fetched from its sender on receipt).

Sync policy. Frame i is tracked against a map that has integrated every frame up to
i - `slam.max_lag` (the lag is i minus the last frame the mapper finished; sequential mode has lag 1).
The tracker blocks, polling, until the mapper is that far. The mapper maps every `mapping.every`-th
frame it receives, as the sequential mode does. The observed lags go to metrics.json ("sync").

Failure. A child that raises reports its traceback to the parent and exits non-zero; a child that
dies without one (segfault, out-of-memory kill) is seen through its exit code. Either way the
parent sets the abort event, joins the other child (terminating it after a few seconds) and raises
ProcessFailed with the cause. Children also leave if the parent disappears. Every wait in every
process is a poll with a timeout that checks those conditions, so nothing hangs.

Ctrl-C. Children are started with SIGINT ignored (inherited from the start), so a terminal's
Ctrl-C reaches only the parent, which sets the stop event: the tracker stops, the mapper finishes
its current frame and hands over its state (frames tracked but not yet mapped are dropped), and the
run writes the outputs so far plus a checkpoint and raises Interrupted. `--resume` works in either
mode. A second Ctrl-C aborts at once.

Failure injection for tests: NEUV_SLAM_FAIL_MAPPER_AT=<i> / NEUV_SLAM_FAIL_TRACKER_AT=<i> make that
process fail when it reaches dataset frame i: by raising, or with NEUV_SLAM_FAIL_KIND=kill by
SIGKILL-ing itself (a crash without a traceback). The time of the failure is printed to stderr.

Threads. The parent's torch thread budget (torch.get_num_threads()) is split between the two
children (`split_threads`); the mapper gets the larger half.
"""

from __future__ import annotations

import io
import logging
import os
import queue
import signal
import sys
import threading
import time
import traceback
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.multiprocessing as mp
from tqdm import tqdm

from neuv_slam.config import Config, ConfigError
from neuv_slam.datasets import make_dataset
from neuv_slam.datasets.base import RGBDDataset
from neuv_slam.slam.system import SlamSystem, initial_pose
from neuv_slam.slam.tracker import predict_pose

__all__ = ["FAIL_ENV", "FAIL_KIND_ENV", "ProcessFailed", "run_multiprocess", "split_threads"]

FAIL_ENV = {"mapper": "NEUV_SLAM_FAIL_MAPPER_AT", "tracker": "NEUV_SLAM_FAIL_TRACKER_AT"}
FAIL_KIND_ENV = "NEUV_SLAM_FAIL_KIND"
_POLL_S = 0.05
_GRACE_S = 3.0  # for a dying child's traceback to arrive, and for a child to leave when told
_STOP_S = 600.0  # at most this long for the mapper to finish its frame after Ctrl-C
_MAX_TB = 20000  # characters of a traceback sent to the parent (a pipe holds 64 KiB)
log = logging.getLogger("neuv_slam")


class ProcessFailed(RuntimeError):
    """The tracker or mapper process failed; the message holds its traceback or exit status."""


def split_threads(total: int) -> tuple[int, int]:
    """Torch intra-op threads (tracker, mapper) from a budget of `total`; the mapper does more work."""
    tracker = max(1, total // 2)
    return tracker, max(1, total - tracker)


@dataclass
class _Link:
    """What the children share with the parent and with each other."""

    events: Any  # child -> parent: ("tracked" | "mapped" | "result" | "error", ...)
    track: Any  # tracker -> mapper: {"index", "c2w" (4, 4) numpy, "iter_ms"}, then None
    maps: Any  # mapper -> tracker: map snapshots {"version", "upto", "nmap", ...}
    progress: Any  # mp.Array("q", 2): (last frame the mapper finished, map version after it)
    stop: Any  # Ctrl-C: finish the current frame, hand over the state
    abort: Any  # the other process failed: leave now
    parent_pid: int

    def leaving(self) -> bool:
        return self.abort.is_set() or os.getppid() != self.parent_pid


class _Leave(Exception):
    """Raised inside a child to leave quietly (abort, or the parent is gone)."""


def _fail_at(role: str) -> int | None:
    text = os.environ.get(FAIL_ENV[role])
    if text is None:
        return None
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"{FAIL_ENV[role]}={text!r}: expected a frame index") from None


def _maybe_fail(role: str, fail_at: int | None, index: int) -> None:
    if fail_at != index:
        return
    when = f"{time.time():.3f}"
    print(f"neuv_slam: injected {role} failure at frame {index}, unix time {when}", file=sys.stderr)
    if os.environ.get(FAIL_KIND_ENV, "raise") == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    raise RuntimeError(f"{role} failure injected at frame {index} ({FAIL_ENV[role]}) at {when}")


def _child(role: str, body, threads: int, link: _Link, *args) -> None:
    """Process entry point: run `body`, report any exception to the parent, exit accordingly."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(threads)
    try:
        body(link, *args)
    except _Leave:
        os._exit(0)
    except BaseException:
        if link.stop.is_set() and role == "tracker":
            os._exit(0)  # after Ctrl-C the tracker's work is discarded anyway
        link.events.put(("error", role, traceback.format_exc()[-_MAX_TB:]))
        link.events.close()
        link.events.join_thread()  # the traceback must be in the pipe before the process ends
        os._exit(1)


# -- tracker -------------------------------------------------------------------------------------


class _MapView:
    """The tracker's copy of the map: the newest snapshot received so far."""

    def __init__(self, system: SlamSystem, link: _Link) -> None:
        self.system = system
        self.link = link
        self.version = -1
        self.first: dict | None = None

    def refresh(self, block: bool) -> None:
        snap = None
        try:
            snap = self.link.maps.get(timeout=_POLL_S) if block else self.link.maps.get_nowait()
            while True:
                snap = self.link.maps.get_nowait()
        except queue.Empty:
            pass
        if snap is not None and snap["version"] > self.version:
            self.system.nmap.load_state_dict(snap["nmap"])
            self.version = snap["version"]
        if snap is not None and "start" in snap:
            self.first = snap  # version 0 says where to start

    def wait_for(self, version: int) -> None:
        while self.version < version:
            if self.link.leaving() or self.link.stop.is_set():
                raise _Leave
            self.refresh(block=True)


def _track(link: _Link, cfg: Config, device: str) -> None:
    dataset = make_dataset(cfg.data)
    system = SlamSystem(cfg, device)
    fail_at = _fail_at("tracker")
    view = _MapView(system, link)
    view.wait_for(0)
    start, last, prev = view.first["start"], view.first["last"], view.first["prev"]
    last = last.to(device)
    prev = None if prev is None else prev.to(device)
    for i in range(start, len(dataset)):
        if link.stop.is_set():
            break
        view.refresh(block=False)
        while True:  # the sync policy
            with link.progress.get_lock():
                upto, version = int(link.progress[0]), int(link.progress[1])
            if i - upto <= cfg.slam.max_lag:
                break
            if link.leaving() or link.stop.is_set():
                raise _Leave
            view.refresh(block=True)
        view.wait_for(version)
        _maybe_fail("tracker", fail_at, i)
        res = system.tracker.track(
            system.nmap, system.to_device(dataset[i]), predict_pose(last, prev, cfg.tracking.motion)
        )
        prev, last = last, res.c2w
        link.track.put({"index": i, "c2w": res.c2w.cpu().numpy(), "iter_ms": res.iter_ms})
        hmv = system.nmap.hmv
        info = {"index": i, "lag": i - upto, "version": view.version, "vertices": hmv.num_vertices}
        link.events.put(("tracked", info))
    link.track.put(None)
    link.track.close()
    link.track.join_thread()  # the mapper must get every pose and the end marker


# -- mapper --------------------------------------------------------------------------------------


def _clone(x):
    if isinstance(x, torch.Tensor):
        return x.detach().clone()
    if isinstance(x, dict):
        return {k: _clone(v) for k, v in x.items()}
    return x


def _record(system: SlamSystem, frame, c2w: torch.Tensor) -> None:
    """The bookkeeping of SlamSystem.process after a frame, so checkpoints resume in either mode."""
    system._prev, system._last = system._last, c2w.detach()
    system.traj.append(frame, c2w, frame.c2w_gt)
    system.frames_done += 1


def _map(link: _Link, cfg: Config, device: str, checkpoint: str | None) -> None:
    dataset = make_dataset(cfg.data)
    system = SlamSystem(cfg, device)
    fail_at = _fail_at("mapper")
    wall_before = 0.0
    if checkpoint:
        state = torch.load(checkpoint, weights_only=False, map_location=device)
        system.load_state_dict(state)
        wall_before = float(state.get("wall_s", 0.0))
    else:
        frame0 = dataset[0]
        _maybe_fail("mapper", fail_at, 0)
        _record(system, frame0, system.mapper.step(system.to_device(frame0), initial_pose(frame0)))
    version, upto = 0, system.frames_done - 1

    def publish(**extra) -> None:
        snap = {"version": version, "upto": upto, "nmap": _clone(system.nmap.state_dict())}
        link.maps.put({**snap, **extra})

    last = system._last.cpu()
    publish(start=system.frames_done, last=last, prev=_clone(system._prev))
    with link.progress.get_lock():
        link.progress[0], link.progress[1] = upto, version
    while not link.stop.is_set():
        if link.leaving():
            raise _Leave
        try:
            msg = link.track.get(timeout=_POLL_S)
        except queue.Empty:
            continue
        if msg is None:
            break
        i = msg["index"]
        if i != system.frames_done:
            raise RuntimeError(f"mapper expected frame {system.frames_done}, the tracker sent {i}")
        _maybe_fail("mapper", fail_at, i)
        frame = dataset[i]
        c2w = torch.as_tensor(msg["c2w"], device=device)
        system.tracking_ms.extend(msg["iter_ms"])
        mapped = system.frames_done % cfg.mapping.every == 0
        if mapped:
            c2w = system.mapper.step(system.to_device(frame), c2w)
        _record(system, frame, c2w)
        upto = i
        if mapped:
            version += 1
            publish()  # before the progress, so the version the tracker waits for is on its way
        with link.progress.get_lock():
            link.progress[0], link.progress[1] = upto, version
        hmv = system.nmap.hmv
        info = {"index": i, "mapped": mapped, "sparse": hmv.num_sparse, "dense": hmv.num_dense}
        link.events.put(("mapped", {**info, "keyframes": len(system.mapper.keyframes)}))
    link.maps.cancel_join_thread()  # snapshots nobody will read must not hold the exit
    buf = io.BytesIO()
    torch.save(system.state_dict(), buf)
    link.events.put(("result", {"state": buf.getvalue(), "wall_before": wall_before}))


# -- parent --------------------------------------------------------------------------------------


@contextmanager
def _sigint_sets(event):
    """SIGINT sets `event` (a second one raises KeyboardInterrupt); no-op off the main thread."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        if event.is_set():
            raise KeyboardInterrupt
        event.set()
        log.warning("SIGINT: stopping after the mapper's current frame, then writing outputs")

    old = signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, old)


def _start_ignoring_sigint(procs) -> None:
    """Start the children with SIGINT ignored: the disposition survives exec and Python keeps it."""
    main = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
    try:
        for p in procs:
            p.start()
    finally:
        if main:
            signal.signal(signal.SIGINT, old)


def _exit_status(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


class _Supervisor:
    """Relays the children's events and watches their exit codes until the mapper's state arrives."""

    def __init__(self, procs: dict, link: _Link, total: int, initial: int, name: str) -> None:
        self.procs = procs
        self.link = link
        self.tracked: list[dict] = []
        self.bar = tqdm(total=total, initial=initial, desc=name, unit="frame")
        self.t0 = time.perf_counter()
        self.initial = initial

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
                event = self.link.events.get(timeout=_POLL_S)
            except queue.Empty:
                continue
            if event[0] == "result":
                return event[1]
            self._handle(event)

    def _exited(self, now: float) -> tuple[str, int, float] | None:
        """A child that ended abnormally; its traceback (or the result) may still be in the pipe."""
        for name, p in self.procs.items():
            code = p.exitcode
            if code is None or (code == 0 and name == "tracker"):
                continue
            return name, code, now + _GRACE_S
        return None

    def _handle(self, event: tuple) -> None:
        kind = event[0]
        if kind == "error":
            self._fail(event[1], event[2])
        elif kind == "tracked":
            info = event[1]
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
        self.bar.close()


def _join(procs: dict) -> None:
    for p in procs.values():
        p.join(timeout=_GRACE_S)
    for p in procs.values():
        if p.is_alive():
            p.terminate()
            p.join(timeout=_GRACE_S)
        if p.is_alive():
            p.kill()
            p.join(timeout=_GRACE_S)


def run_multiprocess(cfg: Config, dataset: RGBDDataset, out_dir: Path, resume: bool) -> dict:
    """Run the sequence with a tracker and a mapper process (module docstring); write `out_dir`.

    Returns metrics.json's content. Raises ProcessFailed if a child fails, Interrupted after Ctrl-C.
    """
    from neuv_slam.slam.outputs import merge_metrics
    from neuv_slam.slam.pipeline import CHECKPOINT, Interrupted, write_run_outputs

    out_dir = Path(out_dir)
    checkpoint = str(out_dir / CHECKPOINT) if resume else None
    initial = 0
    if resume:
        if not Path(checkpoint).is_file():
            raise ConfigError(f"--resume {out_dir}: no {CHECKPOINT} there to continue from")
        initial = int(torch.load(checkpoint, weights_only=False, map_location="cpu")["frames_done"])
    ctx = mp.get_context("spawn")
    link = _Link(
        events=ctx.Queue(),
        track=ctx.Queue(),
        maps=ctx.Queue(),
        progress=ctx.Array("q", [-1, -1]),
        stop=ctx.Event(),
        abort=ctx.Event(),
        parent_pid=os.getpid(),
    )
    tracker_dev = cfg.tracking.device or cfg.device
    mapper_dev = cfg.mapping.device or cfg.device
    tracker_threads, mapper_threads = split_threads(torch.get_num_threads())
    procs = {
        "tracker": ctx.Process(
            target=_child,
            args=("tracker", _track, tracker_threads, link, cfg, tracker_dev),
            name="neuv_slam-tracker",
        ),
        "mapper": ctx.Process(
            target=_child,
            args=("mapper", _map, mapper_threads, link, cfg, mapper_dev, checkpoint),
            name="neuv_slam-mapper",
        ),
    }
    log.info(
        "multiprocess: tracker on %s (%d threads), mapper on %s (%d threads), max_lag %d",
        tracker_dev,
        tracker_threads,
        mapper_dev,
        mapper_threads,
        cfg.slam.max_lag,
    )
    t0 = time.perf_counter()
    sup = _Supervisor(procs, link, len(dataset), initial, cfg.name)
    try:
        with _sigint_sets(link.stop):
            _start_ignoring_sigint(procs.values())
            result = sup.wait_result()
    except BaseException:
        link.abort.set()
        raise
    finally:
        sup.close()
        log.info("DEBUG joining")
        _join(procs)
        log.info("DEBUG joined %s", [p.exitcode for p in procs.values()])
    wall_s = result["wall_before"] + time.perf_counter() - t0
    state = torch.load(io.BytesIO(result["state"]), weights_only=False, map_location=mapper_dev)
    system = SlamSystem(cfg, mapper_dev)
    system.load_state_dict(state)
    interrupted = system.frames_done < len(dataset)
    if interrupted and not link.stop.is_set():
        raise ProcessFailed(
            f"the mapper handed over {system.frames_done} of {len(dataset)} frames without a stop"
        )
    lags = [t["lag"] for t in sup.tracked]
    merge_metrics(
        out_dir,
        {
            "sync": {
                "policy": "frame i is tracked against a map holding every frame up to "
                "i - max_lag; lag = i - last frame the mapper had finished",
                "max_lag": cfg.slam.max_lag,
                "lag_max": max(lags, default=None),
                "lag_mean": sum(lags) / len(lags) if lags else None,
                "frames": [t["index"] for t in sup.tracked],
                "lags": lags,
                "map_versions": [t["version"] for t in sup.tracked],
                "map_vertices": [t["vertices"] for t in sup.tracked],
            }
        },
    )
    metrics = write_run_outputs(system, dataset, cfg, out_dir, wall_s, complete=not interrupted)
    if interrupted:
        torch.save({**system.state_dict(), "wall_s": wall_s}, out_dir / CHECKPOINT)
        raise Interrupted(
            f"stopped after {system.frames_done} of {len(dataset)} frames; "
            f"continue with --resume {out_dir}"
        )
    return metrics
