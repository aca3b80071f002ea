"""Ray samples inside the voxels of hashMV (docs/conventions.md, sections 2 and 4).

Two stages, both vectorised over all rays:

1. **Hit intervals** (``ray_intervals``). Rays are traversed on the sparse lattice first (``lattice_segments``),
   cells that hold no voxel of either level are dropped with one ``coarse_occupied`` lookup, and only the
   remaining cells are cut at their mid planes into dense-lattice cells (``split_segments``). Each such piece
   belongs to its dense voxel if one exists, else to the sparse voxel around it, else to nobody (the ownership
   rule of the conventions). Consecutive pieces of one voxel are merged, so a ray gets one interval per voxel
   crossing. Cost per ray: hash lookups for the sparse cells it crosses plus 4 pieces per occupied cell; the
   map size enters only through the hash tables.
2. **Samples** (``sample_rays``). Each level has its own grid of depths along the ray, ``t = (j + u) * step``
   with ``step = step_size * voxel edge of that level`` (2 cm sparse, 1 cm dense by default) and one offset
   ``u`` per ray (0.5, or uniform in [0, 1) from ``jitter``); a grid depth is a sample when it falls inside an
   interval of that level. So inside a dense voxel only the dense grid is used, a sparse voxel is sampled at
   the sparse step where no dense voxel covers it, and intervals of one level that touch keep an even spacing.
   Samples come out sorted by depth without a sort (intervals are ordered and disjoint).

Cap (``max_samples``): a ray with more samples keeps ``max_samples`` of them spread evenly by index (the
``(2 i + 1) n / (2 S)``-th). Keeping the nearest instead would cut the far end of rays that cross many voxels
in front of the surface - the surface itself - and the rendering weights have no transmittance that would make
the far samples unimportant; thinning keeps the whole [near, far] covered at a coarser step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import torch

from neuv_slam.render.raycast import (
    LatticeSegments,
    lattice_segments,
    pack_valid,
    split_segments,
)

__all__ = [
    "RayIntervals",
    "RaySamples",
    "VoxelLookup",
    "ray_intervals",
    "relocate_samples",
    "sample_points",
    "sample_rays",
]


class VoxelLookup(Protocol):
    """What sampling needs from a voxel map (``neuv_slam.map.HashMV`` provides it)."""

    voxel_size: float

    def lookup_voxels(self, level: int, keys: torch.Tensor) -> torch.Tensor: ...

    def coarse_occupied(self, sparse_cell_keys: torch.Tensor) -> torch.Tensor: ...

    def locate(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]: ...


@dataclass
class RayIntervals:
    """Pieces of rays owned by one voxel each, padded to (R, K), valid ones first and ordered along the ray.

    t_in, t_out: (R, K) metres along the ray; level: (R, K) int64, 0 sparse / 1 dense / -1 padding;
    voxel_id: (R, K) int64 id at that level, -1 padding; valid: (R, K) bool.
    """

    t_in: torch.Tensor
    t_out: torch.Tensor
    level: torch.Tensor
    voxel_id: torch.Tensor
    valid: torch.Tensor


@dataclass
class RaySamples:
    """Samples of the rays that hit the map, padded layout (docs/conventions.md, section 4).

    t: (R', S) metres along the ray, ascending per row (padding repeats the last valid depth);
    valid: (R', S) bool, padding after the valid samples; level: (R', S) int64 (0 sparse, 1 dense, -1 padding);
    voxel_id: (R', S) int64 (-1 padding); ray_index: (R',) int64 row of each kept ray in the input batch;
    delta: (R', S) metres of ray each sample stands for: the part of its run of touching intervals that is
    nearer to it than to any other kept sample (0 on padding); the quadrature weight that turns sums over
    samples of mixed steps (levels, thinning) into integrals along the ray.
    Only ``valid`` entries may be passed to the map and the field.
    """

    t: torch.Tensor
    valid: torch.Tensor
    level: torch.Tensor
    voxel_id: torch.Tensor
    ray_index: torch.Tensor
    delta: torch.Tensor


def _gather(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    if x.dim() == index.dim():
        return torch.gather(x, 1, index)
    return torch.gather(x, 1, index[..., None].expand(*index.shape, x.shape[-1]))


def _merge_runs(
    t_in: torch.Tensor,
    t_out: torch.Tensor,
    level: torch.Tensor,
    vid: torch.Tensor,
    valid: torch.Tensor,
) -> RayIntervals:
    """Merge packed, ordered pieces of one row that continue each other inside the same voxel."""
    r, k = t_in.shape
    if k == 0:
        return RayIntervals(t_in, t_out, level, vid, valid)
    prev_same = torch.zeros_like(valid)
    prev_same[:, 1:] = (
        valid[:, 1:]
        & (level[:, 1:] == level[:, :-1])
        & (vid[:, 1:] == vid[:, :-1])
        & (t_in[:, 1:] == t_out[:, :-1])
    )
    start = valid & ~prev_same
    group = torch.cumsum(start.to(torch.int64), dim=1) - 1  # run number of each piece
    width = int(start.sum(dim=1).max())
    group = torch.where(valid, group, torch.full_like(group, width))  # padding to a spare column
    out_in = torch.zeros((r, width + 1), dtype=t_in.dtype, device=t_in.device)
    out_out = torch.zeros_like(out_in)
    out_level = torch.full((r, width + 1), -1, dtype=torch.int64, device=t_in.device)
    out_vid = torch.full_like(out_level, -1)
    out_in.scatter_(1, torch.where(start, group, width), t_in)
    out_out.scatter_reduce_(1, group, t_out, reduce="amax", include_self=False)
    out_level.scatter_(1, torch.where(start, group, width), level)
    out_vid.scatter_(1, torch.where(start, group, width), vid)
    n = start.sum(dim=1, keepdim=True)
    keep = torch.arange(width, device=t_in.device) < n
    return RayIntervals(
        torch.where(keep, out_in[:, :width], 0.0),
        torch.where(keep, out_out[:, :width], 0.0),
        torch.where(keep, out_level[:, :width], -1),
        torch.where(keep, out_vid[:, :width], -1),
        keep,
    )


def _owners(hmv: VoxelLookup, pieces: LatticeSegments) -> tuple[torch.Tensor, torch.Tensor]:
    """Level and voxel id of every dense-lattice piece (ownership rule), -1 where none or invalid."""
    shape = pieces.valid.shape
    level = torch.full(shape, -1, dtype=torch.int64, device=pieces.valid.device)
    vid = torch.full_like(level, -1)
    idx = torch.nonzero(pieces.valid.reshape(-1)).squeeze(1)
    dense_keys = pieces.keys.reshape(-1, 3).index_select(0, idx)
    dense = hmv.lookup_voxels(1, dense_keys).to(level.device)
    rest = dense < 0
    sparse = hmv.lookup_voxels(0, dense_keys[rest] >> 1).to(level.device)
    lv = torch.where(dense >= 0, 1, -1)
    iv = dense.clone()
    lv[rest] = torch.where(sparse >= 0, 0, -1)
    iv[rest] = sparse
    level.view(-1)[idx] = lv
    vid.view(-1)[idx] = iv
    return level, vid


def ray_intervals(
    hmv: VoxelLookup,
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
) -> RayIntervals:
    """Intervals of each ray inside allocated voxels, with their owner (dense over sparse).

    rays_o: (R, 3) world metres; rays_d: (R, 3) unit directions, world; near, far: (R,) metres along the
    ray. Returns RayIntervals (R, K): one interval per crossing of an owned region of a voxel, ordered
    along the ray; a sparse voxel partly covered by dense voxels yields one interval per uncovered part.
    Discrete (no gradient).
    """
    with torch.no_grad():
        o, d = rays_o.detach(), rays_d.detach()
        coarse = lattice_segments(o, d, near, far, hmv.voxel_size)  # checks the rays
        flat = torch.nonzero(coarse.valid.reshape(-1)).squeeze(1)
        occupied = torch.zeros_like(coarse.valid)
        hit = hmv.coarse_occupied(coarse.keys.reshape(-1, 3).index_select(0, flat))
        hit = hit.to(occupied.device)
        occupied.view(-1)[flat] = hit
        index, packed = pack_valid(occupied)
        coarse = LatticeSegments(
            _gather(coarse.t_in, index),
            _gather(coarse.t_out, index),
            _gather(coarse.keys, index),
            packed,
        )
        pieces = split_segments(coarse, o, d, hmv.voxel_size)
        level, vid = _owners(hmv, pieces)
        index, packed = pack_valid(level >= 0)
        return _merge_runs(
            _gather(pieces.t_in, index),
            _gather(pieces.t_out, index),
            _gather(level, index),
            _gather(vid, index),
            packed,
        )


def _runs(iv: RayIntervals) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Maximal chains of touching intervals: run number, start and end depth of each interval (R, K)."""
    cont = torch.zeros_like(iv.valid)
    cont[:, 1:] = iv.valid[:, 1:] & (iv.t_in[:, 1:] == iv.t_out[:, :-1])
    start = iv.valid & ~cont
    end = iv.valid.clone()
    end[:, :-1] &= ~cont[:, 1:]
    run = torch.cumsum(start.to(torch.int64), dim=1)
    inf = torch.full_like(iv.t_in, torch.inf)
    lo = torch.cummax(torch.where(start, iv.t_in, -inf), dim=1).values
    hi = torch.cummin(torch.where(end, iv.t_out, inf).flip(1), dim=1).values.flip(1)
    return run, lo, hi


def _grid_samples(
    iv: RayIntervals, steps: torch.Tensor, u: torch.Tensor
) -> dict[str, torch.Tensor]:
    """Per-level grid depths inside the intervals, packed per row in depth order.

    steps: (2,) metres per level; u: (R,) grid offset in [0, 1). Returns (R, N) tensors: t, valid, level,
    voxel_id, and run, run_lo, run_hi of the chain of touching intervals each sample lies in.
    The samples are generated as one flat list (interval by interval, each interval's grid depths in
    order, so row by row in depth order) and scattered to their columns: no (R, K, M) grid of
    candidates and no sort.
    """
    r, k = iv.t_in.shape
    step = steps[iv.level.clamp_min(0)]  # (R, K)
    j0 = torch.ceil(iv.t_in / step - u[:, None])
    j1 = torch.ceil(iv.t_out / step - u[:, None])
    count = torch.where(iv.valid, (j1 - j0).clamp_min(0), 0).to(torch.int64).flatten()
    interval = torch.repeat_interleave(torch.arange(r * k, device=u.device), count)
    first = torch.cumsum(count, 0) - count  # flat position of each interval's first candidate
    run, lo, hi = _runs(iv)
    # Per-interval values gathered to the samples in two passes (floats, integers), not one each.
    reals = torch.stack([j0, step, iv.t_in, iv.t_out, lo, hi], dim=2).reshape(r * k, 6)
    ints = torch.stack([first.view(r, k), iv.level, iv.voxel_id, run], dim=2).reshape(r * k, 4)
    reals, ints = reals.index_select(0, interval), ints.index_select(0, interval)
    row = interval // max(k, 1)
    m = (torch.arange(interval.numel(), device=u.device) - ints[:, 0]).to(u.dtype)
    t = (reals[:, 0] + m + u.index_select(0, row)) * reals[:, 1]
    # The grid arithmetic can round a candidate to just outside its interval.
    ok = (t >= reals[:, 2]) & (t < reals[:, 3])
    if not bool(ok.all()):
        row, t, reals, ints = row[ok], t[ok], reals[ok], ints[ok]
    per_row = torch.bincount(row, minlength=r)
    width = int(per_row.max()) if r else 0
    start = torch.cumsum(per_row, 0) - per_row
    col = torch.arange(row.numel(), device=u.device) - start.index_select(0, row)
    flat = row * width + col
    valid = torch.zeros(r * width, dtype=torch.bool, device=u.device)
    valid[flat] = True
    out_reals = reals.new_zeros((r * width, 3)).index_copy_(
        0, flat, torch.stack([t, reals[:, 4], reals[:, 5]], dim=1)
    )
    out_ints = ints.new_zeros((r * width, 3)).index_copy_(0, flat, ints[:, 1:])
    out_reals, out_ints = out_reals.view(r, width, 3), out_ints.view(r, width, 3)
    return {
        "valid": valid.view(r, width),
        "t": out_reals[..., 0],
        "level": out_ints[..., 0],
        "voxel_id": out_ints[..., 1],
        "run": out_ints[..., 2],
        "run_lo": out_reals[..., 1],
        "run_hi": out_reals[..., 2],
    }


def _cell_lengths(
    t: torch.Tensor, valid: torch.Tensor, run: torch.Tensor, lo: torch.Tensor, hi: torch.Tensor
) -> torch.Tensor:
    """Length of the part of its run that is closer to each sample than to any other sample (R, S)."""
    same = valid[:, 1:] & valid[:, :-1] & (run[:, 1:] == run[:, :-1])
    mid = 0.5 * (t[:, 1:] + t[:, :-1])
    left = lo.clone()
    left[:, 1:] = torch.where(same, mid, lo[:, 1:])
    right = hi.clone()
    right[:, :-1] = torch.where(same, mid, hi[:, :-1])
    return torch.where(valid, right - left, torch.zeros_like(t))


def _thin(valid: torch.Tensor, max_samples: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Columns kept when every row holds at most max_samples samples, spread evenly by index."""
    n = valid.sum(dim=1, keepdim=True)  # (R, 1), valid entries are packed at the front
    width = min(max_samples, int(n.max()) if n.numel() else 0)
    i = torch.arange(width, device=valid.device)
    index = torch.where(n > width, ((2 * i + 1) * n) // (2 * width), i)
    return index, i < n


def sample_rays(
    hmv: VoxelLookup,
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
    step_size: float = 0.1,
    max_samples: int = 96,
    jitter: torch.Generator | None = None,
) -> RaySamples:
    """Samples of each ray inside the allocated voxels, both levels merged and sorted by depth.

    rays_o: (R, 3) world metres; rays_d: (R, 3) unit directions, world; near, far: (R,) metres along the
    ray (far per ray: observed depth + margin in tracking and mapping, the maximum depth for novel views);
    step_size: sample step as a fraction of each level's voxel edge; max_samples: cap per ray (see the
    module docstring); jitter: a generator for a random grid offset per ray, ``u = torch.rand(R,
    generator=jitter)`` drawn on the generator's device (deterministic given its state), or None for the
    fixed offset 0.5.
    Returns RaySamples of the rays with at least one sample (R' <= R rows, S <= max_samples columns).
    """
    if not step_size > 0:
        raise ValueError(f"sample_rays: step_size must be > 0, got {step_size}")
    if max_samples < 1:
        raise ValueError(f"sample_rays: max_samples must be >= 1, got {max_samples}")
    device, dtype = rays_o.device, rays_o.dtype
    with torch.no_grad():
        iv = ray_intervals(hmv, rays_o, rays_d, near, far)  # checks the rays
        r = rays_o.shape[0]
        if jitter is None:
            u = torch.full((r,), 0.5, dtype=dtype, device=device)
        else:
            u = torch.rand(r, generator=jitter, device=jitter.device, dtype=dtype).to(device)
        edges = torch.tensor([hmv.voxel_size, hmv.voxel_size / 2], dtype=dtype, device=device)
        g = _grid_samples(iv, step_size * edges, u)
        index, valid = _thin(g.pop("valid"), max_samples)
        g = {name: _gather(x, index) for name, x in g.items()}
        keep = torch.nonzero(valid.any(dim=1)).squeeze(1)
        g = {name: x.index_select(0, keep) for name, x in g.items()}
        valid = valid.index_select(0, keep)
        delta = _cell_lengths(g["t"], valid, g["run"], g["run_lo"], g["run_hi"])
        last = valid.sum(dim=1, keepdim=True).clamp_min(1) - 1
        t = torch.where(valid, g["t"], torch.gather(g["t"], 1, last))
        level = torch.where(valid, g["level"], -1)
        vid = torch.where(valid, g["voxel_id"], -1)
    return RaySamples(t, valid, level, vid, keep, delta)


def sample_points(samples: RaySamples, rays_o: torch.Tensor, rays_d: torch.Tensor) -> torch.Tensor:
    """The samples' points ``o + t d``: (R', S, 3) world metres (padding repeats the last valid
    point), differentiable with respect to rays_o, rays_d: (R, 3) world metres and unit directions
    of the batch the samples were drawn (or relocated) for."""
    kept = samples.ray_index
    return rays_o[kept, None, :] + samples.t[..., None] * rays_d[kept, None, :]


def relocate_samples(
    hmv: VoxelLookup, samples: RaySamples, rays_o: torch.Tensor, rays_d: torch.Tensor
) -> RaySamples:
    """The same samples, at the same depths along the same pixels' rays, for moved rays.

    samples: ``sample_rays``' result for a batch of rays; rays_o, rays_d: (R, 3) world metres and
    unit directions of that batch after a rigid move (the camera's new pose). Each sample's owner is
    the voxel holding its new point (``locate``); samples that leave the map are dropped (the others
    packed to the front, their delta kept), and so are rays left without any.

    Tracking samples a frame's rays once, at the start pose, and moves the samples with the camera:
    the loss is then a continuous function of the pose, where samples drawn anew from the world grid
    jump from one grid depth to the next as the rays move.
    """
    with torch.no_grad():
        kept, valid, t = samples.ray_index, samples.valid, samples.t
        o, d = rays_o.detach().index_select(0, kept), rays_d.detach().index_select(0, kept)
        level = torch.full_like(samples.level, -1)
        vid = torch.full_like(samples.voxel_id, -1)
        points = o[:, None, :] + t[..., None] * d[:, None, :]
        lv, iv = hmv.locate(points[valid])
        level[valid], vid[valid] = lv.to(level.device), iv.to(vid.device)
        index, packed = pack_valid(level >= 0)
        rows = torch.nonzero(packed.any(dim=1)).squeeze(1)
        index, packed = index[rows], packed[rows]
        g = {
            name: _gather(x[rows], index)
            for name, x in (("t", t), ("level", level), ("voxel_id", vid), ("delta", samples.delta))
        }
        last = packed.sum(dim=1, keepdim=True) - 1
        t = torch.where(packed, g["t"], torch.gather(g["t"], 1, last))
        kept = kept[rows]
    return RaySamples(
        t,
        packed,
        torch.where(packed, g["level"], -1),
        torch.where(packed, g["voxel_id"], -1),
        kept,
        torch.where(packed, g["delta"], torch.zeros_like(t)),
    )
