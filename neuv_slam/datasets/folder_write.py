"""Write any dataset's frames in the own-folder layout (datasets/folder.py), so that the folder
loader reads the same frames back: `python -m neuv_slam.convert` (neuv_slam/convert.py).

The frames are written as the source loader yields them under its config: sliced, undistorted,
cropped, downscaled and cut at data.max_depth. Colour becomes 8-bit PNG (exact for 8-bit sources;
float colour is rounded to 1/255), depth 16-bit PNG at the source's depth_scale (exact for 16-bit
sources; metric float depth is rounded to 1 / depth_scale m, and depth beyond 65535 / depth_scale
becomes 0 = invalid, counted in the result). intrinsics.yaml holds the frames' intrinsics and the
distortion coefficients that still apply to them (none once undistorted); poses.txt the ground
truth (a row of nan where missing); timestamps.txt the colour and depth times.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import yaml

from neuv_slam.datasets.base import DatasetError, RGBDDataset

__all__ = ["write_folder"]

_DEPTH_MAX = np.iinfo(np.uint16).max


def _frame_files(out: Path, i: int, rgb: np.ndarray, depth: np.ndarray, scale: float) -> int:
    """rgb/ and depth/ PNGs of frame i; returns the number of depth pixels out of 16-bit range."""
    rgb8 = np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8)
    raw = np.rint(depth.astype(np.float64) * scale)
    over = raw > _DEPTH_MAX
    raw[over] = 0
    for path, img in (
        (out / "rgb" / f"{i:06d}.png", cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR)),
        (out / "depth" / f"{i:06d}.png", raw.astype(np.uint16)),
    ):
        if not cv2.imwrite(str(path), img):
            raise DatasetError(f"cannot write {path}")
    return int(over.sum())


def _pose_line(c2w: np.ndarray | None) -> str:
    # %.17g: the float64 values read back bit for bit.
    return " ".join(["nan"] * 16 if c2w is None else (f"{x:.17g}" for x in c2w.reshape(-1)))


def write_folder(
    dataset: RGBDDataset, out: Path, progress: Callable[[int], None] | None = None
) -> int:
    """The dataset's frames into the empty or new folder out; returns depth pixels dropped (over
    65535 / depth_scale). progress(i) is called after each frame."""
    for sub in ("rgb", "depth"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    scale = float(dataset.depth_scale)
    k = dataset.intrinsics
    meta: dict = {"fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy, "depth_scale": scale}
    if dataset.distortion is not None:
        meta["distortion"] = dataset.distortion
    (out / "intrinsics.yaml").write_text(yaml.safe_dump(meta, sort_keys=False))
    dropped, poses, stamps = 0, [], []
    for frame in dataset.frames(dataset.cfg.prefetch):
        dropped += _frame_files(out, frame.index, frame.rgb, frame.depth, scale)
        poses.append(_pose_line(frame.c2w_gt))
        stamps.append(f"{frame.timestamp!r} {frame.depth_timestamp!r}")
        if progress is not None:
            progress(frame.index)
    if dataset.has_gt:
        (out / "poses.txt").write_text("\n".join(poses) + "\n")
    (out / "timestamps.txt").write_text("\n".join(stamps) + "\n")
    return dropped
