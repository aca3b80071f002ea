"""Trilinear interpolation of per-vertex values inside a voxel (docs/conventions.md, section 3).

A query point is described by the 8 vertex ids of the voxel that owns it and its local coordinate
``uvw in [0, 1]^3`` inside that voxel. Corner ``c`` sits at offset ``(ox, oy, oz)`` with
``c = 4*ox + 2*oy + oz`` (``neuv_slam.map.keys.CORNER_OFFSETS``); its weight is
``prod_a (u_a if o_a == 1 else 1 - u_a)``. Gradients reach both the values and ``uvw`` (the latter is
what lets a pose receive gradients through the sample positions).

``interpolate`` gathers and blends in one pass (``F.embedding_bag`` with per-sample weights)
and has a hand-written backward, to the values and to ``uvw``, instead of materialising the
(N, 8, C) corner values: for the 16 colour features the forward alone is 8x faster on CPU
(docs/results.md, "2026-12-17 (late night)"). ``interpolate_corners`` is the plain-autograd
form, kept where the corner values are transformed before blending (the ``pre`` activation).
"""

from __future__ import annotations

import torch
from torch.autograd.function import once_differentiable
from torch.nn import functional as F

__all__ = ["interpolate", "interpolate_corners", "interpolate_derivatives", "trilinear_weights"]


def _axis_pairs(uvw: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Per axis, the weights (1 - u, u) of offsets 0 and 1: three pairs of (N,) tensors."""
    return [(1.0 - u, u) for u in uvw.unbind(1)]


def _corner_products(pairs: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
    """(N, 8) products px[ox] * py[oy] * pz[oz] in corner order c = 4*ox + 2*oy + oz, from three
    pairs of (N,) factors. Column by column into one tensor: broadcasting over (N, 2, 2, 2) is several
    times slower on CPU (its innermost dimension is 2), and stacking the columns 2x slower."""
    (x0, x1), (y0, y1), (z0, z1) = pairs
    products = (x0 * y0, x0 * y1, x1 * y0, x1 * y1)
    if torch.is_grad_enabled() and any(t.requires_grad for t in (x0, y0, z0)):
        # out= records no gradient: the same products out of place (interpolate_corners' uvw)
        return torch.stack([c for p in products for c in (p * z0, p * z1)], dim=1)
    out = x0.new_empty(x0.shape[0], 8)
    for i, p in enumerate(products):
        torch.mul(p, z0, out=out[:, 2 * i])  # into the column: one pass, not a product and a copy
        torch.mul(p, z1, out=out[:, 2 * i + 1])
    return out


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
    return _corner_products(_axis_pairs(uvw))


def _weight_derivatives(uvw: torch.Tensor) -> list[torch.Tensor]:
    """d trilinear_weights / d uvw[:, a] for a = 0, 1, 2: three (N, 8) tensors. For axis a the
    corner weight's factor (1 - u_a, u_a) becomes (-1, 1): the product of the two other axes'
    factors, negated on the corners at offset 0 on axis a. Written as those 4 products and one
    negation, which equal the 8 products with -1 and 1 bit for bit at a third of the cost."""
    (x0, x1), (y0, y1), (z0, z1) = _axis_pairs(uvw)
    n = uvw.shape[0]
    out = []
    for a, (p, q) in enumerate((((y0, y1), (z0, z1)), ((x0, x1), (z0, z1)), ((x0, x1), (y0, y1)))):
        w = uvw.new_empty(n, 2, 2, 2)  # [:, ox, oy, oz], the corner order c = 4*ox + 2*oy + oz
        up = w.select(a + 1, 1)  # (N, 2, 2): the corners at offset 1 on axis a
        for i, pi in enumerate(p):
            for j, qj in enumerate(q):
                torch.mul(pi, qj, out=up[:, i, j])
        torch.neg(up, out=w.select(a + 1, 0))
        out.append(w.view(n, 8))
    return out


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
    return _Trilinear.apply(values, vertex_ids, uvw.to(values.dtype))


def interpolate_derivatives(
    values: torch.Tensor, vertex_ids: torch.Tensor, uvw: torch.Tensor
) -> list[torch.Tensor]:
    """d interpolate(values, vertex_ids, uvw) / d uvw[:, a] for a = 0, 1, 2, without autograd.

    Shapes as in ``interpolate`` (not checked: a hot path). Returns three (N, C) tensors: the values
    blended with the weights' derivatives, one embedding_bag per axis, as interpolate's backward
    computes them."""
    return [
        F.embedding_bag(vertex_ids, values, per_sample_weights=d, mode="sum")
        for d in _weight_derivatives(uvw)
    ]


class _Trilinear(torch.autograd.Function):
    """sum_c w_c(uvw) * values[ids[:, c]] without the (N, 8, C) corner tensor, forward or backward.

    The values' gradient is index_add, as index_select's backward is. The gradient to uvw is
    sum_c (dw_c / du_a) <values[ids[:, c]], grad> per axis a: an embedding_bag of the values with
    the weights' derivatives, dotted with grad. Autograd through the weights instead (broadcast
    products and sums over (N, 2, 2, 2), then the (N, 8, C) corner gather) took about a third of
    a base mapping iteration (docs/results.md, "2026-12-18")."""

    @staticmethod
    def forward(ctx, values, ids, uvw):
        weights = trilinear_weights(uvw)
        ctx.save_for_backward(values, ids, uvw, weights)
        return F.embedding_bag(ids, values, per_sample_weights=weights, mode="sum")

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):
        values, ids, uvw, weights = ctx.saved_tensors
        grad_values = grad_uvw = None
        if ctx.needs_input_grad[0]:
            grad_values = torch.zeros_like(values)
            if values.shape[1] == 1:
                grad_values.index_add_(0, ids.reshape(-1), (weights * grad).reshape(-1, 1))
            else:
                # Corner by corner: one (N * 8, C) product to add is 2x slower on CPU.
                for c in range(8):
                    grad_values.index_add_(0, ids[:, c], grad * weights[:, c : c + 1])
        if ctx.needs_input_grad[2]:
            derivatives = interpolate_derivatives(values, ids, uvw)
            grad_uvw = torch.stack([(e * grad).sum(1) for e in derivatives], dim=1)
        return grad_values, None, grad_uvw
