"""Classical peer baseline: Open3D tensor dense RGB-D SLAM or frame-to-frame RGB-D odometry.

Two methods, both on CPU with Open3D's tensor pipelines (0.20):

- `model`: frame-to-model tracking as Open3D's examples/python/t_reconstruction_system/dense_slam.py
  does it: a TSDF voxel block grid (`open3d.t.pipelines.slam.Model`), each frame tracked against the
  depth ray-cast from the model at the previous pose (point-to-plane), then integrated.
- `odometry`: frame-to-frame multi-scale RGB-D odometry (`rgbd_odometry_multi_scale`), poses chained
  without a map. Point-to-plane loss by default: on both excerpts it is the more accurate one (TUM
  fr1/xyz 144 frames 1.98 vs 5.77 cm ATE for `--odometry-method hybrid`, Replica room0 20 frames
  0.063 vs 0.23 cm; the photometric term hurts here, with uint8 or float colour alike).

Frames come from the project's own loaders (`neuv_slam.datasets.make_dataset`), so they are exactly
what neuv_slam sees: undistorted, registered, depth in metres (hence depth_scale 1.0 for Open3D). The
loader is forced to full resolution (`data.downscale=1`, `data.crop_edge=0`, put before the `--set`
overrides). The first pose is the first frame's ground truth, as neuv_slam's, so the trajectory lives
in the GT frame. The output folder follows the neuv_slam run-folder format: traj_est.tum,
traj_est.txt, traj_gt.tum, config.yaml and metrics.json (frames, ate with rigid alignment, timing with
fps = frames / wall seconds of the loop, loading included, and the peer's parameters), written by
neuv_slam's own writers, so `--set output.retime_trajectory=true` retimes the peer's TUM poses as it
does neuv_slam's (docs/conventions.md section 1).

Reproduce (TUM fr1/xyz excerpt, then Replica room0 excerpt):

    python scripts/peer_open3d.py configs/tum/fr1_xyz.yaml --method model \
        --set data.root=../shared/data/tum_fr1_xyz_first150 --output /tmp/peer/tum_model
    python scripts/peer_open3d.py configs/tum/fr1_xyz.yaml --method odometry \
        --set data.root=../shared/data/tum_fr1_xyz_first150 --output /tmp/peer/tum_odo
    python scripts/peer_open3d.py configs/replica/room0.yaml --method model \
        --set data.root=../shared/data/replica_room0_first20 --output /tmp/peer/rep_model
    python scripts/peer_open3d.py configs/replica/room0.yaml --method odometry \
        --set data.root=../shared/data/replica_room0_first20 --output /tmp/peer/rep_odo
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from neuv_slam.config import ConfigError, load_config, save_config
from neuv_slam.datasets import DatasetError, Frame, make_dataset
from neuv_slam.runs.outputs import trajectory_metrics, write_trajectories
from neuv_slam.slam.trajectory import Trajectory

# Loader overrides giving full-resolution, uncropped frames (the peer's own resolution).
FULL_RESOLUTION = ["data.downscale=1", "data.crop_edge=0"]


def _import_open3d():
    try:
        import open3d as o3d
    except ImportError as e:
        raise SystemExit(
            "peer_open3d: Open3D is not installed (pip install 'open3d-cpu>=0.18' or the 'eval' "
            f"extra): {e}"
        ) from e
    return o3d


def _images(o3d, frame: Frame):
    """(color, depth) Open3D tensor images: float32 RGB in [0, 1] and float32 depth in metres."""
    color = o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(frame.rgb, dtype=np.float32)))
    depth = o3d.t.geometry.Image(
        o3d.core.Tensor(np.ascontiguousarray(frame.depth, dtype=np.float32))
    )
    return color, depth


class FrameToModel:
    """Open3D dense SLAM: track against the ray-cast model frame, integrate, ray-cast again."""

    def __init__(self, o3d, args, K: np.ndarray, height: int, width: int, c2w0: np.ndarray):
        self.o3d, self.args = o3d, args
        device = o3d.core.Device(args.device)
        intrinsics = o3d.core.Tensor(K, o3d.core.float64)
        self.model = o3d.t.pipelines.slam.Model(
            args.voxel_size,
            args.block_resolution,
            args.block_count,
            o3d.core.Tensor(c2w0, o3d.core.float64),
            device,
        )
        self.input_frame = o3d.t.pipelines.slam.Frame(height, width, intrinsics, device)
        self.raycast_frame = o3d.t.pipelines.slam.Frame(height, width, intrinsics, device)
        self.c2w = o3d.core.Tensor(c2w0, o3d.core.float64)
        self.n = 0

    def step(self, frame: Frame) -> tuple[np.ndarray, float | None]:
        a = self.args
        color, depth = _images(self.o3d, frame)
        self.input_frame.set_data_from_image("depth", depth)
        self.input_frame.set_data_from_image("color", color)
        fitness = None
        if self.n > 0:
            result = self.model.track_frame_to_model(
                self.input_frame, self.raycast_frame, a.depth_scale, a.depth_max, a.depth_diff
            )
            fitness = float(result.fitness)
            self.c2w = self.c2w @ result.transformation  # result: previous-from-current camera
        self.model.update_frame_pose(self.n, self.c2w)
        self.model.integrate(self.input_frame, a.depth_scale, a.depth_max, a.trunc_multiplier)
        self.model.synthesize_model_frame(
            self.raycast_frame, a.depth_scale, a.depth_min, a.depth_max, a.trunc_multiplier, False
        )
        self.n += 1
        return self.c2w.cpu().numpy(), fitness


class FrameToFrame:
    """Open3D multi-scale RGB-D odometry of each frame against the previous one."""

    def __init__(self, o3d, args, K: np.ndarray, c2w0: np.ndarray):
        self.o3d, self.args = o3d, args
        self.device = o3d.core.Device(args.device)
        self.intrinsics = o3d.core.Tensor(K, o3d.core.float64)
        odo = o3d.t.pipelines.odometry
        self.method = {
            "hybrid": odo.Method.Hybrid,
            "point_to_plane": odo.Method.PointToPlane,
            "intensity": odo.Method.Intensity,
        }[args.odometry_method]
        self.criteria = [odo.OdometryConvergenceCriteria(n) for n in args.iterations]
        self.params = odo.OdometryLossParams(depth_outlier_trunc=args.depth_diff)
        self.c2w = c2w0.copy()
        self.previous = None

    def step(self, frame: Frame) -> tuple[np.ndarray, float | None]:
        a, o3d = self.args, self.o3d
        color, depth = _images(o3d, frame)
        current = o3d.t.geometry.RGBDImage(color, depth).to(self.device)
        fitness = None
        if self.previous is not None:
            result = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                current,
                self.previous,
                self.intrinsics,
                o3d.core.Tensor(np.eye(4), o3d.core.float64),
                a.depth_scale,
                a.depth_max,
                self.criteria,
                self.method,
                self.params,
            )
            fitness = float(result.fitness)
            # source = current, target = previous: the transformation maps current-camera points
            # into the previous camera.
            self.c2w = self.c2w @ result.transformation.cpu().numpy()
        self.previous = current
        return self.c2w.copy(), fitness


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config", help="neuv_slam config (e.g. configs/tum/fr1_xyz.yaml)")
    parser.add_argument("--preset", default=None)
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--output", required=True, help="run folder to write")
    parser.add_argument("--method", choices=["model", "odometry"], default="model")
    parser.add_argument("--frames", type=int, default=-1, help="frames to process (-1 = all)")
    parser.add_argument("--voxel-size", type=float, default=0.01, help="metres")
    parser.add_argument("--depth-max", type=float, default=3.0, help="depth cut, metres")
    parser.add_argument("--depth-min", type=float, default=0.1, help="ray-cast near bound, metres")
    parser.add_argument(
        "--depth-diff",
        type=float,
        default=0.07,
        help="correspondence depth-difference threshold (outlier truncation), metres",
    )
    parser.add_argument("--trunc-multiplier", type=float, default=8.0, help="TSDF trunc / voxel")
    parser.add_argument("--block-resolution", type=int, default=16)
    parser.add_argument(
        "--block-count",
        type=int,
        default=10000,
        help="initial voxel blocks (the CPU hash map grows past it; ~900 used on either excerpt)",
    )
    parser.add_argument(
        "--odometry-method",
        choices=["hybrid", "point_to_plane", "intensity"],
        default="point_to_plane",
        help="loss of the frame-to-frame odometry (see the module docstring)",
    )
    parser.add_argument(
        "--iterations",
        type=int,
        nargs="+",
        default=[10, 5, 3],
        help="odometry iterations per pyramid level (Open3D's criteria_list order)",
    )
    parser.add_argument("--device", default="CPU:0")
    args = parser.parse_args(argv)
    args.depth_scale = 1.0  # the loaders give metres
    for name in ("voxel_size", "depth_max", "depth_min", "depth_diff", "trunc_multiplier"):
        if not getattr(args, name) > 0:
            parser.error(f"--{name.replace('_', '-')} must be > 0, got {getattr(args, name)}")
    if args.depth_min >= args.depth_max:
        parser.error(f"--depth-min ({args.depth_min}) must be below --depth-max ({args.depth_max})")
    if args.block_resolution <= 0 or args.block_count <= 0:
        parser.error("--block-resolution and --block-count must be > 0")
    if not args.iterations or min(args.iterations) <= 0:
        parser.error("--iterations must be positive integers")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    o3d = _import_open3d()
    overrides = [*FULL_RESOLUTION, *args.overrides]
    if args.frames >= 0:
        overrides.append(f"data.max_frames={args.frames}")
    try:
        cfg = load_config(args.config, overrides, args.preset)
        ds = make_dataset(cfg.data)
    except (ConfigError, DatasetError, FileNotFoundError) as e:
        sys.exit(f"peer_open3d: {e}")
    if len(ds) < 2:
        sys.exit(f"peer_open3d: {ds.root} gives {len(ds)} frame(s); at least 2 are needed")
    out = Path(args.output)
    if out.exists() and any(out.iterdir()):
        sys.exit(f"peer_open3d: {out} is not empty; give a new --output folder")
    out.mkdir(parents=True, exist_ok=True)

    k = ds.intrinsics
    print(
        f"peer_open3d: {args.method} on {ds.sequence}, {len(ds)} frames {k.width}x{k.height}, "
        f"Open3D {o3d.__version__}, device {args.device}",
        flush=True,
    )
    traj, fitness = Trajectory(), []
    tracker = None
    t0 = time.perf_counter()
    for i in range(len(ds)):
        frame = ds[i]
        if tracker is None:
            if frame.c2w_gt is None:
                sys.exit("peer_open3d: the first frame has no ground-truth pose to start from")
            c2w0 = np.asarray(frame.c2w_gt, dtype=np.float64)
            K = frame.intrinsics.matrix()
            if args.method == "model":
                tracker = FrameToModel(o3d, args, K, k.height, k.width, c2w0)
            else:
                tracker = FrameToFrame(o3d, args, K, c2w0)
        c2w, fit = tracker.step(frame)
        if not np.isfinite(c2w).all():
            sys.exit(f"peer_open3d: tracking diverged at frame {i} (non-finite pose)")
        traj.append(frame, torch.as_tensor(c2w, dtype=torch.float64), frame.c2w_gt)
        fitness.append(fit)
    wall = time.perf_counter() - t0

    # The same files and ATE as a neuv_slam run, output.retime_trajectory included.
    write_trajectories(out, traj, cfg.output.retime_trajectory)
    save_config(cfg, out / "config.yaml", {"peer": "open3d", "method": args.method})

    fits = [f for f in fitness if f is not None]
    blocks = {}
    if isinstance(tracker, FrameToModel):
        hashmap = tracker.model.get_hashmap()
        blocks = {"blocks_used": int(hashmap.size()), "block_capacity": int(hashmap.capacity())}
    metrics = {
        "frames": len(traj.c2w),
        "method": {"model": "open3d_frame_to_model", "odometry": "open3d_frame_to_frame"}[
            args.method
        ],
        "voxel_size": args.voxel_size,
        "depth_max": args.depth_max,
        "open3d_version": o3d.__version__,
        "timing": {
            "wall_s": wall,
            "fps": len(traj.c2w) / wall,
            "protocol": "fps = frames / wall-clock seconds of the tracking loop, loading included",
        },
        "params": {
            "depth_scale": args.depth_scale,
            "depth_min": args.depth_min,
            "depth_diff": args.depth_diff,
            "device": args.device,
            **(
                {
                    "block_resolution": args.block_resolution,
                    "block_count": args.block_count,
                    "trunc_voxel_multiplier": args.trunc_multiplier,
                    "tracking": "point_to_plane, criteria 6/3/1 (Open3D defaults)",
                    **blocks,
                }
                if args.method == "model"
                else {
                    "odometry_method": args.odometry_method,
                    "iterations": args.iterations,
                    "init": "identity",
                }
            ),
        },
        "data": {
            "config": args.config,
            "overrides": overrides,
            "preset": args.preset,
            "sequence": ds.sequence,
            "width": k.width,
            "height": k.height,
            "intrinsics": [k.fx, k.fy, k.cx, k.cy],
        },
        "fitness": {"min": min(fits), "mean": float(np.mean(fits))} if fits else None,
        "complete": True,
    }
    ate = trajectory_metrics(traj, cfg.output.retime_trajectory)
    if ate is not None:
        metrics["ate"] = ate
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1) + "\n")
    rmse = metrics.get("ate", {}).get("rmse_cm")
    ate_text = f"ATE RMSE {rmse:.3f} cm" if rmse is not None else "no ATE (too few GT poses)"
    n = len(traj.c2w)
    print(f"peer_open3d: {n} frames, {ate_text}, {n / wall:.2f} FPS -> {out}")


if __name__ == "__main__":
    main()
