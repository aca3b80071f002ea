"""Per-frame inputs of hashMV allocation: the Canny edge mask and the back-projected world points."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from neuv_slam.geometry import backproject_pixels, transform_points

__all__ = ["edge_mask", "frame_points"]


def edge_mask(
    rgb: np.ndarray | torch.Tensor, low: float = 30, high: float = 60
) -> np.ndarray | torch.Tensor:
    """Canny edges of an RGB frame.

    rgb: (H, W, 3) float in [0, 1] (numpy array or tensor); low, high: Canny hysteresis thresholds on the
    8-bit grey image (the paper's best: 30 / 60). Returns (H, W) bool, True on edge pixels, of the input's
    kind (a tensor comes back on the input's device).
    """
    is_tensor = isinstance(rgb, torch.Tensor)
    arr = rgb.detach().cpu().numpy() if is_tensor else np.asarray(rgb)
    if arr.ndim != 3 or arr.shape[2] != 3 or not np.issubdtype(arr.dtype, np.floating):
        raise ValueError(
            f"edge_mask: expected (H, W, 3) float RGB in [0, 1], got shape {arr.shape} dtype {arr.dtype}"
        )
    if not np.isfinite(arr).all() or arr.min(initial=0.0) < 0.0 or arr.max(initial=0.0) > 1.0:
        raise ValueError("edge_mask: RGB values must be finite and in [0, 1]")
    if not 0 <= low <= high:
        raise ValueError(f"edge_mask: need 0 <= low <= high, got low={low} high={high}")
    rgb8 = np.ascontiguousarray(np.round(arr * 255.0).astype(np.uint8))
    gray = cv2.cvtColor(rgb8, cv2.COLOR_RGB2GRAY)
    edges = cv2.Canny(gray, float(low), float(high)) > 0
    return torch.from_numpy(edges).to(rgb.device) if is_tensor else edges


def frame_points(
    depth: torch.Tensor,
    edge: torch.Tensor | np.ndarray,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    c2w: torch.Tensor,
    stride: int = 1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """World points of a depth frame for allocation.

    depth: (H, W) z-depth metres, 0 = invalid; edge: (H, W) bool edge mask; fx, fy, cx, cy: pixels;
    c2w: (4, 4) camera-to-world, OpenCV axes (cast to depth's dtype and device); stride: keep pixels whose
    row and column are multiples of stride, plus every edge pixel.
    Returns points (N, 3) world metres in depth's dtype and is_edge (N,) bool, row-major pixel order,
    valid-depth pixels only.
    """
    if depth.dim() != 2 or not depth.is_floating_point():
        raise ValueError(
            f"frame_points: depth must be (H, W) float metres, got shape {tuple(depth.shape)} "
            f"dtype {depth.dtype}"
        )
    edge = torch.as_tensor(edge, device=depth.device)
    if edge.shape != depth.shape or edge.dtype != torch.bool:
        raise ValueError(
            f"frame_points: edge must be {tuple(depth.shape)} bool like depth, got shape "
            f"{tuple(edge.shape)} dtype {edge.dtype}"
        )
    if tuple(c2w.shape) != (4, 4):
        raise ValueError(f"frame_points: c2w must be (4, 4), got {tuple(c2w.shape)}")
    if not (isinstance(stride, int) and stride >= 1):
        raise ValueError(f"frame_points: stride must be an integer >= 1, got {stride}")
    if not bool(torch.isfinite(depth).all()) or bool((depth < 0).any()):
        raise ValueError("frame_points: depth must be finite and >= 0 (0 marks invalid pixels)")
    h, w = depth.shape
    rows = torch.arange(h, device=depth.device) % stride == 0
    cols = torch.arange(w, device=depth.device) % stride == 0
    keep = ((rows[:, None] & cols[None, :]) | edge) & (depth > 0)
    # Only the kept pixels (row-major, as the mask orders them): 3x faster at a stride of 8 than
    # back-projecting the whole image, and the same values (backproject_depth's formula).
    v, u = torch.nonzero(keep, as_tuple=True)
    cam = backproject_pixels(u, v, depth[v, u], fx, fy, cx, cy)
    world = transform_points(c2w.to(device=depth.device, dtype=depth.dtype), cam)
    return world, edge[keep]
