"""What evaluation reads from a finished run folder: the estimated trajectory, the ground truth paired
with it, and the run's config and dataset (rebuilt from its config.yaml, on first use only).

Poses are paired by timestamp: `traj_est.txt` holds the poses and `traj_est.tum` their timestamps;
`traj_gt.tum` (or else the dataset's ground truth) is matched to them within TIMESTAMP_TOL.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from neuv_slam.config import Config, load_config
from neuv_slam.datasets import RGBDDataset, make_dataset
from neuv_slam.metrics.trajectory import read_matrices, read_tum

__all__ = [
    "TIMESTAMP_TOL",
    "EvalOptions",
    "RunInputs",
    "dataset_frames",
    "ground_truth",
    "pair_timestamps",
    "read_estimate",
]

TIMESTAMP_TOL = 1e-4  # seconds; trajectories are written with 6 decimals


@dataclass(frozen=True)
class EvalOptions:
    """How a run is evaluated: the options of scripts/eval_run.py, whose --help explains each
    (neuv_slam.runs.evaluate.build_parser); the defaults are the paper's protocol."""

    gt_mesh: str | None = None  # GT mesh (PLY); None: eval.gt_mesh, else the dataset's mesh
    every: int | None = None  # render every k-th frame; None: eval.render_every
    no_keyframes: bool = False  # leave keyframes out of rendering
    mask_invalid_depth: bool = False  # image metrics only over pixels with valid input depth
    images: int = 8  # comparison pictures saved (-1 = all)
    align: Literal["rigid", "none"] = "rigid"  # ATE alignment
    cull: Literal["frustum_depth", "frustum", "none"] = "frustum_depth"
    no_cull_gt: bool = False  # the GT mesh is culled already
    cull_stride: int = 1  # every n-th camera used for culling
    cull_max_edge: float = (
        0.05  # metres; faces subdivided to edges <= this before culling (0 = off)
    )
    icp: bool = False  # ICP-align the reconstruction to the GT mesh
    recon_points: int = 200_000  # points sampled per mesh
    no_render: bool = False  # skip the rendering metrics
    device: str = "cpu"  # device the map is loaded on for rendering

    @classmethod
    def from_args(cls, args: Any) -> EvalOptions:
        """From parsed command-line options (attributes named as the fields; others ignored)."""
        return cls(**{f.name: getattr(args, f.name) for f in dataclasses.fields(cls)})


class RunInputs:
    """The run's config and dataset, built on first use (evaluating from traj_gt.tum without
    rendering or depth culling never opens the dataset, whose files may not be on this machine)."""

    def __init__(self, run_dir: Path):
        self.run_dir = run_dir
        self._cfg: Config | None = None
        self._dataset: RGBDDataset | None = None

    @property
    def cfg(self) -> Config:
        if self._cfg is None:
            self._cfg = load_config(self.run_dir / "config.yaml")
        return self._cfg

    @property
    def dataset(self) -> RGBDDataset:
        if self._dataset is None:
            self._dataset = make_dataset(self.cfg.data)
        return self._dataset


def read_estimate(run_dir: Path) -> tuple[np.ndarray, np.ndarray]:
    """(timestamps (N,), c2w (N, 4, 4)) of the processed frames."""
    for name in ("traj_est.txt", "traj_est.tum"):
        if not (run_dir / name).is_file():
            raise ValueError(f"{run_dir}: {name} is missing (not a finished run folder?)")
    poses = read_matrices(run_dir / "traj_est.txt")
    stamps, _ = read_tum(run_dir / "traj_est.tum")
    if len(stamps) != len(poses):
        raise ValueError(
            f"{run_dir}: traj_est.tum has {len(stamps)} lines but traj_est.txt has {len(poses)}"
        )
    return stamps, poses


def pair_timestamps(ref: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index into ref (N,) of each query (M,) timestamp, -1 where none lies within TIMESTAMP_TOL."""
    order = np.argsort(ref, kind="stable")
    s = ref[order]
    j = np.searchsorted(s, query)
    lo, hi = np.clip(j - 1, 0, len(s) - 1), np.clip(j, 0, len(s) - 1)
    best = np.where(np.abs(s[lo] - query) <= np.abs(s[hi] - query), lo, hi)
    return np.where(np.abs(s[best] - query) < TIMESTAMP_TOL, order[best], -1)


def dataset_frames(run_dir: Path, stamps: np.ndarray, ds: RGBDDataset) -> np.ndarray:
    """(N,) dataset index of each estimated pose, matched by timestamp (ValueError if none)."""
    idx = pair_timestamps(ds.timestamps, stamps)
    missing = np.flatnonzero(idx < 0)
    if missing.size:
        n = int(missing[0])
        raise ValueError(
            f"{run_dir / 'traj_est.tum'}: pose {n} has timestamp {stamps[n]:.6f}, which no frame "
            f"of the dataset of config.yaml ({ds.name} {ds.sequence}) has: not the sequence this "
            "run processed"
        )
    return idx


def ground_truth(
    run_dir: Path, stamps: np.ndarray, inputs: RunInputs
) -> tuple[np.ndarray | None, str]:
    """(N, 4, 4) GT paired with the estimate (NaN where a frame has none) and where it came from."""
    gt = np.full((len(stamps), 4, 4), np.nan)
    gt_path = run_dir / "traj_gt.tum"
    if gt_path.is_file():
        gt_stamps, gt_poses = read_tum(gt_path)
        j = pair_timestamps(gt_stamps, stamps)
        gt[j >= 0] = gt_poses[j[j >= 0]]
        return gt, f"{gt_path.name}, paired by timestamp"
    ds = inputs.dataset
    if not ds.has_gt:
        return None, f"no {gt_path.name} and dataset {ds.name} has no ground truth"
    for n, i in enumerate(dataset_frames(run_dir, stamps, ds)):
        pose = ds.gt_pose(int(i))
        if pose is not None:
            gt[n] = pose
    return gt, f"dataset {ds.name} {ds.sequence} ground truth, paired by timestamp"
