"""Frame-to-frame odometry: projective point-to-plane ICP of a depth image onto the previous one,
coarse to fine (KinectFusion's tracker, without the model).

It gives tracking a start that does not depend on the map or on the motion so far: the tracker
scores it against the map together with the last pose (tracking.motion: odometry) and starts from
the better one, so an odometry failure costs one evaluation and cannot take over.
"""

from __future__ import annotations

import torch

from neuv_slam.datasets.frame import Intrinsics
from neuv_slam.geometry import backproject_depth, backproject_pixels, se3_exp

__all__ = ["downsample_depth", "frame_to_frame", "icp_step", "vertex_normal_maps"]

# Pyramid levels: image widths within these bounds, at most this many, coarse to fine.
_MIN_WIDTH, _MAX_WIDTH, _MAX_LEVELS = 40, 320, 3
_ITERS = (8, 5, 3)  # Gauss-Newton iterations per level, coarsest first
# Correspondences further apart than this are outliers (metres, coarsest level first). The
# coarse gate must pass the far points of a fast hand-held motion: 3 degrees move a point 4 m
# away by 0.21 m. At 0.15 m the far wall was cut off and ICP slid along the floor (13.7 cm off
# on the built-in scene's first step at every 3rd frame); 0.3 / 0.1 m gave the same or better
# steps on every excerpt and stride tried (docs/results.md, "2026-12-17 (late night)").
_MAX_DIST = (0.3, 0.1, 0.04)
_HUBER_M = 0.01  # residuals beyond this get Huber weights
_MAX_POINTS = 20000  # source points per level (a regular subsample beyond)
_BLOCK_SPREAD = 0.05  # a 2x2 block straddling a depth edge (spread > 5 % of depth) is invalid


def downsample_depth(depth: torch.Tensor) -> torch.Tensor:
    """(H, W) z-depth metres, 0 = invalid -> (H // 2, W // 2): the mean of each 2 x 2 block whose
    four depths are valid and within _BLOCK_SPREAD of each other, else 0 (no averaging across a
    depth edge, which would invent a surface between two)."""
    h, w = depth.shape[0] // 2 * 2, depth.shape[1] // 2 * 2
    # The four corners of the blocks as strided views: elementwise passes, where reductions over
    # the (H/2, 2, W/2, 2) view's dims 1 and 3 cost 7x more.
    a, b = depth[0:h:2, 0:w:2], depth[0:h:2, 1:w:2]
    c, d = depth[1:h:2, 0:w:2], depth[1:h:2, 1:w:2]
    lo = torch.minimum(torch.minimum(a, b), torch.minimum(c, d))
    hi = torch.maximum(torch.maximum(a, b), torch.maximum(c, d))
    ok = (lo > 0) & (hi - lo <= _BLOCK_SPREAD * lo)
    return torch.where(ok, ((a + b) + (c + d)) / 4, torch.zeros_like(lo))


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Dot products of 3-vectors along the last dim: (..., 3), (..., 3) -> (...), as three
    products added in order (the values of (a * b).sum(-1) on every image pair tried, and 3x
    faster than that reduction on CPU)."""
    p = a * b
    return p[..., 0] + p[..., 1] + p[..., 2]


def vertex_normal_maps(depth: torch.Tensor, k: Intrinsics) -> torch.Tensor:
    """(H, W, 7) per pixel of a depth image: its camera-frame point (3), unit normal facing the
    camera (3) and validity (1.0 where it has depth here and at the four neighbours, so not on
    the border; else 0.0)."""
    pts = backproject_depth(depth, k.fx, k.fy, k.cx, k.cy)
    normals = torch.zeros_like(pts)
    dx = pts[1:-1, 2:] - pts[1:-1, :-2]
    dy = pts[2:, 1:-1] - pts[:-2, 1:-1]
    n = torch.linalg.cross(dx, dy)
    n = n * torch.where(_dot(n, pts[1:-1, 1:-1])[..., None] > 0, -1.0, 1.0)
    length = n.norm(dim=-1, keepdim=True)
    normals[1:-1, 1:-1] = n / length.clamp_min(1e-12)
    d = depth > 0
    valid = torch.zeros_like(d)
    valid[1:-1, 1:-1] = (
        d[1:-1, 1:-1]
        & d[1:-1, 2:]
        & d[1:-1, :-2]
        & d[2:, 1:-1]
        & d[:-2, 1:-1]
        & (length[..., 0] > 0)
    )
    return torch.cat([pts, normals, valid[..., None].to(pts.dtype)], dim=-1)


def icp_step(
    src: torch.Tensor,
    dst: torch.Tensor,
    k: Intrinsics,
    T: torch.Tensor,
    max_dist: float,
) -> tuple[torch.Tensor, int]:
    """One Gauss-Newton step of the point-to-plane distances of source points projected into the
    destination image.

    src: (M, 3) source camera-frame points; dst: (H, W, 7) vertex_normal_maps of the destination;
    k: its intrinsics; T: (4, 4) destination-from-source estimate; max_dist: metres, outlier bound.
    Returns the twist delta (6,) (rho, phi) of the update T <- se3_exp(delta) @ T, and the number of
    correspondences used (delta is 0 with fewer than 6).
    """
    x = src @ T[:3, :3].T + T[:3, 3]
    z = x[:, 2]
    zs = z.clamp_min(1e-6)
    u = torch.round(k.fx * x[:, 0] / zs + k.cx).long()
    v = torch.round(k.fy * x[:, 1] / zs + k.cy).long()
    h, w = dst.shape[:2]
    inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    # One gather of points, normals and validity; points without a match get weight 0 instead of
    # being compacted away (fewer passes over the points).
    hit = dst.reshape(h * w, 7).index_select(0, v.clamp(0, h - 1) * w + u.clamp(0, w - 1))
    q, n = hit[:, :3], hit[:, 3:6]
    diff = x - q
    ok = inside & (hit[:, 6] > 0) & (_dot(diff, diff) < max_dist**2)
    count = int(ok.sum())
    if count < 6:
        return torch.zeros(6, dtype=T.dtype, device=T.device), count
    r = _dot(n, diff).double()
    # d r / d rho = n, d r / d phi = x x n, for x <- x + phi x x + rho
    jac = torch.cat([n, torch.linalg.cross(x, n)], dim=1).double()
    weight = torch.where(ok, (_HUBER_M / r.abs().clamp_min(1e-12)).clamp(max=1.0), 0.0)
    jw = jac.T * weight
    jtj = jw @ jac + 1e-9 * torch.eye(6, dtype=jw.dtype, device=jw.device)
    return -torch.linalg.solve(jtj, jw @ r).to(T.dtype), count


def _levels(width: int) -> list[int]:
    """Pyramid levels (halvings of the image) to run, coarsest first."""
    levels = [lv for lv in range(8) if _MIN_WIDTH <= width >> lv <= _MAX_WIDTH]
    return levels[:_MAX_LEVELS][::-1]


def frame_to_frame(
    src_depth: torch.Tensor, dst_depth: torch.Tensor, k: Intrinsics
) -> tuple[torch.Tensor, float]:
    """The destination-from-source camera motion (4, 4) between two depth images of one camera.

    src_depth, dst_depth: (H, W) z-depth metres, 0 = invalid; k: their intrinsics. Starts from the
    identity. Returns T, with T @ p mapping a source camera-frame point p into the destination's
    camera frame (so c2w_src = c2w_dst @ T), and the fraction of source points with a
    correspondence at the finest level (0 when the images do not overlap).
    """
    T = torch.eye(4, dtype=torch.float32, device=src_depth.device)
    levels = _levels(src_depth.shape[1])
    src_pyr, dst_pyr = [src_depth], [dst_depth]
    for _ in range(max(levels, default=0)):
        src_pyr.append(downsample_depth(src_pyr[-1]))
        dst_pyr.append(downsample_depth(dst_pyr[-1]))
    used = 0.0
    for i, lv in enumerate(levels):
        kl = k.downscaled(2**lv) if lv > 0 else k
        dst = vertex_normal_maps(dst_pyr[lv], kl)
        src_d = src_pyr[lv]
        v, u = torch.nonzero(src_d > 0, as_tuple=True)
        step = max(1, -(-v.numel() // _MAX_POINTS))
        v, u = v[::step], u[::step]  # only the points used are back-projected
        src = backproject_pixels(u, v, src_d[v, u], kl.fx, kl.fy, kl.cx, kl.cy)
        for _ in range(_ITERS[i]):
            delta, n = icp_step(src, dst, kl, T, _MAX_DIST[i])
            T = se3_exp(delta) @ T
        used = n / max(src.shape[0], 1)
    return T, used
