"""The checked readers every loader shares: images, text, pose lines. Each turns a bad file into a
`DatasetError` that names it and says what was expected."""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np

__all__ = [
    "RIGID_TOL",
    "DatasetError",
    "RawImages",
    "check_depth",
    "check_rigid",
    "decode_rgb",
    "read_depth",
    "read_pose_lines",
    "read_rgb",
    "read_text",
]

# Poses are read from text with 6-9 significant digits; 1e-4 would refuse some real exports.
RIGID_TOL = 1e-3


class DatasetError(ValueError):
    """A dataset folder, index file or image is missing, malformed or inconsistent."""


class RawImages(NamedTuple):
    """One raw frame as a loader reads it.

    rgb: (H, W, 3) uint8 RGB, or float32 in [0, 1]; depth: (H, W) float32 metres, 0 = invalid;
    the paths are only used in error messages.
    """

    rgb: np.ndarray
    depth: np.ndarray
    rgb_path: str
    depth_path: str

    @classmethod
    def read(cls, rgb_path: str | Path, depth_path: str | Path, depth_scale: float) -> RawImages:
        """Read an RGB image and a 16-bit depth image (raw units per metre: depth_scale)."""
        return cls(
            read_rgb(rgb_path), read_depth(depth_path, depth_scale), str(rgb_path), str(depth_path)
        )


def read_text(path: Path) -> str:
    """The UTF-8 text of an index or pose file; DatasetError naming the file if it is not UTF-8."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise DatasetError(f"{path}: not UTF-8 text (byte {e.start}); expected a text file") from e


def read_rgb(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB image; DatasetError naming the file if it is missing or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"missing image file: {path}")
    return decode_rgb(path.read_bytes(), str(path))


def decode_rgb(data: bytes, where: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an encoded (PNG, JPEG, ...) image; DatasetError naming `where`."""
    # libjpeg only warns about a truncated file and OpenCV returns it grey-filled: a JPEG that does
    # not end with its end-of-image marker (trailing zero padding allowed) is cut short.
    if data[:2] == b"\xff\xd8" and not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        raise DatasetError(f"truncated JPEG (no end-of-image marker FFD9 at its end): {where}")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"cannot decode image (corrupt or unsupported format): {where}")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth(path: str | Path, depth_scale: float) -> np.ndarray:
    """(H, W) float32 depth in metres (raw value / depth_scale), 0 = invalid.

    Reads single-channel 16-bit PNGs (or float images) unchanged; DatasetError naming the file if it is
    missing, unreadable, multi-channel, 8-bit, non-finite or negative.
    """
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"missing depth file: {path}")
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise DatasetError(f"cannot decode depth image (corrupt or unsupported format): {path}")
    return check_depth(raw, depth_scale, str(path))


def check_depth(raw: np.ndarray, depth_scale: float, where: str) -> np.ndarray:
    """(H, W) float32 metres (raw / depth_scale) of a decoded depth image; DatasetError naming
    `where` if it is multi-channel, 8-bit, non-finite or negative."""
    if raw.ndim != 2:
        raise DatasetError(f"depth image must be single-channel, got shape {raw.shape}: {where}")
    if (
        raw.dtype == np.uint8
    ):  # 256 levels: a visualisation or a lossy conversion, not a sensor's depth
        raise DatasetError(f"depth image is 8-bit, expected 16-bit (or float) depth: {where}")
    depth = raw.astype(np.float32) / np.float32(depth_scale)
    if not np.isfinite(depth).all():
        raise DatasetError(f"depth image has non-finite values: {where}")
    if (depth < 0).any():
        raise DatasetError(f"depth image has negative values: {where}")
    return depth


def check_rigid(c2w: np.ndarray, where: str) -> np.ndarray:
    """c2w (4, 4) if it is a rigid transform, else DatasetError naming `where` (file:line, frame).

    Rigid: rotation block orthonormal and det +1, last row 0 0 0 1, each within RIGID_TOL.
    """
    rot = c2w[:3, :3]
    if (
        np.abs(rot.T @ rot - np.eye(3)).max() > RIGID_TOL
        or np.linalg.det(rot) < 0
        or np.abs(c2w[3] - [0, 0, 0, 1]).max() > RIGID_TOL
    ):
        rows = "; ".join(" ".join(f"{x:.4g}" for x in row) for row in c2w)
        raise DatasetError(
            f"{where}: not a rigid transform (expected an orthonormal rotation with det +1 and "
            f"last row 0 0 0 1, to {RIGID_TOL:g}), got [{rows}]"
        )
    return c2w


def read_pose_lines(path: Path, expected: int | None = None) -> list[np.ndarray | None]:
    """Camera-to-world poses from a text file with one row-major 4x4 (16 floats) per line.

    Non-finite rows become None (missing ground truth). DatasetError naming the file and line for an
    empty file, a line that is not 16 numbers or not a rigid transform, or (if `expected` is given) a
    different pose count.
    """
    if not path.is_file():
        raise DatasetError(f"missing pose file: {path}")
    lines = [(n, line) for n, line in enumerate(read_text(path).splitlines(), 1) if line.strip()]
    if not lines:
        raise DatasetError(f"pose file is empty: {path}")
    poses: list[np.ndarray | None] = []
    for n, line in lines:
        try:
            values = np.array([float(x) for x in line.split()], dtype=np.float64)
        except ValueError:
            raise DatasetError(
                f"{path}:{n}: expected 16 numbers (a 4x4 pose), got {line!r}"
            ) from None
        if values.size != 16:
            raise DatasetError(f"{path}:{n}: expected 16 numbers (a 4x4 pose), got {values.size}")
        finite = np.isfinite(values).all()
        poses.append(check_rigid(values.reshape(4, 4), f"{path}:{n}") if finite else None)
    if expected is not None and len(poses) != expected:
        raise DatasetError(f"{path}: has {len(poses)} poses but the sequence has {expected} frames")
    return poses
