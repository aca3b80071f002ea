"""The loader of the built-in synthetic scene (generated into its cache folder on first use)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from neuv_slam.datasets import register_dataset
from neuv_slam.datasets.base import DatasetError, RawImages, RGBDDataset, read_pose_lines
from neuv_slam.datasets.frame import Intrinsics
from neuv_slam.datasets.synthetic.generator import DEPTH_SCALE, generate_scene

__all__ = ["SyntheticDataset"]


@register_dataset("synthetic")
class SyntheticDataset(RGBDDataset):
    """The built-in scene of `cfg.synthetic`, generated into its cache folder on first use."""

    requires_root = False  # the data lives in data.synthetic.cache_dir, data.root is unused
    default_depth_scale = DEPTH_SCALE

    def _open(self) -> None:
        s = self.cfg.synthetic
        self.root = generate_scene(
            s.seed,
            s.n_frames,
            s.width,
            s.height,
            s.fov_deg,
            s.depth_noise,
            s.hole_fraction,
            s.cache_dir,
        )
        path = self.root / "intrinsics.json"
        try:
            k = json.loads(path.read_text())
            self._k = Intrinsics(
                float(k["fx"]),
                float(k["fy"]),
                float(k["cx"]),
                float(k["cy"]),
                int(k["width"]),
                int(k["height"]),
            )
        except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise DatasetError(f"{path}: expected fx, fy, cx, cy, width, height: {e}") from e
        self._poses = read_pose_lines(self.root / "poses.txt", expected=s.n_frames)

    @property
    def sequence(self) -> str:
        return f"synthetic_seed{self.cfg.synthetic.seed}"

    @property
    def mesh_path(self) -> Path:
        """The GT mesh (PLY, world metres) of the scene."""
        return self.root / "mesh.ply"

    @property
    def has_gt(self) -> bool:
        return True

    def _raw_len(self) -> int:
        return len(self._poses)

    def _raw_intrinsics(self) -> tuple[Intrinsics, str]:
        return self._k, str(self.root / "intrinsics.json")

    def _raw_files(self, raw_i: int) -> dict[str, str]:
        return {"rgb": f"rgb/{raw_i:06d}.png", "depth": f"depth/{raw_i:06d}.png"}

    def _read_images(self, raw_i: int) -> RawImages:
        files = self._raw_files(raw_i)
        return RawImages.read(
            self.root / files["rgb"], self.root / files["depth"], self.depth_scale
        )

    def _raw_pose(self, raw_i: int) -> np.ndarray | None:
        return self._poses[raw_i]
