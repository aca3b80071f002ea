"""Mesh extraction from a hashMV map and its VDF: lattice sampling, masked marching cubes, welding.

The activated SDF is sampled on one global lattice of spacing ``h`` (which must divide the dense voxel edge,
so every voxel face of either level lies on lattice planes and no lattice cell straddles a voxel). The value
at a lattice point is a function of the point alone, so every block that contains the point sees the same
number, and a surface crossing a block border or a sparse/dense border meets itself exactly:

- **Point values (closed ownership, dense first).** A point is evaluated in an allocated dense voxel whose
  closed cube contains it, else in an allocated sparse voxel whose closed cube contains it. Same-level
  neighbours agree on shared faces (shared vertex ids), and on a sparse/dense border the dense values win,
  which is the conventions' ownership rule extended to the faces: the coarse side adopts the fine values,
  so the sampled field is continuous across the level border (no T-junction cracks).
- **Cells.** A lattice cell is meshed only if it lies inside an allocated voxel of either level; marching
  cubes gets that as its ``mask``, so no face comes from unallocated space and no spurious wall appears
  where a voxel border meets undefined SDF. (scikit-image processes the cube whose upper corner is a True
  mask entry; the tests pin that behaviour down.)
- **Blocks.** Voxels are grouped into cubic blocks of ``block_voxels`` sparse cells per axis; each block
  is one marching-cubes volume of ``(block_voxels * 2 * dense_edge / h + 1)^3`` samples, so memory is
  bounded whatever the map size and the only Python loop is over blocks.
- **Welding.** A vertex on a lattice edge gets its position recomputed in float64 from the edge's two
  samples and its global integer start, so the copies of a vertex on a block border are bit-identical and
  ``merge_vertices`` welds them (scikit-image's float32 output would differ by block).

Vertex colours are the decoder's colours at the vertices (same ownership rule), as uint8 RGBA.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import trimesh
from skimage.measure import marching_cubes

from neuv_slam.field.vdf import VoxelField
from neuv_slam.map.hashmv import HashMV
from neuv_slam.map.keys import CORNER_OFFSETS, pack_keys, unpack_keys

__all__ = ["extract_mesh", "save_mesh"]

# Tolerance, in voxel edges, for "this point lies on a voxel face" (float positions of mesh vertices).
_FACE_EPS = 1e-6
# SDF samples closer than this (metres) to the iso value are set to +this. Since |s| < 1 m (tanh), every
# marching-cubes vertex then sits at least ~1e-4 of a lattice step from both ends of its edge: vertices on
# different edges never coincide (which would make the welded mesh non-manifold) and scikit-image's float32
# output still shows which coordinate is the fractional one. The surface moves by <= 0.1 mm / |grad s|.
_ISO_NUDGE = 1e-4
_OFFSETS = CORNER_OFFSETS.numpy()


def _block_grids(hmv: HashMV, block_key: torch.Tensor, block_voxels: int) -> list[torch.Tensor]:
    """Voxel ids around one block: [dense (2b+2)^3, sparse (b+2)^3] int64, -1 = not allocated.

    Index ``i`` along an axis is the cell ``first - 1 + i`` (a one-cell halo each side, b = block_voxels),
    so points on the block's faces can see the voxels of the neighbouring blocks.
    """
    grids = []
    for level, cells in ((1, 2 * block_voxels), (0, block_voxels)):
        r = torch.arange(-1, cells + 1, device=hmv.device)
        ax = [block_key[a].item() * cells + r for a in range(3)]
        keys = torch.stack(torch.meshgrid(*ax, indexing="ij"), dim=-1).reshape(-1, 3)
        grids.append(hmv.lookup_voxels(level, keys).reshape((cells + 2,) * 3))
    return grids


def _owner(
    grids: list[torch.Tensor], q: torch.Tensor, n_dense: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Owning voxel of points under closed, dense-first ownership, inside one block.

    grids: from ``_block_grids``; q: (P, 3) float64 positions in lattice units relative to the block's
    first lattice point (each coordinate in [0, lattice points per block edge]); n_dense: lattice cells
    per dense voxel edge. Returns level (P,) int64 (-1 none, 0 sparse, 1 dense), voxel id (P,) int64 and
    uvw (P, 3) float64 in [0, 1]. A point on a voxel face is also offered to the voxel on the other side
    of the face, in the fixed order of CORNER_OFFSETS, so the owner depends on the point alone.
    """
    level = torch.full((q.shape[0],), -1, dtype=torch.int64, device=q.device)
    vid = torch.full_like(level, -1)
    uvw = torch.zeros_like(q)
    offsets = CORNER_OFFSETS.to(q.device)
    for lv, grid, cells in ((1, grids[0], n_dense), (0, grids[1], 2 * n_dense)):
        idx = torch.nonzero(level < 0).squeeze(1)
        t = q[idx] / cells
        base = torch.floor(t + _FACE_EPS).to(torch.int64)
        on_face = (t - torch.round(t)).abs() < _FACE_EPS
        for i, o in enumerate(offsets):
            # Offset o asks the neighbour across the faces where o is 1: only points on those faces.
            sel = torch.nonzero((on_face | (o == 0)).all(dim=1)).squeeze(1) if i else None
            ii, tt, key = (idx, t, base - o) if sel is None else (idx[sel], t[sel], base[sel] - o)
            k = key + 1  # the grids' halo
            found = grid[k[:, 0], k[:, 1], k[:, 2]]
            hit = found >= 0
            level[ii[hit]] = lv
            vid[ii[hit]] = found[hit]
            uvw[ii[hit]] = (tt[hit] - key[hit]).clamp(0.0, 1.0)
            # Drop resolved points; from here on only points on some face can still be resolved.
            left = level[idx] < 0
            if i == 0:
                left &= on_face.any(dim=1)
            idx, t, base, on_face = idx[left], t[left], base[left], on_face[left]
    return level, vid, uvw


def _query(hmv: HashMV, field: VoxelField, owner, what: str) -> np.ndarray:
    """SDF (P,) or RGB (P, 3) float64 of the field at points with the given (level, id, uvw) owners."""
    level, vid, uvw = owner
    assert bool((level >= 0).all()), "mesh sample outside every allocated voxel"
    dev = field.sdf_raw.device
    ids = hmv.voxel_vertex_ids(level, vid).to(dev)
    uvw = uvw.to(dev, field.sdf_raw.dtype)
    out = field.query_sdf(ids, uvw) if what == "sdf" else field.query_color(ids, uvw)
    return out.detach().double().cpu().numpy()


def _cell_mask(grids: list[torch.Tensor], n_dense: int) -> np.ndarray:
    """(C, C, C) bool: lattice cells of the block inside an allocated voxel, C = cells per block edge."""
    dense = grids[0][1:-1, 1:-1, 1:-1] >= 0
    sparse = grids[1][1:-1, 1:-1, 1:-1] >= 0
    for axis in range(3):
        sparse = sparse.repeat_interleave(2, dim=axis)
    occ = (dense | sparse).cpu().numpy()
    for axis in range(3):
        occ = np.repeat(occ, n_dense, axis=axis)
    return occ


def _dilate_to_points(cells: np.ndarray) -> np.ndarray:
    """(C, C, C) cell mask -> (C+1, C+1, C+1) mask of the points that are corners of a True cell."""
    c = cells.shape[0]
    pts = np.zeros((c + 1,) * 3, dtype=bool)
    for ox, oy, oz in _OFFSETS:
        pts[ox : ox + c, oy : oy + c, oz : oz + c] |= cells
    return pts


def _has_crossing(vol: np.ndarray, cells: np.ndarray) -> bool:
    """Whether any masked cell has corner values of both signs (else marching cubes finds nothing)."""
    idx = np.argwhere(cells)
    positive = np.stack(
        [vol[idx[:, 0] + ox, idx[:, 1] + oy, idx[:, 2] + oz] > 0 for ox, oy, oz in _OFFSETS], axis=1
    )
    return bool((positive.any(axis=1) & ~positive.all(axis=1)).any())


def _refine_on_edges(v: np.ndarray, vol: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Float64 global lattice positions of marching-cubes vertices, edge vertices recomputed exactly.

    v: (M, 3) float32 vertices in block lattice units as scikit-image returns them; vol: the block's
    samples; origin: (3,) int64 global index of the block's first point. A vertex on a lattice edge (two
    coordinates exact integers) gets its fraction recomputed in float64 from the edge's two samples,
    lower index first, added to the edge's global integer start: the same bits from every block that holds
    the edge (float32, or adding the origin last, would depend on the block). Lewiner's extra vertices
    inside a cube (ambiguous cases) are never shared between blocks and keep scikit-image's position.
    """
    frac = np.abs(v - np.round(v))
    n_frac = (frac > 0).sum(axis=1)
    assert (n_frac > 0).all(), "marching-cubes vertex on a lattice point (iso nudge failed)"
    out = v.astype(np.float64) + origin
    e = np.nonzero(n_frac == 1)[0]
    axis = np.argmax(frac[e], axis=1)
    lo = np.round(v[e]).astype(np.int64)
    lo[np.arange(e.size), axis] = np.floor(v[e, axis]).astype(np.int64)
    hi = lo.copy()
    hi[np.arange(e.size), axis] += 1
    s0 = vol[lo[:, 0], lo[:, 1], lo[:, 2]]
    s1 = vol[hi[:, 0], hi[:, 1], hi[:, 2]]
    exact = (lo + origin).astype(np.float64)
    exact[np.arange(e.size), axis] += s0 / (s0 - s1)
    out[e] = exact
    return out


def _occupied_blocks(hmv: HashMV, block_voxels: int) -> torch.Tensor:
    """(K, 3) int64 keys of the blocks (cubes of block_voxels sparse cells) holding any voxel."""
    sblock = torch.div(hmv.sparse_keys, block_voxels, rounding_mode="floor")
    dblock = torch.div(hmv.dense_keys, 2 * block_voxels, rounding_mode="floor")
    return unpack_keys(torch.unique(pack_keys(torch.cat([sblock, dblock])))).cpu()


def _block_mesh(
    hmv: HashMV, field: VoxelField, bk: torch.Tensor, block_voxels: int, n_dense: int, colour: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None] | None:
    """Marching cubes in one block: vertices (V, 3) in global lattice units, faces (F, 3) and
    colours (V, 3) (None without colour), or None where the block holds no zero crossing."""
    side = 2 * block_voxels * n_dense  # lattice cells per block edge
    grids = _block_grids(hmv, bk, block_voxels)
    cells = _cell_mask(grids, n_dense)
    need = np.argwhere(_dilate_to_points(cells))
    q = torch.from_numpy(need).to(hmv.device, torch.float64)
    sdf = _query(hmv, field, _owner(grids, q, n_dense), "sdf")
    sdf[np.abs(sdf) < _ISO_NUDGE] = _ISO_NUDGE
    vol = np.ones((side + 1,) * 3)
    vol[need[:, 0], need[:, 1], need[:, 2]] = sdf
    if not _has_crossing(vol, cells):
        return None
    mask = np.zeros_like(vol, dtype=bool)
    mask[1:, 1:, 1:] = cells
    v, f, _, _ = marching_cubes(vol, 0.0, mask=mask)
    v_global = _refine_on_edges(v, vol, (bk * side).numpy())
    rgb = None
    if colour:
        q = torch.from_numpy(v_global - (bk * side).numpy()).to(hmv.device)
        rgb = _query(hmv, field, _owner(grids, q, n_dense), "rgb")
    return v_global, f, rgb


def extract_mesh(
    hmv: HashMV,
    field: VoxelField,
    spacing: float = 0.02,
    with_color: bool = True,
    block_voxels: int = 8,
) -> trimesh.Trimesh:
    """Triangle mesh of the zero level set of the field inside the allocated voxels.

    hmv: the map; field: its VDF (vertex ids of ``hmv`` index ``field``); spacing: lattice step in
    metres, must divide the dense voxel edge (``hmv.dense_size``); with_color: attach decoder colours;
    block_voxels: block edge in sparse voxels; a block holds (block_voxels * 2 * dense / spacing + 1)^3
    float64 samples (default 8: 4 MB at 2 cm, 33 MB at 1 cm).
    Returns a ``trimesh.Trimesh`` with vertices in world metres (float64), faces oriented by scikit-image
    (normals towards positive SDF), duplicate vertices welded; with colour, ``visual.vertex_colors``
    is (V, 4) uint8. An empty map, or a field with no zero crossing, gives an empty mesh.
    """
    n_dense = round(hmv.dense_size / spacing)
    if n_dense < 1 or abs(n_dense * spacing - hmv.dense_size) > 1e-6 * hmv.dense_size:
        raise ValueError(
            f"extract_mesh: spacing {spacing} m must divide the dense voxel edge {hmv.dense_size} m"
        )
    if block_voxels < 1:
        raise ValueError(f"extract_mesh: block_voxels must be >= 1, got {block_voxels}")
    h = hmv.dense_size / n_dense
    if field.capacity < hmv.num_vertices:
        raise ValueError(
            f"extract_mesh: field holds {field.capacity} vertices, map has {hmv.num_vertices}"
        )
    verts, faces, colors = [], [], []
    count = 0
    with torch.no_grad():
        for bk in _occupied_blocks(hmv, block_voxels):
            piece = _block_mesh(hmv, field, bk, block_voxels, n_dense, with_color)
            if piece is None:
                continue
            v_global, f, rgb = piece
            colors.append(rgb)
            verts.append(v_global * h)
            faces.append(f + count)
            count += v_global.shape[0]
    if not verts:
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False)
    mesh = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)
    if with_color:
        rgb = np.round(np.concatenate(colors) * 255).clip(0, 255)
        alpha = np.full((rgb.shape[0], 1), 255.0)
        mesh.visual.vertex_colors = np.concatenate([rgb, alpha], axis=1).astype(np.uint8)
    # Duplicates are the vertices on block borders, bit-identical from both sides (_refine_on_edges).
    mesh.merge_vertices()
    return mesh


def save_mesh(mesh: trimesh.Trimesh, path: str | Path) -> Path:
    """Write ``mesh`` as binary PLY (with vertex colours if it has them); path must end in .ply.

    Creates missing parent folders. Returns the path written.
    """
    path = Path(path)
    if path.suffix.lower() != ".ply":
        raise ValueError(f"save_mesh: expected a .ply path, got {path}")
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh.export(str(path), file_type="ply")
    return path
