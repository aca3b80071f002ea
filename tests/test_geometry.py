"""Rigid-body helpers of neuv_slam.geometry against independent references."""

from __future__ import annotations

import torch

from neuv_slam.geometry import (
    backproject_depth,
    backproject_pixels,
    invert_pose,
    pixel_rays,
    retract_pose,
    retract_poses,
    se3_exp,
    se3_log,
    skew,
)


def _twist_matrix(xi: torch.Tensor) -> torch.Tensor:
    """(6,) twist (rho, phi) -> its (4, 4) Lie-algebra matrix."""
    m = torch.zeros(4, 4, dtype=xi.dtype)
    m[:3, :3] = skew(xi[3:])
    m[:3, 3] = xi[:3]
    return m


def _twists() -> torch.Tensor:
    gen = torch.Generator().manual_seed(0)
    xi = torch.randn(20, 6, generator=gen, dtype=torch.float64)
    xi[:5, 3:] *= 1e-9  # near the identity, where the closed form switches to its Taylor series
    return xi


def test_se3_exp_equals_the_matrix_exponential():
    for xi in _twists():
        assert torch.allclose(se3_exp(xi), torch.linalg.matrix_exp(_twist_matrix(xi)), atol=1e-10)


def test_se3_log_inverts_exp():
    xi = _twists()
    xi[:, 3:] *= 0.9  # keep rotation angles below pi, where log is unique
    assert torch.allclose(se3_log(se3_exp(xi)), xi, atol=1e-9)


def test_retract_pose_is_a_camera_frame_update():
    c2w = se3_exp(torch.tensor([1.0, -2.0, 0.5, 0.3, -0.2, 0.1], dtype=torch.float64))
    xi = torch.tensor([0.01, 0.02, -0.03, 0.02, -0.01, 0.03], dtype=torch.float64)
    moved = retract_pose(c2w, xi)
    assert torch.allclose(moved, c2w @ torch.linalg.matrix_exp(_twist_matrix(xi)), atol=1e-12)
    # A pure rotation turns about the camera centre: the centre stays where it was.
    spin = retract_pose(c2w, torch.tensor([0, 0, 0, 0.2, -0.1, 0.3], dtype=torch.float64))
    assert torch.allclose(spin[:3, 3], c2w[:3, 3], atol=1e-12)
    # A pure translation moves the centre along the camera's own axes.
    step = retract_pose(c2w, torch.tensor([0, 0, 0.1, 0, 0, 0], dtype=torch.float64))
    assert torch.allclose(step[:3, 3], c2w[:3, 3] + 0.1 * c2w[:3, 2], atol=1e-12)
    assert torch.allclose(invert_pose(moved) @ moved, torch.eye(4, dtype=torch.float64), atol=1e-12)


def test_retract_pose_rotates_about_the_pivot():
    c2w = se3_exp(torch.tensor([1.0, -2.0, 0.5, 0.3, -0.2, 0.1], dtype=torch.float64))
    depth = 1.7
    pivot = c2w @ torch.tensor([0.0, 0.0, depth, 1.0], dtype=torch.float64)  # world point ahead
    spin = retract_pose(c2w, torch.tensor([0, 0, 0, 0.2, -0.1, 0.3], dtype=torch.float64), depth)
    # The pivot keeps its camera coordinates (0, 0, depth) under a pure rotation ...
    assert torch.allclose(invert_pose(spin) @ pivot, torch.tensor([0, 0, depth, 1.0]).double())
    # ... the camera centre moves, and with zero rotation the update is the plain translation.
    assert not torch.allclose(spin[:3, 3], c2w[:3, 3])
    xi = torch.tensor([0.03, -0.01, 0.02, 0, 0, 0], dtype=torch.float64)
    assert torch.allclose(retract_pose(c2w, xi, depth), retract_pose(c2w, xi), atol=1e-12)


def test_backproject_pixels_equal_the_whole_image_backprojection():
    g = torch.Generator().manual_seed(0)
    depth = torch.rand(30, 40, generator=g) * 3
    u = torch.randint(40, (100,), generator=g)
    v = torch.randint(30, (100,), generator=g)
    image = backproject_depth(depth, 50.0, 55.0, 19.5, 14.0)
    assert torch.equal(backproject_pixels(u, v, depth[v, u], 50.0, 55.0, 19.5, 14.0), image[v, u])


def test_pixel_rays_against_the_pinhole_model():
    g = torch.Generator().manual_seed(1)
    c2w = retract_pose(
        torch.eye(4, dtype=torch.float64), torch.randn(6, generator=g, dtype=torch.float64)
    )
    c2w.requires_grad_(True)
    u, v = torch.tensor([0, 13, 39]), torch.tensor([0, 7, 29])
    o, d, z = pixel_rays(u, v, 50.0, 55.0, 19.5, 14.0, c2w)
    for i in range(3):
        ray = torch.tensor([(u[i] - 19.5) / 50.0, (v[i] - 14.0) / 55.0, 1.0], dtype=torch.float64)
        torch.testing.assert_close(d[i], c2w[:3, :3] @ (ray / ray.norm()))
        torch.testing.assert_close(z[i], 1.0 / ray.norm())
        assert torch.equal(o[i], c2w[:3, 3])
    # Rows of an expanded origin would be gathered per sample on a slow path (geometry.pixel_rays).
    assert o.is_contiguous()
    o.sum().backward()
    torch.testing.assert_close(c2w.grad[:3, 3], torch.full((3,), 3.0, dtype=torch.float64))


def test_retract_poses_equals_one_retract_pose_per_pose():
    g = torch.Generator().manual_seed(2)
    poses = [retract_pose(torch.eye(4), torch.randn(6, generator=g)) for _ in range(5)]
    base = [torch.randn(6, generator=g) * 0.01 for _ in range(5)]
    weights = torch.randn(5, 4, 4, generator=g)
    results = []
    for batched in (False, True):
        xis = [b.clone().requires_grad_(True) for b in base]
        twists = [None, *xis[1:3], None, xis[4]]  # poses 0 and 3 stay as they are
        if batched:
            out = retract_poses(poses, twists)
        else:
            out = [
                p if x is None else retract_pose(p, x) for p, x in zip(poses, twists, strict=True)
            ]
        (torch.stack(out) * weights).sum().backward()
        results.append((out, [x.grad for x in xis]))
    (loop, loop_grads), (batch, batch_grads) = results
    assert batch[0] is poses[0] and batch[3] is poses[3]
    for a, b in zip(loop, batch, strict=True):
        torch.testing.assert_close(b, a, rtol=0, atol=1e-6)
    for i, (a, b) in enumerate(zip(loop_grads, batch_grads, strict=True)):
        if i in (0, 3):
            assert a is None and b is None
        else:
            torch.testing.assert_close(b, a, rtol=1e-5, atol=1e-6)
    assert retract_poses(poses[:2], [None, None]) == poses[:2]
