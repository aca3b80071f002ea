"""hashMV: the two-level hash voxel map (docs/conventions.md, section 2).

Sparse voxels have edge ``voxel_size`` (level 0), dense voxels half that (level 1). Every corner of either level
lies on the dense lattice, so one vertex table keyed by dense-lattice integer coordinates numbers every corner
once, shared across neighbouring voxels and across levels. This module holds the allocation rule and the
checked public API; the tables themselves (hash indices on the map's device, arrays that grow by capacity
doubling and are exposed as views of their used part, so ids are stable forever) are a ``VoxelIndex``
(neuv_slam/map/voxel_index.py).

Keys of a point: the dense key is ``floor(p / dense_size)`` and the sparse key is ``dense_key >> 1``
(= ``floor(dense_key / 2)``, exact for negatives). Deriving the coarse key from the fine one, instead of dividing
by ``voxel_size`` again, guarantees that a point's dense cell always lies inside its sparse cell, even for
points that float rounding puts on a cell face (``point_voxel_keys`` gives both).
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from neuv_slam.map.arrays import ARRAYS, check_arrays
from neuv_slam.map.keys import (
    CORNER_OFFSETS,
    MAX_ABS_KEY,
    out_of_range,
    pack_keys,
    pack_or_absent,
    pack_unchecked,
    point_keys,
    unique_first,
)
from neuv_slam.map.voxel_index import VoxelIndex, decode_owners

__all__ = ["AllocResult", "HashMV"]

# Corners of a dense voxel reach key + 1 and of a sparse voxel 2 * (key >> 1) + 2; keeping dense keys within
# +-(MAX_ABS_KEY - 3) keeps every corner packable (about +-105 km at 0.1 m).
_MAX_DENSE_KEY = MAX_ABS_KEY - 3


class AllocResult(NamedTuple):
    """Ids created by one ``HashMV.allocate`` call: (a,), (b,), (c,) int64, ascending and contiguous."""

    new_sparse: torch.Tensor
    new_dense: torch.Tensor
    new_vertices: torch.Tensor


def _check_int(x: torch.Tensor, name: str, what: str, width: int | None = None) -> None:
    """Raise ValueError unless x is (N, width) int64, or (N,) int64 where width is None."""
    shape_ok = x.dim() == 1 if width is None else (x.dim() == 2 and x.shape[1] == width)
    if not shape_ok or x.dtype != torch.int64:
        want = "(N,)" if width is None else f"(N, {width})"
        raise ValueError(
            f"HashMV.{name}: {what} must be {want} int64, got shape {tuple(x.shape)} dtype {x.dtype}"
        )


class HashMV:
    """Two-level voxel map: sparse voxels of edge ``voxel_size`` plus dense voxels of edge ``voxel_size / 2``.

    With ``multires=False`` only sparse voxels are ever allocated (the single-resolution ablation).
    Storage (a ``VoxelIndex``): a point query is one hash lookup, an add and one gather.
    """

    def __init__(
        self,
        voxel_size: float = 0.2,
        multires: bool = True,
        device: torch.device | str = "cpu",
        initial_capacity: int = 4096,
    ) -> None:
        if not voxel_size > 0:
            raise ValueError(f"HashMV: voxel_size must be > 0 metres, got {voxel_size}")
        if initial_capacity < 1:
            raise ValueError(f"HashMV: initial_capacity must be >= 1, got {initial_capacity}")
        self.voxel_size = float(voxel_size)
        self.dense_size = self.voxel_size / 2
        self.multires = bool(multires)
        self.device = torch.device(device)
        self._index = VoxelIndex(self.device, int(initial_capacity))
        self._corners = CORNER_OFFSETS.to(self.device)

    # -- sizes and views (views of the used rows: read, never write) ----------------------------------
    @property
    def num_sparse(self) -> int:
        return self._index.count(0)

    @property
    def num_dense(self) -> int:
        return self._index.count(1)

    @property
    def num_vertices(self) -> int:
        return self._index.num_vertices

    @property
    def sparse_keys(self) -> torch.Tensor:
        """(Ns, 3) int64 sparse voxel keys; row = sparse voxel id (a strided view)."""
        return self._index.keys(0)

    @property
    def dense_keys(self) -> torch.Tensor:
        """(Nd, 3) int64 dense voxel keys; row = dense voxel id (a strided view)."""
        return self._index.keys(1)

    @property
    def sparse_vertices(self) -> torch.Tensor:
        """(Ns, 8) int64 vertex ids of each sparse voxel, CORNER_OFFSETS order (a strided view)."""
        return self._index.vertices(0)

    @property
    def dense_vertices(self) -> torch.Tensor:
        """(Nd, 8) int64 vertex ids of each dense voxel, CORNER_OFFSETS order (a strided view)."""
        return self._index.vertices(1)

    @property
    def vertex_coords(self) -> torch.Tensor:
        """(V, 3) int64 dense-lattice coordinates of each vertex (position = coords * dense_size)."""
        return self._index.vertex_coords

    def bounds(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Corners lo, hi (3,) float32 world metres of the smallest box holding every voxel, or None
        for an empty map (every voxel corner is a vertex, so the vertices' box is the voxels')."""
        coords = self.vertex_coords
        if coords.shape[0] == 0:
            return None
        return coords.min(dim=0).values * self.dense_size, coords.max(
            dim=0
        ).values * self.dense_size

    # -- keys ------------------------------------------------------------------------------------------
    def _scaled(self, points: torch.Tensor, name: str) -> tuple[torch.Tensor, bool]:
        """points / dense_size, checked to be (N, 3) float and finite.

        Also says whether every floor(q) is packable, so that the hot paths skip further range checks;
        unpackable (very distant) points are not an error: they lie in no voxel.
        """
        if points.dim() != 2 or points.shape[1] != 3 or not points.is_floating_point():
            raise ValueError(
                f"HashMV.{name}: expected (N, 3) float points, got shape {tuple(points.shape)} "
                f"dtype {points.dtype}"
            )
        q = points.to(self.device) / self.dense_size
        if q.numel() == 0 or not out_of_range(q, MAX_ABS_KEY - 1):
            return q, True
        if out_of_range(q, 2.0**62):
            point_keys(points, self.dense_size)  # raises the precise error
        return q, False

    def point_voxel_keys(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sparse and dense keys of points: (N, 3) float world metres -> ((N, 3), (N, 3)) int64.

        dense = floor(p / dense_size) and sparse = dense >> 1; use this, not two ``point_keys`` calls,
        wherever both levels must agree.
        """
        dense = torch.floor(self._scaled(points, "point_voxel_keys")[0]).to(torch.int64)
        return dense >> 1, dense

    # -- allocation ------------------------------------------------------------------------------------
    def _new_cells(
        self, points: torch.Tensor, is_edge: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The keys of the dense (D, 3) and sparse (S, 3) voxels that `allocate` creates for these
        points, in creation order (see there); reads the map, changes nothing."""
        q, _ = self._scaled(points, "allocate")
        if is_edge.shape != (q.shape[0],) or is_edge.dtype != torch.bool:
            raise ValueError(
                f"HashMV.allocate: is_edge must be ({q.shape[0]},) bool, got shape "
                f"{tuple(is_edge.shape)} dtype {is_edge.dtype}"
            )
        is_edge = is_edge.to(self.device)
        dense = torch.floor(q).to(torch.int64)
        if dense.numel() and out_of_range(dense, _MAX_DENSE_KEY):
            reach = _MAX_DENSE_KEY * self.dense_size
            raise ValueError(f"HashMV.allocate: points beyond +-{reach:.0f} m from the origin")
        order = torch.cat([torch.nonzero(is_edge).squeeze(1), torch.nonzero(~is_edge).squeeze(1)])
        packed = pack_unchecked(dense[order])
        first, _ = unique_first(packed)
        cells = dense[order[first]]
        cell_edge = is_edge[order[first]] & self.multires
        free = self._index.owners(packed[first]) < 0
        cand = (cells >> 1)[~cell_edge & free]
        return cells[cell_edge & free], cand[unique_first(pack_unchecked(cand))[0]]

    def allocate(
        self, points: torch.Tensor, is_edge: torch.Tensor, limit: int = 0
    ) -> AllocResult | int:
        """Allocate voxels (and their corner vertices) for the points of one frame.

        points: (N, 3) float world metres; is_edge: (N,) bool, the point's pixel is on a Canny edge;
        limit > 0: allocate nothing when the batch needs more new voxels than that.
        Returns the ids created by this call (see AllocResult), or, over the limit, the number of
        voxels it would have created (the map unchanged).

        Semantics are those of this sequential loop ("first come, first served"): visit the edge points,
        then the other points, each group in input order; skip a point already covered by the ownership
        rule (it lies in an existing dense voxel, or else in an existing sparse voxel, existing including
        voxels created earlier in the loop); otherwise create a dense voxel for an edge point (multires)
        or a sparse voxel for any other point (every point with ``multires=False``). Voxel ids are handed
        out in creation order, and each new voxel numbers its not yet known corners in CORNER_OFFSETS
        order, so all dense voxels of a batch and their new corners come before the sparse ones.

        Consequences: an edge point inside an existing sparse voxel creates nothing (the sparse voxel
        covers it). An edge point and a non-edge point of one batch in the same new sparse cell: the edge
        point creates its dense voxel first; the non-edge point is skipped if it lies in that dense voxel,
        otherwise it creates the sparse voxel, which then overlaps the dense one (where both exist the
        dense level owns space, see ``locate``).

        Vectorised form: points are reduced to their distinct dense cells in first-visit order. A cell
        holding an edge point is settled in the edge phase (after which it is covered either way), so the
        sparse phase only sees cells without edge points, which no new dense voxel can cover. Cost:
        sorts of the batch's keys, O(N log N), plus O(new); nothing grows with the map except the
        amortised doubling of the tables.
        """
        new_dense, new_sparse = self._new_cells(points, is_edge)
        if 0 < limit < new_dense.shape[0] + new_sparse.shape[0]:
            return new_dense.shape[0] + new_sparse.shape[0]
        nv0 = self.num_vertices
        corners = torch.cat(
            [new_dense[:, None, :] + self._corners, 2 * new_sparse[:, None, :] + 2 * self._corners]
        ).reshape(-1, 3)
        vid = self._index.number_vertices(corners).reshape(-1, 8)
        b = new_dense.shape[0]
        dense_ids = self._index.add_voxels(1, new_dense, vid[:b])
        sparse_ids = self._index.add_voxels(0, new_sparse, vid[b:])
        self._index.index_voxels(new_dense, dense_ids, new_sparse, sparse_ids)
        return AllocResult(
            sparse_ids, dense_ids, torch.arange(nv0, self.num_vertices, device=self.device)
        )

    # -- queries ---------------------------------------------------------------------------------------
    def lookup_voxels(self, level: int, keys: torch.Tensor) -> torch.Tensor:
        """Voxel ids of keys at one level: keys (N, 3) int64 -> (N,) int64, -1 where not allocated."""
        if level not in (0, 1):
            raise ValueError(
                f"HashMV.lookup_voxels: level must be 0 (sparse) or 1 (dense), got {level}"
            )
        _check_int(keys, "lookup_voxels", "keys", 3)
        keys = keys.to(self.device)
        if level == 0:
            return self._index.sparse_of_cells(keys)[0]
        lv, vid = decode_owners(self._index.owners(pack_or_absent(keys)))
        return torch.where(lv == 1, vid, -1)

    def locate(self, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Owning voxel of each point (the dense voxel containing it wins over the sparse one).

        points: (N, 3) float world metres. Returns level (N,) int64 in {-1 none, 0 sparse, 1 dense} and
        voxel_id (N,) int64 at that level (-1 for none).
        """
        q, packable = self._scaled(points, "locate")
        dense = torch.floor(q).to(torch.int64)
        return decode_owners(self._index.owners(pack_or_absent(dense, packable)))

    def coarse_occupied(self, sparse_cell_keys: torch.Tensor) -> torch.Tensor:
        """Whether each sparse cell holds a sparse voxel or any dense voxel: (N, 3) int64 -> (N,) bool."""
        _check_int(sparse_cell_keys, "coarse_occupied", "sparse_cell_keys", 3)
        return self._index.sparse_of_cells(sparse_cell_keys.to(self.device))[1]

    def _check_voxels(self, level: torch.Tensor, voxel_id: torch.Tensor, name: str) -> None:
        _check_int(level, name, "level")
        _check_int(voxel_id, name, "voxel_id")
        if level.shape != voxel_id.shape:
            raise ValueError(
                f"HashMV.{name}: level {tuple(level.shape)} and voxel_id {tuple(voxel_id.shape)} "
                "differ in length"
            )
        n_at = torch.where(level == 1, self.num_dense, self.num_sparse)
        bad = ((level != 0) & (level != 1)) | (voxel_id < 0) | (voxel_id >= n_at)
        if bool(bad.any()):
            i = int(torch.nonzero(bad)[0])
            raise ValueError(
                f"HashMV.{name}: entry {i} (level {int(level[i])}, id {int(voxel_id[i])}) is not an "
                f"allocated voxel ({self.num_sparse} sparse, {self.num_dense} dense)"
            )

    def voxel_vertex_ids(self, level: torch.Tensor, voxel_id: torch.Tensor) -> torch.Tensor:
        """Corner vertex ids: level (N,) int64 in {0, 1}, voxel_id (N,) int64 -> (N, 8) int64."""
        level, voxel_id = level.to(self.device), voxel_id.to(self.device)
        self._check_voxels(level, voxel_id, "voxel_vertex_ids")
        return self._index.vertices_at(2 * voxel_id + level)

    def voxel_vertex_rows(
        self, level: torch.Tensor, voxel_id: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The corner vertex ids of these voxels in compact form: rows[local] == voxel_vertex_ids.

        level, voxel_id: (N,) int64 as in ``voxel_vertex_ids`` (repeats allowed: one entry per sample).
        Returns rows (U,) int64, the distinct vertex ids, ascending; local (N, 8) int64 indices into
        rows. Training gathers only these U rows, so its cost follows the batch, not the map.
        Deduplicating voxels before vertices keeps the sort at (voxels touched x 8), not (N x 8);
        runs of equal entries (a ray's samples inside one voxel) are merged before that sort.
        """
        level, voxel_id = level.to(self.device), voxel_id.to(self.device)
        self._check_voxels(level, voxel_id, "voxel_vertex_rows")
        runs, per_entry = torch.unique_consecutive(2 * voxel_id + level, return_inverse=True)
        voxels, per_run = torch.unique(runs, return_inverse=True)
        rows, per_corner = torch.unique(self._index.vertices_at(voxels), return_inverse=True)
        return rows, per_corner[per_run.index_select(0, per_entry)]

    def local_coords(
        self, points: torch.Tensor, level: torch.Tensor, voxel_id: torch.Tensor
    ) -> torch.Tensor:
        """Position of each point inside its voxel, uvw = (p - voxel origin) / voxel edge.

        points: (N, 3) float world metres (differentiable); level, voxel_id: (N,) int64, valid voxels.
        Returns (N, 3) in points' dtype, clamped to [0, 1] so that samples a rounding error outside their
        voxel's faces stay on them (the clamp passes no gradient there).
        """
        q, _ = self._scaled(points, "local_coords")
        level, voxel_id = level.to(self.device), voxel_id.to(self.device)
        self._check_voxels(level, voxel_id, "local_coords")
        key = self._index.keys_at(2 * voxel_id + level)
        edge = (2 - level).to(q.dtype)[:, None]  # voxel edge in dense-lattice units
        return (q / edge - key.to(q.dtype)).clamp(0.0, 1.0)

    def vertex_positions(
        self, vertex_ids: torch.Tensor, dtype: torch.dtype = torch.float32
    ) -> torch.Tensor:
        """World positions of vertices: vertex_ids (M,) int64 -> (M, 3) ``dtype`` metres."""
        _check_int(vertex_ids, "vertex_positions", "vertex_ids")
        vertex_ids = vertex_ids.to(self.device)
        if vertex_ids.numel() and bool(
            ((vertex_ids < 0) | (vertex_ids >= self.num_vertices)).any()
        ):
            raise ValueError(f"HashMV.vertex_positions: ids outside [0, {self.num_vertices})")
        return self.vertex_coords.index_select(0, vertex_ids).to(dtype) * self.dense_size

    # -- persistence and bookkeeping -------------------------------------------------------------------
    def state_dict(self) -> dict:
        """voxel_size, multires and the arrays of ``ARRAYS`` (copies); indices are rebuilt on load."""
        d: dict = {"voxel_size": self.voxel_size, "multires": self.multires}
        d.update({n: getattr(self, n).clone(memory_format=torch.contiguous_format) for n in ARRAYS})
        return d

    @classmethod
    def from_state_dict(cls, d: dict, device: torch.device | str | None = None) -> HashMV:
        """Rebuild a map saved by ``state_dict`` on ``device`` (default: where its tensors are).

        Raises ValueError for a missing entry, a wrong shape, repeated keys, or corner ids that disagree
        with the voxel keys and vertex coordinates.
        """
        if device is None:
            device = d["sparse_keys"].device if "sparse_keys" in d else "cpu"
        device = torch.device(device)
        t = check_arrays(d, device, CORNER_OFFSETS.to(device))
        m = cls(
            float(d["voxel_size"]), bool(d["multires"]), device, max(1024, *map(len, t.values()))
        )
        m.append(t)
        return m

    def counts(self) -> tuple[int, int, int]:
        """(sparse voxels, dense voxels, vertices): where `rows_since` starts."""
        return self.num_sparse, self.num_dense, self.num_vertices

    def rows_since(self, counts: tuple[int, int, int]) -> dict[str, torch.Tensor]:
        """The rows of the arrays of ``ARRAYS`` added since the map held `counts` (copies): what
        another map that held the same rows then needs (``append``) to equal this one. O(rows)."""
        s, d, v = counts
        start = {"sparse_keys": s, "dense_keys": d, "sparse_vertices": s, "dense_vertices": d}
        start["vertex_coords"] = v
        return {n: getattr(self, n)[start[n] :].clone() for n in ARRAYS}

    def append(self, rows: dict[str, torch.Tensor]) -> None:
        """Append voxels and vertices given as rows of the arrays of ``ARRAYS`` with the ids that
        follow this map's (as ``rows_since`` of a map with the same earlier rows gives them; what
        ``allocate`` added, in the same order). Not checked: the rows come from a HashMV."""
        t = {n: rows[n].to(self.device, torch.int64) for n in ARRAYS}
        index = self._index
        ns, nd = self.num_sparse, self.num_dense
        index.add_vertices(pack_keys(t["vertex_coords"]), t["vertex_coords"])
        index.add_voxels(0, t["sparse_keys"], t["sparse_vertices"])
        index.add_voxels(1, t["dense_keys"], t["dense_vertices"])
        index.index_voxels(
            t["dense_keys"],
            nd + torch.arange(t["dense_keys"].shape[0], device=self.device),
            t["sparse_keys"],
            ns + torch.arange(t["sparse_keys"].shape[0], device=self.device),
        )

    def memory_stats(self) -> dict:
        """Voxel counts per level, vertices, occupied sparse cells, and MB held by indices and id arrays
        (allocated capacity). Vertex parameters (SDF, features) live with the field, not here."""
        return {
            "sparse_voxels": self.num_sparse,
            "dense_voxels": self.num_dense,
            "vertices": self.num_vertices,
            "cells": self._index.num_cells,
            "index_mb": self._index.memory_bytes() / 2**20,
        }

    def to(self, device: torch.device | str) -> HashMV:
        """Move the map to ``device`` in place; returns self."""
        self.device = torch.device(device)
        self._index.to(self.device)
        self._corners = self._corners.to(self.device)
        return self
