"""The sequential run: one process, frame after frame through `SlamSystem.process`, deterministic.

Interruption: Ctrl-C (SIGINT) finishes the frame in progress, then writes the outputs so far and a
checkpoint, and raises `Interrupted`; `--resume RUN_DIR` loads that checkpoint and continues. A
resumed run ends in the same state as an uninterrupted one (all RNG and optimiser state is in the
checkpoint).
"""

from __future__ import annotations

import contextlib
import logging
import signal
import time
from pathlib import Path

from tqdm import tqdm

from neuv_slam.config import Config
from neuv_slam.datasets.base import RGBDDataset
from neuv_slam.runs.folder import CHECKPOINT, Interrupted, load_checkpoint
from neuv_slam.runs.monitors import Convergence, SameVolume
from neuv_slam.runs.outputs import trajectory_metrics, write_run_outputs
from neuv_slam.runs.viewer import open_viewer  # issue 17: live view
from neuv_slam.slam.system import SlamSystem

__all__ = ["run_sequential"]

log = logging.getLogger("neuv_slam")


class _StopFlag:
    """SIGINT sets a flag checked between frames instead of raising in the middle of an update."""

    def __init__(self) -> None:
        self.set = False
        self._old = None

    def __enter__(self) -> _StopFlag:
        def handler(signum, frame):
            if self.set:  # a second Ctrl-C aborts at once
                raise KeyboardInterrupt
            self.set = True
            log.warning("SIGINT: stopping after this frame, then writing outputs and a checkpoint")

        self._old = signal.signal(signal.SIGINT, handler)
        return self

    def __exit__(self, *exc) -> None:
        signal.signal(signal.SIGINT, self._old)


class _Clock:
    """Run time: wall-clock seconds since the start plus those before a resume, less the seconds
    spent on evaluation renders (`pause`)."""

    def __init__(self, before: float) -> None:
        self.before = before
        self.t0 = time.perf_counter()
        self.paused = 0.0

    def pause(self, seconds: float) -> None:
        self.paused += seconds

    def run_s(self) -> float:
        return self.before + time.perf_counter() - self.t0 - self.paused

    def since_start_s(self) -> float:
        return time.perf_counter() - self.t0 - self.paused


def _log_frame(system: SlamSystem, i: int) -> None:
    log.info(
        "frame %d: %d sparse / %d dense voxels, %d keyframes",
        i,
        system.nmap.hmv.num_sparse,
        system.nmap.hmv.num_dense,
        len(system.mapper.keyframes),
    )


def _progress(system: SlamSystem, cfg: Config, i: int, done: int, clock: _Clock) -> dict:
    post = {"fps": f"{done / clock.since_start_s():.2f}"}
    if i % 10 == 9:
        a = trajectory_metrics(system.traj, cfg.output.retime_trajectory)
        if a is not None:
            post["ate_cm"] = f"{a['rmse_cm']:.2f}"
    return post


def run_sequential(cfg: Config, dataset: RGBDDataset, out_dir: Path, resume: bool = False) -> dict:
    """Process the sequence into `out_dir` (see module docstring). Returns metrics.json's content."""
    device = cfg.mapping.device or cfg.device
    system = SlamSystem(cfg, device)
    wall_before = 0.0
    if resume:
        state = load_checkpoint(out_dir / CHECKPOINT, device)
        system.load_state_dict(state)
        wall_before = float(state.get("wall_s", 0.0))
    start = system.frames_done
    clock = _Clock(wall_before)
    convergence = None
    if cfg.eval.convergence_every_s > 0:
        convergence = Convergence(cfg, dataset, out_dir, wall_before)
    same_volume = SameVolume(cfg, out_dir, resume)
    interrupted = False
    bar = tqdm(total=len(dataset), initial=start, desc=cfg.name, unit="frame")
    frames = dataset.frames(cfg.data.prefetch, start)
    viewer = open_viewer(cfg, out_dir)  # issue 17: live view
    with _StopFlag() as stop, contextlib.closing(frames), contextlib.closing(viewer):
        for i, frame in enumerate(frames, start):
            system.process(frame)
            viewer.on_frame(system, frame)  # issue 17: live view
            clock.pause(same_volume.maybe_render(system, frame))
            _log_frame(system, i)
            if convergence is not None:
                clock.pause(convergence.maybe_render(system, clock.run_s()))
            bar.set_postfix(_progress(system, cfg, i, i + 1 - start, clock))
            bar.update(1)
            if stop.set and i + 1 < len(dataset):
                interrupted = True
                break
    bar.close()
    if not interrupted:
        system.finish()
    wall_s = clock.run_s()
    metrics = write_run_outputs(
        system,
        dataset,
        cfg,
        out_dir,
        wall_s,
        not interrupted,
        same_volume.metrics() if same_volume.every > 0 else None,
    )
    if interrupted:
        raise Interrupted(
            f"stopped after {system.frames_done} of {len(dataset)} frames; "
            f"continue with --resume {out_dir}"
        )
    return metrics
