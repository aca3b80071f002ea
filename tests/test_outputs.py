"""Trajectory outputs as tracked or moved to the colour timestamps (slam.outputs.estimate_arrays).

A tracked pose is the camera's at its depth image's time; TUM's depth images are up to 20 ms from
the colour images they are paired with. The reference is a constant-velocity motion, which the
retimed estimate must reproduce exactly at the colour timestamps.
"""

from __future__ import annotations

import numpy as np
import pytest
import slam_fixtures as sf
import torch
from scipy.spatial.transform import Rotation

from neuv_slam.config import load_config
from neuv_slam.datasets import make_dataset
from neuv_slam.metrics.trajectory import interpolate_poses, read_matrices, read_tum
from neuv_slam.runs.outputs import estimate_arrays, trajectory_metrics
from neuv_slam.runs.runner import run_slam
from neuv_slam.slam.trajectory import Trajectory


def _motion(t: np.ndarray) -> np.ndarray:
    """(N, 4, 4) c2w of a camera turning at 0.5 rad/s about a fixed body axis, moving at 0.3 m/s."""
    out = np.tile(np.eye(4), (len(t), 1, 1))
    out[:, :3, :3] = Rotation.from_rotvec(t[:, None] * np.array([0.1, 0.5, -0.2])).as_matrix()
    out[:, :3, 3] = t[:, None] * np.array([0.3, 0.0, -0.1])
    return out


def _trajectory(t_rgb: np.ndarray, t_depth: np.ndarray) -> Trajectory:
    tracked = _motion(t_depth)
    return Trajectory(
        indices=list(range(len(t_rgb))),
        timestamps=t_rgb.tolist(),
        c2w=list(tracked),
        gt=list(_motion(t_rgb)),
        depth_timestamps=t_depth.tolist(),
    )


T_RGB = np.arange(12) / 30.0
T_DEPTH = T_RGB + np.random.default_rng(0).uniform(-0.02, 0.02, 12)


def test_retimed_estimate_is_the_motion_at_the_colour_timestamps():
    traj = _trajectory(T_RGB, T_DEPTH)
    est, gt = estimate_arrays(traj, retime=True)
    np.testing.assert_allclose(est, _motion(T_RGB), atol=1e-12)
    np.testing.assert_array_equal(gt, _motion(T_RGB))
    as_tracked, _ = estimate_arrays(traj, retime=False)
    np.testing.assert_array_equal(as_tracked, _motion(T_DEPTH))
    assert trajectory_metrics(traj, retime=True)["rmse_cm"] < 1e-9
    assert trajectory_metrics(traj, retime=False)["rmse_cm"] > 0.1  # 0.3 m/s x up to 20 ms
    assert "interpolated in time" in trajectory_metrics(traj, retime=True)["protocol"]
    assert "interpolated" not in trajectory_metrics(traj, retime=False)["protocol"]


def test_equal_timestamps_leave_the_poses_untouched():
    traj = _trajectory(T_RGB, T_RGB)
    est, _ = estimate_arrays(traj, retime=True)
    np.testing.assert_array_equal(est, np.stack(traj.c2w))


def test_checkpoints_without_depth_timestamps_load_and_say_how_to_go_on():
    state = _trajectory(T_RGB, T_DEPTH).state_dict()
    del state["depth_timestamps"]
    old = Trajectory.from_state_dict(state)
    with pytest.raises(ValueError, match=r"output\.retime_trajectory=false"):
        estimate_arrays(old, retime=True)
    np.testing.assert_array_equal(estimate_arrays(old, retime=False)[0], np.stack(old.c2w))


def test_non_increasing_depth_timestamps_are_refused():
    t_depth = T_DEPTH.copy()
    t_depth[3] = t_depth[2]
    with pytest.raises(ValueError, match="not strictly increasing"):
        estimate_arrays(_trajectory(T_RGB, t_depth), retime=True)


@pytest.mark.slow
def test_tum_run_writes_tracked_poses_and_retimes_them_on_request(tum_dir, tmp_path):
    torch.set_num_threads(1)
    sets = [
        f"data.root={tum_dir}",
        "data.max_frames=4",
        "data.downscale=8",
        "output.mesh_spacing=0.05",
        *sf.SMALL,
        "tracking.border=2",
        "mapping.first_iters=10",
    ]
    written = {}
    for retime in (False, True):
        cfg = load_config(
            sf.REPO / "configs" / "tum" / "fr1_xyz.yaml",
            [*sets, f"output.retime_trajectory={str(retime).lower()}"],
        )
        ds = make_dataset(cfg.data)
        out = tmp_path / str(retime)
        out.mkdir()
        run_slam(cfg, ds, out)
        ckpt = torch.load(out / "checkpoint.pt", weights_only=True)["traj"]
        stamps, _ = read_tum(out / "traj_est.tum")
        np.testing.assert_array_equal(stamps, ds.timestamps)
        np.testing.assert_array_equal(ckpt["depth_timestamps"], ds.depth_timestamps)
        # traj_est.* hold the poses on the refined keyframes (sf.estimate), moved in time or not.
        written[retime] = (sf.estimate(out), read_matrices(out / "traj_est.txt"))
    tracked, as_tracked = written[False]
    np.testing.assert_allclose(as_tracked, tracked, atol=1e-9)  # the default: NICE-SLAM's
    tracked, retimed = written[True]
    want = interpolate_poses(tracked, ds.depth_timestamps, ds.timestamps)
    np.testing.assert_allclose(retimed, want, atol=1e-9)
    assert np.abs(want[:, :3, 3] - tracked[:, :3, 3]).max() > 1e-4  # the move is not a no-op
