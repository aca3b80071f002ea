"""Replica as rendered by NICE-SLAM: results/frame%06d.jpg, results/depth%06d.png, traj.txt.

traj.txt holds one camera-to-world 4x4 per line (16 floats, row-major, OpenCV axes): no conversion.
Intrinsics come from the config (configs/replica/replica.yaml) or from cam_params.json, which the
NICE-SLAM download keeps one folder above the scenes; the image size comes from cam_params.json or,
without it, from the first depth image.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import cv2
import numpy as np

from neuv_slam.datasets import register_dataset
from neuv_slam.datasets.base import (
    DatasetError,
    RawImages,
    RGBDDataset,
    read_pose_lines,
    read_text,
)
from neuv_slam.datasets.frame import Intrinsics

__all__ = ["ReplicaDataset"]

_FRAME_RE = re.compile(r"^frame(\d+)\.jpg$")


@register_dataset("replica")
class ReplicaDataset(RGBDDataset):
    """Replica (NICE-SLAM layout); depth / 6553.5 unless data.depth_scale says otherwise."""

    default_depth_scale = 6553.5

    def _open(self) -> None:
        results = self.root / "results"
        if not results.is_dir():
            raise DatasetError(f"missing folder {results} (expected NICE-SLAM's Replica layout)")
        numbers = sorted(
            int(m.group(1)) for p in results.iterdir() if (m := _FRAME_RE.match(p.name))
        )
        if not numbers:
            raise DatasetError(f"no results/frame*.jpg images in {results}")
        if numbers != list(range(len(numbers))):
            missing = next(
                i for i in range(len(numbers) + 1) if i >= len(numbers) or numbers[i] != i
            )
            raise DatasetError(f"missing image file: {self._rgb_path(missing)}")
        self._n = len(numbers)
        for i in range(self._n):
            if not self._depth_path(i).is_file():
                raise DatasetError(f"missing depth file: {self._depth_path(i)}")
        self._poses = read_pose_lines(self.root / "traj.txt", expected=self._n)
        self._cam = self._read_cam_params()

    def _rgb_path(self, i: int) -> Path:
        return self.root / "results" / f"frame{i:06d}.jpg"

    def _depth_path(self, i: int) -> Path:
        return self.root / "results" / f"depth{i:06d}.png"

    def _read_cam_params(self) -> tuple[dict, Path] | None:
        for path in (self.root / "cam_params.json", self.root.parent / "cam_params.json"):
            if path.is_file():
                try:
                    cam = json.loads(read_text(path))["camera"]
                except (json.JSONDecodeError, KeyError, TypeError) as e:
                    raise DatasetError(
                        f"{path}: expected {{'camera': {{w, h, fx, ...}}}}: {e}"
                    ) from e
                if self.cfg.depth_scale is None and "scale" in cam:
                    self.depth_scale = float(cam["scale"])
                return cam, path
        return None

    def _raw_len(self) -> int:
        return self._n

    def _raw_intrinsics(self) -> tuple[Intrinsics, str]:
        if self._cam is not None:
            cam, path = self._cam
            try:
                k = Intrinsics(
                    *(float(cam[key]) for key in ("fx", "fy", "cx", "cy")),
                    int(cam["w"]),
                    int(cam["h"]),
                )
            except (KeyError, TypeError, ValueError) as e:
                raise DatasetError(f"{path}: needs numeric w, h, fx, fy, cx, cy: {e}") from e
            return k, str(path)
        c = self.cfg
        if None in (c.fx, c.fy, c.cx, c.cy):
            raise DatasetError(
                f"no cam_params.json next to {self.root}: set data.fx, data.fy, data.cx, data.cy"
            )
        first = cv2.imread(str(self._depth_path(0)), cv2.IMREAD_UNCHANGED)
        if first is None:
            raise DatasetError(
                f"cannot decode depth image (corrupt or unsupported format): {self._depth_path(0)}"
            )
        h, w = first.shape[:2]
        return Intrinsics(c.fx, c.fy, c.cx, c.cy, w, h), "the config (data.fx/fy/cx/cy)"

    def _raw_files(self, raw_i: int) -> dict[str, str]:
        return {
            "rgb": self._rgb_path(raw_i).relative_to(self.root).as_posix(),
            "depth": self._depth_path(raw_i).relative_to(self.root).as_posix(),
        }

    def _read_images(self, raw_i: int) -> RawImages:
        rgb_path, depth_path = self._rgb_path(raw_i), self._depth_path(raw_i)
        return RawImages.read(rgb_path, depth_path, self.depth_scale)

    def _raw_pose(self, raw_i: int) -> np.ndarray | None:
        return self._poses[raw_i]

    @property
    def has_gt(self) -> bool:
        return True
