"""TUM RGB-D benchmark sequences: rgb.txt, depth.txt, groundtruth.txt, rgb/ and depth/ PNGs.

RGB and depth are not synchronised. They are paired as TUM's associate.py does: every (rgb, depth)
pair closer than data.max_time_diff is a candidate, and candidates are accepted greedily from the
closest, each image used at most once. Ground truth (motion capture, ~100 Hz, camera-to-world,
OpenCV axes) is looked up at the nearest timestamp to the RGB image, within the same tolerance.
Intrinsics and distortion of freiburg 1/2/3 are taken from the folder name unless the config sets them.
Index entries must name files inside the sequence folder; ground truth whose rows are not unit
quaternions is refused, and ground truth that covers none of the frames is a logged warning.
"""

from __future__ import annotations

import logging
import posixpath
import re
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from neuv_slam.datasets import register_dataset
from neuv_slam.datasets.base import DatasetError, RawImages, RGBDDataset, read_text
from neuv_slam.datasets.frame import Intrinsics

__all__ = [
    "FREIBURG_CAMERAS",
    "TUMDataset",
    "associate",
    "pose_matrices",
    "poses_at",
    "read_tum_list",
    "read_tum_trajectory",
]

# (fx, fy, cx, cy), distortion k1 k2 p1 p2 k3; from the TUM benchmark's camera calibration page.
FREIBURG_CAMERAS = {
    1: ((517.3, 516.5, 318.6, 255.3), [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]),
    2: ((520.9, 521.0, 325.1, 249.7), [0.2312, -0.7849, -0.0033, -0.0001, 0.9172]),
    3: ((535.4, 539.2, 320.1, 247.6), [0.0, 0.0, 0.0, 0.0, 0.0]),
}
_FREIBURG_RE = re.compile(r"(?:freiburg|fr)([123])(?![0-9])", re.IGNORECASE)
QUAT_NORM_TOL = (
    0.01  # TUM writes 4 decimals (norms within 2e-4 of 1); anything further is not a rotation
)
log = logging.getLogger("neuv_slam")


def read_tum_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """`timestamp filename` lines (comments '#') -> (N,) float64 seconds and file names.

    The names are relative to the index file's folder; DatasetError for one that leaves it.
    """
    if not path.is_file():
        raise DatasetError(f"missing index file: {path}")
    stamps, names = [], []
    for n, line in enumerate(read_text(path).splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.split()
        try:
            stamps.append(float(parts[0]))
        except ValueError:
            raise DatasetError(f"{path}:{n}: expected 'timestamp filename', got {line!r}") from None
        if len(parts) != 2:
            raise DatasetError(f"{path}:{n}: expected 'timestamp filename', got {line!r}")
        # Compared as written, not resolved: a symlinked rgb/ folder is a normal way to store data.
        norm = posixpath.normpath(parts[1].replace("\\", "/"))
        if posixpath.isabs(norm) or norm.split("/")[0] == "..":
            raise DatasetError(
                f"{path}:{n}: {parts[1]!r} points outside the sequence folder {path.parent} "
                "(data.root); expected a path relative to it, such as rgb/<timestamp>.png"
            )
        names.append(parts[1])
    if not stamps:
        raise DatasetError(f"index file lists no images: {path}")
    return np.array(stamps, dtype=np.float64), names


def read_tum_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """TUM trajectory `t tx ty tz qx qy qz qw` -> (N,) seconds and (N, 4, 4) float64 camera-to-world.

    Rows with non-finite values are kept as NaN poses so lookups can report them as missing; a
    quaternion whose norm is not 1 (within QUAT_NORM_TOL) is a DatasetError naming file and line.
    """
    rows = []
    for n, line in enumerate(read_text(path).splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            values = [float(x) for x in line.split()]
        except ValueError:
            values = []
        if len(values) != 8:
            raise DatasetError(
                f"{path}:{n}: expected 'timestamp tx ty tz qx qy qz qw', got {line!r}"
            )
        norm = float(np.linalg.norm(values[4:]))
        if np.isfinite(values).all() and abs(norm - 1) > QUAT_NORM_TOL:
            raise DatasetError(
                f"{path}:{n}: quaternion qx qy qz qw has norm {norm:.4g}, expected a unit "
                f"quaternion (norm 1 within {QUAT_NORM_TOL:g})"
            )
        rows.append(values)
    if not rows:
        raise DatasetError(f"trajectory file is empty: {path}")
    data = np.array(rows, dtype=np.float64)
    # A row with a non-finite timestamp is as unusable as one with a non-finite pose.
    xyz = np.where(np.isfinite(data[:, :1]), data[:, 1:4], np.nan)
    return data[:, 0], pose_matrices(xyz, data[:, 4:])


def pose_matrices(xyz: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """(N, 4, 4) float64 poses from (N, 3) translations and (N, 4) unit quaternions qx qy qz qw.

    Rows with a non-finite value become NaN poses (missing ground truth).
    """
    poses = np.full((len(xyz), 4, 4), np.nan)
    ok = np.isfinite(xyz).all(axis=1) & np.isfinite(quat).all(axis=1)
    poses[ok] = np.eye(4)
    poses[ok, :3, :3] = Rotation.from_quat(quat[ok]).as_matrix()  # scipy: scalar-last, as TUM
    poses[ok, :3, 3] = xyz[ok]
    return poses


def poses_at(
    gt_t: np.ndarray, gt_poses: np.ndarray, stamps: np.ndarray, max_diff: float
) -> list[np.ndarray | None] | None:
    """The pose of (N, 4, 4) gt_poses at ascending times gt_t (N,) nearest each of stamps (M,).

    None for a frame with no finite pose within max_diff seconds; None overall where no frame has one.
    """
    j = _nearest(gt_t, stamps)
    ok = (np.abs(gt_t[j] - stamps) < max_diff) & np.isfinite(gt_poses[j]).all(axis=(1, 2))
    if not ok.any():
        return None
    return [gt_poses[jj] if good else None for jj, good in zip(j, ok, strict=True)]


def associate(a: np.ndarray, b: np.ndarray, max_diff: float) -> tuple[np.ndarray, np.ndarray]:
    """One-to-one pairs between sorted timestamp arrays, closest first (TUM associate.py).

    a: (N,) and b: (M,) seconds, ascending. Returns index arrays (K,) into a and b, ordered by a.
    """
    lo = np.searchsorted(b, a - max_diff, side="left")
    hi = np.searchsorted(b, a + max_diff, side="right")
    counts = hi - lo
    ia = np.repeat(np.arange(len(a)), counts)
    first = np.repeat(np.cumsum(counts) - counts, counts)  # position of each a's first candidate
    ib = np.repeat(lo, counts) + np.arange(len(ia)) - first
    diff = np.abs(a[ia] - b[ib])
    keep = diff < max_diff
    ia, ib, diff = ia[keep], ib[keep], diff[keep]
    used_a = np.zeros(len(a), dtype=bool)
    used_b = np.zeros(len(b), dtype=bool)
    pairs = []
    # Greedy acceptance is inherently sequential; it runs once per sequence over a few pairs per frame.
    for k in np.argsort(diff, kind="stable"):
        if not used_a[ia[k]] and not used_b[ib[k]]:
            used_a[ia[k]] = used_b[ib[k]] = True
            pairs.append((ia[k], ib[k]))
    pairs.sort()
    out = np.array(pairs, dtype=np.int64).reshape(-1, 2)
    return out[:, 0], out[:, 1]


@register_dataset("tum")
class TUMDataset(RGBDDataset):
    """TUM RGB-D; depth / 5000 unless data.depth_scale says otherwise."""

    default_depth_scale = 5000.0

    def _open(self) -> None:
        rgb_t, rgb_names = read_tum_list(self.root / "rgb.txt")
        depth_t, depth_names = read_tum_list(self.root / "depth.txt")
        for stamps, path in ((rgb_t, "rgb.txt"), (depth_t, "depth.txt")):
            if np.any(np.diff(stamps) < 0):
                raise DatasetError(f"{self.root / path}: timestamps are not in increasing order")
        ia, ib = associate(rgb_t, depth_t, self.cfg.max_time_diff)
        if len(ia) == 0:
            raise DatasetError(
                f"{self.root}: no rgb/depth pair within data.max_time_diff={self.cfg.max_time_diff} s"
            )
        self._stamps = rgb_t[ia]
        self._depth_stamps = depth_t[ib]
        self._rgb = [self.root / rgb_names[i] for i in ia]
        self._depth = [self.root / depth_names[i] for i in ib]
        for path in (*self._rgb, *self._depth):
            if not path.is_file():
                raise DatasetError(f"missing image file: {path}")
        gt_path = self.root / "groundtruth.txt"
        self._gt = self._read_gt(gt_path) if gt_path.is_file() else None
        match = _FREIBURG_RE.search(self.root.absolute().name)  # as named, links not followed
        self._freiburg = int(match.group(1)) if match else None

    def _read_gt(self, gt_path: Path) -> list[np.ndarray | None] | None:
        """Ground truth at each frame's colour timestamp; None where no frame has any.

        The poses are rigid by construction (from unit quaternions, checked when read).
        """
        gt_t, gt_poses = read_tum_trajectory(gt_path)
        if np.any(np.diff(gt_t) < 0):
            raise DatasetError(f"{gt_path}: timestamps are not in increasing order")
        poses = poses_at(gt_t, gt_poses, self._stamps, self.cfg.max_time_diff)
        if poses is None:
            log.warning(
                "%s covers %.3f-%.3f s but no frame (%.3f-%.3f s) has a pose there within "
                "data.max_time_diff=%g s: running without ground truth",
                gt_path,
                gt_t[0],
                gt_t[-1],
                self._stamps[0],
                self._stamps[-1],
                self.cfg.max_time_diff,
            )
        return poses

    def _raw_len(self) -> int:
        return len(self._stamps)

    def _raw_intrinsics(self) -> tuple[Intrinsics, str]:
        w, h = 640, 480  # every TUM RGB-D sequence; frames of another size fail the size check
        if self._freiburg is not None:
            fx, fy, cx, cy = FREIBURG_CAMERAS[self._freiburg][0]
            return Intrinsics(fx, fy, cx, cy, w, h), f"freiburg{self._freiburg} defaults"
        c = self.cfg
        if None in (c.fx, c.fy, c.cx, c.cy):
            raise DatasetError(
                f"cannot tell freiburg 1/2/3 from the folder name {self.root.name!r}: "
                "set data.fx, data.fy, data.cx, data.cy (and data.distortion)"
            )
        return Intrinsics(c.fx, c.fy, c.cx, c.cy, w, h), "the config (data.fx/fy/cx/cy)"

    def _raw_distortion(self) -> list[float] | None:
        return FREIBURG_CAMERAS[self._freiburg][1] if self._freiburg is not None else None

    def _raw_files(self, raw_i: int) -> dict[str, str]:
        return {
            "rgb": self._rgb[raw_i].relative_to(self.root).as_posix(),
            "depth": self._depth[raw_i].relative_to(self.root).as_posix(),
        }

    def _read_images(self, raw_i: int) -> RawImages:
        rgb_path, depth_path = self._rgb[raw_i], self._depth[raw_i]
        return RawImages.read(rgb_path, depth_path, self.depth_scale)

    def _raw_timestamp(self, raw_i: int) -> float:
        return float(self._stamps[raw_i])

    def _raw_depth_timestamp(self, raw_i: int) -> float:
        return float(self._depth_stamps[raw_i])

    def _raw_pose(self, raw_i: int) -> np.ndarray | None:
        return None if self._gt is None else self._gt[raw_i]

    @property
    def has_gt(self) -> bool:
        return self._gt is not None


def _nearest(sorted_t: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Index into the ascending sorted_t (N,) of the value nearest each query (M,)."""
    if len(sorted_t) == 1:
        return np.zeros(len(query), dtype=np.int64)
    j = np.clip(np.searchsorted(sorted_t, query), 1, len(sorted_t) - 1)
    left_closer = query - sorted_t[j - 1] <= sorted_t[j] - query
    return np.where(left_closer, j - 1, j)
