"""Tracking alone, against a map fitted from GT poses of the synthetic scene (issue 4).

A pose perturbed by 5 cm and 3 degrees must converge to within 5 mm and 0.3 degrees of GT. The map
is fitted from frames 2 and 4 (three passes of Mapper.step at their GT poses) and frame 3, which
the map never saw, is tracked. The tracker runs 100 iterations from lr 0.02 for translation and
rotation (decaying to 0.002): a 5 cm / 3 degree start is several frames' worth of motion, and the
per-frame defaults (30 iterations from 0.01) stop at about 1.5 cm from it. Measured: 2.2-2.3 mm
and 0.06-0.09 degrees.
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import slam_fixtures as sf
import torch

from neuv_slam.config_schema import TrackingConfig
from neuv_slam.datasets import make_dataset
from neuv_slam.geometry import pose_distance, se3_exp, so3_exp
from neuv_slam.slam.model_odometry import model_start
from neuv_slam.slam.rays import make_rays, sample_pixels
from neuv_slam.slam.system import SlamSystem
from neuv_slam.slam.tracker import Tracker, _stalled, motion_model, predict_pose

MAPPED = (2, 4)
TRACKED = 3
FIT = ["mapping.rays=1024", "mapping.iters=30", "mapping.first_iters=150"]
# The paper's tracker (the tests below that name no method are about it).
TRACK = [
    "tracking.method=paper",
    "tracking.rays=1024",
    "tracking.iters=100",
    "tracking.lr=0.02",
    "tracking.lr_rot=0.02",
]


@pytest.fixture(scope="module")
def fitted(tmp_path_factory):
    """(system with the fitted map, FrameData of the tracked frame)."""
    cfg = sf.slam_config(sf.scene_cache(tmp_path_factory), *FIT, *TRACK)
    dataset = make_dataset(cfg.data)
    system = SlamSystem(cfg, "cpu")
    for _ in range(3):
        for i in MAPPED:
            frame = dataset[i]
            system.mapper.step(system.to_device(frame), torch.as_tensor(frame.c2w_gt).float())
    return system, system.to_device(dataset[TRACKED])


def perturbation(sign: float) -> torch.Tensor:
    """(4, 4) camera-frame offset: 5 cm along a skew direction, 3 degrees about a skew axis."""
    t = torch.tensor([1.0, -1.0, 0.5])
    axis = torch.tensor([1.0, 2.0, -1.0])
    delta = torch.eye(4)
    delta[:3, :3] = so3_exp(sign * math.radians(3) * axis / axis.norm())
    delta[:3, 3] = sign * 0.05 * t / t.norm()
    return delta


@pytest.mark.slow
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_perturbed_pose_converges(fitted, sign):
    system, frame = fitted
    start = frame.c2w_gt @ perturbation(sign)
    dt, dr = pose_distance(start.double(), frame.c2w_gt.double())
    assert abs(float(dt) - 0.05) < 1e-6 and abs(math.degrees(float(dr)) - 3) < 1e-4
    res = system.tracker.track(system.nmap, frame, start)
    dt, dr = pose_distance(res.c2w.double(), frame.c2w_gt.double())
    print(
        f"tracked from 5 cm / 3 deg: {float(dt) * 1000:.2f} mm, {math.degrees(float(dr)):.3f} deg"
    )
    assert float(dt) < 0.005
    assert math.degrees(float(dr)) < 0.3


def random_offset(gen: torch.Generator, metres: float, degrees: float) -> torch.Tensor:
    """(4, 4) camera-frame offset of the given size along a random direction and axis."""
    t = torch.randn(3, generator=gen)
    axis = torch.randn(3, generator=gen)
    delta = torch.eye(4)
    delta[:3, :3] = so3_exp(math.radians(degrees) * axis / axis.norm())
    delta[:3, 3] = metres * t / t.norm()
    return delta


@pytest.mark.slow
@pytest.mark.parametrize("resample_m", [0.0, 1.0])
def test_gauss_newton_converges_in_few_iterations_from_random_starts(fitted, resample_m):
    """Levenberg-Marquardt from 2 cm / 2 degrees in six random directions: within 5 mm and 0.3
    degrees in 15 iterations, where the paper's Adam at its defaults (30 iterations) converges from
    2 of 12 such starts (docs/results.md, "Gauss-Newton tracking"); also with the start's samples
    moved with the camera all the way (tracking.resample_m: 1 m)."""
    system, frame = fitted
    cfg = dataclasses.replace(
        system.cfg.tracking, method="gauss_newton", iters=15, resample_m=resample_m
    )
    _assert_converges(system, frame, cfg, torch.Generator().manual_seed(0), 0.02, 2.0)


def _assert_converges(system, frame, cfg, gen, metres, degrees, starts=6):
    """Tracking with cfg from `starts` random offsets of the given size ends within 5 mm and 0.3
    degrees of GT."""
    for _ in range(starts):
        start = frame.c2w_gt @ random_offset(gen, metres, degrees)
        res = Tracker(cfg, system.cfg.loss, seed=0).track(system.nmap, frame, start)
        dt, dr = pose_distance(res.c2w.double(), frame.c2w_gt.double())
        assert float(dt) < 0.005 and math.degrees(float(dr)) < 0.3, (float(dt), float(dr))


@pytest.mark.slow
def test_the_model_start_widens_the_basin_to_6_cm_and_6_degrees(fitted):
    """Issue 14's basin: from 6 cm / 6 degrees in six random directions, Levenberg-Marquardt
    started from the frame aligned to the map's view (tracking.model_start: always) ends within
    5 mm and 0.3 degrees. Without that start 4 of these 6 converge (and 5 of 12 other draws,
    docs/results.md)."""
    pytest.importorskip("open3d")
    system, frame = fitted
    cfg = dataclasses.replace(
        system.cfg.tracking, method="gauss_newton", iters=15, model_start="always"
    )
    _assert_converges(system, frame, cfg, torch.Generator().manual_seed(1), 0.06, 6.0)


def test_the_model_start_recovers_a_known_offset_and_declines_an_empty_view(fitted):
    """model_start alone: from 4 cm / 4 degrees it lands within 2 cm and 1 degree of GT (the
    tracker refines from there); a guess looking away from the map gives None."""
    pytest.importorskip("open3d")
    system, frame = fitted
    gen = torch.Generator().manual_seed(2)
    start = frame.c2w_gt @ random_offset(gen, 0.04, 4.0)
    aligned = model_start(system.nmap, frame, start)
    dt, dr = pose_distance(aligned.double(), frame.c2w_gt.double())
    assert float(dt) < 0.02 and math.degrees(float(dr)) < 1.0, (float(dt), math.degrees(dr))
    away = frame.c2w_gt.clone()
    away[:3, :3] = away[:3, :3] @ so3_exp(torch.tensor([0.0, math.pi, 0.0]))  # looks backwards
    assert model_start(system.nmap, frame, away) is None


def _loss_at(system, frame, c2w, u, v, moved_from=None) -> float:
    """The tracking loss at pose c2w on pixels (u, v); with moved_from (4, 4), on the samples
    drawn at that pose and moved with the camera."""
    moved = None
    if moved_from is not None:
        moved = system.nmap.render(*_train_rays(system, frame, moved_from, u, v)).samples
    loss, _, _ = system.nmap.ray_loss(
        make_rays(frame, u, v, c2w),
        system.cfg.loss,
        outlier_factor=system.cfg.tracking.outlier_factor,
        moved=moved,
    )
    return float(loss.detach())


def _train_rays(system, frame, c2w, u, v):
    """rays_o, rays_d, far, jitter, near as NeuralMap.ray_loss renders them."""
    rays = make_rays(frame, u, v, c2w)
    nmap = system.nmap
    return rays.rays_o, rays.rays_d, nmap.train_far(rays.t_gt), None, nmap.train_near(rays.t_gt)


@pytest.mark.parametrize(
    ("method", "resample_m"), [("paper", 0.0), ("gauss_newton", 0.0), ("gauss_newton", 1.0)]
)
def test_result_is_lowest_loss_pose_and_map_stays_frozen(fitted, method, resample_m):
    """The returned loss is the loss of the returned pose on the frame's ray set (without
    tracking.resample_m, on the start's samples moved with the camera), it is no worse than the
    start's, and tracking leaves the map's parameters untouched and trainable."""
    system, frame = fitted
    cfg = dataclasses.replace(
        system.cfg.tracking, method=method, early_stop=0.0, resample_m=resample_m
    )
    tracker = Tracker(dataclasses.replace(cfg, iters=8), system.cfg.loss, seed=5)
    before = {k: v.clone() for k, v in system.nmap.field.state_dict().items()}
    gen_state = tracker.gen.get_state()
    start = frame.c2w_gt @ perturbation(1.0)
    res = tracker.track(system.nmap, frame, start)
    # The tracker draws its ray set once per frame: replay that draw.
    gen = torch.Generator()
    gen.set_state(gen_state)
    u, v = sample_pixels(frame.valid, cfg.rays, cfg.border, gen)
    moved_from = None if resample_m == 0 else start
    assert _loss_at(system, frame, res.c2w, u, v, moved_from) == pytest.approx(res.loss, rel=1e-5)
    assert res.loss < _loss_at(system, frame, start, u, v)
    assert res.iters == 8 and len(res.iter_ms) == 8
    for k, v in system.nmap.field.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert all(p.requires_grad for p in system.nmap.field.parameters())


def test_early_stop(fitted):
    system, frame = fitted
    cfg = system.cfg.tracking
    tracker = Tracker(dataclasses.replace(cfg, early_stop=1.0), system.cfg.loss, seed=0)
    res = tracker.track(system.nmap, frame, frame.c2w_gt)
    assert res.iters == 1


def test_the_stall_rule_stops_on_a_kept_step_of_little_gain():
    assert _stalled([1.0, 0.95], 0.1) and not _stalled([1.0, 0.8], 0.1)
    assert not _stalled([1.0, 1.0], 0.1)  # a step undone: more damping, not convergence
    assert not _stalled([1.0], 0.1) and not _stalled([1.0, 0.95], 0.0)


def test_gauss_newton_stops_once_the_loss_stalls(fitted):
    """tracking.stall_tol: the run stops at the first kept step that gains less than that
    fraction, as the same run with that many iterations would end."""
    system, frame = fitted
    cfg = dataclasses.replace(system.cfg.tracking, method="gauss_newton", iters=15, early_stop=0.0)
    start = frame.c2w_gt @ perturbation(1.0)

    def track(**kw):
        return Tracker(dataclasses.replace(cfg, **kw), system.cfg.loss, seed=0).track(
            system.nmap, frame, start
        )

    stalled = track(stall_tol=0.02)
    assert 2 <= stalled.iters < 15
    prefix = track(iters=stalled.iters)
    assert prefix.loss == stalled.loss and torch.equal(prefix.c2w, stalled.c2w)
    before = track(iters=stalled.iters - 1).loss
    assert 0 < before - stalled.loss < 0.02 * before


def test_pose_off_the_map_is_skipped_at_its_start(fitted):
    """No ray hits the map (a covered lens, a pose far off): no pose to optimise, so the result
    says why and keeps the start, which SlamSystem then books without mapping the frame."""
    system, frame = fitted
    far = se3_exp(torch.tensor([100.0, 0, 0, 0, 0, 0])) @ frame.c2w_gt
    res = system.tracker.track(system.nmap, frame, far)
    assert res.skipped == "no ray hits the map" and torch.equal(res.c2w, far)


def test_predict_pose():
    a = se3_exp(torch.tensor([0.1, -0.2, 0.3, 0.05, 0.02, -0.1], dtype=torch.float64))
    step = se3_exp(torch.tensor([0.02, 0.01, 0.0, 0.0, 0.03, 0.01], dtype=torch.float64))
    b = step @ a  # one world-frame step from a
    assert torch.equal(predict_pose(b, a, "zero"), b[None])
    assert torch.equal(predict_pose(b, None, "constant_velocity"), b[None])
    guesses = predict_pose(b, a, "constant_velocity")
    expected = step @ step @ a  # the same step again, then the last pose as the fallback
    assert guesses.shape == (2, 4, 4)
    assert torch.allclose(guesses[0], expected, atol=1e-12)
    assert torch.equal(guesses[1], b)


def test_tracking_starts_from_the_best_candidate(fitted):
    """With a candidate off the map (a diverged motion prediction) and a good one, tracking gives
    exactly what tracking from the good one alone gives."""
    system, frame = fitted
    cfg = dataclasses.replace(system.cfg.tracking, iters=4)
    good = frame.c2w_gt @ perturbation(1.0)
    far = se3_exp(torch.tensor([100.0, 0, 0, 0, 0, 0])) @ frame.c2w_gt
    alone = Tracker(cfg, system.cfg.loss, seed=3).track(system.nmap, frame, good)
    for candidates in (torch.stack([far, good]), torch.stack([good, far])):
        res = Tracker(cfg, system.cfg.loss, seed=3).track(system.nmap, frame, candidates)
        assert torch.equal(res.c2w, alone.c2w) and res.loss == alone.loss


def test_motion_model_auto_is_the_methods_own():
    assert motion_model(TrackingConfig()) == "odometry"  # the default: gauss_newton
    assert motion_model(TrackingConfig(method="paper")) == "zero"  # the paper's tracker
    assert motion_model(TrackingConfig(method="paper", motion="odometry")) == "odometry"
    assert motion_model(TrackingConfig(motion="constant_velocity")) == "constant_velocity"


def test_samples_are_drawn_anew_once_the_pose_moved_resample_m(fitted, monkeypatch):
    """tracking.resample_m: samples are drawn at the start and again only at iterations whose pose
    is more than that far from where they were last drawn; in between they are moved."""
    import neuv_slam.slam.neural_map as neural_map

    system, frame = fitted
    draws, moves = [], []
    real_draw, real_move = neural_map.sample_rays, neural_map.relocate_samples
    monkeypatch.setattr(
        neural_map, "sample_rays", lambda *a, **k: draws.append(1) or real_draw(*a, **k)
    )
    monkeypatch.setattr(
        neural_map, "relocate_samples", lambda *a, **k: moves.append(1) or real_move(*a, **k)
    )
    start = frame.c2w_gt @ perturbation(1.0)
    counts = {}
    for resample_m in (0.0, 0.01, 1.0):
        cfg = dataclasses.replace(
            system.cfg.tracking,
            method="gauss_newton",
            iters=8,
            early_stop=0.0,
            resample_m=resample_m,
        )
        draws.clear()
        moves.clear()
        Tracker(cfg, system.cfg.loss, seed=0).track(system.nmap, frame, start)
        counts[resample_m] = (len(draws), len(moves))
    assert counts[0.0] == (8, 0) and counts[1.0] == (1, 7)
    assert 1 < counts[0.01][0] < 8 and sum(counts[0.01]) == 8


@pytest.mark.parametrize("method", ["gauss_newton", "paper"])
def test_the_sdf_stage_start_is_kept_only_when_it_lowers_the_loss(fitted, monkeypatch, method):
    """tracking.sdf_iters: the rendering stage starts from the aligned pose when its tracking loss
    is lower than the guess's, else from the guess (the solver judges its first render and hands
    back); the result names the guess as its start."""
    import neuv_slam.slam.tracker as tracker_module

    system, frame = fitted
    guess = frame.c2w_gt @ perturbation(1.0)
    cfg = dataclasses.replace(system.cfg.tracking, method=method, iters=1, sdf_iters=3)

    def track(aligned, **kw):
        monkeypatch.setattr(tracker_module, "align_to_sdf", lambda *a, **k: aligned)
        c = dataclasses.replace(cfg, **kw)
        return Tracker(c, system.cfg.loss, seed=0).track(system.nmap, frame, guess)

    # One iteration: the result is its start (Adam's is its start retracted by a zero twist).
    good = track(frame.c2w_gt)
    torch.testing.assert_close(good.c2w, frame.c2w_gt, rtol=0, atol=1e-6)
    assert torch.equal(good.start, guess)
    off = se3_exp(torch.tensor([0.0, 0.3, 0.0, 0.0, 0.0, 0.0])) @ frame.c2w_gt
    bad = track(off)
    torch.testing.assert_close(bad.c2w, guess, rtol=0, atol=1e-6)
    assert torch.equal(bad.start, guess)
    assert torch.equal(bad.c2w, track(off, sdf_iters=0).c2w)
