"""Ray samples inside the voxels of hashMV (docs/conventions.md, sections 2 and 4).

Samples (``sample_rays``) are drawn in the hit intervals of ``render.intervals``. Each level has its own
grid of depths along the ray, ``t = (j + u) * step`` with ``step = step_size * voxel edge of that level`` (2
cm sparse, 1 cm dense by default) and one offset ``u`` per ray (0.5, or uniform in [0, 1) from ``jitter``);
a grid depth is a sample when it falls inside an interval of that level. So inside a dense voxel only the
dense grid is used, a sparse voxel is sampled at the sparse step where no dense voxel covers it, and
intervals of one level that touch keep an even spacing. Samples come out sorted by depth without a sort
(intervals are ordered and disjoint). Like the intervals they are one flat list until the result is padded,
which keeps the flat lists for rendering (``RaySamples.packed``).

Cap (``max_samples``): a ray with more samples keeps ``max_samples`` of them spread evenly by index (the
``(2 i + 1) n / (2 S)``-th). Keeping the nearest instead would cut the far end of rays that cross many voxels
in front of the surface - the surface itself - and the rendering weights have no transmittance that would make
the far samples unimportant; thinning keeps the whole [near, far] covered at a coarser step.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

from neuv_slam.render.intervals import (
    FlatIntervals,
    VoxelLookup,
    flat_intervals,
    row_columns,
    run_ends,
    to_rows,
)
from neuv_slam.render.raycast import pack_valid

__all__ = [
    "PackedSamples",
    "RaySamples",
    "gather_packed",
    "packed_index",
    "packed_samples",
    "relocate_samples",
    "sample_points",
    "sample_rays",
]


class PackedSamples(NamedTuple):
    """The valid samples of a RaySamples as flat lists (N,) each, ray by ray and in depth order
    along each ray (the order of ``packed_index``): ray int64 row in the (R', S)
    layout; t, delta metres; level, voxel_id int64."""

    ray: torch.Tensor
    t: torch.Tensor
    delta: torch.Tensor
    level: torch.Tensor
    voxel_id: torch.Tensor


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
    packed: the valid entries as flat lists, when the producer had them (``sample_rays`` does);
    None: ``packed_samples`` gathers them from the padded fields.
    """

    t: torch.Tensor
    valid: torch.Tensor
    level: torch.Tensor
    voxel_id: torch.Tensor
    ray_index: torch.Tensor
    delta: torch.Tensor
    packed: PackedSamples | None = None


def packed_index(valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The packed layout of padded samples: (ray, column) (N,) int64 each, the valid entries of
    valid (R, S) bool in row-major order, so ``x[packed_index(valid)]`` lists them ray by ray,
    each ray's samples in their order along it (docs/conventions.md, section 4)."""
    return torch.nonzero(valid, as_tuple=True)


def gather_packed(x: torch.Tensor, at: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """``x[at]`` (N, ...) of padded per-sample values x (R, S, ...), at = ``packed_index``; an
    index_select, as indexing with index tensors is 3x slower on CPU (docs/results.md)."""
    r, s = x.shape[:2]
    return x.reshape(r * s, *x.shape[2:]).index_select(0, at[0] * s + at[1])


def packed_samples(samples: RaySamples) -> PackedSamples:
    """The valid samples of ``samples`` as flat lists: those it carries, else gathered from its
    padded fields at ``packed_index(samples.valid)``."""
    if samples.packed is not None:
        return samples.packed
    at = packed_index(samples.valid)
    fields = (samples.t, samples.delta, samples.level, samples.voxel_id)
    return PackedSamples(at[0], *(gather_packed(x, at) for x in fields))


def _gather(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    if x.dim() == index.dim():
        return torch.gather(x, 1, index)
    return torch.gather(x, 1, index[..., None].expand(*index.shape, x.shape[-1]))


def _runs(iv: FlatIntervals) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Maximal chains of touching intervals: for each interval (M,) the number of its chain
    (counted over the whole list), and the chain's start and end depth."""
    go_on = (iv.ray[1:] == iv.ray[:-1]) & (iv.t_in[1:] == iv.t_out[:-1])
    first, last = run_ends(go_on, iv.ray.numel())
    run = torch.zeros_like(iv.ray)
    run[first[1:]] = 1
    run = torch.cumsum(run, dim=0)
    lo = iv.t_in.index_select(0, first).index_select(0, run)
    return run, lo, iv.t_out.index_select(0, last).index_select(0, run)


class _Samples(NamedTuple):
    """Samples of a batch of rays as one flat list, ray by ray in depth order, (N,) each: row
    int64 ray in the batch; t metres; level, vid int64; run int64 chain of touching intervals
    (``_runs``) and its start and end depth lo, hi metres."""

    row: torch.Tensor
    t: torch.Tensor
    level: torch.Tensor
    vid: torch.Tensor
    run: torch.Tensor
    lo: torch.Tensor
    hi: torch.Tensor


def _grid_samples(iv: FlatIntervals, steps: torch.Tensor, u: torch.Tensor) -> _Samples:
    """Per-level grid depths inside the intervals, in depth order.

    steps: (2,) metres per level; u: (R,) grid offset in [0, 1) of each ray. The samples are
    generated interval by interval, each interval's grid depths in order, so ray by ray in depth
    order: no (R, K, M) grid of candidates and no sort.
    """
    step = steps.index_select(0, iv.level)
    shift = u.index_select(0, iv.ray)
    j0 = torch.ceil(iv.t_in / step - shift)
    j1 = torch.ceil(iv.t_out / step - shift)
    count = (j1 - j0).clamp_min(0).to(torch.int64)
    interval = torch.repeat_interleave(torch.arange(count.numel(), device=u.device), count)
    first = torch.cumsum(count, 0) - count  # flat position of each interval's first candidate
    run, lo, hi = _runs(iv)
    # Per-interval values gathered to the samples in two passes (floats, integers), not one each.
    reals = torch.stack([j0, step, iv.t_in, iv.t_out, lo, hi], dim=1)
    ints = torch.stack([first, iv.level, iv.vid, run, iv.ray], dim=1)
    reals, ints = reals.index_select(0, interval), ints.index_select(0, interval)
    m = (torch.arange(interval.numel(), device=u.device) - ints[:, 0]).to(u.dtype)
    t = (reals[:, 0] + m + u.index_select(0, ints[:, 4])) * reals[:, 1]
    # The grid arithmetic can round a candidate to just outside its interval.
    ok = (t >= reals[:, 2]) & (t < reals[:, 3])
    if not bool(ok.all()):
        t, reals, ints = t[ok], reals[ok], ints[ok]
    return _Samples(ints[:, 4], t, ints[:, 1], ints[:, 2], ints[:, 3], reals[:, 4], reals[:, 5])


def _thin(row: torch.Tensor, n: torch.Tensor, max_samples: int) -> torch.Tensor | None:
    """Samples kept (N,) bool when every ray holds at most max_samples of them, spread evenly by
    index: the ((2 i + 1) n // (2 max_samples))-th of a ray's n (n: (R,) int64 samples per ray);
    None when no ray holds more."""
    if not n.numel() or int(n.max()) <= max_samples:
        return None
    crowded = torch.nonzero(n > max_samples).squeeze(1)
    start = torch.cumsum(n, 0) - n
    i = torch.arange(max_samples, device=row.device)
    n_c = n.index_select(0, crowded)[:, None]
    picks = start.index_select(0, crowded)[:, None] + ((2 * i + 1) * n_c) // (2 * max_samples)
    keep = n.index_select(0, row) <= max_samples
    keep[picks.flatten()] = True
    return keep


def _cell_lengths(s: _Samples) -> torch.Tensor:
    """Length (N,) of the part of its run that is closer to each sample than to any other sample."""
    same = s.run[1:] == s.run[:-1]  # runs never span two rays
    mid = 0.5 * (s.t[1:] + s.t[:-1])
    left = s.lo.clone()
    left[1:] = torch.where(same, mid, s.lo[1:])
    right = s.hi.clone()
    right[:-1] = torch.where(same, mid, s.hi[:-1])
    return right - left


def _padded(s: _Samples, delta: torch.Tensor, n: torch.Tensor) -> RaySamples:
    """The padded layout (docs/conventions.md, section 4) of flat samples, their cells delta (N,)
    and their count per ray n (R,) int64."""
    kept = torch.nonzero(n).squeeze(1)
    count = n.index_select(0, kept)
    row = (torch.cumsum((n > 0).to(torch.int64), 0) - 1).index_select(0, s.row)
    col, width = row_columns(row, count)
    flat, shape = row * width + col, (kept.numel(), width)
    last = s.t.index_select(0, torch.cumsum(count, 0) - 1)
    return RaySamples(
        last.repeat_interleave(width).index_copy_(0, flat, s.t).view(shape),
        to_rows(torch.ones_like(row, dtype=torch.bool), flat, shape, False),
        to_rows(s.level, flat, shape, -1),
        to_rows(s.vid, flat, shape, -1),
        kept,
        to_rows(delta, flat, shape, 0.0),
        # The flat lists themselves: rendering works on them, and would otherwise gather them back.
        PackedSamples(row, s.t, delta, s.level, s.vid),
    )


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
        iv = flat_intervals(hmv, rays_o, rays_d, near, far)  # checks the rays
        r = rays_o.shape[0]
        if jitter is None:
            u = torch.full((r,), 0.5, dtype=dtype, device=device)
        else:
            u = torch.rand(r, generator=jitter, device=jitter.device, dtype=dtype).to(device)
        edges = torch.tensor([hmv.voxel_size, hmv.voxel_size / 2], dtype=dtype, device=device)
        s = _grid_samples(iv, step_size * edges, u)
        n = torch.bincount(s.row, minlength=r)
        keep = _thin(s.row, n, max_samples)
        if keep is not None:
            kept = torch.nonzero(keep).squeeze(1)
            s = _Samples(*(x.index_select(0, kept) for x in s))
            n = n.clamp_max(max_samples)  # a thinned ray keeps exactly max_samples
        return _padded(s, _cell_lengths(s), n)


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
