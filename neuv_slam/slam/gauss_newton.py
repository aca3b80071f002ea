"""Levenberg-Marquardt steps of a camera pose on a loss that is a sum over rays.

Tracking's loss is a sum of per-ray shares l_r (render.losses.ray_losses), and share r depends on
the pose only through ray r's origin and direction. One backward pass of the summed loss to the
rays' origins and directions therefore gives every ray's own gradient at once, and the chain rule
through the pose (pose_generators) turns them into g_r = d l_r / d xi (6,). Gauss-Newton on the
residuals sqrt(l_r), whose squares sum to the loss, needs nothing more:

    J_r = g_r / (2 sqrt(l_r)),   J^T J = sum_r g_r g_r^T / (4 l_r),   J^T r = sum_r g_r / 2,

so a step costs one forward and one backward pass, as an Adam step does, plus a 6 x 6 solve, and
it lands near the minimum in a few steps where Adam's fixed-size steps need dozens and then
jitter at the learning rate's scale.
"""

from __future__ import annotations

import torch

from neuv_slam.geometry import skew

__all__ = ["lm_step", "pose_generators", "ray_pose_gradients"]

# Shares below this fraction of the mean share are raised to it in J^T J: for an L1 term
# (colour, depth) g_r g_r^T / l_r grows without bound as the residual vanishes.
SHARE_FLOOR = 1e-2


def pose_generators(c2w: torch.Tensor, pivot_depth: float) -> torch.Tensor:
    """d retract_pose(c2w, xi, pivot_depth) / d xi_k at xi = 0, k = 0..5: (6, 4, 4).

    retract_pose is c2w @ P @ exp(xi) @ P^-1 and d exp(xi) / d xi_k at 0 is the k-th se(3)
    generator: translation (rho) along the camera axes, then rotation (phi) about them.
    """
    gens = torch.zeros(6, 4, 4, dtype=c2w.dtype, device=c2w.device)
    eye = torch.eye(3, dtype=c2w.dtype, device=c2w.device)
    gens[:3, :3, 3] = eye
    gens[3:, :3, :3] = skew(eye)
    shift = torch.eye(4, dtype=c2w.dtype, device=c2w.device)
    shift[2, 3] = pivot_depth
    back = torch.eye(4, dtype=c2w.dtype, device=c2w.device)
    back[2, 3] = -pivot_depth
    return c2w @ shift @ gens @ back


def ray_pose_gradients(
    grad_o: torch.Tensor, grad_d: torch.Tensor, dirs_cam: torch.Tensor, gens: torch.Tensor
) -> torch.Tensor:
    """Per-ray gradients with respect to the pose twist: (N, 6).

    grad_o, grad_d: (N, 3) d l_r / d rays_o[r] and d l_r / d rays_d[r] (world); dirs_cam: (N, 3)
    the rays' unit directions in camera axes (rays_d = R @ dirs_cam, rays_o the camera centre);
    gens: (6, 4, 4) pose_generators.
    """
    d_origin = gens[:, :3, 3]  # (6, 3)
    d_dirs = torch.einsum("kij,nj->nki", gens[:, :3, :3], dirs_cam)  # (N, 6, 3)
    return grad_o @ d_origin.T + torch.einsum("nki,ni->nk", d_dirs, grad_d)


def lm_step(ray_grads: torch.Tensor, shares: torch.Tensor, damping: float) -> torch.Tensor:
    """The Levenberg-Marquardt step (6,) of the loss sum_r shares[r] from per-ray gradients.

    ray_grads: (N, 6) d shares[r] / d xi; shares: (N,) >= 0, the loss's per-ray parts; damping:
    Marquardt's lambda, scaling diag(J^T J) (0 = Gauss-Newton). In float64: J^T J of rays that
    nearly agree is close to singular.
    """
    g = ray_grads.double()
    s = shares.double()
    s = s.clamp_min(SHARE_FLOOR * float(s.mean().clamp_min(1e-30)))
    jtj = (g.T * (1.0 / (4.0 * s))) @ g
    jtr = g.sum(dim=0) / 2.0
    a = jtj + damping * torch.diag(jtj.diagonal().clamp_min(1e-30))
    return -torch.linalg.solve(a, jtr).to(ray_grads.dtype)
