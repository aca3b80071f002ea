"""ScanNet as exported by its SensReader: color/N.jpg, depth/N.png, pose/N.txt, intrinsic/*.txt.

Both common layouts are accepted: those folders directly under data.root, or under data.root/frames/
(NICE-SLAM's layout). Depth is 640x480 in millimetres; the 1296x968 colour is resized to the depth
resolution (INTER_AREA) and the depth camera's intrinsics (intrinsic_depth.txt) describe both, as in
NICE-SLAM and Vox-Fusion. ScanNet marks frames without tracking with `-inf` poses: those are None;
every other pose must be a rigid transform (all are read and checked when the sequence is opened).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from neuv_slam.datasets import register_dataset
from neuv_slam.datasets.base import (
    DatasetError,
    RawImages,
    RGBDDataset,
    check_rigid,
    read_depth,
    read_rgb,
    read_text,
)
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
                for line in read_text(path).split("\n")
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
        self._poses = (
            [self._read_pose(i) for i in range(self._n)] if (base / "pose").is_dir() else None
        )

    def _read_pose(self, raw_i: int) -> np.ndarray | None:
        path = self._base / "pose" / f"{raw_i}.txt"
        pose = read_matrix(path)
        return check_rigid(pose, str(path)) if np.isfinite(pose).all() else None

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

    def _raw_files(self, raw_i: int) -> dict[str, str]:
        base = self._base.relative_to(self.root)
        return {
            "rgb": (base / "color" / f"{raw_i}.jpg").as_posix(),
            "depth": (base / "depth" / f"{raw_i}.png").as_posix(),
        }

    def _read_images(self, raw_i: int) -> RawImages:
        files = self._raw_files(raw_i)
        rgb_path, depth_path = self.root / files["rgb"], self.root / files["depth"]
        rgb = read_rgb(rgb_path)
        depth = read_depth(depth_path, self.depth_scale)
        rgb = cv2.resize(rgb, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_AREA)
        return RawImages(rgb, depth, str(rgb_path), str(depth_path))

    def _raw_pose(self, raw_i: int) -> np.ndarray | None:
        return None if self._poses is None else self._poses[raw_i]

    @property
    def has_gt(self) -> bool:
        return self._poses is not None
