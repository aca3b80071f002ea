"""Intervals of rays inside the voxels of hashMV, with their owner (docs/conventions.md, sections 2 and 4).

Rays are traversed on the sparse lattice first (``raycast.lattice_bounds``), cells that hold no voxel of
either level are dropped with one ``coarse_occupied`` lookup, and only the remaining cells are cut at their mid
planes into dense-lattice cells (``raycast.split_segments``). Each such piece belongs to its dense voxel if one
exists, else to the sparse voxel around it, else to nobody (the ownership rule of the conventions).
Consecutive pieces of one voxel are merged, so a ray gets one interval per voxel crossing. Cost per ray: hash
lookups for the sparse cells it crosses plus 4 pieces per occupied cell; the map size enters only through the
hash tables.

Everything after the traversal works on flat lists, ray by ray and in depth order along each ray: the
occupied cells, their pieces, the intervals. A padded (rays x cells) layout would be mostly padding (a TUM
training ray crosses some 25 sparse cells, 5 of them occupied), and sampling took 1.7x as long on it
(docs/results.md, "2026-12-18 (third session)"). ``render.sampling`` draws the samples from the flat list.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol

import torch

from neuv_slam.render.raycast import LatticeSegments, lattice_bounds, midpoint_keys, split_segments

__all__ = [
    "FlatIntervals",
    "RayIntervals",
    "VoxelLookup",
    "flat_intervals",
    "ray_intervals",
    "row_columns",
    "run_ends",
    "to_rows",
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


class FlatIntervals(NamedTuple):
    """Intervals of a batch of rays as one flat list, ray by ray and along each ray (M,) each:
    ray int64 row in the batch; t_in, t_out metres; level int64 0 / 1; vid int64 voxel id."""

    ray: torch.Tensor
    t_in: torch.Tensor
    t_out: torch.Tensor
    level: torch.Tensor
    vid: torch.Tensor


def _select(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Rows ``index`` of x flattened over its first two dimensions (R, K, ...) -> (N, ...)."""
    return x.reshape(-1, *x.shape[2:]).index_select(0, index)


def _occupied_pieces(
    hmv: VoxelLookup,
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The dense-lattice pieces of the rays' occupied sparse cells, ray by ray and along each ray:
    (ray (M,) int64, t_in (M,), t_out (M,) metres, keys (M, 3) int64 dense-lattice cells)."""
    t_in, t_out, valid = lattice_bounds(rays_o, rays_d, near, far, hmv.voxel_size)  # checks
    # Every segment a row of its own: keys and splits are computed only for those that matter.
    flat = torch.nonzero(valid.reshape(-1)).squeeze(1)
    ray = flat // valid.shape[1]
    o, d = rays_o.index_select(0, ray), rays_d.index_select(0, ray)
    t_in, t_out = _select(t_in, flat)[:, None], _select(t_out, flat)[:, None]
    keys = midpoint_keys(o, d, t_in, t_out, hmv.voxel_size)
    hit = torch.nonzero(hmv.coarse_occupied(keys[:, 0]).to(flat.device)).squeeze(1)
    ray, o, d, t_in, t_out, keys = (x.index_select(0, hit) for x in (ray, o, d, t_in, t_out, keys))
    cells = LatticeSegments(t_in, t_out, keys, torch.ones_like(t_in, dtype=torch.bool))
    pieces = split_segments(cells, o, d, hmv.voxel_size)
    real = torch.nonzero(pieces.valid.reshape(-1)).squeeze(1)
    return (
        ray.index_select(0, real // 4),
        _select(pieces.t_in, real),
        _select(pieces.t_out, real),
        _select(pieces.keys, real),
    )


def _owners(hmv: VoxelLookup, keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Level and voxel id (M,) of dense-lattice cells keys (M, 3) (ownership rule), -1 where none."""
    dense = hmv.lookup_voxels(1, keys).to(keys.device)
    rest = dense < 0
    sparse = hmv.lookup_voxels(0, keys[rest] >> 1).to(keys.device)
    level = torch.where(dense >= 0, 1, -1)
    vid = dense.clone()
    level[rest] = torch.where(sparse >= 0, 0, -1)
    vid[rest] = sparse
    return level, vid


def run_ends(go_on: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """First and last entries (K,) int64 of the runs of a flat list of n entries whose entry i + 1
    continues entry i where go_on (max(n - 1, 0),) bool says so."""
    first = torch.ones(n, dtype=torch.bool, device=go_on.device)
    last = first.clone()
    first[1:] = ~go_on
    last[:-1] = ~go_on
    return torch.nonzero(first).squeeze(1), torch.nonzero(last).squeeze(1)


def flat_intervals(
    hmv: VoxelLookup,
    rays_o: torch.Tensor,
    rays_d: torch.Tensor,
    near: torch.Tensor,
    far: torch.Tensor,
) -> FlatIntervals:
    """``ray_intervals`` as one flat list: the pieces a voxel owns, consecutive pieces of one voxel
    merged. Works on the occupied cells only, never on a padded (rays x cells) layout."""
    with torch.no_grad():
        o, d = rays_o.detach(), rays_d.detach()
        ray, t_in, t_out, keys = _occupied_pieces(hmv, o, d, near, far)
        level, vid = _owners(hmv, keys)
        owned = torch.nonzero(level >= 0).squeeze(1)
        ray, t_in, t_out, level, vid = (
            x.index_select(0, owned) for x in (ray, t_in, t_out, level, vid)
        )
        first, last = run_ends(
            (ray[1:] == ray[:-1])
            & (level[1:] == level[:-1])
            & (vid[1:] == vid[:-1])
            & (t_in[1:] == t_out[:-1]),
            ray.numel(),
        )
        # A merged interval ends where its last piece does: pieces of one run touch, so t_out grows.
        return FlatIntervals(
            *(x.index_select(0, first) for x in (ray, t_in)),
            t_out.index_select(0, last),
            *(x.index_select(0, first) for x in (level, vid)),
        )


def row_columns(ray: torch.Tensor, per_row: torch.Tensor) -> tuple[torch.Tensor, int]:
    """Column of each entry of a flat list (ray (M,) int64, ascending) in its ray's row, and the
    largest row length; per_row: (R,) int64 entries per ray, ``torch.bincount(ray, minlength=R)``."""
    width = int(per_row.max()) if per_row.numel() else 0
    start = torch.cumsum(per_row, 0) - per_row
    return torch.arange(ray.numel(), device=ray.device) - start.index_select(0, ray), width


def to_rows(
    x: torch.Tensor, flat: torch.Tensor, shape: tuple[int, int], fill: float
) -> torch.Tensor:
    """A flat list x (N,) laid out in rows: a tensor of ``shape`` (R, W) holding x[i] at flat
    position flat[i] (row * W + column) and ``fill`` elsewhere."""
    out = torch.full((shape[0] * shape[1],), fill, dtype=x.dtype, device=x.device)
    return out.index_copy_(0, flat, x).view(shape)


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
    iv = flat_intervals(hmv, rays_o, rays_d, near, far)
    r = rays_o.shape[0]
    col, width = row_columns(iv.ray, torch.bincount(iv.ray, minlength=r))
    flat, shape = iv.ray * width + col, (r, width)
    return RayIntervals(
        to_rows(iv.t_in, flat, shape, 0.0),
        to_rows(iv.t_out, flat, shape, 0.0),
        to_rows(iv.level, flat, shape, -1),
        to_rows(iv.vid, flat, shape, -1),
        to_rows(torch.ones_like(iv.ray, dtype=torch.bool), flat, shape, False),
    )
