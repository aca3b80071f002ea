"""Frame-to-frame odometry (slam.odometry) against slow references and known scenes."""

from __future__ import annotations

import math

import numpy as np
import pytest
import slam_fixtures as sf
import torch

from neuv_slam.datasets import make_dataset
from neuv_slam.datasets.frame import Intrinsics
from neuv_slam.geometry import backproject_depth, pose_distance, se3_exp
from neuv_slam.slam.odometry import (
    downsample_depth,
    frame_to_frame,
    icp_step,
    vertex_normal_maps,
)
from neuv_slam.slam.system import SlamSystem

K = Intrinsics(50.0, 52.0, 19.5, 14.5, 40, 30)


def test_downsample_depth_against_a_loop():
    gen = torch.Generator().manual_seed(0)
    depth = 1.0 + torch.rand(31, 40, generator=gen)
    depth[torch.rand(31, 40, generator=gen) < 0.1] = 0.0
    depth[5:9, 10:12] = 1.0
    depth[5:9, 12:14] = 1.04  # within 5 %: averaged
    depth[20:22, 30:32] = torch.tensor([[1.0, 1.2], [1.0, 1.0]])  # an edge: invalid
    got = downsample_depth(depth)
    assert got.shape == (15, 20)
    for i in range(15):
        for j in range(20):
            block = [float(depth[2 * i + a, 2 * j + b]) for a in (0, 1) for b in (0, 1)]
            lo, hi = min(block), max(block)
            expect = sum(block) / 4 if lo > 0 and hi - lo <= 0.05 * lo else 0.0
            assert float(got[i, j]) == pytest.approx(expect, rel=1e-6), (i, j)


def _plane_depth(normal: torch.Tensor, offset: float, k: Intrinsics) -> torch.Tensor:
    """z-depth (H, W) of the plane n . p = offset seen by camera k at the origin."""
    v, u = torch.meshgrid(
        torch.arange(k.height, dtype=torch.float64),
        torch.arange(k.width, dtype=torch.float64),
        indexing="ij",
    )
    rays = torch.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, torch.ones_like(u)], dim=-1)
    return offset / (rays @ normal)


def test_vertex_normals_of_a_plane_face_the_camera():
    normal = torch.tensor([0.3, -0.2, -1.0], dtype=torch.float64)
    normal = normal / normal.norm()
    depth = _plane_depth(-normal, 2.0, K)  # the plane n . p = -2, in front of the camera
    table = vertex_normal_maps(depth, K)
    valid = table[..., 6] > 0
    assert int(valid.sum()) == (K.height - 2) * (K.width - 2) and not bool(valid[0].any())
    got = table[..., 3:6][valid]
    torch.testing.assert_close(got, normal.expand_as(got))
    torch.testing.assert_close(table[..., :3], backproject_depth(depth, K.fx, K.fy, K.cx, K.cy))


def _icp_step_loop(src, table, k, T, max_dist, huber):
    """icp_step written point by point (float64 numpy)."""
    h, w = table.shape[:2]
    jtj, jtr, count = np.zeros((6, 6)), np.zeros(6), 0
    R, t = T[:3, :3].double().numpy(), T[:3, 3].double().numpy()
    for p in src.double().numpy():
        x = R @ p + t
        if x[2] <= 0:
            continue
        u = int(np.round(k.fx * x[0] / x[2] + k.cx))
        v = int(np.round(k.fy * x[1] / x[2] + k.cy))
        if not (0 <= u < w and 0 <= v < h) or table[v, u, 6] <= 0:
            continue
        q, n = table[v, u, :3].double().numpy(), table[v, u, 3:6].double().numpy()
        if np.linalg.norm(x - q) >= max_dist:
            continue
        r = float(n @ (x - q))
        j = np.concatenate([n, np.cross(x, n)])
        wgt = min(1.0, huber / max(abs(r), 1e-12))
        jtj += wgt * np.outer(j, j)
        jtr += wgt * j * r
        count += 1
    return -np.linalg.solve(jtj + 1e-9 * np.eye(6), jtr), count


def test_icp_step_against_a_loop():
    """A bumpy surface seen from two poses: the vectorised step equals the loop's."""
    v, u = torch.meshgrid(torch.arange(30.0), torch.arange(40.0), indexing="ij")
    dst_depth = (2.0 + 0.2 * torch.sin(u / 4) * torch.cos(v / 5)).double()
    dst_depth[10:14, 5:9] = 0.0
    table = vertex_normal_maps(dst_depth, K)
    src_depth = dst_depth.roll(1, dims=1)
    src = backproject_depth(src_depth, K.fx, K.fy, K.cx, K.cy)[src_depth > 0][::7]
    T = se3_exp(torch.tensor([0.01, -0.02, 0.005, 0.01, -0.005, 0.02], dtype=torch.float64))
    delta, count = icp_step(src, table, K, T, 0.08)
    expect, expect_count = _icp_step_loop(src, table, K, T, 0.08, 0.01)
    assert count == expect_count > 100
    np.testing.assert_allclose(delta.numpy(), expect, rtol=1e-7, atol=1e-10)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    cfg = sf.slam_config(sf.scene_cache(tmp_path_factory))
    return cfg, make_dataset(cfg.data)


@pytest.mark.parametrize("first, gap", [(10, 1), (10, 3), (0, 3), (0, 4)])
def test_frame_to_frame_recovers_the_scene_motion(scene, first, gap):
    """Built-in scene, frames `first` and `first + gap` (2 cm / 1 degree per frame): the relative
    pose to within 4 mm and 0.4 degrees, where the identity is off by the whole motion. From
    frame 0, 3 and 4 frames on, the far wall moves by more than 0.15 m: with that coarse gate ICP
    slid 16-17 cm along the floor."""
    _, ds = scene
    a, b = ds[first], ds[first + gap]
    T, used = frame_to_frame(torch.as_tensor(b.depth), torch.as_tensor(a.depth), a.intrinsics)
    truth = torch.as_tensor(np.linalg.inv(a.c2w_gt) @ b.c2w_gt)
    dt, dr = pose_distance(T.double(), truth)
    moved_t, _ = pose_distance(torch.eye(4, dtype=torch.float64), truth)
    print(
        f"gap {gap}: {1000 * float(dt):.2f} mm, {math.degrees(float(dr)):.3f} deg, used {used:.2f}"
    )
    assert float(moved_t) > 0.015 * gap and used > 0.5
    assert float(dt) < 0.004 and math.degrees(float(dr)) < 0.4


def test_odometry_start_is_the_reference_pose_moved(scene, tmp_path_factory):
    """tracking.motion: odometry: the tracker starts from the last accepted frame's pose moved by
    frame_to_frame when that fits the map better than the last pose."""
    cfg = sf.slam_config(
        sf.scene_cache(tmp_path_factory),
        "tracking.motion=odometry",
        "tracking.method=gauss_newton",
        "tracking.iters=3",
    )
    ds = make_dataset(cfg.data)
    system = SlamSystem(cfg, "cpu")
    system.process(ds[0])
    frame = system.to_device(ds[3])
    reference = system.motion_state()["reference"]
    res = system.track(frame)
    motion, _ = frame_to_frame(frame.depth, reference[0], frame.intrinsics)
    torch.testing.assert_close(res.start, reference[1] @ motion)
    system.record(ds[3], res.c2w, res.iter_ms)
    assert torch.equal(system.motion_state()["reference"][1], res.c2w)
    system.record(ds[4], res.c2w, [])  # booked without tracking it (a mapper process does)
    assert system.motion_state()["reference"] is None
