"""Point-to-SDF alignment (slam.sdf_align): its Jacobian against autograd through the pose, and
convergence onto a known SDF (the corner of a room: floor and two walls)."""

import math

import pytest
import torch

from neuv_slam.field.vdf import VoxelField
from neuv_slam.geometry import pose_distance, se3_exp, so3_exp
from neuv_slam.map import HashMV
from neuv_slam.slam.sdf_align import (
    align_to_sdf,
    field_sdf_gradient,
    sdf_and_gradient,
    sdf_residuals,
)

F64 = torch.float64
TRUNC = 0.05


def _corner_sdf(p: torch.Tensor) -> torch.Tensor:
    """Distance to the nearest of the planes x = 0, y = 0, z = 0, inside the octant x, y, z > 0
    (the room), clamped to +-TRUNC like the trained field."""
    return p.min(dim=1).values.clamp(-TRUNC, TRUNC)


def _corner_map() -> tuple[HashMV, VoxelField, torch.Tensor]:
    """A map of the corner's surfaces with its SDF at the vertices, and points on them (N, 3)."""
    g = torch.Generator().manual_seed(0)
    faces = []
    for axis in range(3):
        p = torch.rand(300, 3, generator=g, dtype=F64) * 0.8 + 0.05
        p[:, axis] = 0.0
        faces.append(p)
    surface = torch.cat(faces)
    hmv = HashMV(0.2, multires=False)
    band = torch.cat([surface + s * TRUNC for s in (-1.0, 0.0, 1.0)])
    hmv.allocate(band, torch.zeros(band.shape[0], dtype=torch.bool))
    field = VoxelField(4, 8, 3, "post", 16, "cpu", dtype=F64)
    field.ensure_capacity(hmv.num_vertices)
    ids = torch.arange(hmv.num_vertices)
    field.set_sdf(ids, _corner_sdf(hmv.vertex_positions(ids, F64)))
    return hmv, field, surface


def _camera() -> torch.Tensor:
    """c2w (4, 4) of a camera at (0.9, 0.9, 0.9) looking into the corner."""
    c2w = torch.eye(4, dtype=F64)
    c2w[:3, :3] = so3_exp(torch.tensor([0.6, -0.4, 0.3], dtype=F64))
    c2w[:3, 3] = 0.9
    return c2w


def test_gradient_is_that_of_the_field():
    hmv, field, surface = _corner_map()
    pts = surface[::7] + torch.tensor([0.01, 0.02, 0.015], dtype=F64)
    index, s, grad = sdf_and_gradient(hmv, field, pts)
    for i, j in enumerate(index[:40].tolist()):
        p = pts[j].clone().requires_grad_(True)
        sdf, _, valid = field.query_points(hmv, p[None])
        assert bool(valid[0])
        (g,) = torch.autograd.grad(sdf.sum(), p)
        torch.testing.assert_close(s[i], sdf[0].detach())
        torch.testing.assert_close(grad[i], g)


def test_jacobian_matches_autograd_through_the_pose():
    """J[i] = d sdf(c2w exp(xi) x_i) / d xi at 0, against torch.autograd.functional.jacobian of
    that very expression, point by point."""
    hmv, field, surface = _corner_map()
    c2w = _camera()
    w2c = torch.linalg.inv(c2w)
    pts_cam = (surface[::5] + 0.01) @ w2c[:3, :3].T + w2c[:3, 3]
    index, r, jac = sdf_residuals(hmv, field, pts_cam, c2w, band=1.0)
    assert index.numel() > 50

    def residuals(xi):
        moved = c2w @ se3_exp(xi)
        p = pts_cam[index] @ moved[:3, :3].T + moved[:3, 3]
        sdf, _, _ = field.query_points(hmv, p)
        return sdf

    ref = torch.autograd.functional.jacobian(residuals, torch.zeros(6, dtype=F64))
    torch.testing.assert_close(r, residuals(torch.zeros(6, dtype=F64)))
    torch.testing.assert_close(jac, ref)


def test_band_keeps_the_points_near_the_surface():
    """Residuals are those of the points in voxels whose |sdf| is below the band, in order."""
    hmv, field, surface = _corner_map()
    c2w = _camera()
    w2c = torch.linalg.inv(c2w)
    offsets = torch.linspace(-0.1, 0.1, surface.shape[0], dtype=F64)[:, None]
    world = surface + offsets
    pts_cam = world @ w2c[:3, :3].T + w2c[:3, 3]
    inside, s_all, _ = sdf_and_gradient(hmv, field, world)
    index, r, _ = sdf_residuals(hmv, field, pts_cam, c2w, band=0.01)
    near = s_all.abs() < 0.01
    assert 0 < index.numel() < inside.numel()
    assert torch.equal(index, inside[near])
    torch.testing.assert_close(r, s_all[near])


def test_alignment_recovers_the_pose_from_3_cm_and_3_degrees():
    """Points seen from the true pose, alignment started 3 cm / 3 degrees off in four directions:
    back within 1 mm and 0.05 degrees (the SDF is exact up to the tanh's and the crease's error)."""
    hmv, field, surface = _corner_map()
    c2w = _camera()
    w2c = torch.linalg.inv(c2w)
    pts_cam = surface @ w2c[:3, :3].T + w2c[:3, 3]
    gen = torch.Generator().manual_seed(1)
    for _ in range(4):
        t, axis = torch.randn(3, generator=gen, dtype=F64), torch.randn(3, generator=gen, dtype=F64)
        off = torch.eye(4, dtype=F64)
        off[:3, :3] = so3_exp(math.radians(3.0) * axis / axis.norm())
        off[:3, 3] = 0.03 * t / t.norm()
        start = c2w @ off
        out = align_to_sdf(hmv, field, pts_cam, start, 15, 0.8 * TRUNC, 0.01)
        dt, dr = pose_distance(out, c2w)
        assert float(dt) < 1e-3 and math.degrees(float(dr)) < 0.05, (float(dt), float(dr))
        dt0, _ = pose_distance(start, c2w)
        assert float(dt0) > 0.02


def test_too_few_points_leave_the_pose():
    hmv, field, _ = _corner_map()
    c2w = _camera()
    far = torch.full((10, 3), 50.0, dtype=F64)  # nowhere near the map
    assert torch.equal(align_to_sdf(hmv, field, far, c2w, 5, 0.04, 0.01), c2w)


@pytest.mark.parametrize("dtype", [torch.float32, F64])
@pytest.mark.parametrize("sparse_grad", [False, True])
@pytest.mark.parametrize("activation", ["post", "pre", "none"])
def test_field_sdf_gradient_is_autograds(activation, sparse_grad, dtype):
    """field_sdf_gradient (forward, no graph) against a backward pass through query_sdf: bit for
    bit with post and none, within rounding with pre (autograd goes through the weights there)."""
    g = torch.Generator().manual_seed(5)
    field = VoxelField(4, 8, 3, activation, 64, "cpu", dtype=dtype, sparse_grad=sparse_grad)
    with torch.no_grad():
        field.sdf_raw.copy_(torch.randn(field.sdf_raw.shape, generator=g, dtype=dtype) * 0.3)
    ids = torch.randint(0, 40, (300, 8), generator=g)
    uvw = torch.rand(300, 3, generator=g, dtype=dtype).requires_grad_(True)
    (ref,) = torch.autograd.grad(field.query_sdf(ids, uvw).sum(), uvw)
    sdf, grad = field_sdf_gradient(field, ids, uvw)
    assert sdf.shape == (300,) and grad.shape == (300, 3) and not grad.requires_grad
    with torch.no_grad():
        assert torch.equal(sdf, field.query_sdf(ids, uvw))
    if activation == "pre":
        torch.testing.assert_close(grad, ref)
    else:
        assert torch.equal(grad, ref)


def test_sdf_and_gradient_is_a_backward_pass_bit_for_bit():
    """On float32 points of both levels (dense voxels at edges), some outside the map, with
    sparse gradients on (as in tracking): the same index, SDF and spatial gradient as autograd
    through query_points."""
    g = torch.Generator().manual_seed(2)
    hmv = HashMV(voxel_size=0.2)
    seeds = torch.rand(60, 3, generator=g) * 2 - 1
    hmv.allocate(seeds, torch.rand(60, generator=g) < 0.4)
    field = VoxelField(4, 8, 3, "post", hmv.num_vertices, "cpu", sparse_grad=True)
    with torch.no_grad():
        field.sdf_raw.copy_(torch.randn(field.sdf_raw.shape, generator=g) * 0.3)
    pts = seeds[torch.randint(0, 60, (500,), generator=g)] + torch.randn(500, 3, generator=g) / 10
    level, _ = hmv.locate(pts)
    assert int((level == 1).sum()) > 0 and int((level == 0).sum()) > 0 and int((level < 0).sum())
    q = pts.clone().requires_grad_(True)
    s_all, _, valid = field.query_points(hmv, q, color=False)
    (ref,) = torch.autograd.grad(s_all.sum(), q)
    index, sdf, grad = sdf_and_gradient(hmv, field, pts)
    assert torch.equal(index, torch.nonzero(valid).squeeze(1))
    assert torch.equal(sdf, s_all.detach()[index]) and torch.equal(grad, ref[index])
