"""Ordered segments of rays through the cells of a cubic lattice (plane-crossing traversal).

A ray ``o + t d`` between ``near`` and ``far`` is cut at every lattice plane it crosses: on axis ``a`` the planes
``x_a = k * cell`` give ``t = (k * cell - o_a) / d_a``. All crossings of all three axes are generated at once
(a padded ``arange`` per axis), merged with ``near`` and ``far`` and sorted per ray; consecutive boundaries are
the segments, and each segment's cell is the floor of its midpoint. There is no Python loop at all; the padded
width is the largest crossing count in the batch, so the cost per ray grows with ``(far - near) / cell`` and
never with anything else.

Keys are taken at segment midpoints, never at crossings, so that a crossing rounded a little too early or late
cannot put a segment into the neighbouring cell.

Layout: every function returns ``LatticeSegments`` with tensors of shape (R, K); ``valid`` marks real segments
(rays have different counts; segments of zero length, where two planes are crossed at one point, are invalid
too). Valid segments of a ray are sorted by ``t_in``; invalid entries may sit between them unless the result
went through ``pack_valid``.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = [
    "LatticeSegments",
    "check_rays",
    "clip_to_box",
    "lattice_bounds",
    "lattice_segments",
    "midpoint_keys",
    "pack_valid",
    "split_segments",
]


class LatticeSegments(NamedTuple):
    """Pieces of rays inside lattice cells, padded to (R, K).

    t_in, t_out: (R, K) metres along the ray (unit directions), t_in < t_out where valid.
    keys: (R, K, 3) int64 cell keys (floor(p / cell)) of the segment midpoints; 0 where invalid.
    valid: (R, K) bool.
    """

    t_in: torch.Tensor
    t_out: torch.Tensor
    keys: torch.Tensor
    valid: torch.Tensor


def check_rays(
    rays_o: torch.Tensor, rays_d: torch.Tensor, near: torch.Tensor, far: torch.Tensor
) -> None:
    """Raise ValueError unless rays_o, rays_d are (R, 3) of one float dtype and near, far (R,), all finite."""
    r = rays_o.shape[0] if rays_o.dim() == 2 else -1
    if rays_o.dim() != 2 or rays_o.shape[1] != 3 or rays_d.shape != rays_o.shape:
        raise ValueError(
            f"rays: expected rays_o and rays_d of shape (R, 3), got {tuple(rays_o.shape)} and "
            f"{tuple(rays_d.shape)}"
        )
    if not rays_o.is_floating_point() or rays_d.dtype != rays_o.dtype:
        raise ValueError(f"rays: expected one float dtype, got {rays_o.dtype} and {rays_d.dtype}")
    if near.shape != (r,) or far.shape != (r,):
        raise ValueError(
            f"rays: expected near and far of shape ({r},), got {tuple(near.shape)} and "
            f"{tuple(far.shape)}"
        )
    for name, x in (("rays_o", rays_o), ("rays_d", rays_d), ("near", near), ("far", far)):
        if x.numel() and not bool(torch.isfinite(x).all()):
            raise ValueError(f"rays: {name} contains NaN or Inf")


def clip_to_box(
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
    lo: torch.Tensor,
    hi: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """[near, far] of each ray cut to the part inside the axis-aligned box [lo, hi] (slab test).

    rays_o: (R, 3) world metres; rays_d: (R, 3) directions, world; near, far: (R,) metres along the
    ray; lo, hi: (3,) world metres, the box's corners. Returns (near, far) (R,); a ray that misses
    the box (or whose [near, far] lies outside it) gets far = near = its near (no segment). An
    axis the ray runs parallel to constrains nothing when the origin lies within the box's extent
    on it, and excludes the ray otherwise.
    """
    with torch.no_grad():
        o, d = rays_o.detach(), rays_d.detach()
        parallel = d == 0
        safe_d = torch.where(parallel, torch.ones_like(d), d)
        t0, t1 = (lo - o) / safe_d, (hi - o) / safe_d
        enter, leave = torch.minimum(t0, t1), torch.maximum(t0, t1)
        inside = (o >= lo) & (o <= hi)
        inf = torch.full_like(enter, torch.inf)
        enter = torch.where(parallel, torch.where(inside, -inf, inf), enter)
        leave = torch.where(parallel, torch.where(inside, inf, -inf), leave)
        new_near = torch.maximum(near, enter.max(dim=1).values)
        new_far = torch.minimum(far, leave.min(dim=1).values)
        miss = new_near > new_far
        return torch.where(miss, near, new_near), torch.where(miss, near, new_far)


def midpoint_keys(
    rays_o: torch.Tensor, rays_d: torch.Tensor, t_in: torch.Tensor, t_out: torch.Tensor, cell: float
) -> torch.Tensor:
    """Cell keys (R, K, 3) int64, floor(p / cell), of the midpoints of segments t_in, t_out (R, K)
    metres of rays rays_o, rays_d (R, 3) world metres and unit directions."""
    mid = rays_o[:, None, :] + (0.5 * (t_in + t_out))[..., None] * rays_d[:, None, :]
    return torch.floor(mid / cell).to(torch.int64)


def lattice_segments(
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
    cell: float,
) -> LatticeSegments:
    """Segments of each ray inside the cells of the lattice of spacing ``cell``, ordered along the ray.

    rays_o: (R, 3) world metres; rays_d: (R, 3) unit directions, world; near, far: (R,) metres along the
    ray (a ray with far <= near has no segment); cell: lattice spacing in metres.
    Returns LatticeSegments of width K = 1 + the largest number of plane crossings of any ray.
    Not differentiable (the traversal is discrete); runs under no_grad on detached inputs.
    """
    t_in, t_out, valid = lattice_bounds(rays_o, rays_d, near, far, cell)
    with torch.no_grad():
        o, d = rays_o.detach(), rays_d.detach()
        keys = midpoint_keys(o, d, t_in, t_out, cell) * valid[..., None]
    return LatticeSegments(t_in, t_out, keys, valid)


def lattice_bounds(
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
    cell: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``lattice_segments`` without the keys: (t_in, t_out, valid) (R, K), for callers that key
    only the segments they keep (``midpoint_keys``)."""
    check_rays(rays_o, rays_d, near, far)
    if not cell > 0:
        raise ValueError(f"lattice_segments: cell must be > 0 metres, got {cell}")
    with torch.no_grad():
        o, d = rays_o.detach(), rays_d.detach()
        near = near.detach().to(o.dtype)
        far = torch.maximum(far.detach().to(o.dtype), near)
        p0 = o + near[:, None] * d
        p1 = o + far[:, None] * d
        first = torch.floor(torch.minimum(p0, p1) / cell) + 1
        last = torch.ceil(torch.maximum(p0, p1) / cell) - 1
        count = (last - first + 1).clamp_min(0).to(torch.int64)  # (R, 3)
        width = int(count.max()) if count.numel() else 0
        steps = torch.arange(width, device=o.device, dtype=o.dtype)
        planes = (first[..., None] + steps) * cell  # (R, 3, width)
        # Axes the ray runs parallel to have count 0, so the placeholder divisor is never used.
        safe_d = torch.where(d == 0, torch.ones_like(d), d)
        t = (planes - o[..., None]) / safe_d[..., None]
        t = torch.maximum(torch.minimum(t, far[:, None, None]), near[:, None, None])
        t = torch.where(steps < count[..., None], t, torch.full_like(t, torch.inf))
        bounds = torch.cat([near[:, None], t.flatten(1), far[:, None]], dim=1)
        bounds = bounds.sort(dim=1).values
        n_seg = 1 + int(count.sum(dim=1).max()) if count.numel() else 1
        t_in, t_out = bounds[:, :n_seg], bounds[:, 1 : n_seg + 1]
        valid = torch.isfinite(t_out) & (t_out > t_in)
        t_in = torch.where(valid, t_in, torch.zeros_like(t_in))
        t_out = torch.where(valid, t_out, torch.zeros_like(t_out))
    return t_in, t_out, valid


def pack_valid(valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Move the True entries of each row to the front, keeping their order.

    valid: (R, K) bool. Returns (index (R, K') int64 column of each packed entry in the original row,
    packed_valid (R, K') bool), K' = the largest count of True in a row; padding points at column 0.
    """
    r, k = valid.shape
    count = valid.sum(dim=1, keepdim=True)
    width = int(count.max()) if valid.numel() else 0
    # Each True entry's rank in its row is its packed column; False entries go to a spare column.
    rank = torch.where(valid, torch.cumsum(valid, dim=1) - 1, width)
    columns = torch.arange(k, device=valid.device).expand(r, k)
    index = torch.zeros((r, width + 1), dtype=torch.int64, device=valid.device)
    index = index.scatter_(1, rank, columns)[:, :width]
    packed = torch.arange(width, device=valid.device) < count
    return torch.where(packed, index, torch.zeros_like(index)), packed


def split_segments(
    seg: LatticeSegments, rays_o: torch.Tensor, rays_d: torch.Tensor, cell: float
) -> LatticeSegments:
    """Cut segments of the lattice of spacing ``cell`` into the cells of the lattice of spacing cell / 2.

    A segment inside parent cell ``K`` can only cross that cell's three mid planes ``(2 K_a + 1) * cell / 2``,
    so each (R, K) segment becomes at most 4 children: (R, 4 K), in order along the ray. Child keys are
    ``2 K + (midpoint on the far side of the mid plane)``, so a child always lies in its parent.
    rays_o: (R, 3) world metres; rays_d: (R, 3) unit directions; both as given to ``lattice_segments``.
    """
    with torch.no_grad():
        o, d = rays_o.detach(), rays_d.detach()
        half = cell / 2
        mids = (2 * seg.keys + 1).to(o.dtype) * half  # (R, K, 3)
        safe_d = torch.where(d == 0, torch.ones_like(d), d)[:, None, :]
        t = (mids - o[:, None, :]) / safe_d
        inside = (d[:, None, :] != 0) & (t > seg.t_in[..., None]) & (t < seg.t_out[..., None])
        # The crossings in order (three compare-and-swaps), those not inside the segment last at
        # t_out, so that the children past the last real one have zero length.
        a, b, c = torch.where(inside, t, seg.t_out[..., None]).unbind(-1)
        a, b = torch.minimum(a, b), torch.maximum(a, b)
        b, c = torch.minimum(b, c), torch.maximum(b, c)
        a, b = torch.minimum(a, b), torch.maximum(a, b)
        bounds = torch.stack([seg.t_in, a, b, c, seg.t_out], dim=-1)  # (R, K, 5)
        t_in, t_out = bounds[..., :-1], bounds[..., 1:]  # (R, K, 4)
        valid = seg.valid[..., None] & (t_out > t_in)
        t_in, t_out, valid = t_in.flatten(1), t_out.flatten(1), valid.flatten(1)
        mid = o[:, None, :] + (0.5 * (t_in + t_out))[..., None] * d[:, None, :]
        parent = seg.keys.repeat_interleave(4, dim=1)
        upper = mid >= (2 * parent + 1).to(o.dtype) * half
        keys = (2 * parent + upper) * valid[..., None]
    return LatticeSegments(t_in, t_out, keys, valid)
