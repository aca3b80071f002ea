"""The one frame type every dataset yields (conventions: docs/conventions.md, section 1)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Frame", "Intrinsics"]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (floats, never rounded) and the image size they belong to."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def downscaled(self, k: int) -> Intrinsics:
        """Intrinsics of the image shrunk by the integer factor k (pixel-centre convention)."""
        return Intrinsics(
            self.fx / k,
            self.fy / k,
            (self.cx + 0.5) / k - 0.5,
            (self.cy + 0.5) / k - 0.5,
            self.width // k,
            self.height // k,
        )

    def shrink_factor(self, max_width: int) -> int:
        """An integer factor that shrinks the image to at most max_width px wide: the smallest
        one, raised to the next that divides both sides (so that ``downscaled`` describes whole
        pixels) if one lies within twice it. Else the smallest, and ``downscaled`` drops the last
        partial block: sizes like 1241 x 376 have no common divisor at all."""
        least = max(1, -(-self.width // max_width))
        for factor in range(least, 2 * least + 1):
            if self.width % factor == 0 and self.height % factor == 0:
                return factor
        return least

    def matrix(self) -> np.ndarray:
        """(3, 3) float64 camera matrix K."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)


@dataclass
class Frame:
    """One RGB-D frame.

    rgb: (H, W, 3) float32 in [0, 1]; depth: (H, W) float32 z-depth metres, 0 = invalid;
    c2w_gt: (4, 4) float64 camera-to-world (OpenCV axes) or None where ground truth is missing or non-finite;
    timestamp: seconds where the dataset has them, else the frame index as float (the colour image's
    time); depth_timestamp: the depth image's time, equal to timestamp where the two are taken
    together (TUM pairs unsynchronised images up to data.max_time_diff apart).
    """

    index: int
    timestamp: float
    depth_timestamp: float
    rgb: np.ndarray
    depth: np.ndarray
    c2w_gt: np.ndarray | None
    intrinsics: Intrinsics
