"""Image quality metrics: PSNR, SSIM (Wang et al. 2004) and MS-SSIM (Wang et al. 2003), in torch.

Images are `(H, W, C)` or batched `(B, H, W, C)` floats (C = 3 for RGB) in [0, data_range]; the
result is a scalar tensor, or `(B,)` for a batch, on the input's device and dtype.

SSIM follows the reference setting (Wang et al.; scikit-image's `structural_similarity` with
`gaussian_weights=True, sigma=1.5, use_sample_covariance=False`): an 11x11 Gaussian window
(sigma 1.5, truncated at 3.5 sigma), K1 = 0.01, K2 = 0.03, statistics only where the whole window
lies inside the image (the "valid" region, i.e. 5 pixels cropped on each side), SSIM map averaged
over that region and then over channels.

Masks (`(H, W)` or `(B, H, W)` bool, True = evaluate, e.g. valid GT depth):
- PSNR: the MSE is taken over the masked pixels (all channels).
- SSIM: the SSIM map is averaged over the windows whose *centre* pixel is masked; a window may still
  see unmasked neighbours, so a mask selects where SSIM is reported, not which pixels exist.
- MS-SSIM: as SSIM at every scale, the mask being downsampled with "all four children masked".
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["MS_SSIM_WEIGHTS", "ms_ssim", "psnr", "ssim"]

# Wang, Simoncelli, Bovik 2003, section 3.1 (the weights every implementation uses).
MS_SSIM_WEIGHTS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)
_K1, _K2 = 0.01, 0.03


def _check(
    pred: torch.Tensor, gt: torch.Tensor, mask: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None, bool]:
    """Validate and batch: returns (B, H, W, C) pred, gt, (B, H, W) mask or None, and was-batched."""
    if not (isinstance(pred, torch.Tensor) and isinstance(gt, torch.Tensor)):
        raise ValueError("pred and gt must be torch tensors")
    if pred.shape != gt.shape or pred.ndim not in (3, 4):
        raise ValueError(
            f"pred and gt must have the same shape (H, W, C) or (B, H, W, C); got "
            f"{tuple(pred.shape)} and {tuple(gt.shape)}"
        )
    if not (pred.is_floating_point() and gt.is_floating_point()):
        raise ValueError(f"pred and gt must be float images, got {pred.dtype} and {gt.dtype}")
    if pred.device != gt.device:
        raise ValueError(f"pred is on {pred.device} but gt on {gt.device}")
    if not (torch.isfinite(pred).all() and torch.isfinite(gt).all()):
        raise ValueError("pred or gt contains non-finite values")
    batched = pred.ndim == 4
    if not batched:
        pred, gt = pred[None], gt[None]
    gt = gt.to(pred.dtype)
    if mask is not None:
        if mask.dtype != torch.bool:
            raise ValueError(f"mask must be a bool tensor (True = evaluate), got {mask.dtype}")
        if mask.ndim == 2:
            mask = mask.expand(pred.shape[0], *mask.shape)
        if mask.shape != pred.shape[:3]:
            raise ValueError(
                f"mask shape {tuple(mask.shape)} does not match images {tuple(pred.shape[:3])}"
            )
        if not mask.flatten(1).any(1).all():
            raise ValueError("mask selects no pixel in at least one image")
        mask = mask.to(pred.device)
    return pred, gt, mask, batched


def psnr(
    pred: torch.Tensor,
    gt: torch.Tensor,
    mask: torch.Tensor | None = None,
    data_range: float = 1.0,
) -> torch.Tensor:
    """Peak signal-to-noise ratio in dB: 10 log10(data_range^2 / MSE); +inf for identical images.

    pred, gt: (H, W, C) or (B, H, W, C); mask: (H, W) or (B, H, W) bool. Returns () or (B,).
    """
    p, g, m, batched = _check(pred, gt, mask)
    se = (p - g).square().mean(-1)  # (B, H, W), channel mean so masked pixels weigh equally
    mse = se.flatten(1).mean(1) if m is None else (se * m).flatten(1).sum(1) / m.flatten(1).sum(1)
    out = 10 * torch.log10(data_range**2 / mse)
    return out if batched else out[0]


def _gaussian_1d(window: int, sigma: float, like: torch.Tensor) -> torch.Tensor:
    x = torch.arange(window, dtype=like.dtype, device=like.device) - (window - 1) / 2
    g = torch.exp(-0.5 * (x / sigma) ** 2)
    return g / g.sum()


def _ssim_maps(
    x: torch.Tensor, y: torch.Tensor, window: int, sigma: float, data_range: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """SSIM and contrast-structure maps over the valid region.

    x, y: (B, C, H, W). Returns two (B, C, H - window + 1, W - window + 1) maps.
    """
    _, c, h, w = x.shape
    if window < 1 or window % 2 == 0:
        raise ValueError(f"window must be a positive odd number of pixels, got {window}")
    if min(h, w) < window:
        raise ValueError(
            f"image of {h}x{w} pixels is smaller than the {window}x{window} SSIM window"
        )
    g = _gaussian_1d(window, sigma, x)
    stack = torch.cat([x, y, x * x, y * y, x * y], dim=1)  # (B, 5C, H, W)
    n = stack.shape[1]
    stack = F.conv2d(stack, g.view(1, 1, 1, -1).expand(n, 1, 1, window), groups=n)
    stack = F.conv2d(stack, g.view(1, 1, -1, 1).expand(n, 1, window, 1), groups=n)
    mx, my, mxx, myy, mxy = stack.split(c, dim=1)
    vx, vy, vxy = mxx - mx * mx, myy - my * my, mxy - mx * my
    c1, c2 = (_K1 * data_range) ** 2, (_K2 * data_range) ** 2
    cs = (2 * vxy + c2) / (vx + vy + c2)
    return (2 * mx * my + c1) / (mx * mx + my * my + c1) * cs, cs


def _masked_mean(
    maps: torch.Tensor, mask: torch.Tensor | None, window: int, where: str = ""
) -> torch.Tensor:
    """(B, C, h, w) valid-region maps -> (B, C) means over the windows centred on masked pixels."""
    if mask is None:
        return maps.flatten(2).mean(-1)
    r = (window - 1) // 2
    m = mask[:, r : mask.shape[1] - r, r : mask.shape[2] - r].to(maps.dtype)[:, None]
    count = m.flatten(2).sum(-1)
    if (count == 0).any():
        raise ValueError(
            f"mask selects no pixel at least {r} pixels away from the image border{where}"
        )
    return (maps * m).flatten(2).sum(-1) / count


def ssim(
    pred: torch.Tensor,
    gt: torch.Tensor,
    window: int = 11,
    sigma: float = 1.5,
    mask: torch.Tensor | None = None,
    data_range: float = 1.0,
) -> torch.Tensor:
    """Structural similarity (Gaussian window, valid region; see the module docstring for masks).

    pred, gt: (H, W, C) or (B, H, W, C), min(H, W) >= window. Returns () or (B,) in [-1, 1].
    """
    p, g, m, batched = _check(pred, gt, mask)
    s, _ = _ssim_maps(p.permute(0, 3, 1, 2), g.permute(0, 3, 1, 2), window, sigma, data_range)
    out = _masked_mean(s, m, window).mean(-1)
    return out if batched else out[0]


def ms_ssim(
    pred: torch.Tensor,
    gt: torch.Tensor,
    window: int = 11,
    sigma: float = 1.5,
    mask: torch.Tensor | None = None,
    data_range: float = 1.0,
    weights: tuple[float, ...] = MS_SSIM_WEIGHTS,
) -> torch.Tensor:
    """Multi-scale SSIM: prod_{j<M} cs_j^w_j * ssim_M^w_M, per channel, then the channel mean.

    Between scales the images are 2x2 average-pooled (an odd last row/column is dropped). As in
    TensorFlow's and pytorch_msssim's versions, negative cs / ssim means are clamped to 0 before the
    fractional powers. pred, gt: (H, W, C) or (B, H, W, C) with min(H, W) >= window * 2^(M-1)
    (176 pixels for the default 5 scales). Returns () or (B,).
    """
    p, g, m, batched = _check(pred, gt, mask)
    scales = len(weights)
    if scales == 0:
        raise ValueError("ms_ssim needs at least one scale weight")
    need = window * 2 ** (scales - 1)
    if min(p.shape[1:3]) < need:
        raise ValueError(
            f"ms_ssim with {scales} scales and a {window}-pixel window needs images of at least "
            f"{need}x{need}, got {p.shape[1]}x{p.shape[2]}"
        )
    x, y = p.permute(0, 3, 1, 2), g.permute(0, 3, 1, 2)
    w = torch.tensor(weights, dtype=x.dtype, device=x.device)
    out = torch.ones(x.shape[:2], dtype=x.dtype, device=x.device)
    for j in range(scales):
        s, cs = _ssim_maps(x, y, window, sigma, data_range)
        term = s if j == scales - 1 else cs
        where = f" at MS-SSIM scale {j + 1} of {scales} ({x.shape[2]}x{x.shape[3]} pixels)"
        out = out * _masked_mean(term, m, window, where).clamp_min(0) ** w[j]
        if j < scales - 1:
            x, y = F.avg_pool2d(x, 2), F.avg_pool2d(y, 2)
            if m is not None:
                m = -F.max_pool2d(-m[:, None].to(x.dtype), 2)[:, 0] > 0.5
    out = out.mean(-1)
    return out if batched else out[0]
