"""The tables behind hashMV: the cell index, the per-voxel rows and the vertex table.

``HashMV`` (neuv_slam/map/hashmv.py) holds the allocation rule and the checked public API; this module
holds how its voxels and vertices are stored and found. Its methods trust their inputs (keys already
checked and packable, ids allocated): they are the internals of ``HashMV``, which checks at its boundary.

Layout: one hash table maps each occupied sparse *cell* (holding a sparse voxel, dense voxels, or both)
to a row with the cell's sparse voxel id and, for each of its 8 octants (the dense cells inside it),
the owner code ``2 * id + level`` of the voxel that owns that octant under the ownership rule
(-1 = none). The table stores 8 * row, and row 0 is an all -1 sentinel that absent cells read (lookup
default 0), so a point query is one hash lookup, an add and one gather; since every point query goes
through it, that table runs at load <= 1/4. Voxel keys and corner ids are stored in pair rows: row i
holds sparse voxel i's and dense voxel i's entries side by side, so that one gather at row
``2 * id + level`` (the owner code) serves a mixed batch of both levels. A second table maps
dense-lattice vertex coordinates to vertex ids. Every array grows by capacity doubling and ids are
stable forever (the map only grows).
"""

from __future__ import annotations

import torch

from neuv_slam.map.hashtable import GrowableRows, TensorHashTable
from neuv_slam.map.keys import cell_and_octant, pack_or_absent, pack_unchecked, unique_first

__all__ = ["VoxelIndex", "decode_owners"]


def decode_owners(code: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Owner codes (2 * id + level, -1 = none) -> level (-1, 0, 1) and voxel id (-1 = none)."""
    # code >> 63 is 0 for codes >= 0 and -1 (all bits) for -1, which the | turns into level -1.
    return (code & 1) | (code >> 63), code >> 1


class VoxelIndex:
    """Storage of a two-level voxel map on ``device`` (see the module docstring for the layout).

    capacity: voxels per level (and half the vertices) to reserve before the first doubling.
    """

    def __init__(self, device: torch.device, capacity: int) -> None:
        self.device = device
        self._cells = TensorHashTable(device, 4 * capacity, max_load=0.25)
        self._verts = TensorHashTable(device, 4 * capacity)
        self._cell_sparse = GrowableRows(1, device, capacity)
        self._owner = GrowableRows(8, device, capacity)
        self._cell_sparse.resize(1)  # row 0: the all -1 sentinel (new rows start as -1)
        self._owner.resize(1)
        self._pair_keys = GrowableRows(6, device, capacity)
        self._pair_vertices = GrowableRows(16, device, capacity)
        self._n = [0, 0]  # sparse, dense voxel counts
        self._vertex_coords = GrowableRows(3, device, 2 * capacity)

    # -- sizes and views (views of the used rows: read, never write) ----------------------------------
    def count(self, level: int) -> int:
        """Voxels of one level (0 sparse, 1 dense)."""
        return self._n[level]

    @property
    def num_vertices(self) -> int:
        return self._vertex_coords.n

    @property
    def num_cells(self) -> int:
        """Occupied sparse cells (the sentinel row not counted)."""
        return self._cell_sparse.n - 1

    def keys(self, level: int) -> torch.Tensor:
        """(N, 3) int64 voxel keys of one level; row = voxel id (a strided view)."""
        return self._pair_keys.data[: self._n[level], 3 * level : 3 * level + 3]

    def vertices(self, level: int) -> torch.Tensor:
        """(N, 8) int64 corner vertex ids of one level's voxels, CORNER_OFFSETS order (a strided view)."""
        return self._pair_vertices.data[: self._n[level], 8 * level : 8 * level + 8]

    @property
    def vertex_coords(self) -> torch.Tensor:
        """(V, 3) int64 dense-lattice coordinates of each vertex."""
        return self._vertex_coords.view()

    def keys_at(self, code: torch.Tensor) -> torch.Tensor:
        """Voxel keys (N, 3) int64 of voxels given by code = 2 * id + level (N,) int64."""
        return self._pair_keys.data.view(-1, 3).index_select(0, code)

    def vertices_at(self, code: torch.Tensor) -> torch.Tensor:
        """Corner vertex ids (N, 8) int64 of voxels given by code = 2 * id + level (N,) int64."""
        return self._pair_vertices.data.view(-1, 8).index_select(0, code)

    # -- lookups ---------------------------------------------------------------------------------------
    def owners(self, packed_dense: torch.Tensor) -> torch.Tensor:
        """Owner code (2 * id + level, -1 = none) of each packed dense cell (N,) int64."""
        cell, octant = cell_and_octant(packed_dense)
        return self._owner.data.view(-1).take(self._cells.lookup(cell, default=0) + octant)

    def sparse_of_cells(self, sparse_cell_keys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Sparse voxel id (N,) of each sparse cell (N, 3) int64 (-1 = none), and whether the cell is
        occupied at all (N,) bool."""
        base = self._cells.lookup(pack_or_absent(2 * sparse_cell_keys), default=0)
        return self._cell_sparse.data.view(-1).take(base >> 3), base > 0

    # -- growth ----------------------------------------------------------------------------------------
    def number_vertices(self, coords: torch.Tensor) -> torch.Tensor:
        """Vertex ids (N,) int64 of dense-lattice coordinates (N, 3) int64 (packable).

        Coordinates not in the table yet get new ids in order of first occurrence.
        """
        packed = pack_unchecked(coords)
        vid = self._verts.lookup(packed)
        missing = torch.nonzero(vid < 0).squeeze(1)
        first_v, inv_v = unique_first(packed[missing])
        vid[missing] = self.num_vertices + inv_v
        fresh = missing[first_v]
        self.add_vertices(packed[fresh], coords[fresh])
        return vid

    def add_vertices(self, packed: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
        """Append vertices: packed (k,) int64 keys of coords (k, 3) int64, distinct and not in the
        table. Returns their ids (k,), the next k."""
        nv0 = self.num_vertices
        ids = nv0 + torch.arange(packed.numel(), device=self.device)
        self._verts.insert(packed, ids, check=False)
        self._vertex_coords.append(coords)
        return ids

    def add_voxels(self, level: int, keys: torch.Tensor, vertices: torch.Tensor) -> torch.Tensor:
        """Store new voxels of one level (keys (k, 3), vertex ids (k, 8)); returns their ids (k,).

        They are found by ``owners`` only once ``index_voxels`` has entered them.
        """
        n0 = self._n[level]
        n1 = n0 + keys.shape[0]
        for pair, rows in ((self._pair_keys, keys), (self._pair_vertices, vertices)):
            w = rows.shape[1]
            pair.resize(n1)
            pair.data[n0:n1, level * w : (level + 1) * w] = rows
        self._n[level] = n1
        return torch.arange(n0, n1, device=self.device)

    def index_voxels(
        self,
        dense_keys: torch.Tensor,
        dense_ids: torch.Tensor,
        sparse_keys: torch.Tensor,
        sparse_ids: torch.Tensor,
    ) -> None:
        """Enter new voxels (keys unique per level, not yet indexed) into the cell table and rows."""
        cell_d, octant = cell_and_octant(pack_unchecked(dense_keys))
        packed = torch.cat([cell_d, pack_unchecked(2 * sparse_keys)])
        rows = self._cells.lookup(packed) >> 3  # -1 stays -1
        missing = torch.nonzero(rows < 0).squeeze(1)
        first, inv = unique_first(packed[missing])
        r0, n_new = self._cell_sparse.n, first.numel()
        rows[missing] = r0 + inv
        self._cells.insert(
            packed[missing[first]], 8 * (r0 + torch.arange(n_new, device=self.device)), check=False
        )
        self._cell_sparse.resize(r0 + n_new)
        self._owner.resize(r0 + n_new)
        b = dense_keys.shape[0]
        owner = self._owner.data
        owner[rows[:b], octant] = 2 * dense_ids + 1
        # A sparse voxel owns the octants of its cell that no dense voxel owns (dense codes are odd).
        rs = rows[b:]
        block = owner[rs]
        owner[rs] = torch.where((block >= 0) & (block & 1 == 1), block, 2 * sparse_ids[:, None])
        self._cell_sparse.data[rs, 0] = sparse_ids

    # -- bookkeeping -----------------------------------------------------------------------------------
    def memory_bytes(self) -> int:
        """Bytes held by the tables and rows (allocated capacity)."""
        rows = (
            self._cell_sparse,
            self._owner,
            self._pair_keys,
            self._pair_vertices,
            self._vertex_coords,
        )
        nbytes = self._cells.memory_bytes() + self._verts.memory_bytes()
        return nbytes + sum(r.data.numel() * r.data.element_size() for r in rows)

    def to(self, device: torch.device) -> VoxelIndex:
        """Move every table and row to ``device`` in place; returns self."""
        self.device = device
        for x in (self._cells, self._verts, self._cell_sparse, self._owner):
            x.to(device)
        for x in (self._pair_keys, self._pair_vertices, self._vertex_coords):
            x.to(device)
        return self
