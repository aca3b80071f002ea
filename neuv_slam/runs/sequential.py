"""The sequential run: one process, frame after frame through `SlamSystem.process`, deterministic.

Stopping: Ctrl-C (SIGINT) or SIGTERM finishes the frame (or refinement step) in progress, then
writes the outputs so far and a checkpoint, marks metrics.json incomplete with the reason, and
raises `Interrupted`; `--resume RUN_DIR` loads that checkpoint and continues, to the same end state
as an uninterrupted run (all RNG and optimiser state is in the checkpoint). An error while a frame
is processed (a corrupt image, a frame of another size, ...) does the same and raises `RunFailed`
naming the frame and its files: the frame is not booked, so once the file is fixed `--resume`
processes it again (a frame that failed during mapping may have left part of its update in the
map). A frame without usable depth is not an error: it is skipped (SlamSystem.track).

A live camera (`RGBDDataset.live`) has no end of its own: there the first Ctrl-C ends its input,
and the run finishes as at the end of a recording (final refinement, every output, complete); a
second one interrupts the refinement as above.
"""

from __future__ import annotations

import contextlib
import logging
import time
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from neuv_slam.config import Config
from neuv_slam.datasets.base import RGBDDataset
from neuv_slam.runs.folder import CHECKPOINT, Interrupted, RunFailed, load_checkpoint
from neuv_slam.runs.monitors import Convergence, SameVolume
from neuv_slam.runs.outputs import trajectory_metrics, write_run_outputs
from neuv_slam.runs.signals import StopFlag
from neuv_slam.runs.viewer import NoViewer, open_viewer
from neuv_slam.slam.system import SlamSystem

__all__ = ["run_sequential"]

log = logging.getLogger("neuv_slam")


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


@dataclass
class _Stop:
    """Why a run ended before its last step: for metrics.json and the one line the user sees."""

    reason: str
    frame: int | None = None  # the frame being processed (None: between frames, or refining)
    error: Exception | None = None

    def metrics(self, dataset: RGBDDataset) -> dict:
        out: dict = {"reason": self.reason, "frame": self.frame}
        if self.frame is not None and self.frame < len(dataset):
            out["files"] = dataset.frame_files(self.frame)
        return out


def _process_frames(
    system: SlamSystem,
    dataset: RGBDDataset,
    cfg: Config,
    clock: _Clock,
    monitors: tuple[SameVolume, Convergence | None, NoViewer],
    stop: StopFlag,
) -> _Stop | None:
    """The frame loop; returns why it stopped early, or None once every frame is processed."""
    same_volume, convergence, viewer = monitors
    start = system.frames_done
    bar = tqdm(total=len(dataset), initial=start, desc=cfg.name, unit="frame")
    frames = dataset.frames(cfg.data.prefetch, start)
    with contextlib.closing(frames), contextlib.closing(bar):
        for i in range(start, len(dataset)):
            if stop.set and dataset.live:  # the end of a live camera's input, not of the run
                log.info("%s: the live input ends after %d frames", stop.signal_name, i)
                dataset.close()
                stop.clear()
                return None
            if stop.set:
                return _Stop(f"interrupted ({stop.signal_name}) before frame {i}")
            try:
                frame = next(frames)
                system.process(frame)
                viewer.on_frame(system, frame)
                clock.pause(same_volume.maybe_render(system, frame))
                if convergence is not None:
                    clock.pause(convergence.maybe_render(system, clock.run_s()))
            except Exception as e:  # the run folder keeps what was done before this frame
                log.exception("frame %d failed", i)
                return _Stop(f"frame {i}: {_one_line(e)}", i, e)
            _log_frame(system, i)
            bar.set_postfix(_progress(system, cfg, i, i + 1 - start, clock))
            bar.update(1)
    return None


def _one_line(e: Exception) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def _finish(system: SlamSystem, stop: StopFlag) -> _Stop | None:
    """The final refinement; returns why it stopped early, or None once it is done."""
    try:
        if system.finish(stop):
            return None
    except Exception as e:
        log.exception("the final refinement failed")
        return _Stop(f"final refinement: {_one_line(e)}", None, e)
    return _Stop(f"interrupted ({stop.signal_name}) during the final refinement")


def run_sequential(cfg: Config, dataset: RGBDDataset, out_dir: Path, resume: bool = False) -> dict:
    """Process the sequence into `out_dir` (see module docstring). Returns metrics.json's content.

    Raises Interrupted after SIGINT / SIGTERM and RunFailed after an error, each once the outputs
    so far and a checkpoint are written (the folder is then resumable).
    """
    device = cfg.mapping.device or cfg.device
    system = SlamSystem(cfg, device)
    wall_before = 0.0
    if resume:
        state = load_checkpoint(out_dir / CHECKPOINT, device)
        system.load_state_dict(state)
        wall_before = float(state.get("wall_s", 0.0))
    clock = _Clock(wall_before)
    convergence = None
    if cfg.eval.convergence_every_s > 0:
        convergence = Convergence(cfg, dataset, out_dir, wall_before)
    same_volume = SameVolume(cfg, out_dir, resume)
    viewer = open_viewer(cfg, out_dir)
    with StopFlag() as stop, contextlib.closing(viewer):
        monitors = (same_volume, convergence, viewer)
        stopped = _process_frames(system, dataset, cfg, clock, monitors, stop)
        if stopped is None:
            stopped = _finish(system, stop)
    metrics = write_run_outputs(
        system,
        dataset,
        cfg,
        out_dir,
        clock.run_s(),
        stopped is None,
        same_volume.metrics() if same_volume.every > 0 else None,
        stopped=None if stopped is None else stopped.metrics(dataset),
    )
    if stopped is None:
        return metrics
    done = f"{system.frames_done} of {len(dataset)} frames done"
    if stopped.error is None:
        raise Interrupted(f"{stopped.reason}, {done}; continue with --resume {out_dir}")
    files = ", ".join(stopped.metrics(dataset).get("files", {}).values())
    raise RunFailed(
        f"{stopped.reason}{f' ({files})' if files else ''}; {done}, outputs so far and a "
        f"checkpoint written: fix the cause, then continue with --resume {out_dir}"
    ) from stopped.error
