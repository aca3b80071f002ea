"""The pieces of Gauss-Newton tracking against slow references: autograd through the pose, and the
closed-form least-squares solution."""

from __future__ import annotations

import pytest
import torch

from neuv_slam.geometry import pixel_rays, retract_pose, se3_exp
from neuv_slam.slam.gauss_newton import lm_step, pose_generators, ray_pose_gradients

F64 = torch.float64
POSE = se3_exp(torch.tensor([0.3, -0.1, 0.8, 0.2, -0.4, 0.1], dtype=F64))


@pytest.mark.parametrize("pivot", [0.0, 1.7])
def test_pose_generators_are_the_derivative_of_retract_pose(pivot):
    xi = torch.zeros(6, dtype=F64)
    expect = torch.autograd.functional.jacobian(lambda x: retract_pose(POSE, x, pivot), xi)
    torch.testing.assert_close(pose_generators(POSE, pivot), expect.permute(2, 0, 1))


def _toy_shares(rays_o: torch.Tensor, rays_d: torch.Tensor) -> torch.Tensor:
    """A per-ray scalar of each ray's origin and direction only: (N,)."""
    target = torch.tensor([0.5, -0.2, 2.0], dtype=F64)
    point = rays_o + 2.5 * rays_d
    return ((point - target) ** 2).sum(dim=1) + torch.sin(3 * rays_d).sum(dim=1) * rays_o[:, 0]


@pytest.mark.parametrize("pivot", [0.0, 1.7])
def test_ray_pose_gradients_against_per_ray_autograd(pivot):
    """One backward pass of the summed shares, chained through the generators, equals the Jacobian
    of every share with respect to the twist (autograd, one row per ray)."""
    u = torch.tensor([3.0, 40.0, 71.0, 12.0])
    v = torch.tensor([5.0, 30.0, 2.0, 55.0])
    k = (60.0, 62.0, 40.0, 30.0)

    def shares_of(xi: torch.Tensor) -> torch.Tensor:
        o, d, _ = pixel_rays(u, v, *k, retract_pose(POSE, xi, pivot))
        return _toy_shares(o, d)

    expect = torch.autograd.functional.jacobian(shares_of, torch.zeros(6, dtype=F64))
    o, d, _ = pixel_rays(u, v, *k, POSE)
    o = o.detach().clone().requires_grad_(True)
    d = d.detach().requires_grad_(True)
    grad_o, grad_d = torch.autograd.grad(_toy_shares(o, d).sum(), [o, d])
    dirs_cam = d.detach() @ POSE[:3, :3]
    got = ray_pose_gradients(grad_o, grad_d, dirs_cam, pose_generators(POSE, pivot))
    torch.testing.assert_close(got, expect)


def _away_from_zero(gen: torch.Generator) -> torch.Tensor:
    """(50,) residuals with |b| in [0.5, 1.5): no share under lm_step's floor."""
    b = torch.rand(50, generator=gen, dtype=F64) + 0.5
    return torch.where(torch.rand(50, generator=gen) < 0.5, -b, b)


def test_lm_step_without_damping_solves_linear_least_squares():
    """Shares (a_r . xi + b_r)^2: one Gauss-Newton step from 0 is the least-squares solution."""
    gen = torch.Generator().manual_seed(1)
    a = torch.randn(50, 6, generator=gen, dtype=F64)
    b = _away_from_zero(gen)
    shares = b**2
    grads = 2 * b[:, None] * a
    expect = torch.linalg.lstsq(a, -b[:, None]).solution[:, 0]
    torch.testing.assert_close(lm_step(grads, shares, 0.0), expect)


def test_lm_step_damping_shortens_the_step_towards_the_gradient():
    gen = torch.Generator().manual_seed(2)
    a = torch.randn(50, 6, generator=gen, dtype=F64)
    b = _away_from_zero(gen)
    grads, shares = 2 * b[:, None] * a, b**2
    steps = [lm_step(grads, shares, lam) for lam in (0.0, 1.0, 100.0, 1e6)]
    norms = [float(s.norm()) for s in steps]
    assert norms == sorted(norms, reverse=True)
    # Heavily damped, the step is -(1/lambda) diag(J^T J)^-1 J^T r: a scaled gradient descent step.
    jtj = a.T @ a
    descent = -(a.T @ b) / jtj.diagonal() / 1e6
    torch.testing.assert_close(steps[-1], descent, rtol=1e-4, atol=0)
