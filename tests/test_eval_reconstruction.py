"""Acc / Comp / Comp. Ratio against closed forms and brute force; culling against a per-vertex loop."""

import sys

import numpy as np
import pytest
import trimesh
from scipy.spatial.distance import cdist
from scipy.special import erfcx

from neuv_slam.metrics.reconstruction import (
    cull_mesh,
    icp_align,
    observed_vertex_mask,
    point_metrics,
    reconstruction_metrics,
)

N = 50_000  # points per mesh in these tests: 1 m^2 planes, mean spacing ~4.5 mm


def _plane(x0=0.0, x1=1.0, y0=0.0, y1=1.0, z=0.0) -> trimesh.Trimesh:
    """Axis-aligned rectangle at height z (two triangles)."""
    v = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], dtype=np.float64)
    return trimesh.Trimesh(v, np.array([[0, 1, 2], [0, 2, 3]]), process=False)


def _nn_mean_poisson(h: float, density: float) -> float:
    """E[sqrt(h^2 + r^2)]: r = distance to the nearest point of a planar Poisson process (per m^2).

    P(r > x) = exp(-density pi x^2), so E = h + integral_h^inf exp(-density pi (s^2 - h^2)) ds
    = h + erfcx(h sqrt(density pi)) / (2 sqrt(density)); h = 0 gives 1 / (2 sqrt(density)).
    """
    return h + erfcx(h * np.sqrt(density * np.pi)) / (2 * np.sqrt(density))


def test_point_metrics_hand_computed_and_brute_force():
    rec = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    gt = np.array([[0.0, 0.0, 0.03], [0.0, 0.0, 0.1], [5.0, 0.0, 0.0]])
    m = point_metrics(rec, gt, threshold=0.05)
    assert m["acc_cm"] == pytest.approx(100 * (0.03 + np.hypot(1.0, 0.03)) / 2)
    assert m["comp_cm"] == pytest.approx(100 * (0.03 + 0.1 + 4.0) / 3)
    assert m["comp_ratio_pct"] == pytest.approx(100 / 3)
    assert m["chamfer_l1_cm"] == pytest.approx((m["acc_cm"] + m["comp_cm"]) / 2)
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(300, 3)), rng.normal(size=(200, 3)) + 0.1
    d = cdist(a, b)  # slow twin: all pairwise distances
    m = point_metrics(a, b, threshold=0.3)
    assert m["acc_cm"] == pytest.approx(100 * d.min(1).mean(), rel=1e-12)
    assert m["comp_cm"] == pytest.approx(100 * d.min(0).mean(), rel=1e-12)
    assert m["comp_ratio_pct"] == pytest.approx(100 * (d.min(0) < 0.3).mean(), rel=1e-12)


def test_mesh_against_itself_gives_the_sampling_floor():
    m = reconstruction_metrics(_plane(), _plane(), n_points=N, seed=0)
    floor_cm = 100 * _nn_mean_poisson(0.0, N)  # ~0.22 cm for 50k points on 1 m^2
    assert m["acc_cm"] == pytest.approx(floor_cm, rel=0.03)
    assert m["comp_cm"] == pytest.approx(floor_cm, rel=0.03)
    assert m["comp_ratio_pct"] == 100.0
    assert "seed 0 for the reconstruction, 1 for GT" in m["protocol"]


@pytest.mark.parametrize("n", [N, 200_000])
def test_one_cm_shift_along_the_normal(n):
    # Each distance is sqrt(h^2 + r^2) with r the in-plane gap to the nearest GT sample, so the
    # exact mean is 1 cm plus a sampling bias (formula above), to leading order
    # E[r^2] / 2h = 1 / (2 pi n h): 0.031 cm at 50k points per m^2, 0.008 cm at the protocol's 200k.
    m = reconstruction_metrics(_plane(z=0.01), _plane(), n_points=n, seed=3)
    expected_cm = 100 * _nn_mean_poisson(0.01, n)
    assert 0 < expected_cm - 1.0 <= 100 / (2 * np.pi * n * 0.01)
    assert m["acc_cm"] == pytest.approx(expected_cm, rel=2e-3)
    assert m["comp_cm"] == pytest.approx(expected_cm, rel=2e-3)
    assert m["comp_ratio_pct"] == 100.0


def test_comp_ratio_of_a_half_reconstruction():
    # GT: the unit square; reconstruction: its left half. GT points with x < 0.55 are within 5 cm,
    # so the ratio is 55 %; Comp is half the mean gap of the right half (0.25 m) plus the floor.
    m = reconstruction_metrics(_plane(x1=0.5), _plane(), n_points=N, seed=1)
    assert m["comp_ratio_pct"] == pytest.approx(55.0, abs=0.6)
    floor_cm = 100 * _nn_mean_poisson(0.0, 2 * N)
    assert m["comp_cm"] == pytest.approx(0.5 * 25.0 + 0.5 * floor_cm, rel=0.01)
    assert m["acc_cm"] == pytest.approx(100 * _nn_mean_poisson(0.0, N), rel=0.05)


def test_seed_makes_it_reproducible():
    a = reconstruction_metrics(_plane(z=0.02), _plane(), n_points=2000, seed=7)
    b = reconstruction_metrics(_plane(z=0.02), _plane(), n_points=2000, seed=7)
    c = reconstruction_metrics(_plane(z=0.02), _plane(), n_points=2000, seed=8)
    assert a["acc_cm"] == b["acc_cm"] and a["acc_cm"] != c["acc_cm"]


def test_icp_recovers_a_small_offset():
    pytest.importorskip("open3d")
    gt = trimesh.creation.box(extents=[1.0, 0.8, 0.6])  # 3-D structure: the offset is observable
    shift = np.array([0.01, -0.006, 0.008])
    rec = gt.copy()
    rec.apply_translation(shift)
    raw = reconstruction_metrics(rec, gt, n_points=20_000, seed=0)
    fit = reconstruction_metrics(rec, gt, n_points=20_000, seed=0, align="icp")
    np.testing.assert_allclose(np.array(fit["T_align"])[:3, 3], -shift, atol=1.5e-3)
    np.testing.assert_allclose(np.array(fit["T_align"])[:3, :3], np.eye(3), atol=5e-3)
    assert fit["acc_cm"] < raw["acc_cm"] - 0.2
    assert "ICP" in fit["protocol"] and fit["icp"]["fitness"] > 0.9


def test_icp_without_open3d_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "open3d", None)
    with pytest.raises(ImportError, match="pip install open3d"):
        icp_align(np.zeros((3, 3)), np.zeros((3, 3)))


INTR = (50.0, 50.0, 31.5, 23.5, 64, 48)  # fx fy cx cy W H


def _slow_observed(verts, poses, depths, mode, margin):
    """One vertex, one camera at a time."""
    fx, fy, cx, cy, w, h = INTR
    out = np.zeros(len(verts), dtype=bool)
    for i, x in enumerate(verts):
        for k, c2w in enumerate(poses):
            p = np.linalg.inv(c2w) @ np.append(x, 1.0)
            if p[2] <= 0:
                continue
            u, v = fx * p[0] / p[2] + cx, fy * p[1] / p[2] + cy
            if not (-0.5 <= u < w - 0.5 and -0.5 <= v < h - 0.5):
                continue
            if mode == "frustum_depth":
                d = depths[k][int(np.floor(v + 0.5)), int(np.floor(u + 0.5))]
                if d <= 0 or p[2] > d + margin:
                    continue
            out[i] = True
    return out


def _cameras():
    """Two cameras at the origin region looking along +z (one slightly shifted and turned)."""
    c2w0 = np.eye(4)
    c2w1 = np.eye(4)
    a = 0.3
    c2w1[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    c2w1[:3, 3] = [0.2, 0.0, 0.0]
    return np.stack([c2w0, c2w1])


@pytest.mark.parametrize("mode", ["frustum", "frustum_depth"])
def test_observed_mask_matches_slow_loop(mode):
    rng = np.random.default_rng(2)
    verts = rng.uniform([-3, -3, -1], [3, 3, 4], size=(400, 3))
    poses = _cameras()
    depths = [rng.uniform(0.5, 3.0, size=(48, 64)) for _ in poses]
    depths[0][:10] = 0.0  # invalid depth counts as unobserved
    fast = observed_vertex_mask(verts, poses, INTR, depths, mode=mode, depth_margin=0.1)
    slow = _slow_observed(verts, poses, depths, mode, 0.1)
    np.testing.assert_array_equal(fast, slow)
    assert 0 < fast.sum() < len(verts)


def test_culling_removes_unseen_and_occluded_parts():
    seen = _plane(-0.5, 0.5, -0.4, 0.4, z=2.0)  # fills the middle of camera 0's view at 2 m
    behind_camera = _plane(-0.5, 0.5, -0.4, 0.4, z=-1.0)  # never in any frustum
    hidden = _plane(-0.2, 0.2, -0.2, 0.2, z=3.0)  # in the frustum, but behind the seen wall
    mesh = trimesh.util.concatenate([seen, behind_camera, hidden])
    poses = _cameras()[:1]
    depth = np.full((48, 64), 2.0)  # the wall, seen head-on: z-depth 2 m everywhere

    frustum, info = cull_mesh(mesh, poses, INTR, mode="frustum")
    np.testing.assert_allclose(frustum.area, seen.area + hidden.area)
    assert info["faces_kept"] == 4 and info["faces_before"] == 6 and info["cameras_used"] == 1

    occl, info = cull_mesh(mesh, poses, INTR, depths=[depth], mode="frustum_depth")
    np.testing.assert_allclose(occl.area, seen.area)
    assert np.allclose(occl.vertices[:, 2], 2.0)
    assert "not behind the observed depth by more than 5 cm" in info["protocol"]


def test_culling_accepts_intrinsics_objects_and_stride():
    from neuv_slam.datasets.frame import Intrinsics

    mesh = _plane(-0.5, 0.5, -0.4, 0.4, z=2.0)
    poses = np.concatenate([_cameras()[:1], np.full((1, 4, 4), np.nan), _cameras()[:1]])
    culled, info = cull_mesh(mesh, poses, Intrinsics(*INTR), stride=2)
    assert info["cameras_used"] == 2 and len(culled.faces) == 2


def test_bad_inputs_raise():
    with pytest.raises(ValueError, match="needs one depth map per pose"):
        cull_mesh(_plane(z=2.0), _cameras(), INTR, mode="frustum_depth")
    with pytest.raises(ValueError, match="no face is observed"):
        cull_mesh(_plane(z=-2.0), _cameras(), INTR)
    with pytest.raises(ValueError, match=r"depths\[0\]: expected shape \(48, 64\)"):
        cull_mesh(_plane(z=2.0), _cameras()[:1], INTR, [np.ones((4, 4))], mode="frustum_depth")
    with pytest.raises(ValueError, match="intrinsics"):
        cull_mesh(_plane(z=2.0), _cameras(), (50.0, 50.0, 31.5))
    with pytest.raises(ValueError, match=r"gt_mesh: expected a trimesh\.Trimesh"):
        reconstruction_metrics(_plane(), trimesh.Scene())
    with pytest.raises(ValueError, match="rec_mesh: mesh has no surface"):
        reconstruction_metrics(trimesh.Trimesh(), _plane())
    with pytest.raises(ValueError, match="align must be"):
        reconstruction_metrics(_plane(), _plane(), align="sim3")
