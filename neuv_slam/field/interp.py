"""Trilinear interpolation of per-vertex values inside a voxel (docs/conventions.md, section 3).

A query point is described by the 8 vertex ids of the voxel that owns it and its local coordinate
``uvw in [0, 1]^3`` inside that voxel. Corner ``c`` sits at offset ``(ox, oy, oz)`` with
``c = 4*ox + 2*oy + oz`` (``neuv_slam.map.keys.CORNER_OFFSETS``); its weight is
``prod_a (u_a if o_a == 1 else 1 - u_a)``. Everything is plain autograd, so gradients reach both the
values and ``uvw`` (the latter is what lets a pose receive gradients through the sample positions).
"""

from __future__ import annotations

import torch

__all__ = ["interpolate", "interpolate_corners", "trilinear_weights"]


def trilinear_weights(uvw: torch.Tensor) -> torch.Tensor:
    """Trilinear weights of the 8 voxel corners.

    uvw: (N, 3) local coordinates inside the voxel, nominally in [0, 1] (not clamped: values outside
    extrapolate linearly, which callers avoid by construction).
    Returns (N, 8) weights in corner order ``c = 4*ox + 2*oy + oz``; each row sums to 1.
    """
    if uvw.dim() != 2 or uvw.shape[1] != 3 or not uvw.is_floating_point():
        raise ValueError(
            f"trilinear_weights: uvw must be (N, 3) float, got shape {tuple(uvw.shape)} "
            f"dtype {uvw.dtype}"
        )
    # (N, 3, 2): per axis, the weight of offset 0 and offset 1.
    per_axis = torch.stack([1.0 - uvw, uvw], dim=-1)
    wx, wy, wz = per_axis.unbind(1)
    # Outer product indexed [ox, oy, oz]; flattening row-major gives c = 4*ox + 2*oy + oz.
    return (wx[:, :, None, None] * wy[:, None, :, None] * wz[:, None, None, :]).reshape(-1, 8)


def interpolate_corners(corners: torch.Tensor, uvw: torch.Tensor) -> torch.Tensor:
    """Blend values already gathered at the 8 corners.

    corners: (N, 8, C) corner values in corner order; uvw: (N, 3) local coordinates in [0, 1].
    Returns (N, C). Used directly where the corner values are transformed before blending
    (the ``pre`` SDF activation).
    """
    if corners.dim() != 3 or corners.shape[1] != 8:
        raise ValueError(
            f"interpolate_corners: corners must be (N, 8, C), got {tuple(corners.shape)}"
        )
    if uvw.shape[:1] != corners.shape[:1]:
        raise ValueError(
            f"interpolate_corners: uvw {tuple(uvw.shape)} and corners {tuple(corners.shape)} "
            "disagree on N"
        )
    w = trilinear_weights(uvw).to(corners.dtype)
    # Multiply-and-sum: einsum lowers this to a batched matmul of tiny matrices, 2-3x slower on CPU.
    return (w.unsqueeze(-1) * corners).sum(1)


def interpolate(values: torch.Tensor, vertex_ids: torch.Tensor, uvw: torch.Tensor) -> torch.Tensor:
    """Trilinear interpolation of per-vertex values.

    values: (V, C) per-vertex values (any float dtype, any device).
    vertex_ids: (N, 8) int64 vertex ids of each point's voxel, corner order as above, each in [0, V).
    uvw: (N, 3) local coordinates of the points inside their voxels, in [0, 1].
    Returns (N, C), differentiable with respect to ``values`` and ``uvw``.
    """
    if values.dim() != 2:
        raise ValueError(f"interpolate: values must be (V, C), got shape {tuple(values.shape)}")
    if vertex_ids.dim() != 2 or vertex_ids.shape[1] != 8 or vertex_ids.dtype != torch.int64:
        raise ValueError(
            f"interpolate: vertex_ids must be (N, 8) int64, got shape {tuple(vertex_ids.shape)} "
            f"dtype {vertex_ids.dtype}"
        )
    # index_select's backward is a plain index_add, faster on CPU than advanced indexing's.
    corners = values.index_select(0, vertex_ids.reshape(-1)).reshape(
        *vertex_ids.shape, values.shape[1]
    )
    return interpolate_corners(corners, uvw)
