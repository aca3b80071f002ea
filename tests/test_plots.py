"""The run folder's pictures (neuv_slam/runs/plots.py): they are written, and what they plot is the
data it should be (the error curve is the ATE's aligned errors; the depth error is clipped)."""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from neuv_slam.metrics.trajectory import ate
from neuv_slam.runs.plots import (
    DEPTH_ERROR_CLIP_M,
    plot_trajectory,
    render_panels,
    save_render_plot,
    trajectory_plot_data,
)
from neuv_slam.slam.trajectory import Trajectory


def _trajectory(n: int = 30, gt: bool = True) -> Trajectory:
    """GT on a circle; the estimate rotated, shifted and noisy (so alignment matters)."""
    rng = np.random.default_rng(0)
    t = np.arange(n) / 10.0
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, 0, 3], poses[:, 1, 3], poses[:, 2, 3] = np.cos(t), np.sin(t), 0.1 * t
    offset = np.eye(4)
    offset[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    offset[:3, 3] = [0.5, -0.2, 0.1]
    est = offset @ poses
    est[:, :3, 3] += rng.normal(0, 0.01, (n, 3))
    gt_poses = list(poses) if gt else [None] * n
    return Trajectory(list(range(n)), (100 + t).tolist(), list(est), gt_poses, (100 + t).tolist())


def _png(path) -> np.ndarray:
    img = cv2.imread(str(path))
    assert img is not None, path
    return img


def test_trajectory_plot_shows_the_ates_errors(tmp_path):
    traj = _trajectory()
    data = trajectory_plot_data(traj, retime=False)
    est, gt = np.stack(traj.c2w), np.stack(traj.gt)
    result = ate(est, gt)
    T = np.asarray(result["T_align"])
    expected = 100 * np.linalg.norm(est[:, :3, 3] @ T[:3, :3].T + T[:3, 3] - gt[:, :3, 3], axis=1)
    np.testing.assert_allclose(data["err_cm"], expected, rtol=1e-12)
    np.testing.assert_allclose(np.sqrt(np.mean(data["err_cm"] ** 2)), result["rmse_cm"], rtol=1e-9)
    assert data["ate_cm"] == result["rmse_cm"] and data["ate_cm"] < 2.0  # aligned: noise only
    np.testing.assert_allclose(data["t_s"], np.arange(30) / 10.0, atol=1e-12)
    np.testing.assert_array_equal(data["gt_xy"], gt[:, :2, 3])
    path = tmp_path / "plots" / "trajectory.png"
    plot_trajectory(path, traj, retime=False)
    h, w = _png(path).shape[:2]
    assert h == 640 and w == 1280


def test_trajectory_plot_without_gt(tmp_path):
    traj = _trajectory(gt=False)
    data = trajectory_plot_data(traj, retime=False)
    assert not data["aligned"] and "err_cm" not in data
    np.testing.assert_array_equal(data["est_xy"], np.stack(traj.c2w)[:, :2, 3])
    plot_trajectory(tmp_path / "t.png", traj, retime=False)
    h, w = _png(tmp_path / "t.png").shape[:2]
    assert h == 640 and 640 <= w < 800


def test_render_plot(tmp_path):
    rng = np.random.default_rng(1)
    rgb_ref = rng.uniform(0, 1, (60, 80, 3)).astype(np.float32)
    depth_ref = rng.uniform(0.5, 3.0, (60, 80)).astype(np.float32)
    depth_ref[:5] = 0  # no input depth
    depth = depth_ref + np.linspace(-0.3, 0.3, 80, dtype=np.float32)
    depth[:, :3] = 0  # nothing rendered
    data = render_panels(np.clip(rgb_ref + 0.1, 0, 1), depth, rgb_ref, depth_ref)
    err = data["depth_error"]
    assert np.isnan(err[:5]).all() and np.isnan(err[:, :3]).all()
    inner = err[5:, 3:]
    np.testing.assert_allclose(
        inner,
        np.minimum(np.abs(depth - depth_ref)[5:, 3:], DEPTH_ERROR_CLIP_M),
        rtol=1e-6,
    )
    assert inner.max() == np.float32(DEPTH_ERROR_CLIP_M)
    assert data["depth_max"] == float(np.percentile(depth_ref[depth_ref > 0], 99))
    path = tmp_path / "render_000007.png"
    save_render_plot(path, np.clip(rgb_ref + 0.1, 0, 1), depth, rgb_ref, depth_ref)
    h, w = _png(path).shape[:2]
    assert w >= 900 and 300 <= h < w
