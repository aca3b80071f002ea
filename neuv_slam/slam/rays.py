"""Frames on the compute device and the rays the tracker and mapper draw from them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from neuv_slam.datasets.frame import Frame, Intrinsics
from neuv_slam.geometry import pixel_rays
from neuv_slam.map.allocation import edge_mask

__all__ = [
    "FrameData",
    "RayBatch",
    "concat_rays",
    "draw_pixels",
    "frame_to_device",
    "make_rays",
    "pixel_pool",
    "sample_pixels",
]


@dataclass
class FrameData:
    """A frame as tensors on one device.

    rgb: (H, W, 3) float32 [0, 1]; depth: (H, W) float32 z-depth metres, 0 = invalid;
    edge: (H, W) bool Canny edges of the RGB, None for a frame made to be tracked only;
    c2w_gt: (4, 4) float32 or None.
    """

    index: int
    timestamp: float
    depth_timestamp: float
    rgb: torch.Tensor
    depth: torch.Tensor
    edge: torch.Tensor | None
    c2w_gt: torch.Tensor | None
    intrinsics: Intrinsics

    @property
    def valid(self) -> torch.Tensor:
        return self.depth > 0


@dataclass
class RayBatch:
    """Rays through sampled pixels.

    rays_o, rays_d: (N, 3) world origin (metres) and unit direction; t_gt: (N,) observed distance
    along the ray (metres, 0 = invalid); z_per_t: (N,) camera z per metre of ray; rgb_gt: (N, 3).
    """

    rays_o: torch.Tensor
    rays_d: torch.Tensor
    t_gt: torch.Tensor
    z_per_t: torch.Tensor
    rgb_gt: torch.Tensor


def concat_rays(batches: list[RayBatch]) -> RayBatch:
    """One batch of the rays of all `batches`, in order."""
    return RayBatch(
        *(torch.cat([getattr(b, f) for b in batches]) for f in RayBatch.__dataclass_fields__)
    )


def frame_to_device(
    frame: Frame,
    device: torch.device | str,
    canny_low: float,
    canny_high: float,
    edges: bool = True,
) -> FrameData:
    """Move a dataset frame to `device` and compute its Canny edge map (thresholds in 8-bit grey
    levels); edges=False leaves `edge` None, for a frame that is only tracked (only integration
    reads the edges)."""
    if not np.isfinite(frame.depth).all() or not np.isfinite(frame.rgb).all():
        raise ValueError(f"frame {frame.index}: non-finite values in rgb or depth")
    c2w = None
    if frame.c2w_gt is not None:
        c2w = torch.as_tensor(frame.c2w_gt, dtype=torch.float32, device=device)
    return FrameData(
        index=frame.index,
        timestamp=frame.timestamp,
        depth_timestamp=frame.depth_timestamp,
        rgb=torch.as_tensor(frame.rgb, dtype=torch.float32, device=device),
        depth=torch.as_tensor(frame.depth, dtype=torch.float32, device=device),
        edge=torch.as_tensor(edge_mask(frame.rgb, canny_low, canny_high), device=device)
        if edges
        else None,
        c2w_gt=c2w,
        intrinsics=frame.intrinsics,
    )


def pixel_pool(valid: torch.Tensor, border: int) -> torch.Tensor:
    """Flat indices (P,) int64 (row * W + column) of the valid pixels at least `border` px from the
    edge (border capped at a quarter of the image's smaller side). valid: (H, W) bool.

    A frame's pool is the same for every draw from it: the mapper builds it once per mapping step
    (the scan of a VGA mask cost 1 ms of every iteration)."""
    h, w = valid.shape
    mask = valid.clone()
    # A border meant for VGA-sized frames would swallow a thumbnail: cap it at a quarter of the side.
    border = min(border, min(h, w) // 4)
    if border > 0:
        mask[:border] = False
        mask[h - border :] = False
        mask[:, :border] = False
        mask[:, w - border :] = False
    idx = mask.reshape(-1).nonzero().squeeze(1)
    if idx.numel() == 0:
        raise ValueError("no pixel with valid depth to sample rays from")
    return idx


def draw_pixels(
    pool: torch.Tensor, width: int, n: int, generator: torch.Generator | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """n pixels drawn uniformly (with replacement) from a pixel_pool of an image `width` px wide.
    Returns u (n,), v (n,) int64 column and row."""
    pick = torch.randint(pool.numel(), (n,), generator=generator, device="cpu").to(pool.device)
    flat = pool[pick]
    return flat % width, flat // width


def sample_pixels(
    valid: torch.Tensor, n: int, border: int, generator: torch.Generator | None
) -> tuple[torch.Tensor, torch.Tensor]:
    """draw_pixels from the pixel_pool of valid (H, W) bool and border: u (n,), v (n,) int64."""
    return draw_pixels(pixel_pool(valid, border), valid.shape[1], n, generator)


def make_rays(frame: FrameData, u: torch.Tensor, v: torch.Tensor, c2w: torch.Tensor) -> RayBatch:
    """Rays of `frame` through pixels (u, v) for the camera pose c2w (4, 4) (differentiable)."""
    k = frame.intrinsics
    rays_o, rays_d, z_per_t = pixel_rays(u, v, k.fx, k.fy, k.cx, k.cy, c2w)
    t_gt = frame.depth[v, u] / z_per_t
    return RayBatch(rays_o, rays_d, t_gt, z_per_t, frame.rgb[v, u])
