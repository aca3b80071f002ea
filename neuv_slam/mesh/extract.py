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
  bounded whatever the map size and the only Python loop is over blocks. Block volumes start at block-grid
  origins, so a vertex on a border between blocks gets bit-identical coordinates from both sides and
  ``merge_vertices`` welds it.

Vertex colours are the decoder's colours at the welded vertices (same ownership rule), as uint8 RGBA.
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
# Samples closer than this fraction of the lattice step to the iso value are moved off it (metres of SDF:
# 2 micrometres at 2 cm, far below the float32 precision of the stored field near a surface... of note only
# in that it is tiny against the lattice step).
_ISO_EPS = 1e-4


def _closed_owner(
    hmv: HashMV, q: torch.Tensor, n_dense: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Owning voxel of points under closed, dense-first ownership.

    q: (P, 3) float64 positions in lattice units (world metres / h), on hmv's device; n_dense: lattice
    cells per dense voxel edge. Returns level (P,) int64 (-1 none, 0 sparse, 1 dense), voxel id (P,)
    int64 and uvw (P, 3) float64 in [0, 1]. Only points on a voxel face look at their neighbours (the
    loop is over the 8 fixed neighbour offsets, vectorised over points).
    """
    p = q.shape[0]
    level = torch.full((p,), -1, dtype=torch.int64, device=q.device)
    vid = torch.full_like(level, -1)
    uvw = torch.zeros_like(q)
    offsets = CORNER_OFFSETS.to(q.device)
    for lv, cells in ((1, n_dense), (0, 2 * n_dense)):
        if (hmv.num_dense if lv == 1 else hmv.num_sparse) == 0:
            continue
        t = q / cells
        base = torch.floor(t + _FACE_EPS)
        on_face = (t - torch.round(t)).abs() < _FACE_EPS
        for o in offsets:
            todo = level < 0
            if bool(o.any()):
                todo &= (on_face | (o == 0)).all(dim=1)
            idx = torch.nonzero(todo).squeeze(1)
            if idx.numel() == 0:
                continue
            key = base[idx] - o
            found = hmv.lookup_voxels(lv, key.to(torch.int64))
            hit = found >= 0
            idx, key = idx[hit], key[hit]
            level[idx], vid[idx] = lv, found[hit]
            uvw[idx] = (t[idx] - key).clamp(0.0, 1.0)
    return level, vid, uvw


def _query(hmv: HashMV, field: VoxelField, q: torch.Tensor, n_dense: int, what: str) -> torch.Tensor:
    """SDF (P,) or RGB (P, 3) of the field at points q (P, 3) lattice units; every point must be owned."""
    level, vid, uvw = _closed_owner(hmv, q, n_dense)
    assert bool((level >= 0).all()), "mesh sample outside every allocated voxel"
    dev = field.sdf_raw.device
    ids = hmv.voxel_vertex_ids(level, vid).to(dev)
    uvw = uvw.to(dev, field.sdf_raw.dtype)
    out = field.query_sdf(ids, uvw) if what == "sdf" else field.query_color(ids, uvw)
    return out.double().cpu()


def _cell_mask(
    sparse_local: np.ndarray, dense_local: np.ndarray, block_voxels: int, n_dense: int
) -> np.ndarray:
    """(C, C, C) bool cells inside allocated voxels of one block, C = 2 * block_voxels * n_dense.

    sparse_local: (a, 3) sparse keys relative to the block's first sparse cell, in [0, block_voxels);
    dense_local: (b, 3) dense keys relative to the block's first dense cell, in [0, 2 * block_voxels).
    """
    m = 2 * block_voxels
    occ = np.zeros((m, m, m), dtype=bool)
    for o in CORNER_OFFSETS.numpy():
        s = 2 * sparse_local + o
        occ[s[:, 0], s[:, 1], s[:, 2]] = True
    occ[dense_local[:, 0], dense_local[:, 1], dense_local[:, 2]] = True
    for axis in range(3):
        occ = np.repeat(occ, n_dense, axis=axis)
    return occ


def _dilate_to_points(cells: np.ndarray) -> np.ndarray:
    """(C, C, C) cell mask -> (C+1, C+1, C+1) mask of the points that are corners of a True cell."""
    c = cells.shape[0]
    pts = np.zeros((c + 1,) * 3, dtype=bool)
    for ox, oy, oz in CORNER_OFFSETS.numpy():
        pts[ox : ox + c, oy : oy + c, oz : oz + c] |= cells
    return pts


def _has_crossing(vol: np.ndarray, cells: np.ndarray) -> bool:
    """Whether any masked cell has corner values of both signs (else marching cubes finds nothing)."""
    c = cells.shape[0]
    views = [vol[ox : ox + c, oy : oy + c, oz : oz + c] for ox, oy, oz in CORNER_OFFSETS.numpy()]
    lo = np.minimum.reduce(views)
    hi = np.maximum.reduce(views)
    return bool((cells & (lo < 0) & (hi > 0)).any())


def _group_by_block(
    hmv: HashMV, block_voxels: int
) -> tuple[torch.Tensor, list[torch.Tensor], list[torch.Tensor]]:
    """Block keys (K, 3) of the occupied blocks and, per block, its sparse and dense voxel ids."""
    sblock = torch.div(hmv.sparse_keys.cpu(), block_voxels, rounding_mode="floor")
    dblock = torch.div(hmv.dense_keys.cpu(), 2 * block_voxels, rounding_mode="floor")
    uniq, inv = torch.unique(pack_keys(torch.cat([sblock, dblock])), return_inverse=True)
    ns = sblock.shape[0]
    groups = []
    for part in (inv[:ns], inv[ns:]):
        order = torch.argsort(part, stable=True)
        counts = torch.bincount(part, minlength=uniq.numel()).tolist()
        groups.append(list(torch.split(order, counts)))
    return unpack_keys(uniq), groups[0], groups[1]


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
    block_voxels: block edge in sparse voxels (memory per block ~ (block_voxels * 2 * dense / spacing)^3
    float64 samples).
    Returns a ``trimesh.Trimesh`` with vertices in world metres (float64), faces oriented by scikit-image
    (normals towards positive SDF), duplicate vertices welded; with colour, ``visual.vertex_colors``
    is (V, 4) uint8. An empty map, or a field with no zero crossing, gives an empty mesh.
    """
    n_dense = int(round(hmv.dense_size / spacing))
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
    verts: list[np.ndarray] = []
    faces: list[np.ndarray] = []
    count = 0
    if hmv.num_sparse + hmv.num_dense:
        block_keys, sparse_of, dense_of = _group_by_block(hmv, block_voxels)
        side = 2 * block_voxels * n_dense  # cells per block edge
        skeys, dkeys = hmv.sparse_keys.cpu(), hmv.dense_keys.cpu()
        with torch.no_grad():
            for b in range(block_keys.shape[0]):
                bk = block_keys[b]
                cells = _cell_mask(
                    (skeys[sparse_of[b]] - bk * block_voxels).numpy(),
                    (dkeys[dense_of[b]] - bk * 2 * block_voxels).numpy(),
                    block_voxels,
                    n_dense,
                )
                need = np.argwhere(_dilate_to_points(cells))
                origin = (bk * side).numpy()
                q = torch.from_numpy(need + origin).double().to(hmv.device)
                vol = np.ones((side + 1,) * 3)
                sdf = _query(hmv, field, q, n_dense, "sdf").numpy()
                # A sample at (or within rounding of) the iso value makes several marching-cubes vertices
                # coincide and the welded mesh non-manifold; nudging it to +eps keeps them apart.
                sdf[np.abs(sdf) < _ISO_EPS * h] = _ISO_EPS * h
                vol[need[:, 0], need[:, 1], need[:, 2]] = sdf
                if not _has_crossing(vol, cells):
                    continue
                mask = np.zeros_like(vol, dtype=bool)
                mask[1:, 1:, 1:] = cells
                v, f, _, _ = marching_cubes(vol, 0.0, mask=mask)
                verts.append((v.astype(np.float64) + origin) * h)
                faces.append(f + count)
                count += v.shape[0]
    if not verts:
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64), process=False)
    mesh = trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), process=False)
    mesh.merge_vertices()
    if with_color:
        q = torch.from_numpy(np.asarray(mesh.vertices) / h).to(hmv.device)
        with torch.no_grad():
            rgb = _query(hmv, field, q, n_dense, "rgb").numpy()
        rgba = np.concatenate(
            [np.round(rgb * 255).clip(0, 255), np.full((rgb.shape[0], 1), 255.0)], axis=1
        )
        mesh.visual.vertex_colors = rgba.astype(np.uint8)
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
