"""Tracking and mapping as two torch.multiprocessing processes (spawn) sharing the map.

Sharing. The mapper owns the map and, after each mapping step, publishes a snapshot of the map's
tensors (hashMV index + VDF parameters) with a version number on a queue; torch.multiprocessing
moves them into shared memory (CPU) or passes CUDA IPC handles (GPU), so the tracker reads them
without pickling the data. A new snapshot per version is also what makes map growth work across
processes: grown tensors are simply new tensors. The tracker drains the queue before each frame and
loads the newest version.

Sync policy. The tracker may run at most `slam.max_lag` frames ahead of the last frame the mapper
has finished; beyond that it blocks until the mapper catches up. The mapper maps every
`mapping.every`-th frame it receives and skips the rest (as in the sequential mode).

Failure. Each child reports an exception on the error queue and exits non-zero; the parent watches
both and, as soon as either fails, stops the other and raises with the child's traceback. It never
waits without a timeout. Ctrl-C: children ignore SIGINT; the parent sets the stop event, the mapper
sends its state and the run writes partial outputs and a checkpoint (resumed sequentially).
"""

from __future__ import annotations

import os
import queue
import signal
import time
import traceback
from pathlib import Path

import torch
import torch.multiprocessing as mp

from neuv_slam.config import Config
from neuv_slam.datasets import make_dataset
from neuv_slam.datasets.base import RGBDDataset
from neuv_slam.slam.system import SlamSystem, initial_pose
from neuv_slam.slam.tracker import predict_pose

__all__ = ["run_multiprocess"]

_POLL_S = 0.05


def _snapshot(system: SlamSystem) -> dict:
    state = system.nmap.state_dict()

    def clone(x):
        if isinstance(x, torch.Tensor):
            return x.detach().clone()
        if isinstance(x, dict):
            return {k: clone(v) for k, v in x.items()}
        return x

    return clone(state)


def _child_setup(threads: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(threads)


def _tracker_main(cfg: Config, device: str, qs: dict, stop, mapped_upto, threads: int) -> None:
    try:
        _child_setup(threads)
        dataset = make_dataset(cfg.data)
        system = SlamSystem(cfg, device)
        version = -1
        prev = None

        def refresh(block: bool) -> None:
            nonlocal version
            snap = None
            try:
                snap = qs["map"].get(timeout=_POLL_S) if block else qs["map"].get_nowait()
                while True:
                    snap = qs["map"].get_nowait()
            except queue.Empty:
                pass
            if snap is not None and snap["version"] > version:
                system.nmap.load_state_dict(snap["state"])
                version = snap["version"]

        last = initial_pose(dataset[0]).to(device)
        while version < 0 and not stop.is_set():
            refresh(block=True)
        for i in range(1, len(dataset)):
            if stop.is_set():
                break
            refresh(block=False)
            while i - mapped_upto.value > cfg.slam.max_lag and not stop.is_set():
                refresh(block=True)
            frame = dataset[i]
            guess = predict_pose(last, prev, cfg.tracking.motion)
            res = system.tracker.track(system.nmap, system.to_device(frame), guess)
            prev, last = last, res.c2w
            qs["track"].put({"index": i, "c2w": res.c2w.cpu(), "iter_ms": res.iter_ms})
        qs["track"].put(None)
    except Exception:
        qs["error"].put(("tracker", traceback.format_exc()))
        os._exit(1)


def _mapper_main(cfg: Config, device: str, qs: dict, stop, mapped_upto, threads: int) -> None:
    try:
        _child_setup(threads)
        dataset = make_dataset(cfg.data)
        system = SlamSystem(cfg, device)
        fail_at = int(os.environ.get("NEUV_SLAM_FAIL_MAPPER_AT", "-1"))
        frame0 = dataset[0]
        c2w = system.mapper.step(system.to_device(frame0), initial_pose(frame0).to(device))
        system.traj.append(frame0, c2w, frame0.c2w_gt)
        system.frames_done = 1
        version = 0
        qs["map"].put({"version": version, "state": _snapshot(system)})
        mapped_upto.value = 0
        while not stop.is_set():
            try:
                msg = qs["track"].get(timeout=_POLL_S)
            except queue.Empty:
                continue
            if msg is None:
                break
            i = msg["index"]
            if i == fail_at:
                raise RuntimeError(
                    f"mapper failure injected at frame {i} (NEUV_SLAM_FAIL_MAPPER_AT)"
                )
            frame = dataset[i]
            c2w = msg["c2w"].to(device)
            system.tracking_ms.extend(msg["iter_ms"])
            if system.frames_done % cfg.mapping.every == 0:
                c2w = system.mapper.step(system.to_device(frame), c2w)
                version += 1
                qs["map"].put({"version": version, "state": _snapshot(system)})
            system.traj.append(frame, c2w, frame.c2w_gt)
            system.frames_done += 1
            mapped_upto.value = i
        qs["result"].put(_to_cpu(system.state_dict()))
    except Exception:
        qs["error"].put(("mapper", traceback.format_exc()))
        os._exit(1)


def _to_cpu(x):
    if isinstance(x, torch.Tensor):
        return x.cpu()
    if isinstance(x, dict):
        return {k: _to_cpu(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_to_cpu(v) for v in x]
    return x


def run_multiprocess(cfg: Config, dataset: RGBDDataset, out_dir: Path, resume: bool) -> dict:
    from neuv_slam.slam.pipeline import CHECKPOINT, Interrupted, write_run_outputs

    if resume:
        raise ValueError(
            "--resume continues runs in slam.mode=sequential; add --set slam.mode=sequential"
        )
    ctx = mp.get_context("spawn")
    qs = {name: ctx.Queue() for name in ("track", "map", "error", "result")}
    stop = ctx.Event()
    mapped_upto = ctx.Value("i", -1)
    tracker_dev = cfg.tracking.device or cfg.device
    mapper_dev = cfg.mapping.device or cfg.device
    threads = max(1, (os.cpu_count() or 2) // 2)
    procs = {
        "tracker": ctx.Process(
            target=_tracker_main, args=(cfg, tracker_dev, qs, stop, mapped_upto, threads)
        ),
        "mapper": ctx.Process(
            target=_mapper_main, args=(cfg, mapper_dev, qs, stop, mapped_upto, threads)
        ),
    }
    t0 = time.perf_counter()
    for p in procs.values():
        p.start()
    result = None
    interrupted = False
    try:
        while result is None:
            try:
                who, tb = qs["error"].get_nowait()
            except queue.Empty:
                pass
            else:
                raise RuntimeError(f"the {who} process failed:\n{tb}")
            try:
                result = qs["result"].get(timeout=_POLL_S)
            except queue.Empty:
                pass
            for name, p in procs.items():
                if result is None and p.exitcode not in (None, 0):
                    time.sleep(0.2)  # its traceback may still be in flight
                    try:
                        who, tb = qs["error"].get_nowait()
                    except queue.Empty:
                        who, tb = name, f"exit code {p.exitcode}, no traceback"
                    raise RuntimeError(f"the {who} process failed:\n{tb}")
    except KeyboardInterrupt:
        interrupted = True
        stop.set()
        result = qs["result"].get(timeout=60)
    finally:
        stop.set()
        for p in procs.values():
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
                p.join(timeout=5)
    wall_s = time.perf_counter() - t0
    system = SlamSystem(cfg, mapper_dev)
    system.load_state_dict(result)
    metrics = write_run_outputs(system, dataset, cfg, out_dir, wall_s, complete=not interrupted)
    if interrupted:
        torch.save({**system.state_dict(), "wall_s": wall_s}, out_dir / CHECKPOINT)
        raise Interrupted(f"stopped; continue with --resume {out_dir} --set slam.mode=sequential")
    return metrics
