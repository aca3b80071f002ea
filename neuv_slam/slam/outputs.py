"""The run folder: trajectories, mesh, checkpoint, metrics and pictures (names are a user contract).

config.yaml, log.txt                 written by the CLI
traj_est.tum, traj_est.txt           estimate, TUM format and one 4x4 c2w per line
traj_gt.tum                          ground truth of the processed frames, where it exists
mesh.ply                             coloured marching-cubes mesh
checkpoint.pt                        everything needed to resume or re-render
metrics.json                         frames, ate, timing, memory (+ "complete": true once finished)
plots/trajectory.png, plots/render_*.png
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import torch

from neuv_slam.eval.timing import peak_rss_mb
from neuv_slam.eval.trajectory import ate, interpolate_poses, write_matrices, write_tum
from neuv_slam.mesh.extract import extract_mesh, save_mesh
from neuv_slam.slam.neural_map import NeuralMap
from neuv_slam.slam.system import Trajectory

__all__ = [
    "estimate_arrays",
    "merge_metrics",
    "plot_trajectory",
    "save_render_plot",
    "trajectory_metrics",
    "write_trajectories",
]


def estimate_arrays(traj: Trajectory, retime: bool) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) estimated c2w at the frames' (colour) timestamps and (N, 4, 4) GT, NaN where missing.

    A tracked pose is the camera's at its depth image's time. With `retime` (output.retime_trajectory)
    the poses are moved to the colour timestamps, at which GT is looked up and which the trajectory
    files carry, by interpolating the tracked trajectory in time (eval.trajectory.interpolate_poses;
    the newest frame extrapolates the last segment). On TUM the two images of a frame are up to 20 ms
    apart, at 0.2-0.4 m/s. Without retime (the default, the protocol of NICE-SLAM, Vox-Fusion and
    the paper), or where the two times are equal, the poses are as tracked.
    """
    est, gt = traj.arrays()
    if not _retimes(traj, retime):
        return est, gt
    t_rgb = np.asarray(traj.timestamps, dtype=np.float64)
    t_depth = np.asarray(traj.depth_timestamps, dtype=np.float64)
    if not np.isfinite(t_depth).all():
        raise ValueError(
            "the trajectory has frames without a depth timestamp (a checkpoint written before they "
            "were recorded): resume with --set output.retime_trajectory=false"
        )
    if np.any(np.diff(t_depth) <= 0):
        raise ValueError(
            "cannot retime the trajectory: the depth timestamps of the processed frames are not "
            "strictly increasing (set output.retime_trajectory=false to write the poses as tracked)"
        )
    return interpolate_poses(est, t_depth, t_rgb), gt


def _retimes(traj: Trajectory, retime: bool) -> bool:
    return retime and len(traj.c2w) >= 2 and traj.timestamps != traj.depth_timestamps


def write_trajectories(out_dir: Path, traj: Trajectory, retime: bool) -> None:
    est, gt = estimate_arrays(traj, retime)
    write_tum(out_dir / "traj_est.tum", traj.timestamps, est)
    write_matrices(out_dir / "traj_est.txt", est)
    has_gt = np.isfinite(gt).all(axis=(1, 2))
    if has_gt.any():
        write_tum(out_dir / "traj_gt.tum", np.asarray(traj.timestamps)[has_gt], gt[has_gt])


def trajectory_metrics(traj: Trajectory, retime: bool) -> dict | None:
    """ATE of the estimate so far (rigid alignment), or None without GT for at least 3 frames."""
    est, gt = estimate_arrays(traj, retime)
    if len(est) < 3 or np.isfinite(gt).all(axis=(1, 2)).sum() < 3:
        return None
    result = ate(est, gt, align="rigid")
    if _retimes(traj, retime):
        result["protocol"] += (
            "; estimate at the colour timestamps: the tracked poses (at the depth images' times) "
            "interpolated in time (output.retime_trajectory)"
        )
    return result


def read_metrics(out_dir: Path) -> dict:
    """The run folder's metrics.json ({} when there is none yet)."""
    path = out_dir / "metrics.json"
    try:
        return json.loads(path.read_text()) if path.is_file() else {}
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e})") from e


def merge_metrics(out_dir: Path, update: dict) -> dict:
    """Merge `update` into metrics.json key by key (other tools' keys are kept)."""
    path = out_dir / "metrics.json"
    data = read_metrics(out_dir)
    data.update(update)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=float) + "\n")
    tmp.replace(path)
    return data


def plot_trajectory(path: Path, traj: Trajectory, retime: bool, size: int = 640) -> None:
    """x-y projection of the estimate (red) and GT (green), as the paper's trajectory figure."""
    est, gt = estimate_arrays(traj, retime)
    pts = [est[:, :2, 3]]
    has_gt = np.isfinite(gt).all(axis=(1, 2))
    if has_gt.any():
        pts.append(gt[has_gt, :2, 3])
    allp = np.concatenate(pts)
    lo, hi = allp.min(0), allp.max(0)
    scale = (size - 80) / max(float((hi - lo).max()), 1e-3)
    img = np.full((size, size, 3), 255, np.uint8)

    def px(p: np.ndarray) -> np.ndarray:
        q = (p - lo) * scale + 40
        return np.stack([q[:, 0], size - q[:, 1]], 1).round().astype(np.int32)

    if has_gt.any():
        cv2.polylines(img, [px(gt[has_gt, :2, 3])], False, (0, 160, 0), 2, cv2.LINE_AA)
    cv2.polylines(img, [px(est[:, :2, 3])], False, (0, 0, 220), 2, cv2.LINE_AA)
    cv2.putText(img, "GT", (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 160, 0), 1)
    cv2.putText(img, "estimate", (10, 40), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 220), 1)
    cv2.putText(
        img,
        f"x-y plane, {100 / scale:.3g} cm per pixel",
        (10, size - 10),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.45,
        (0, 0, 0),
        1,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), img)


def _depth_vis(depth: np.ndarray, dmax: float) -> np.ndarray:
    d = np.clip(depth / max(dmax, 1e-6), 0, 1)
    vis = cv2.applyColorMap((d * 255).astype(np.uint8), cv2.COLORMAP_TURBO)
    vis[depth <= 0] = 0
    return vis


def save_render_plot(
    path: Path, rgb: np.ndarray, depth: np.ndarray, rgb_ref: np.ndarray, depth_ref: np.ndarray
) -> None:
    """2x2 picture: input colour | rendered colour over input depth | rendered depth."""
    dmax = float(np.percentile(depth_ref[depth_ref > 0], 99)) if (depth_ref > 0).any() else 1.0

    def bgr(x: np.ndarray) -> np.ndarray:
        return cv2.cvtColor((np.clip(x, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2BGR)

    top = np.concatenate([bgr(rgb_ref), bgr(rgb)], 1)
    bottom = np.concatenate([_depth_vis(depth_ref, dmax), _depth_vis(depth, dmax)], 1)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), np.concatenate([top, bottom], 0))


def write_mesh(out_dir: Path, nmap: NeuralMap, spacing: float):
    mesh = extract_mesh(nmap.hmv, nmap.field, spacing=spacing)
    save_mesh(mesh, out_dir / "mesh.ply")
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
