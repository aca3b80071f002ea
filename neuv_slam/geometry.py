"""Camera and rigid-body geometry shared by every stage (conventions: docs/conventions.md, section 1).

All functions are pure, take tensors in and give tensors out, and work on any device and float dtype.
"""

from __future__ import annotations

import torch

__all__ = [
    "backproject_depth",
    "backproject_pixels",
    "invert_pose",
    "pixel_rays",
    "pose_distance",
    "retract_pose",
    "retract_poses",
    "se3_exp",
    "se3_log",
    "skew",
    "so3_exp",
    "so3_log",
    "transform_points",
]


def backproject_depth(
    depth: torch.Tensor, fx: float, fy: float, cx: float, cy: float
) -> torch.Tensor:
    """Camera-frame points of a depth image.

    depth: (H, W) z-depth in metres, 0 = invalid.
    Returns (H, W, 3) points in OpenCV camera axes; invalid pixels give (0, 0, 0).
    """
    h, w = depth.shape
    v, u = torch.meshgrid(
        torch.arange(h, device=depth.device, dtype=depth.dtype),
        torch.arange(w, device=depth.device, dtype=depth.dtype),
        indexing="ij",
    )
    return backproject_pixels(u, v, depth, fx, fy, cx, cy)


def backproject_pixels(
    u: torch.Tensor, v: torch.Tensor, z: torch.Tensor, fx: float, fy: float, cx: float, cy: float
) -> torch.Tensor:
    """Camera-frame points of pixels: u, v (...) column and row (integers are pixel centres), z
    (...) their z-depths in metres. Returns (..., 3) points in OpenCV camera axes, in z's dtype
    (backproject_depth of a whole image, for the pixels at hand only)."""
    u, v = u.to(z.dtype), v.to(z.dtype)
    return torch.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], dim=-1)


def pixel_rays(
    u: torch.Tensor,
    v: torch.Tensor,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    c2w: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """World rays through pixel centres.

    u, v: (N,) pixel column and row (float or int; integers are pixel centres).
    c2w: (4, 4) camera-to-world, OpenCV axes (differentiable: gradients flow to the pose).
    Returns rays_o (N, 3) world metres, rays_d (N, 3) unit directions world, and
    z_per_t (N,): camera z-depth per metre along the ray, so that t = depth / z_per_t.
    """
    u = u.to(c2w.dtype)
    v = v.to(c2w.dtype)
    d_cam = torch.stack([(u - cx) / fx, (v - cy) / fy, torch.ones_like(u)], dim=-1)
    norm = d_cam.norm(dim=-1, keepdim=True)
    d_cam = d_cam / norm
    rays_d = d_cam @ c2w[:3, :3].T
    # Materialised: gathering rows of an expanded (stride 0) tensor with index_select is some 15x
    # slower on CPU than of a contiguous one, and every sample gathers its ray's origin.
    rays_o = c2w[:3, 3].expand_as(rays_d).contiguous()
    return rays_o, rays_d, d_cam[:, 2]


def transform_points(T: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """Apply a rigid transform. T: (4, 4); points: (..., 3). Returns (..., 3)."""
    return points @ T[:3, :3].T + T[:3, 3]


def invert_pose(T: torch.Tensor) -> torch.Tensor:
    """Inverse of rigid transforms T: (..., 4, 4), using R^T (no general matrix inverse)."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    out = torch.zeros_like(T)
    out[..., :3, :3] = R.transpose(-1, -2)
    out[..., :3, 3:] = -R.transpose(-1, -2) @ t
    out[..., 3, 3] = 1.0
    return out


def skew(w: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    zero = torch.zeros_like(w[..., 0])
    wx, wy, wz = w.unbind(-1)
    return torch.stack([zero, -wz, wy, wz, zero, -wx, -wy, wx, zero], dim=-1).reshape(
        *w.shape[:-1], 3, 3
    )


def _taylor_coeffs(theta2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """sin(x)/x, (1-cos x)/x^2, (x - sin x)/x^3 as functions of x^2, with series below 1e-4 rad^2.

    The series keep both values and gradients finite at x = 0 (the zero-motion initial guess of the
    tracker sits exactly there).
    """
    small = theta2 < 1e-4
    safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = safe.sqrt()
    a = torch.where(small, 1 - theta2 / 6 + theta2**2 / 120, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24 + theta2**2 / 720, (1 - torch.cos(theta)) / safe)
    c = torch.where(
        small,
        1.0 / 6 - theta2 / 120 + theta2**2 / 5040,
        (theta - torch.sin(theta)) / (safe * theta),
    )
    return a, b, c


def so3_exp(phi: torch.Tensor) -> torch.Tensor:
    """Rodrigues: axis-angle (..., 3) radians -> rotation (..., 3, 3)."""
    a, b, _ = _taylor_coeffs((phi * phi).sum(-1))
    K = skew(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device).expand_as(K)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def so3_log(R: torch.Tensor) -> torch.Tensor:
    """Rotation (..., 3, 3) -> axis-angle (..., 3) radians, valid for angles in [0, pi)."""
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    theta = torch.arccos(cos)
    vee = torch.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]],
        dim=-1,
    )
    small = theta < 1e-4
    safe_sin = torch.where(small, torch.ones_like(theta), torch.sin(theta))
    scale = torch.where(small, 0.5 + theta**2 / 12, theta / (2 * safe_sin))
    return scale[..., None] * vee


def se3_exp(xi: torch.Tensor) -> torch.Tensor:
    """Twist (..., 6) = (rho, phi) -> rigid transform (..., 4, 4)."""
    rho, phi = xi[..., :3], xi[..., 3:]
    a, b, c = _taylor_coeffs((phi * phi).sum(-1))
    K = skew(phi)
    K2 = K @ K
    eye = torch.eye(3, dtype=xi.dtype, device=xi.device).expand_as(K)
    R = eye + a[..., None, None] * K + b[..., None, None] * K2
    V = eye + b[..., None, None] * K + c[..., None, None] * K2
    top = torch.cat([R, (V @ rho[..., None])], dim=-1)
    bottom = torch.zeros(*xi.shape[:-1], 1, 4, dtype=xi.dtype, device=xi.device)
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def retract_pose(c2w: torch.Tensor, xi: torch.Tensor, pivot_depth: float = 0.0) -> torch.Tensor:
    """The pose c2w (..., 4, 4) moved by the twist xi (..., 6) in the camera's axes, rotating
    about the point pivot_depth metres ahead on the optical axis: c2w @ P @ exp(xi) @ P^-1,
    P = translation (0, 0, pivot_depth). pivot_depth = 0 is the plain camera-frame update
    c2w @ exp(xi).

    Tracking and pose refinement optimise xi with Adam, whose steps are per coordinate, so the
    parametrisation decides how well rotation and translation are separated. A rotation about the
    camera centre sweeps the observed points sideways by angle x depth (a pan looks like a slide);
    a rotation about a point among them (the frame's median depth) moves them least, which keeps
    the two parts of xi nearly independent.
    """
    if pivot_depth == 0.0:
        return c2w @ se3_exp(xi)
    shift = torch.eye(4, dtype=c2w.dtype, device=c2w.device)
    shift[2, 3] = pivot_depth
    back = torch.eye(4, dtype=c2w.dtype, device=c2w.device)
    back[2, 3] = -pivot_depth
    return c2w @ shift @ se3_exp(xi) @ back


def retract_poses(
    poses: list[torch.Tensor], twists: list[torch.Tensor | None]
) -> list[torch.Tensor]:
    """poses[k] (4, 4) moved by twists[k] (6,) as retract_pose (None: left as it is), all in one
    batched call: one se3_exp of (K, 6) costs what one of (6,) does (11 poses with their backward:
    2 against 19 ms on CPU). The same function as K calls; a run's rounding may differ."""
    at = [k for k, xi in enumerate(twists) if xi is not None]
    out = list(poses)
    if at:
        moved = retract_pose(
            torch.stack([poses[k] for k in at]), torch.stack([twists[k] for k in at])
        )
        for k, pose in zip(at, moved.unbind(0), strict=True):
            out[k] = pose
    return out


def se3_log(T: torch.Tensor) -> torch.Tensor:
    """Rigid transform (..., 4, 4) -> twist (..., 6) = (rho, phi)."""
    phi = so3_log(T[..., :3, :3])
    theta2 = (phi * phi).sum(-1)
    K = skew(phi)
    eye = torch.eye(3, dtype=T.dtype, device=T.device).expand_as(K)
    # V^-1 = I - K/2 + (1/theta^2)(1 - a / (2b)) K^2, with its series 1/12 + theta^2/720 near zero.
    a, b, _ = _taylor_coeffs(theta2)
    small = theta2 < 1e-4
    safe = torch.where(small, torch.ones_like(theta2), theta2)
    d = torch.where(small, 1.0 / 12 + theta2 / 720, (1 - a / (2 * b)) / safe)
    V_inv = eye - 0.5 * K + d[..., None, None] * (K @ K)
    rho = (V_inv @ T[..., :3, 3:])[..., 0]
    return torch.cat([rho, phi], dim=-1)


def pose_distance(T_a: torch.Tensor, T_b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Translation (metres) and rotation (radians) of the relative pose T_a^-1 T_b; (..., 4, 4) each."""
    rel = invert_pose(T_a) @ T_b
    return rel[..., :3, 3].norm(dim=-1), so3_log(rel[..., :3, :3]).norm(dim=-1)
