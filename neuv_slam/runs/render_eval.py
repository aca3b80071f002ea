"""The rendering block of a run's evaluation: the map rendered at the estimated poses, against the input.

Every k-th processed frame (keyframes optionally left out) is rendered at its *estimated* pose and
compared with the input frame: PSNR, SSIM, MS-SSIM, LPIPS (or "unavailable" and why), depth L1;
comparison pictures go to `plots/eval_render_%06d.png` (neuv_slam/runs/evaluate.py runs it).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from neuv_slam.metrics.image import MS_SSIM_WEIGHTS, ms_ssim, psnr, ssim
from neuv_slam.runs.folder import PLOTS
from neuv_slam.runs.inputs import EvalOptions, RunInputs, dataset_frames

__all__ = ["MS_SSIM_WINDOW", "eval_rendering", "save_comparison"]

MS_SSIM_WINDOW = 11


class _Lpips:
    """LPIPS per frame, or None with `status` saying why it is unavailable (never a made-up value)."""

    def __init__(self) -> None:
        self.status = "ok"
        try:
            from neuv_slam.metrics.lpips import LPIPSUnavailable, lpips
        except ImportError as e:
            self.status = f"unavailable: neuv_slam.metrics.lpips cannot be imported ({e})"
            return
        self._fn, self._unavailable = lpips, LPIPSUnavailable

    def __call__(self, pred: torch.Tensor, gt: torch.Tensor) -> float | None:
        if self.status != "ok":
            return None
        try:
            return float(self._fn(pred, gt))
        except self._unavailable as e:
            self.status = f"unavailable: {e}"
            return None


def _as_image(x: Any, name: str, shape: tuple[int, ...]) -> torch.Tensor:
    t = torch.as_tensor(x).detach().to("cpu", torch.float32)
    if tuple(t.shape) != shape:
        raise ValueError(f"render: {name} has shape {tuple(t.shape)}, expected {shape}")
    if not torch.isfinite(t).all():
        raise ValueError(f"render: {name} has non-finite values")
    return t


def _colour_depth(depth: np.ndarray, d_max: float) -> np.ndarray:
    d8 = np.clip(depth / max(d_max, 1e-6) * 255, 0, 255).astype(np.uint8)
    out = cv2.applyColorMap(d8, cv2.COLORMAP_TURBO)
    out[depth <= 0] = 0
    return out


def save_comparison(path: Path, frame, rgb: np.ndarray, depth: np.ndarray, text: str) -> None:
    """2x2 picture: input / rendered colour on top, input / rendered depth (same scale) below."""
    valid = frame.depth[frame.depth > 0]
    d_max = float(np.percentile(valid, 99)) if valid.size else float(depth.max(initial=1.0))
    top = np.concatenate([frame.rgb, np.clip(rgb, 0, 1)], axis=1)
    top = cv2.cvtColor((top * 255 + 0.5).astype(np.uint8), cv2.COLOR_RGB2BGR)
    bottom = np.concatenate([_colour_depth(frame.depth, d_max), _colour_depth(depth, d_max)], 1)
    img = np.concatenate([top, bottom], axis=0)
    scale = max(img.shape[1] / 1200, 0.4)
    for (x, y), label in [
        ((0, 0), "input"),
        ((frame.rgb.shape[1], 0), f"rendered  {text}"),
        ((0, frame.rgb.shape[0]), f"input depth (0-{d_max:.1f} m)"),
        ((frame.rgb.shape[1], frame.rgb.shape[0]), "rendered depth"),
    ]:
        org = (x + 5, y + int(22 * scale))
        cv2.putText(img, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, (255, 255, 255), 2)
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cannot write {path}")


def _lines(
    run_dir: Path, est: np.ndarray, index: np.ndarray, every: int, keyframes: set, skip_kf: bool
) -> list[tuple[int, int]]:
    """(pose line, dataset frame) of every k-th processed frame, keyframes (dataset indices) left
    out with skip_kf."""
    lines = [
        (n, int(index[n]))
        for n in range(0, len(est), every)
        if not (skip_kf and int(index[n]) in keyframes)
    ]
    if not lines:
        raise ValueError(f"{run_dir}: no frame left to render (every {every}, keyframes excluded)")
    return lines


def _frame_row(
    i: int, rgb: torch.Tensor, depth: torch.Tensor, frame, mask_invalid: bool, lpips_fn, big: bool
) -> dict:
    """The metrics of dataset frame i rendered as rgb (H, W, 3) [0, 1] and depth (H, W) metres."""
    gt_rgb = torch.from_numpy(frame.rgb)
    gt_depth = torch.from_numpy(frame.depth)
    valid = gt_depth > 0
    mask = valid if mask_invalid else None
    row = {
        "frame": i,
        "psnr": float(psnr(rgb, gt_rgb, mask=mask)),
        "ssim": float(ssim(rgb, gt_rgb, mask=mask)),
        "ms_ssim": float(ms_ssim(rgb, gt_rgb, mask=mask)) if big else None,
        "depth_l1_cm": float((depth - gt_depth).abs()[valid].mean() * 100) if valid.any() else None,
    }
    pair = (rgb, gt_rgb) if mask is None else (rgb * mask[..., None], gt_rgb * mask[..., None])
    row["lpips"] = lpips_fn(*pair)
    return row


def _protocol(every: int, options: EvalOptions, k) -> str:
    masking = (
        "pixels with invalid input depth excluded (LPIPS: both images zeroed there)"
        if options.mask_invalid_depth
        else "all pixels"
    )
    return (
        f"map rendered at the estimated pose of every k-th processed frame (k = {every}) "
        f"(keyframes {'excluded' if options.no_keyframes else 'included'}), compared with the "
        f"input frame at {k.width}x{k.height}, rendered colour clamped to [0, 1]; {masking}; "
        "mean over frames of per-frame PSNR, SSIM "
        "(11x11 Gaussian, sigma 1.5), MS-SSIM (5 scales), LPIPS (AlexNet); depth L1 (cm) over "
        "pixels with valid input depth"
    )


def eval_rendering(
    run_dir: Path,
    inputs: RunInputs,
    options: EvalOptions,
    stamps: np.ndarray,
    est: np.ndarray,
    load_state: Callable,
) -> dict:
    """The rendering block: per-frame metrics and their means over frames, with the protocol.

    stamps (N,), est (N, 4, 4): the estimated trajectory; load_state(run_dir, device) gives the run's
    map (anything with `render(c2w, intrinsics)` and `keyframe_indices`).
    """
    every = options.every if options.every is not None else inputs.cfg.eval.render_every
    if every < 1:
        raise ValueError(f"--every must be >= 1, got {every}")
    ds = inputs.dataset
    state = load_state(run_dir, options.device)
    keyframes = {int(k) for k in state.keyframe_indices}
    index = dataset_frames(run_dir, stamps, ds)
    lines = _lines(run_dir, est, index, every, keyframes, options.no_keyframes)
    frames = [i for _, i in lines]
    lpips_fn = _Lpips()
    k = ds.intrinsics
    big_enough = min(k.height, k.width) >= MS_SSIM_WINDOW * 2 ** (len(MS_SSIM_WEIGHTS) - 1)
    n_img = len(frames) if options.images < 0 else options.images
    picks = (
        set(np.linspace(0, len(frames) - 1, n_img).round().astype(int).tolist()) if n_img else set()
    )
    per_frame = []
    for n, (line, i) in enumerate(lines):
        frame = ds[i]
        with torch.no_grad():
            rgb, depth = state.render(torch.as_tensor(est[line], dtype=torch.float32), k)
        rgb = _as_image(rgb, "rgb", (k.height, k.width, 3)).clamp(0, 1)
        depth = _as_image(depth, "depth", (k.height, k.width))
        row = _frame_row(i, rgb, depth, frame, options.mask_invalid_depth, lpips_fn, big_enough)
        per_frame.append(row)
        if n in picks:
            path = run_dir / PLOTS / f"eval_render_{i:06d}.png"
            text = f"frame {i}  PSNR {row['psnr']:.2f} dB"
            save_comparison(path, frame, rgb.numpy(), depth.numpy(), text)

    return _summary(per_frame, frames, every, options, k, big_enough, lpips_fn.status)


def _summary(
    per_frame: list[dict],
    frames: list[int],
    every: int,
    options: EvalOptions,
    k,
    big: bool,
    lp: str,
) -> dict:
    """The rendering block: means over frames of the per-frame rows, and how they were measured."""

    def mean(key: str) -> float | None:
        vals = [r[key] for r in per_frame if r[key] is not None]
        return float(np.mean(vals)) if vals else None

    return {
        "psnr": mean("psnr"),
        "ssim": mean("ssim"),
        "ms_ssim": mean("ms_ssim"),
        "lpips": mean("lpips"),
        "depth_l1_cm": mean("depth_l1_cm"),
        "ms_ssim_status": "ok"
        if big
        else f"unavailable: images of {k.width}x{k.height} are too small",
        "lpips_status": lp,
        "every": every,
        "keyframes": "excluded" if options.no_keyframes else "included",
        "mask_invalid_depth": bool(options.mask_invalid_depth),
        "frames": frames,
        "n_frames": len(frames),
        "per_frame": per_frame,
        "protocol": _protocol(every, options, k),
    }
