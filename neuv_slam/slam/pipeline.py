"""Run a whole sequence: sequential (one process, deterministic) or two processes; write the run folder.

Interruption: Ctrl-C (SIGINT) finishes the frame in progress, then writes the outputs so far and a
checkpoint, and raises `Interrupted`; `--resume RUN_DIR` loads that checkpoint and continues. In
sequential mode a resumed run ends in the same state as an uninterrupted one (all RNG and optimiser
state is in the checkpoint).
"""

from __future__ import annotations

import json
import logging
import math
import signal
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from neuv_slam.config import Config
from neuv_slam.datasets.base import RGBDDataset
from neuv_slam.datasets.frame import Frame
from neuv_slam.eval.image_metrics import psnr
from neuv_slam.slam.checkpoint import load_checkpoint, save_checkpoint
from neuv_slam.slam.outputs import (
    memory_metrics,
    merge_metrics,
    plot_trajectory,
    read_metrics,
    save_render_plot,
    trajectory_metrics,
    write_mesh,
    write_trajectories,
)
from neuv_slam.slam.system import SlamSystem, Trajectory

__all__ = ["CHECKPOINT", "Interrupted", "is_complete", "run_slam", "write_run_outputs"]

CHECKPOINT = "checkpoint.pt"
log = logging.getLogger("neuv_slam")


def is_complete(out_dir: Path) -> bool:
    """Whether the run folder holds a finished run (metrics.json with "complete": true)."""
    path = Path(out_dir) / "metrics.json"
    if not path.is_file():
        return False
    try:
        return json.loads(path.read_text()).get("complete") is True
    except json.JSONDecodeError:
        return False


class Interrupted(RuntimeError):
    """The run was stopped by SIGINT after writing its partial outputs and checkpoint."""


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


def _render_views(system_nmap, dataset: RGBDDataset, traj: Trajectory, cfg: Config, out_dir: Path):
    """Rendered-vs-input pictures for a few processed frames, at most 320 px wide."""
    n = len(traj.indices)
    if n == 0 or cfg.output.render_frames <= 0:
        return {}
    picks = np.unique(np.linspace(0, n - 1, cfg.output.render_frames).round().astype(int))
    psnrs = {}
    for p in picks:
        frame = dataset[int(p)] if traj.indices[p] == dataset[int(p)].index else None
        if frame is None:
            continue
        k = frame.intrinsics
        factor = max(1, int(np.ceil(k.width / 320)))
        while k.width % factor or k.height % factor:
            factor += 1
        ks = k.downscaled(factor)
        rgb, depth = system_nmap.render_image(torch.as_tensor(traj.c2w[p]), ks)
        ref_rgb = frame.rgb[factor // 2 :: factor, factor // 2 :: factor][: ks.height, : ks.width]
        ref_d = frame.depth[factor // 2 :: factor, factor // 2 :: factor][: ks.height, : ks.width]
        save_render_plot(
            out_dir / "plots" / f"render_{frame.index:06d}.png",
            rgb.cpu().numpy(),
            depth.cpu().numpy(),
            ref_rgb,
            ref_d,
        )
        psnrs[frame.index] = float(psnr(rgb.cpu(), torch.as_tensor(ref_rgb)))
    return psnrs


def _view_psnr(system: SlamSystem, c2w, frame: Frame) -> float:
    """PSNR of the map rendered at c2w (4, 4) against frame's image, all pixels, full resolution."""
    rgb, _ = system.nmap.render_image(torch.as_tensor(c2w), frame.intrinsics)
    return float(psnr(rgb.cpu().clamp(0, 1), torch.as_tensor(frame.rgb)))


class _Convergence:
    """The convergence experiment: every `eval.convergence_every_s` seconds of run time, render the
    first frame's view (at its GT pose where known, so tracking error does not enter) and record its
    PSNR against the input image, into convergence.json as [{"wall_s", "psnr", "frame"}]."""

    def __init__(
        self, cfg: Config, dataset: RGBDDataset, out_dir: Path, wall_before: float = 0.0
    ) -> None:
        """wall_before: run time already spent before a resume; the points recorded until then are
        read back from convergence.json and the next render comes at the next multiple of the period."""
        self.every = cfg.eval.convergence_every_s
        self.frame = dataset[0]
        self.path = out_dir / "convergence.json"
        self.points: list[dict] = []
        if wall_before > 0 and self.path.is_file():
            self.points = json.loads(self.path.read_text())
        self.next = self.every * (math.floor(wall_before / self.every) + 1)

    def maybe_render(self, system: SlamSystem, wall_s: float) -> float:
        """Render if a checkpoint time has passed; returns the seconds it took."""
        if wall_s < self.next:
            return 0.0
        t0 = time.perf_counter()
        pose = self.frame.c2w_gt if self.frame.c2w_gt is not None else system.traj.c2w[0]
        value = _view_psnr(system, pose, self.frame)
        self.points.append({"wall_s": wall_s, "psnr": value, "frame": self.frame.index})
        self.path.write_text(json.dumps(self.points, indent=1) + "\n")
        while self.next <= wall_s:
            self.next += self.every
        return time.perf_counter() - t0


class _SameVolume:
    """Rendering under the same training volume (paper Table 5, "rendering was conducted at every
    keyframe interval"): right after the mapping step of every `eval.same_volume_every`-th
    processed frame (positions 0, n, 2n, ...), render that frame at its estimated pose and record
    its PSNR against the input image. Every method then renders after the same frames of training.
    """

    def __init__(self, cfg: Config, out_dir: Path, resume: bool) -> None:
        self.every = cfg.eval.same_volume_every
        self.mapping_every = cfg.mapping.every
        self.points: list[dict] = []
        self.render_s = 0.0
        if resume:  # the frames rendered before the interruption, saved with its outputs
            previous = read_metrics(out_dir).get("same_volume") or {}
            self.points = list(previous.get("per_frame", []))
            self.render_s = float(previous.get("render_s", 0.0))

    def maybe_render(self, system: SlamSystem, frame: Frame) -> float:
        """Render if the frame just processed is due (call after `system.process(frame)`); returns
        the seconds it took."""
        position = system.frames_done - 1
        if self.every == 0 or position % self.every:
            return 0.0
        t0 = time.perf_counter()
        value = _view_psnr(system, system.traj.c2w[-1], frame)
        mapped = position % self.mapping_every == 0
        self.points.append({"frame": frame.index, "psnr": value, "mapped": mapped})
        dt = time.perf_counter() - t0
        self.render_s += dt
        return dt

    def metrics(self) -> dict:
        values = [p["psnr"] for p in self.points]
        unmapped = ""
        if self.every % self.mapping_every:
            unmapped = (
                f"; eval.same_volume_every={self.every} is not a multiple of mapping.every="
                f"{self.mapping_every}, so frames with mapped=false were rendered after tracking only"
            )
        return {
            "psnr": float(np.mean(values)) if values else None,
            "every": self.every,
            "per_frame": self.points,
            "render_s": self.render_s,
            "protocol": f"during the run, right after the mapping step of every {self.every}-th "
            "processed frame (positions 0, n, 2n, ...), that frame rendered at full resolution at "
            "its estimated pose; PSNR of the colour clamped to [0, 1] against the input image, "
            "all pixels, mean over those frames; render time excluded from the run's wall time"
            + unmapped,
        }


def write_run_outputs(
    system: SlamSystem,
    dataset: RGBDDataset,
    cfg: Config,
    out_dir: Path,
    wall_s: float,
    complete: bool,
    same_volume: dict | None = None,
) -> dict:
    """Everything of the run-folder contract; metrics.json gets "complete": true only when finished.

    Reconstruction and full rendering metrics (culling, LPIPS, every k-th frame) are
    scripts/eval_run.py's job: they need the GT mesh and take minutes. same_volume: the
    same-training-volume rendering block (sequential mode); the two-process mode does not measure
    it, which metrics.json then says (psnr null) when `eval.same_volume_every` asks for it.
    """
    retime = cfg.output.retime_trajectory
    write_trajectories(out_dir, system.traj, retime)
    plot_trajectory(out_dir / "plots" / "trajectory.png", system.traj, retime)
    if cfg.output.save_checkpoint or not complete:
        save_checkpoint(system.state_dict(), out_dir / CHECKPOINT)
    mesh = write_mesh(out_dir, system.nmap, cfg.output.mesh_spacing)
    n = len(system.traj.indices)
    metrics: dict = {
        "frames": n,
        "timing": {
            "tracking_ms_per_iter": float(np.mean(system.tracking_ms))
            if system.tracking_ms
            else None,
            "mapping_ms_per_iter": float(np.mean(system.mapper.iter_ms))
            if system.mapper.iter_ms
            else None,
            "wall_s": wall_s,
            "fps": n / wall_s if wall_s > 0 else None,
            "protocol": "fps = processed frames / wall-clock seconds of the whole run "
            "(loading, tracking, mapping; outputs excluded); per-iteration times are means of "
            "perf_counter (CPU) around one optimiser iteration",
        },
        "memory": memory_metrics(system.nmap),
        "mesh": {"vertices": len(mesh.vertices), "faces": len(mesh.faces)},
        "complete": False,
    }
    ate = trajectory_metrics(system.traj, retime)
    if ate is not None:
        metrics["ate"] = ate
    if same_volume is not None:
        metrics["same_volume"] = same_volume
    elif cfg.eval.same_volume_every > 0:
        metrics["same_volume"] = {
            "psnr": None,
            "protocol": f"not measured: slam.mode={cfg.slam.mode} renders no frames during the "
            "run (only the sequential mode does)",
        }
    metrics["render_psnr_preview"] = _render_views(system.nmap, dataset, system.traj, cfg, out_dir)
    metrics["complete"] = complete
    return merge_metrics(out_dir, metrics)


def run_slam(cfg: Config, dataset: RGBDDataset, out_dir: Path, resume: bool = False) -> dict:
    """Process the sequence into `out_dir` (see module docstring). Returns metrics.json's content."""
    if cfg.slam.mode == "multiprocess":
        from neuv_slam.slam.multiprocess import run_multiprocess

        return run_multiprocess(cfg, dataset, out_dir, resume)
    device = cfg.mapping.device or cfg.device
    system = SlamSystem(cfg, device)
    wall_before = 0.0
    if resume:
        state = load_checkpoint(out_dir / CHECKPOINT, device)
        system.load_state_dict(state)
        wall_before = float(state.get("wall_s", 0.0))
    start = system.frames_done
    t0 = time.perf_counter()
    paused = 0.0  # seconds spent on evaluation renders, excluded from the run's time
    convergence = None
    if cfg.eval.convergence_every_s > 0:
        convergence = _Convergence(cfg, dataset, out_dir, wall_before)
    same_volume = _SameVolume(cfg, out_dir, resume)
    interrupted = False
    bar = tqdm(total=len(dataset), initial=start, desc=cfg.name, unit="frame")
    with _StopFlag() as stop:
        for i in range(start, len(dataset)):
            frame = dataset[i]
            system.process(frame)
            paused += same_volume.maybe_render(system, frame)
            log.info(
                "frame %d: %d sparse / %d dense voxels, %d keyframes",
                i,
                system.nmap.hmv.num_sparse,
                system.nmap.hmv.num_dense,
                len(system.mapper.keyframes),
            )
            if convergence is not None:
                paused += convergence.maybe_render(
                    system, wall_before + time.perf_counter() - t0 - paused
                )
            post = {"fps": f"{(i + 1 - start) / (time.perf_counter() - t0 - paused):.2f}"}
            if i % 10 == 9:
                a = trajectory_metrics(system.traj, cfg.output.retime_trajectory)
                if a is not None:
                    post["ate_cm"] = f"{a['rmse_cm']:.2f}"
            bar.set_postfix(post)
            bar.update(1)
            if stop.set and i + 1 < len(dataset):
                interrupted = True
                break
    bar.close()
    complete = not interrupted
    if complete:
        system.finish()
    wall_s = wall_before + time.perf_counter() - t0 - paused
    metrics = write_run_outputs(
        system,
        dataset,
        cfg,
        out_dir,
        wall_s,
        complete,
        same_volume.metrics() if same_volume.every > 0 else None,
    )
    if interrupted:
        state = system.state_dict()
        state["wall_s"] = wall_s
        save_checkpoint(state, out_dir / CHECKPOINT)
        raise Interrupted(
            f"stopped after {system.frames_done} of {len(dataset)} frames; "
            f"continue with --resume {out_dir}"
        )
    return metrics
