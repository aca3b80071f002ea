"""Trilinear interpolation of per-vertex values inside a voxel (docs/conventions.md, section 3).

A query point is described by the 8 vertex ids of the voxel that owns it and its local coordinate
``uvw in [0, 1]^3`` inside that voxel. Corner ``c`` sits at offset ``(ox, oy, oz)`` with
``c = 4*ox + 2*oy + oz`` (``neuv_slam.map.keys.CORNER_OFFSETS``); its weight is
``prod_a (u_a if o_a == 1 else 1 - u_a)``. Gradients reach both the values and ``uvw`` (the latter is
what lets a pose receive gradients through the sample positions).

``interpolate`` gathers and blends in one pass (``blend``: ``F.embedding_bag`` with per-sample
weights, a hand-written backward) instead of materialising the (N, 8, C) corner values: for the
16 colour features the forward alone is 8x faster on CPU (docs/results.md, "2026-12-17 (late
night)"). ``interpolate_corners`` is the plain-autograd form, kept where the corner values are
transformed before blending (the ``pre`` activation).
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable
from torch.nn import functional as F

__all__ = ["blend", "interpolate", "interpolate_corners", "trilinear_weights"]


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
    if uvw.shape != (vertex_ids.shape[0], 3):
        raise ValueError(
            f"interpolate: uvw must be ({vertex_ids.shape[0]}, 3), got {tuple(uvw.shape)}"
        )
    return blend(values, vertex_ids, trilinear_weights(uvw).to(values.dtype))


class _Blend(torch.autograd.Function):
    """sum_c weights[n, c] * values[ids[n, c]] without the (N, 8, C) corner tensor in the forward.
    embedding_bag's own backward to per-sample weights is slower than this one on CPU, and the
    values' gradient here is index_add, as index_select's backward is."""

    @staticmethod
    def forward(ctx, values, ids, weights):
        ctx.save_for_backward(values, ids, weights)
        return F.embedding_bag(ids, values, per_sample_weights=weights, mode="sum")

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        values, ids, weights = ctx.saved_tensors
        flat = ids.reshape(-1)
        grad_values = grad_weights = None
        if ctx.needs_input_grad[0]:
            per_corner = (weights[:, :, None] * grad[:, None, :]).reshape(-1, values.shape[1])
            grad_values = torch.zeros_like(values).index_add_(0, flat, per_corner)
        if ctx.needs_input_grad[2]:
            corners = values.index_select(0, flat).reshape(*ids.shape, values.shape[1])
            # One channel (the SDF): a product. More: a batched dot product, which builds no
            # (N, 8, C) temporary (4x faster than multiplying and summing at 16 channels).
            if values.shape[1] == 1:
                grad_weights = corners[..., 0] * grad
            else:
                grad_weights = torch.bmm(corners, grad[:, :, None])[..., 0]
        return grad_values, None, grad_weights


def blend(values: torch.Tensor, vertex_ids: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """Weighted sum of per-vertex values over each point's corners (the fused gather and blend).

    values: (V, C) per-vertex values; vertex_ids: (N, K) int64 in [0, V) (not range-checked: the
    rendering hot path); weights: (N, K) of values' dtype and device. Returns (N, C),
    ``sum_k weights[:, k, None] * values[vertex_ids[:, k]]``, differentiable (once) with respect to
    values and weights.
    """
    if weights.shape != vertex_ids.shape or weights.dtype != values.dtype:
        raise ValueError(
            f"blend: weights must be {tuple(vertex_ids.shape)} {values.dtype}, got "
            f"{tuple(weights.shape)} {weights.dtype}"
        )
    return _Blend.apply(values, vertex_ids, weights)
