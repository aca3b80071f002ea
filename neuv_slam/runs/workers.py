"""The tracker and mapper processes of the two-process mode (design: neuv_slam/runs/multiprocess.py).

`child_main(role, body, threads, link, ...)` is each process's entry point; `track_loop` and
`map_loop` are their bodies. Everything they exchange travels through a `Link`.
"""

from __future__ import annotations

import io
import os
import queue
import signal
import struct
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from typing import Any

import torch

from neuv_slam.config import Config
from neuv_slam.datasets import make_dataset
from neuv_slam.runs.folder import load_checkpoint
from neuv_slam.slam.system import SlamSystem, map_tensors

__all__ = [
    "FAIL_ENV",
    "FAIL_KIND_ENV",
    "POLL_S",
    "Link",
    "child_main",
    "map_loop",
    "track_loop",
]

FAIL_ENV = {"mapper": "NEUV_SLAM_FAIL_MAPPER_AT", "tracker": "NEUV_SLAM_FAIL_TRACKER_AT"}
FAIL_KIND_ENV = "NEUV_SLAM_FAIL_KIND"
POLL_S = 0.05  # every wait is a poll of this period that also checks stop / abort / parent
PARENT_POLL_S = 0.2  # a child's watch on its parent (_leave_with_the_parent)
_MAX_TB = 20000  # characters of a traceback sent to the parent (a pipe holds 64 KiB)


@dataclass
class Link:
    """What the children share with the parent and with each other."""

    events: Any  # child -> parent: ("tracked" | "mapped" | "result" | "error", ...)
    track: Any  # tracker -> mapper: {"index", "frame" (the dataset Frame: read and decoded once),
    # "c2w" (4, 4) numpy, "iter_ms", "skipped", "retries", "align_ms"}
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


def _maybe_fail(role: str, fail_at: int | None, index: int, link: Link) -> None:
    if fail_at != index:
        return
    when = f"{time.time():.3f}"
    print(f"neuv_slam: injected {role} failure at frame {index}, unix time {when}", file=sys.stderr)
    kind = os.environ.get(FAIL_KIND_ENV, "raise")
    if kind == "kill":
        os.kill(os.getpid(), signal.SIGKILL)
    if kind == "block":  # stuck for good in a read that no poll interrupts
        os.read(os.pipe()[0], 1)
    if kind == "half":  # killed halfway through an event, as a kill during a queue write leaves it
        header = struct.pack("!i", 1 << 20)  # multiprocessing's framing: a 1 MiB message ...
        os.write(link.events._writer.fileno(), header + bytes(4096))  # ... of which 4 KiB come
        os.kill(os.getpid(), signal.SIGKILL)
    raise RuntimeError(f"{role} failure injected at frame {index} ({FAIL_ENV[role]}) at {when}")


def _leave_with_the_parent(parent_pid: int) -> None:
    """Exit the process once its parent is gone, whatever the main thread is doing. The loops'
    own checks (Link.leaving) cannot run while it is blocked: a queue read whose writer was
    killed mid-message waits for the rest for ever (the reader holds the pipe's write end too,
    so it never sees an end of file)."""
    while os.getppid() == parent_pid:
        time.sleep(PARENT_POLL_S)
    os._exit(0)


def child_main(role: str, body, threads: int, link: Link, *args) -> None:
    """Process entry point: run `body`, report any exception to the parent, exit accordingly."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(threads)
    threading.Thread(target=_leave_with_the_parent, args=(link.parent_pid,), daemon=True).start()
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
    """The tracker's copy of the map. It applies a version only once the frame it is tracking
    may see it (`apply_upto`), never one from a frame more recent, however early it arrives: the
    map each frame is tracked against does not depend on the two processes' timing."""

    def __init__(self, system: SlamSystem, link: Link) -> None:
        self.system = system
        self.link = link
        self.version = -1  # applied
        self.upto = -1  # the last frame the applied version holds
        self.received = -1
        self.waiting: list[dict] = []  # received, not yet applied (from frames too recent)
        self.first: dict | None = None
        self.sync_ms = 0.0  # spent applying map versions since the last frame

    def receive(self, block: bool) -> None:
        """Take every map version that has arrived (block: wait for one, briefly)."""
        snaps = []
        try:
            snaps.append(
                self.link.maps.get(timeout=POLL_S) if block else self.link.maps.get_nowait()
            )
            while True:
                snaps.append(self.link.maps.get_nowait())
        except queue.Empty:
            pass
        except (EOFError, OSError) as e:  # shared memory is fetched from its sender on receipt
            raise RuntimeError("lost a map version in transit: did the mapper exit?") from e
        for snap in snaps:
            if snap["version"] != self.received + 1:
                raise RuntimeError(f"map version {snap['version']} after {self.received}: one lost")
            self.received = snap["version"]
            self.waiting.append(snap)

    def apply_upto(self, frame: int) -> None:
        """Apply, in order, the versions received that hold no frame after `frame` (version 0, the
        whole map and where to start, always)."""
        t0 = time.perf_counter()
        while self.waiting and ("nmap" in self.waiting[0] or self.waiting[0]["upto"] <= frame):
            snap = self.waiting.pop(0)
            if "nmap" in snap:
                self.system.nmap.load_state_dict(snap["nmap"])
                self.first = snap
            else:
                self.system.nmap.apply_delta(snap["delta"])
            self.version, self.upto = snap["version"], snap["upto"]
        self.sync_ms += (time.perf_counter() - t0) * 1000

    def wait_for(self, version: int) -> None:
        """Receive up to `version` (every version the mapper has published by then)."""
        while self.received < version:
            if self.link.leaving() or self.link.stop.is_set():
                raise _Leave
            self.receive(block=True)


def track_loop(link: Link, cfg: Config, device: str) -> None:
    """The tracker: wait for map version 0 (it says where to start), then track each frame i
    against the map as the mapper left it after frame i - `slam.max_lag`, waiting for that."""
    dataset = make_dataset(cfg.data)
    system = SlamSystem(cfg, device)
    fail_at = _fail_at("tracker")
    view = _MapView(system, link)
    view.wait_for(0)
    view.apply_upto(-1)
    start = view.first["start"]
    system.start_from(view.first["motion"])
    for i, frame in enumerate(dataset.frames(cfg.data.prefetch, start), start):
        if link.stop.is_set():
            break
        while True:  # the sync policy: the mapper has finished frame i - max_lag
            with link.progress.get_lock():
                upto, version = int(link.progress[0]), int(link.progress[1])
            if i - upto <= cfg.slam.max_lag:
                break
            if link.leaving() or link.stop.is_set():
                raise _Leave
            view.receive(block=True)
        view.wait_for(version)
        view.apply_upto(i - cfg.slam.max_lag)
        _maybe_fail("tracker", fail_at, i, link)
        res = system.track(system.to_device(frame, edges=False))
        system.advance(res.c2w)
        pose = res.c2w.cpu().numpy()
        link.track.put(
            {
                "index": i,
                "frame": frame,
                "c2w": pose,
                "iter_ms": res.iter_ms,
                "skipped": res.skipped,
                "retries": res.retries,
                "align_ms": res.align_ms,
            }
        )
        hmv = system.nmap.hmv
        lag = i - view.upto
        info = {"index": i, "lag": lag, "version": view.version, "vertices": hmv.num_vertices}
        link.events.put(("tracked", {**info, "sync_ms": view.sync_ms}))
        view.sync_ms = 0.0
    link.track.put(None)
    link.track.close()
    link.track.join_thread()  # the mapper must get every pose and the end marker


# -- mapper --------------------------------------------------------------------------------------


class _Publisher:
    """The mapper's side of the map's versions: the whole map as version 0, then deltas."""

    def __init__(self, system: SlamSystem, link: Link) -> None:
        self.system = system
        self.link = link
        self.version = 0
        nmap = system.nmap
        upto = system.frames_done - 1
        first = {
            "version": 0,
            "upto": upto,
            "nmap": map_tensors(nmap.state_dict(), lambda t: t.detach().clone()),
        }
        link.maps.put({**first, "start": system.frames_done, "motion": system.motion_state()})
        self.since = nmap.hmv.counts()
        system.mapper.record_changes()

    def publish(self, upto: int) -> None:
        """The next version: what changed since the last one (NeuralMap.delta)."""
        nmap = self.system.nmap
        delta = nmap.delta(self.since, self.system.mapper.changed_rows())
        self.since = nmap.hmv.counts()
        self.version += 1
        self.link.maps.put({"version": self.version, "upto": upto, "delta": delta})


def _start_mapper(
    cfg: Config, device: str, checkpoint: str | None, fail_at: int | None, link: Link
):
    """The mapper's system after frame 0 (or from `checkpoint`) and the run time spent before a
    resume. Later frames come from the tracker, which reads them."""
    system = SlamSystem(cfg, device)
    wall_before = 0.0
    if checkpoint:
        state = load_checkpoint(checkpoint, device)
        system.load_state_dict(state)
        wall_before = float(state.get("wall_s", 0.0))
    else:
        _maybe_fail("mapper", fail_at, 0, link)
        system.process(make_dataset(cfg.data)[0])  # frame 0 anchors the map: no tracking
    return system, wall_before


def map_loop(link: Link, cfg: Config, device: str, checkpoint: str | None) -> None:
    """The mapper: bootstrap on frame 0 (or load `checkpoint`), publish version 0, then integrate and
    map each tracked pose, publishing a delta per mapping step; finally hand over the state."""
    fail_at = _fail_at("mapper")
    system, wall_before = _start_mapper(cfg, device, checkpoint, fail_at, link)
    upto = system.frames_done - 1
    versions = _Publisher(system, link)
    with link.progress.get_lock():
        link.progress[0], link.progress[1] = upto, versions.version
    while not link.stop.is_set():
        if link.leaving():
            raise _Leave
        try:
            msg = link.track.get(timeout=POLL_S)
        except queue.Empty:
            continue
        if msg is None:
            break
        i = msg["index"]
        if i != system.frames_done:
            raise RuntimeError(f"mapper expected frame {system.frames_done}, the tracker sent {i}")
        _maybe_fail("mapper", fail_at, i, link)
        frame = msg["frame"]
        c2w = torch.as_tensor(msg["c2w"], device=device)
        mapped = system.mapping_due and msg["skipped"] is None
        if mapped:
            c2w = system.map(system.to_device(frame), c2w)
        system.record(frame, c2w, msg["iter_ms"], msg["skipped"], msg["retries"], msg["align_ms"])
        upto = i
        if mapped:  # before the progress, so the version the tracker waits for is on its way
            versions.publish(upto)
        with link.progress.get_lock():
            link.progress[0], link.progress[1] = upto, versions.version
        hmv = system.nmap.hmv
        info = {"index": i, "mapped": mapped, "sparse": hmv.num_sparse, "dense": hmv.num_dense}
        link.events.put(("mapped", {**info, "keyframes": len(system.mapper.keyframes)}))
    link.maps.cancel_join_thread()  # versions nobody will read must not hold the exit
    buf = io.BytesIO()
    torch.save(system.state_dict(), buf)
    link.events.put(("result", {"state": buf.getvalue(), "wall_before": wall_before}))
