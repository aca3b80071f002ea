"""ScanNet as exported by its SensReader: color/N.jpg, depth/N.png, pose/N.txt, intrinsic/*.txt.

Both common layouts are accepted: those folders directly under data.root, or under data.root/frames/
(NICE-SLAM's layout). Depth is 640x480 in millimetres; the 1296x968 colour is resized to the depth
resolution (INTER_AREA) and the depth camera's intrinsics (intrinsic_depth.txt) describe both, as in
NICE-SLAM and Vox-Fusion. ScanNet marks frames without tracking with `-inf` poses: those are None.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from neuv_slam.datasets import register_dataset
from neuv_slam.datasets.base import DatasetError, RawImages, RGBDDataset, read_depth, read_rgb
from neuv_slam.datasets.frame import Intrinsics

__all__ = ["ScanNetDataset", "read_matrix"]


def read_matrix(path: Path) -> np.ndarray:
    """A 4x4 matrix written as 4 lines of 4 numbers (ScanNet pose and intrinsic files); may be inf."""
    if not path.is_file():
        raise DatasetError(f"missing file: {path}")
    try:
        m = np.array(
            [
                [float(x) for x in line.split()]
                for line in path.read_text().split("\n")
                if line.strip()
            ]
        )
    except ValueError:
        raise DatasetError(f"{path}: expected a 4x4 matrix of numbers") from None
    if m.shape != (4, 4):
        raise DatasetError(f"{path}: expected a 4x4 matrix, got shape {m.shape}")
    return m


def _numbered(folder: Path, suffix: str) -> dict[int, Path]:
    """Files `<int><suffix>` in folder, keyed by their number."""
    return {int(p.stem): p for p in folder.glob(f"*{suffix}") if p.stem.isdigit()}


@register_dataset("scannet")
class ScanNetDataset(RGBDDataset):
    """ScanNet (SensReader export); depth / 1000 unless data.depth_scale says otherwise."""

    default_depth_scale = 1000.0

    def _open(self) -> None:
        base = self.root / "frames" if (self.root / "frames" / "color").is_dir() else self.root
        for sub in ("color", "depth"):
            if not (base / sub).is_dir():
                raise DatasetError(
                    f"missing folder {base / sub} (expected ScanNet's color/ depth/ pose/ intrinsic/, "
                    "directly or under frames/)"
                )
        self._base = base
        colors = _numbered(base / "color", ".jpg")
        depths = _numbered(base / "depth", ".png")
        if not colors:
            raise DatasetError(f"no color/*.jpg images in {base}")
        self._n = max(colors) + 1
        for i in range(self._n):
            if i not in colors:
                raise DatasetError(f"missing image file: {base / 'color' / f'{i}.jpg'}")
            if i not in depths:
                raise DatasetError(f"missing depth file: {base / 'depth' / f'{i}.png'}")
        self._has_pose = (base / "pose").is_dir()

    def _raw_len(self) -> int:
        return self._n

    def _raw_intrinsics(self) -> tuple[Intrinsics, str]:
        first = self._base / "depth" / "0.png"
        img = cv2.imread(str(first), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise DatasetError(
                f"cannot decode depth image (corrupt or unsupported format): {first}"
            )
        h, w = img.shape[:2]
        c = self.cfg
        if None not in (c.fx, c.fy, c.cx, c.cy):
            return Intrinsics(c.fx, c.fy, c.cx, c.cy, w, h), "the config (data.fx/fy/cx/cy)"
        path = self._base / "intrinsic" / "intrinsic_depth.txt"
        if not path.is_file():
            raise DatasetError(
                f"missing intrinsics file: {path} (or set data.fx, data.fy, data.cx, data.cy)"
            )
        K = read_matrix(path)
        return Intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], w, h), str(path)

    def _read_images(self, raw_i: int) -> RawImages:
        rgb_path = self._base / "color" / f"{raw_i}.jpg"
        depth_path = self._base / "depth" / f"{raw_i}.png"
        rgb = read_rgb(rgb_path)
        depth = read_depth(depth_path, self.depth_scale)
        rgb = cv2.resize(rgb, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_AREA)
        return RawImages(rgb, depth, str(rgb_path), str(depth_path))

    def _raw_pose(self, raw_i: int) -> np.ndarray | None:
        if not self._has_pose:
            return None
        pose = read_matrix(self._base / "pose" / f"{raw_i}.txt")
        return pose if np.isfinite(pose).all() else None

    @property
    def has_gt(self) -> bool:
        return self._has_pose
