"""Loss of tracking is noticed before the frame reaches the map (slam.guard)."""

from __future__ import annotations

import dataclasses
import math
import types

import numpy as np
import pytest
import slam_fixtures as sf
import torch

from neuv_slam.config import TrackingConfig
from neuv_slam.datasets import make_dataset
from neuv_slam.datasets.synthetic.generator import make_scene
from neuv_slam.datasets.synthetic.scene import render_view
from neuv_slam.geometry import se3_exp, so3_exp
from neuv_slam.metrics.trajectory import ate
from neuv_slam.slam.guard import MAX_LOST_IN_A_ROW, TrackingGuard, pose_step
from neuv_slam.slam.system import SlamSystem
from neuv_slam.slam.tracker import TrackResult


def test_pose_step_against_a_known_motion():
    a = se3_exp(torch.tensor([0.1, -0.2, 0.3, 0.05, 0.02, -0.1], dtype=torch.float64))
    step = se3_exp(torch.tensor([0.3, 0.0, 0.4, 0.0, 0.0, math.radians(20)], dtype=torch.float64))
    metres, degrees = pose_step(a, a @ step)
    assert metres == pytest.approx(float(step[:3, 3].norm()), abs=1e-9)
    assert degrees == pytest.approx(20.0, abs=1e-6)


def test_the_guard_judges_hits_steps_and_losses():
    cfg = TrackingConfig(lost_loss_factor=8.0, lost_resid_factor=3.0, min_hits=0.2, max_step_m=0.5)
    guard = TrackingGuard(cfg)
    eye = torch.eye(4)

    def result(loss: float, hits: float = 1.0, moved: float = 0.0, resid=0.01) -> TrackResult:
        c2w = eye.clone()
        c2w[0, 3] = moved
        return TrackResult(c2w, loss, 10, [], hits=hits, resid=resid, start=eye)

    def problem(res: TrackResult) -> str | None:
        return guard.problem(res, eye)

    assert "hit the map" in problem(result(1.0, hits=0.1))
    assert "moved 0.60 m" in problem(result(1.0, moved=0.6))
    assert problem(result(100.0)) is None  # no median yet: nothing to compare with
    for loss in (1.0, 1.2, 0.9, 1.1, 1.0):
        guard.accept(result(loss))
    assert problem(result(7.9, resid=0.05)) is None
    assert problem(result(8.5, resid=0.02)) is None  # new space: the depth still agrees
    assert "loss 8.5 x and depth residual 5.0 x" in problem(result(8.5, resid=0.05))
    for _ in range(MAX_LOST_IN_A_ROW):
        guard.reject()
    assert problem(result(100.0, resid=1.0)) is None  # moved on: take what comes
    guard.accept(result(1.0))
    assert problem(result(100.0, resid=1.0)) is not None


@pytest.mark.slow
def test_an_unrelated_frame_is_lost_not_mapped_and_tracking_reacquires(tmp_path_factory):
    """Frame 12's images replaced by the view 90 degrees to its left (the scene rendered there): it
    is marked lost, leaves the map as it was, and the frames after it are tracked again, the run's
    ATE within 2x of the clean run's. (Frame 24's images, 12 degrees away, are no test any more:
    odometry and Gauss-Newton track them at their true pose.)"""
    cfg = sf.slam_config(sf.scene_cache(tmp_path_factory), "mapping.final_iters=0")
    ds = make_dataset(cfg.data)
    frames = [ds[i] for i in range(len(ds))]
    turn = np.eye(4)
    turn[:3, :3] = so3_exp(torch.tensor([0.0, -math.pi / 2, 0.0], dtype=torch.float64)).numpy()
    scene, _ = make_scene(cfg.data.synthetic.seed)
    depth, rgb = render_view(scene, frames[12].c2w_gt @ turn, frames[12].intrinsics)
    bad = dataclasses.replace(
        frames[12], depth=depth.astype(np.float32), rgb=rgb.astype(np.float32)
    )
    system = SlamSystem(cfg, "cpu")
    voxels = []
    for frame in [*frames[:12], bad, *frames[13:]]:
        system.process(frame)
        voxels.append(system.nmap.hmv.num_sparse + system.nmap.hmv.num_dense)
    est, gt = system.traj.arrays()
    bad_ate = ate(est, gt)["rmse_cm"]
    assert [s["frame"] for s in system.skipped] == [12]
    assert system.skipped[0]["reason"].startswith("lost: ")
    assert voxels[12] == voxels[11]  # not integrated
    assert 12 not in [kf.index for kf in system.mapper.keyframes]
    # The clean sequence: the shared reference run (its refinement leaves the online poses alone).
    _, clean = sf.sequential_run(tmp_path_factory, sf.scene_cache(tmp_path_factory))
    clean_ate = clean["ate_online"]["rmse_cm"]
    print(f"ATE clean {clean_ate:.2f} cm, with the lost frame {bad_ate:.2f} cm:", system.skipped)
    assert bad_ate <= 2 * clean_ate
    assert clean["skipped_frames"]["count"] == 0  # and no false alarm on the clean sequence
    # kept at the motion model's prediction (the last pose), not at the odometry's jump
    np.testing.assert_array_equal(system.traj.c2w[12], system.traj.c2w[11])


def test_an_implausible_frame_is_retried_first_from_the_models_view(tmp_path, monkeypatch):
    """tracking.model_start: retry. The guard rejects the first result; the retry starts from the
    frame aligned to the map's view from the first try's start (slam.model_odometry), before the
    other guesses; without the setting, from the other guesses only."""
    import neuv_slam.slam.system as system_module

    first, other, aligned = torch.eye(4), torch.eye(4), torch.eye(4)
    other[0, 3], aligned[1, 3] = 0.1, 0.2
    for setting, expected in (("retry", [first, aligned]), ("off", [first, other])):
        cfg = sf.slam_config(tmp_path, f"tracking.model_start={setting}")
        system = SlamSystem(cfg, "cpu")
        system._last = torch.eye(4)
        starts, views = [], []

        def track(nmap, frame, init, starts=starts):
            start = init.reshape(-1, 4, 4)[0]
            starts.append(start)
            return TrackResult(start, 1.0, 5, [], hits=1.0, resid=0.01, start=start)

        def view(nmap, frame, c2w, views=views):
            views.append(c2w)
            return aligned

        monkeypatch.setattr(system.tracker, "track", track)
        monkeypatch.setattr(system_module, "model_start", view)
        # Implausible until the pose has moved from the first guess.
        monkeypatch.setattr(
            system.guard,
            "problem",
            lambda res, last: "bad" if torch.equal(res.c2w, first) else None,
        )
        frame = types.SimpleNamespace(index=7)
        res = system._guarded(frame, torch.stack([first, other]), prediction=first)
        assert res.skipped is None and res.retries == 1
        assert all(torch.equal(a, b) for a, b in zip(starts, expected, strict=True))
        assert [torch.equal(v, first) for v in views] == ([True] if setting == "retry" else [])
