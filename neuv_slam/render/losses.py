"""Rendering losses of tracking and mapping (the paper's loss plus Vox-Fusion's free-space term).

Every distance is along the unit ray (docs/conventions.md, section 1): the observed ``depth_gt`` of a ray is
its z-depth divided by ``z_per_t``, 0 where the sensor gave none. Rays are those kept by the sampler
(``RaySamples.ray_index`` selects their observations); their samples come packed (``render.volume``'s
``packed_index``): per-sample values (N,) and ``ray`` (N,) int64, the ray of each. A ray ``mask`` (R,) bool removes rays from every term;
rays with invalid depth are also removed from the depth, SDF and free-space terms.

- colour: mean over rays and channels of |C - C_gt| (Vox-Fusion's mean, so its weight 0.5 keeps its meaning),
  or with ``color_norm="mse"`` of (C - C_gt)^2 (mapping's default, see ``MappingConfig.color_loss``);
- depth: mean over rays with valid depth of |D - D_gt|;
- SDF: the paper's ``1/|R| sum_rays 1/|S_r| sum_{s in S_r} (s - (D_gt - t))^2`` over the samples S_r of a ray
  inside the truncation band ``|D_gt - t| < st``; |R| counts the rays with valid depth;
- optional per-ray weights on the depth and SDF terms (``depth_noise_weights``): a ray's terms count in
  proportion to 1 / D_gt^p, normalised to mean 1, so that far, noisier depth pulls less (p = 2 for
  structured-light sensors such as the Kinect, whose depth noise grows with z^2);
- free space: mean over samples in front of the band (``t < D_gt - st``) of ``(s - st)^2``, pulling them to
  the truncation value as Vox-Fusion does.
Empty terms are 0 (with a graph, so backward still works).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

from neuv_slam.render.volume import RenderOut, ray_sum

__all__ = [
    "LossWeights",
    "color_l1",
    "color_mse",
    "depth_l1",
    "depth_noise_weights",
    "free_space_loss",
    "ray_losses",
    "sdf_loss",
    "total_loss",
]

# Weights use at least this distance: the closest depth a Kinect-type sensor returns is ~0.5 m, and
# without a floor one wrong near return would take most of the batch's weight.
_NOISE_MIN_DEPTH = 0.3


@dataclass(frozen=True)
class LossWeights:
    """Weights of the loss terms (defaults: Vox-Fusion's rgb 0.5, depth 1, sdf 5000, free space 10)."""

    rgb: float = 0.5
    depth: float = 1.0
    sdf: float = 5000.0
    free_space: float = 10.0
    depth_noise_power: float = 0.0  # p of depth_noise_weights (0 = every ray alike, the paper's)
    color_norm: Literal["l1", "mse"] = "l1"  # the colour term: color_l1 or color_mse


def _ray_mask(mask: torch.Tensor | None, n: int, device: torch.device) -> torch.Tensor:
    if mask is None:
        return torch.ones(n, dtype=torch.bool, device=device)
    if mask.shape != (n,) or mask.dtype != torch.bool:
        raise ValueError(f"losses: mask must be ({n},) bool, got {tuple(mask.shape)} {mask.dtype}")
    return mask


def _masked_mean(x: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """Mean of x over the True entries of m (broadcast to x); 0 when there are none."""
    m = m.expand_as(x)
    return torch.where(m, x, torch.zeros_like(x)).sum() / m.sum().clamp_min(1)


def _sdf_band(
    t: torch.Tensor,
    ray: torch.Tensor,
    depth_gt: torch.Tensor,
    truncation: float,
    rays: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The SDF targets depth_gt - t (N,) and the samples inside the truncation band (N,) bool
    of the rays `rays` (R,) bool."""
    target = depth_gt.index_select(0, ray) - t
    return target, rays.index_select(0, ray) & (target.abs() < truncation)


def _in_front(
    t: torch.Tensor,
    ray: torch.Tensor,
    depth_gt: torch.Tensor,
    truncation: float,
    rays: torch.Tensor,
) -> torch.Tensor:
    """The samples (N,) bool of the rays `rays` (R,) bool in front of the truncation band."""
    return rays.index_select(0, ray) & (t < depth_gt.index_select(0, ray) - truncation)


def _check_samples(
    sdf: torch.Tensor, t: torch.Tensor, ray: torch.Tensor, depth_gt: torch.Tensor
) -> None:
    if sdf.dim() != 1 or t.shape != sdf.shape or ray.shape != sdf.shape:
        raise ValueError(
            f"losses: sdf, t, ray must be equal (N,), got {tuple(sdf.shape)}, {tuple(t.shape)}, "
            f"{tuple(ray.shape)}"
        )
    if ray.dtype != torch.int64:
        raise ValueError(f"losses: ray must be int64, got {ray.dtype}")
    if depth_gt.dim() != 1:
        raise ValueError(f"losses: depth_gt must be (R,), got {tuple(depth_gt.shape)}")


def _check_colors(color: torch.Tensor, color_gt: torch.Tensor, name: str) -> None:
    if color.dim() != 2 or color.shape[1] != 3 or color_gt.shape != color.shape:
        raise ValueError(
            f"{name}: expected two (R, 3) tensors, got {tuple(color.shape)}, {tuple(color_gt.shape)}"
        )


def color_l1(
    color: torch.Tensor, color_gt: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """color, color_gt: (R, 3) in [0, 1]; mask: (R,) bool or None. Returns () mean |color - color_gt|."""
    _check_colors(color, color_gt, "color_l1")
    m = _ray_mask(mask, color.shape[0], color.device)
    return _masked_mean((color - color_gt).abs(), m[:, None])


def color_mse(
    color: torch.Tensor, color_gt: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """color, color_gt: (R, 3) in [0, 1]; mask: (R,) bool or None. Returns () mean (color - color_gt)^2."""
    _check_colors(color, color_gt, "color_mse")
    m = _ray_mask(mask, color.shape[0], color.device)
    return _masked_mean((color - color_gt).square(), m[:, None])


def depth_noise_weights(
    depth_gt: torch.Tensor, power: float, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Per-ray weights max(D_gt, 0.3 m)^-power, normalised to mean 1 over the masked rays with valid depth.

    depth_gt: (R,) metres along the ray, 0 = invalid; power >= 0; mask: (R,) bool or None.
    Returns (R,) weights (0 on invalid or masked rays; all 1 there for power 0). Not differentiable.
    """
    if depth_gt.dim() != 1:
        raise ValueError(f"depth_noise_weights: depth_gt must be (R,), got {tuple(depth_gt.shape)}")
    if not power >= 0:
        raise ValueError(f"depth_noise_weights: power must be >= 0, got {power}")
    m = _ray_mask(mask, depth_gt.shape[0], depth_gt.device) & (depth_gt > 0)
    w = depth_gt.detach().clamp_min(_NOISE_MIN_DEPTH) ** -power
    w = torch.where(m, w, torch.zeros_like(w))
    return w / (w.sum() / m.sum().clamp_min(1)).clamp_min(1e-12)


def depth_l1(
    depth: torch.Tensor,
    depth_gt: torch.Tensor,
    mask: torch.Tensor | None = None,
    ray_weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """depth, depth_gt: (R,) metres along the ray (depth_gt 0 = invalid); mask: (R,) bool or None;
    ray_weight: (R,) or None (all 1).

    Returns () mean of ray_weight x |depth - depth_gt| over the rays with valid observed depth.
    """
    if depth.dim() != 1 or depth_gt.shape != depth.shape:
        raise ValueError(
            f"depth_l1: expected two (R,) tensors, got {tuple(depth.shape)}, {tuple(depth_gt.shape)}"
        )
    m = _ray_mask(mask, depth.shape[0], depth.device) & (depth_gt > 0)
    residual = (depth - depth_gt).abs()
    return _masked_mean(residual if ray_weight is None else residual * ray_weight, m)


def sdf_loss(
    sdf: torch.Tensor,
    t: torch.Tensor,
    ray: torch.Tensor,
    depth_gt: torch.Tensor,
    truncation: float,
    mask: torch.Tensor | None = None,
    ray_weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """SDF against the observed distance inside the truncation band (the paper's per-ray mean, see above).

    sdf, t: (N,) metres, packed samples; ray: (N,) int64 their rays; depth_gt: (R,) metres along the
    ray, 0 = invalid; truncation: st metres; mask: (R,) bool or None; ray_weight: (R,) or None (all
    1), multiplies each ray's mean. Returns () m^2.
    """
    _check_samples(sdf, t, ray, depth_gt)
    n_rays = depth_gt.shape[0]
    rays = _ray_mask(mask, n_rays, sdf.device) & (depth_gt > 0)
    target, band = _sdf_band(t, ray, depth_gt, truncation, rays)
    sq = torch.where(band, (sdf - target) ** 2, torch.zeros_like(sdf))
    per_ray = ray_sum(sq, ray, n_rays) / ray_sum(band.to(sdf.dtype), ray, n_rays).clamp_min(1)
    if ray_weight is not None:
        per_ray = per_ray * ray_weight
    return per_ray.sum() / rays.sum().clamp_min(1)


def free_space_loss(
    sdf: torch.Tensor,
    t: torch.Tensor,
    ray: torch.Tensor,
    depth_gt: torch.Tensor,
    truncation: float,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Samples in front of the band (t < depth_gt - st) pulled to s = st: mean (s - st)^2 over them.

    Shapes as in ``sdf_loss``. Returns () m^2.
    """
    _check_samples(sdf, t, ray, depth_gt)
    rays = _ray_mask(mask, depth_gt.shape[0], sdf.device) & (depth_gt > 0)
    front = _in_front(t, ray, depth_gt, truncation, rays)
    return _masked_mean((sdf - truncation) ** 2, front)


_COLOR_TERMS = {"l1": color_l1, "mse": color_mse}


def total_loss(
    render: RenderOut,
    sdf: torch.Tensor,
    t: torch.Tensor,
    ray: torch.Tensor,
    color_gt: torch.Tensor,
    depth_gt: torch.Tensor,
    truncation: float,
    weights: LossWeights,
    mask: torch.Tensor | None = None,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Weighted sum of the four terms.

    render: RenderOut of the R rays (its ``ok`` also masks the colour and depth terms: a ray with no
    weight has no rendered value); sdf, t: (N,) the packed samples rendered, ray: (N,) int64 their
    rays; color_gt: (R, 3);
    depth_gt: (R,) metres along the ray, 0 = invalid; truncation: st metres; weights: LossWeights;
    mask: (R,) bool or None. Returns (loss (), parts) with parts the unweighted terms "rgb", "depth",
    "sdf", "free_space" (detached).
    """
    if not truncation > 0:
        raise ValueError(f"total_loss: truncation must be > 0 metres, got {truncation}")
    if weights.color_norm not in _COLOR_TERMS:
        raise ValueError(
            f"total_loss: color_norm must be one of {sorted(_COLOR_TERMS)}, got {weights.color_norm!r}"
        )
    m = _ray_mask(mask, depth_gt.shape[0], sdf.device)
    shown = m & render.ok
    w = None
    if weights.depth_noise_power > 0:
        w = depth_noise_weights(depth_gt, weights.depth_noise_power, m)
    parts = {
        "rgb": _COLOR_TERMS[weights.color_norm](render.color, color_gt, shown),
        "depth": depth_l1(render.depth, depth_gt, shown, w),
        "sdf": sdf_loss(sdf, t, ray, depth_gt, truncation, m, w),
        "free_space": free_space_loss(sdf, t, ray, depth_gt, truncation, m),
    }
    loss = (
        weights.rgb * parts["rgb"]
        + weights.depth * parts["depth"]
        + weights.sdf * parts["sdf"]
        + weights.free_space * parts["free_space"]
    )
    return loss, {name: x.detach() for name, x in parts.items()}


def ray_losses(
    render: RenderOut,
    sdf: torch.Tensor,
    t: torch.Tensor,
    ray: torch.Tensor,
    color_gt: torch.Tensor,
    depth_gt: torch.Tensor,
    truncation: float,
    weights: LossWeights,
    mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """Each ray's share of ``total_loss`` (same arguments): (R,) whose sum is its loss.

    Every term of total_loss is a sum over rays once its normalising counts are fixed, and ray r's
    share depends on ray r alone; Gauss-Newton tracking (slam.gauss_newton) needs the shares one by
    one. Returns (R,) (0 for masked rays).
    """
    _check_samples(sdf, t, ray, depth_gt)
    n_rays = depth_gt.shape[0]
    m = _ray_mask(mask, n_rays, sdf.device)
    shown = m & render.ok
    w = torch.ones_like(depth_gt)
    if weights.depth_noise_power > 0:
        w = depth_noise_weights(depth_gt, weights.depth_noise_power, m)
    diff = render.color - color_gt
    per_ray = diff.abs() if weights.color_norm == "l1" else diff.square()
    rgb = torch.where(shown, per_ray.sum(dim=1), 0.0) / (3 * shown.sum().clamp_min(1))
    has_depth = shown & (depth_gt > 0)
    residual = (render.depth - depth_gt).abs() * w
    depth = torch.where(has_depth, residual, 0.0) / has_depth.sum().clamp_min(1)
    rays = m & (depth_gt > 0)
    target, band = _sdf_band(t, ray, depth_gt, truncation, rays)
    sq = ray_sum(torch.where(band, (sdf - target) ** 2, 0.0), ray, n_rays)
    sq = sq / ray_sum(band.to(sdf.dtype), ray, n_rays).clamp_min(1)
    sdf_term = sq * w / rays.sum().clamp_min(1)
    front = _in_front(t, ray, depth_gt, truncation, rays)
    free = ray_sum(torch.where(front, (sdf - truncation) ** 2, 0.0), ray, n_rays)
    free = free / front.sum().clamp_min(1)
    return (
        weights.rgb * rgb
        + weights.depth * depth
        + weights.sdf * sdf_term
        + weights.free_space * free
    )
