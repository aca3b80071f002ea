"""The estimated trajectory as the run folder reports it: poses at the colour timestamps (optionally
retimed from the depth images' times) and their ATE against ground truth."""

from __future__ import annotations

import numpy as np

from neuv_slam.metrics.trajectory import ate, interpolate_poses
from neuv_slam.slam.trajectory import Trajectory, on_keyframes

__all__ = ["ON_KEYFRAMES", "estimate_arrays", "trajectory_metrics"]

# What traj_est.* hold, as metrics.json states it.
ON_KEYFRAMES = (
    "each frame re-expressed relative to its nearest keyframe at that keyframe's pose as mapping "
    "refined it (Co-SLAM's practice; traj_est.tum)"
)


def estimate_arrays(
    traj: Trajectory, retime: bool, keyframes: dict[int, np.ndarray] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) estimated c2w at the frames' (colour) timestamps and (N, 4, 4) GT, NaN where missing.

    keyframes: {frame index: (4, 4) c2w} the keyframes' refined poses: every frame is then
    re-expressed relative to its nearest keyframe (trajectory.on_keyframes, what traj_est.* hold);
    None: the poses as tracked online (traj_online.tum).

    A tracked pose is the camera's at its depth image's time. With `retime` (output.retime_trajectory)
    the poses are moved to the colour timestamps, at which GT is looked up and which the trajectory
    files carry, by interpolating the tracked trajectory in time (eval.trajectory.interpolate_poses;
    the newest frame extrapolates the last segment). On TUM the two images of a frame are up to 20 ms
    apart, at 0.2-0.4 m/s. Without retime (the default, the protocol of NICE-SLAM, Vox-Fusion and
    the paper), or where the two times are equal, the poses are as tracked.
    """
    est, gt = traj.arrays()
    if keyframes:
        est = on_keyframes(est, traj.indices, keyframes)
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


def trajectory_metrics(
    traj: Trajectory, retime: bool, keyframes: dict[int, np.ndarray] | None = None
) -> dict | None:
    """ATE of the estimate so far (rigid alignment), or None without GT for at least 3 frames;
    keyframes: as estimate_arrays."""
    est, gt = estimate_arrays(traj, retime, keyframes)
    if len(est) < 3 or np.isfinite(gt).all(axis=(1, 2)).sum() < 3:
        return None
    result = ate(est, gt, align="rigid")
    if _retimes(traj, retime):
        result["protocol"] += (
            "; estimate at the colour timestamps: the tracked poses (at the depth images' times) "
            "interpolated in time (output.retime_trajectory)"
        )
    return result
