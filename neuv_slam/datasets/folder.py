"""A plain folder of your own RGB-D frames (format in README.md, "Your own data").

    root/rgb/<name>.png|.jpg      colour, any size (all frames the same)
    root/depth/<name>.png         single-channel depth, metres = value / depth_scale, 0 = invalid
    root/intrinsics.yaml          fx, fy, cx, cy (pixels), depth_scale; optional distortion
    root/poses.txt                optional: one camera-to-world 4x4 per line (16 numbers, row-major,
                                  OpenCV axes x right, y down, z forward); a row of nan = unknown
    root/timestamps.txt           optional: one line per frame, the colour image's time in seconds,
                                  optionally followed by the depth image's (else the frame index)

Colour and depth are paired by file name (without extension) and ordered naturally (the numbers in
a name compared as numbers: frame_2 before frame_10). Every name must follow the sequence's naming
(the same text around its numbers, e.g. frame_<n>); a stray file such as thumb.png among them is an
error, as is a .png and a .jpg of the same frame. `frame_files(i)` gives the files of frame i.
"""

from __future__ import annotations

import math
import re
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
import yaml

from neuv_slam.datasets import register_dataset
from neuv_slam.datasets.base import (
    DatasetError,
    RawImages,
    RGBDDataset,
    read_pose_lines,
    read_text,
)
from neuv_slam.datasets.frame import Intrinsics
from neuv_slam.typed_yaml import describe_yaml_error

__all__ = ["FolderDataset", "natural_key"]

_RGB_SUFFIXES = (".png", ".jpg", ".jpeg")
_REQUIRED = ("fx", "fy", "cx", "cy", "depth_scale")
_OPTIONAL = ("distortion",)
_NUMBER = re.compile(r"(\d+)", re.ASCII)
_STRAY_SHOWN = 5  # stray names listed in the error


def natural_key(name: str) -> tuple:
    """Sort key comparing the digit runs of `name` as integers ("f2" < "f10")."""
    # re.split alternates text and digit runs (text first), so equal positions hold the same type.
    return tuple(int(p) if i % 2 else p for i, p in enumerate(_NUMBER.split(name)))


def _frames(folder: Path, suffixes: tuple[str, ...]) -> dict[str, Path]:
    """The images in folder by stem; DatasetError for two images of one stem or stray names."""
    frames: dict[str, Path] = {}
    for p in sorted(folder.iterdir()):
        if p.suffix.lower() not in suffixes:
            continue
        if p.stem in frames:
            raise DatasetError(
                f"ambiguous frame {p.stem!r}: both {frames[p.stem]} and {p} exist "
                "(expected one image per frame name)"
            )
        frames[p.stem] = p
    patterns = {stem: _NUMBER.sub("<n>", stem) for stem in frames}
    counts = Counter(patterns.values())
    if len(counts) > 1:
        naming, _ = counts.most_common(1)[0]
        stray = sorted(
            (frames[s].name for s, pat in patterns.items() if pat != naming), key=natural_key
        )
        shown = ", ".join(stray[:_STRAY_SHOWN]) + (", ..." if len(stray) > _STRAY_SHOWN else "")
        raise DatasetError(
            f"{folder}: {len(stray)} file(s) do not follow the sequence's naming {naming!r} "
            f"(<n> = frame number): {shown}; remove or rename them"
        )
    return frames


def _read_stamps(path: Path, expected: int) -> np.ndarray:
    """(N, 2) float64 seconds, colour and depth time per frame, from timestamps.txt."""
    rows = []
    for n, line in enumerate(read_text(path).splitlines(), 1):
        if not line.strip():
            continue
        try:
            values = [float(x) for x in line.split()]
        except ValueError:
            values = []
        if len(values) not in (1, 2) or not np.isfinite(values).all():
            raise DatasetError(
                f"{path}:{n}: expected 'colour_time [depth_time]' (seconds), got {line!r}"
            )
        rows.append(values if len(values) == 2 else values * 2)  # one time: taken together
    if len(rows) != expected:
        raise DatasetError(f"{path}: has {len(rows)} lines but the sequence has {expected} frames")
    return np.array(rows, dtype=np.float64)


@register_dataset("folder")
class FolderDataset(RGBDDataset):
    """Your own RGB-D frames in the folder format above."""

    def _open(self) -> None:
        for sub in ("rgb", "depth"):
            if not (self.root / sub).is_dir():
                raise DatasetError(
                    f"missing folder {self.root / sub} (see README: own data format)"
                )
        rgb = _frames(self.root / "rgb", _RGB_SUFFIXES)
        depth = _frames(self.root / "depth", (".png",))
        if not rgb:
            raise DatasetError(f"no .png/.jpg images in {self.root / 'rgb'}")
        for stem in sorted(rgb.keys() ^ depth.keys()):
            where = "depth" if stem in rgb else "rgb"
            raise DatasetError(f"missing image file: {self.root / where / stem}.* (pair of {stem})")
        names = sorted(rgb, key=natural_key)
        self._rgb = [rgb[s] for s in names]
        self._depth = [depth[s] for s in names]
        self._meta = self._read_intrinsics_file()
        if self.cfg.depth_scale is None:
            self.depth_scale = self._meta["depth_scale"]
        poses_path = self.root / "poses.txt"
        self._poses = read_pose_lines(poses_path, len(names)) if poses_path.is_file() else None
        stamps_path = self.root / "timestamps.txt"
        self._stamps = _read_stamps(stamps_path, len(names)) if stamps_path.is_file() else None

    def _read_intrinsics_file(self) -> dict:
        path = self.root / "intrinsics.yaml"
        if not path.is_file():
            raise DatasetError(f"missing intrinsics file: {path} (needs {', '.join(_REQUIRED)})")
        try:
            meta = yaml.safe_load(read_text(path))
        except yaml.YAMLError as e:
            raise DatasetError(f"{path}: invalid YAML: {describe_yaml_error(e)}") from e
        if not isinstance(meta, dict):
            raise DatasetError(f"{path}: expected a mapping with {', '.join(_REQUIRED)}")
        unknown = sorted(set(meta) - set(_REQUIRED) - set(_OPTIONAL))
        if unknown:
            raise DatasetError(
                f"{path}: unknown key {unknown[0]!r}; valid keys: {', '.join(_REQUIRED + _OPTIONAL)}"
            )
        for key in _REQUIRED:
            value = meta.get(key)
            if isinstance(value, str):  # PyYAML reads exponents without a dot as strings
                try:
                    value = float(value)
                except ValueError:
                    pass
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise DatasetError(f"{path}: {key} must be a number, got {value!r}")
            meta[key] = float(value)
        dist = meta.get("distortion")
        if dist is not None and not (
            isinstance(dist, list)
            and len(dist) in (4, 5, 8)
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in dist)
        ):
            raise DatasetError(f"{path}: distortion must be 4, 5 or 8 numbers, got {dist!r}")
        if not math.isfinite(meta["depth_scale"]) or meta["depth_scale"] <= 0:
            raise DatasetError(
                f"{path}: depth_scale must be finite and > 0, got {meta['depth_scale']}"
            )
        return meta

    def _raw_len(self) -> int:
        return len(self._rgb)

    def _raw_intrinsics(self) -> tuple[Intrinsics, str]:
        img = cv2.imread(str(self._depth[0]), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise DatasetError(
                f"cannot decode depth image (corrupt or unsupported format): {self._depth[0]}"
            )
        h, w = img.shape[:2]
        m = self._meta
        return Intrinsics(m["fx"], m["fy"], m["cx"], m["cy"], w, h), str(
            self.root / "intrinsics.yaml"
        )

    def _raw_distortion(self) -> list[float] | None:
        return self._meta.get("distortion")

    def _raw_files(self, raw_i: int) -> dict[str, str]:
        return {
            "rgb": self._rgb[raw_i].relative_to(self.root).as_posix(),
            "depth": self._depth[raw_i].relative_to(self.root).as_posix(),
        }

    def _read_images(self, raw_i: int) -> RawImages:
        rgb_path, depth_path = self._rgb[raw_i], self._depth[raw_i]
        return RawImages.read(rgb_path, depth_path, self.depth_scale)

    def _raw_pose(self, raw_i: int) -> np.ndarray | None:
        return None if self._poses is None else self._poses[raw_i]

    def _raw_timestamp(self, raw_i: int) -> float:
        return float(raw_i) if self._stamps is None else float(self._stamps[raw_i, 0])

    def _raw_depth_timestamp(self, raw_i: int) -> float:
        return float(raw_i) if self._stamps is None else float(self._stamps[raw_i, 1])

    @property
    def has_gt(self) -> bool:
        return self._poses is not None
