"""The arrays that define a hashMV map (everything else is an index rebuilt from them), and the
checks a saved map's arrays must pass before they are indexed (HashMV.from_state_dict)."""

from __future__ import annotations

import torch

from neuv_slam.map.keys import pack_keys

__all__ = ["ARRAYS", "check_arrays"]

# Name -> width (int64 columns). Rows: voxel ids of their level, or vertex ids.
ARRAYS = {
    "sparse_keys": 3,
    "dense_keys": 3,
    "sparse_vertices": 8,
    "dense_vertices": 8,
    "vertex_coords": 3,
}


def check_arrays(d: dict, device: torch.device, corners: torch.Tensor) -> dict[str, torch.Tensor]:
    """The arrays of a saved map, int64 on `device`, checked; corners: (8, 3) CORNER_OFFSETS.

    Raises ValueError for a missing entry, a wrong shape, repeated keys, or corner ids that disagree
    with the voxel keys and vertex coordinates.
    """
    missing = [n for n in ("voxel_size", "multires", *ARRAYS) if n not in d]
    if missing:
        raise ValueError(f"HashMV.from_state_dict: missing entries {missing}")
    t = {n: d[n].to(device, torch.int64) for n in ARRAYS}
    count = {n: t[n].shape[0] for n in ("sparse_keys", "dense_keys", "vertex_coords")}
    rows_like = {"sparse_vertices": "sparse_keys", "dense_vertices": "dense_keys"}
    for n, width in ARRAYS.items():
        expect = (count[rows_like.get(n, n)], width)
        if tuple(t[n].shape) != expect:
            raise ValueError(
                f"HashMV.from_state_dict: '{n}' has shape {tuple(t[n].shape)}, expected {expect}"
            )
    for n in count:
        if torch.unique(pack_keys(t[n])).numel() != count[n]:
            raise ValueError(f"HashMV.from_state_dict: '{n}' holds repeated entries")
    nv = count["vertex_coords"]
    for n, expect in (
        ("sparse_vertices", 2 * t["sparse_keys"][:, None, :] + 2 * corners),
        ("dense_vertices", t["dense_keys"][:, None, :] + corners),
    ):
        ids = t[n]
        if ids.numel() and bool(((ids < 0) | (ids >= nv)).any()):
            raise ValueError(f"HashMV.from_state_dict: '{n}' holds ids outside [0, {nv})")
        if not torch.equal(t["vertex_coords"][ids], expect):
            raise ValueError(
                f"HashMV.from_state_dict: '{n}' disagrees with the voxel keys and 'vertex_coords'"
            )
    return t
