"""What a run writes into its folder (names: neuv_slam/runs/folder.py): trajectories, mesh, plots,
and the trajectory and memory blocks of metrics.json."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from neuv_slam.config import Config
from neuv_slam.datasets.base import RGBDDataset, block_centres
from neuv_slam.mesh.extract import extract_mesh, save_mesh
from neuv_slam.metrics.image import psnr
from neuv_slam.metrics.timing import peak_rss_mb
from neuv_slam.metrics.trajectory import write_matrices, write_tum
from neuv_slam.runs.estimates import ON_KEYFRAMES, estimate_arrays, trajectory_metrics
from neuv_slam.runs.folder import (
    CHECKPOINT,
    MESH,
    PLOTS,
    TRAJ_EST_TUM,
    TRAJ_EST_TXT,
    TRAJ_GT_TUM,
    TRAJ_ONLINE_TUM,
    merge_metrics,
    save_checkpoint,
)
from neuv_slam.runs.plots import plot_trajectory, save_render_plot
from neuv_slam.slam.neural_map import NeuralMap
from neuv_slam.slam.system import SlamSystem
from neuv_slam.slam.trajectory import Trajectory

__all__ = [
    "estimate_arrays",
    "plot_trajectory",
    "save_render_plot",
    "trajectory_metrics",
    "write_run_outputs",
    "write_trajectories",
]


def write_trajectories(
    out_dir: Path, traj: Trajectory, retime: bool, keyframes: dict[int, np.ndarray] | None = None
) -> None:
    """traj_est.tum / .txt (on the refined keyframes, if given), traj_online.tum (as tracked, when
    keyframes are given) and traj_gt.tum."""
    est, gt = estimate_arrays(traj, retime, keyframes)
    write_tum(out_dir / TRAJ_EST_TUM, traj.timestamps, est)
    write_matrices(out_dir / TRAJ_EST_TXT, est)
    if keyframes is not None:
        write_tum(out_dir / TRAJ_ONLINE_TUM, traj.timestamps, estimate_arrays(traj, retime)[0])
    has_gt = np.isfinite(gt).all(axis=(1, 2))
    if has_gt.any():
        write_tum(out_dir / TRAJ_GT_TUM, np.asarray(traj.timestamps)[has_gt], gt[has_gt])


def write_mesh(out_dir: Path, nmap: NeuralMap, spacing: float):
    mesh = extract_mesh(nmap.hmv, nmap.field, spacing=spacing)
    save_mesh(mesh, out_dir / MESH)
    return mesh


def memory_metrics(nmap: NeuralMap) -> dict:
    s = nmap.memory_stats()
    out = {
        "embedding_mb": s["embedding_mb"],
        "decoder_mb": s["decoder_mb"],
        "sparse_voxels": s["sparse_voxels"],
        "dense_voxels": s["dense_voxels"],
        "vertices": s["vertices"],
        "peak_rss_mb": peak_rss_mb(),
    }
    if torch.cuda.is_available() and nmap.device.type == "cuda":
        out["peak_cuda_mb"] = torch.cuda.max_memory_allocated(nmap.device) / 2**20
    return out


def _render_views(system_nmap, dataset: RGBDDataset, traj: Trajectory, cfg: Config, out_dir: Path):
    """Rendered-vs-input pictures for a few processed frames, at most 320 px wide."""
    n = len(traj.indices)
    if n == 0 or cfg.output.render_frames <= 0:
        return {}
    picks = np.unique(np.linspace(0, n - 1, cfg.output.render_frames).round().astype(int))
    psnrs = {}
    for p in picks:
        frame = dataset[int(p)]
        if traj.indices[p] != frame.index:
            continue
        k = frame.intrinsics
        factor = k.shrink_factor(320)
        ks = k.downscaled(factor)
        rgb, depth = system_nmap.render_image(torch.as_tensor(traj.c2w[p]), ks)
        ref_rgb, ref_d = block_centres(frame.rgb, factor), block_centres(frame.depth, factor)
        save_render_plot(
            out_dir / PLOTS / f"render_{frame.index:06d}.png",
            rgb.cpu().numpy(),
            depth.cpu().numpy(),
            ref_rgb,
            ref_d,
        )
        psnrs[frame.index] = float(psnr(rgb.cpu(), torch.as_tensor(ref_rgb)))
    return psnrs


def _timing(system: SlamSystem, wall_s: float) -> dict:
    n = len(system.traj.indices)
    online_s = wall_s - system.refinement_s
    return {
        "tracking_ms_per_iter": float(np.mean(system.tracking_ms)) if system.tracking_ms else None,
        "mapping_ms_per_iter": float(np.mean(system.mapper.iter_ms))
        if system.mapper.iter_ms
        else None,
        "tracking_sdf_ms_per_frame": float(np.mean(system.align_ms)) if system.align_ms else None,
        "wall_s": wall_s,
        "fps": n / wall_s if wall_s > 0 else None,
        "refinement_s": system.refinement_s,
        "online_fps": n / online_s if online_s > 0 else None,
        "protocol": "fps = processed frames / wall-clock seconds of the whole run "
        "(loading, tracking, mapping, the final refinement; outputs excluded); online_fps the "
        "same without the final refinement's refinement_s (the rate of the frames themselves, "
        "as a live camera sees it); per-iteration times are means of perf_counter (CPU) around "
        "one optimiser iteration; tracking_sdf_ms_per_frame: the point-to-SDF stage before "
        "them (tracking.sdf_iters), per frame, None without one",
    }


def _tracking_blocks(system: SlamSystem, n: int) -> dict:
    return {
        "tracking": {
            "lost_frames": sum(s["reason"].startswith("lost") for s in system.skipped),
            "retries": system.retries,
            "iters_mean": len(system.tracking_ms) / max(1, n - 1),
            "protocol": "lost: tracked frames judged implausible (slam.guard) and kept at the "
            "prediction; retries: trackings rerun from another start; iters_mean: tracking "
            "iterations per frame after the first, retries included",
        },
        "skipped_frames": {
            "count": len(system.skipped),
            "frames": system.skipped,
            "protocol": "frames neither tracked nor mapped (too little valid depth, or no ray "
            "hitting the map); their pose is the motion model's prediction",
        },
    }


def _optional_blocks(dataset: RGBDDataset, cfg: Config, same_volume: dict | None) -> dict:
    """metrics.json's "live" (a live camera's frame counts) and "same_volume" blocks."""
    out: dict = {}
    live = dataset.live_stats()
    if live is not None:
        out["live"] = {
            **live,
            "protocol": "received: framesets the camera delivered during the run; taken: those "
            "processed (one per frame, each the newest); dropped: those replaced by a newer one "
            "while the run was busy",
        }
    if same_volume is not None:
        out["same_volume"] = same_volume
    elif cfg.eval.same_volume_every > 0:
        out["same_volume"] = {
            "psnr": None,
            "protocol": f"not measured: slam.mode={cfg.slam.mode} renders no frames during the "
            "run (only the sequential mode does)",
        }
    return out


def write_run_outputs(
    system: SlamSystem,
    dataset: RGBDDataset,
    cfg: Config,
    out_dir: Path,
    wall_s: float,
    complete: bool,
    same_volume: dict | None = None,
    stopped: dict | None = None,
) -> dict:
    """Everything of the run-folder contract; metrics.json gets "complete": true only when finished.

    Reconstruction and full rendering metrics (culling, LPIPS, every k-th frame) are
    scripts/eval_run.py's job: they need the GT mesh and take minutes. same_volume: the
    same-training-volume rendering block (sequential mode); the two-process mode does not measure
    it, which metrics.json then says (psnr null) when `eval.same_volume_every` asks for it.
    stopped: why an incomplete run stopped ({"reason", "frame", "files"}), into metrics.json.
    The checkpoint is written first, so that a run that stopped on an error stays resumable even if
    its other outputs cannot be written.
    """
    if cfg.output.save_checkpoint or not complete:
        # wall_s: a resumed run's clock continues from it.
        save_checkpoint({**system.state_dict(), "wall_s": wall_s}, out_dir / CHECKPOINT)
    retime = cfg.output.retime_trajectory
    n = len(system.traj.indices)
    keyframes = system.mapper.keyframe_poses()
    write_trajectories(out_dir, system.traj, retime, keyframes)
    if n > 0:
        path = out_dir / PLOTS / "trajectory.png"
        plot_trajectory(path, system.traj, retime, keyframes=keyframes)
    mesh = write_mesh(out_dir, system.nmap, cfg.output.mesh_spacing)
    metrics: dict = {
        "frames": n,
        "timing": _timing(system, wall_s),
        "memory": memory_metrics(system.nmap),
        "mesh": {"vertices": len(mesh.vertices), "faces": len(mesh.faces)},
        **_tracking_blocks(system, n),
        "complete": False,
    }
    ate = trajectory_metrics(system.traj, retime, keyframes)
    if ate is not None:
        metrics["ate"] = ate
        metrics["ate"]["protocol"] += f"; {ON_KEYFRAMES}"
        metrics["ate_online"] = trajectory_metrics(system.traj, retime)
        metrics["ate_online"]["protocol"] += (
            "; each frame's pose as tracked online (traj_online.tum)"
        )
    metrics.update(_optional_blocks(dataset, cfg, same_volume))
    metrics["render_psnr_preview"] = _render_views(system.nmap, dataset, system.traj, cfg, out_dir)
    metrics["stopped"] = stopped
    metrics["complete"] = complete
    return merge_metrics(out_dir, metrics)
