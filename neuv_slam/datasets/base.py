"""The RGB-D sequence interface every loader implements, and the checked image readers they share.

A loader subclasses `RGBDDataset` and implements four small methods on the *raw* (full, unsliced,
full-resolution) sequence: `_open` (parse index files, check they exist), `_raw_len`,
`_raw_intrinsics` and `_read_images`, plus optionally `_raw_timestamp`, `_raw_depth_timestamp`,
`_raw_pose` and `_raw_distortion`. The base class does everything shared, identically for every
dataset: slicing (start/stride/max_frames), intrinsics overrides, undistortion, border crop,
downscaling, the depth cut-off, and the checks that turn bad files into `DatasetError`s naming the
file (every loader passes its ground-truth poses through `check_rigid`). A loader that reads files
also implements `_raw_files`, so that `frame_files(i)` can say which files made frame i.

Order of the image operations (intrinsics follow each step): undistort (raw K kept as the new K) ->
crop `crop_edge` px per border (cx, cy shift) -> downscale by k (Intrinsics.downscaled) -> max_depth.
"""

from __future__ import annotations

import abc
import math
import queue
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import ClassVar, NamedTuple

import cv2
import numpy as np

from neuv_slam.config import DataConfig
from neuv_slam.datasets.frame import Frame, Intrinsics

__all__ = [
    "DatasetError",
    "RGBDDataset",
    "RawImages",
    "check_rigid",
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
    data = path.read_bytes()
    # libjpeg only warns about a truncated file and OpenCV returns it grey-filled: a JPEG that does
    # not end with its end-of-image marker (trailing zero padding allowed) is cut short.
    if data[:2] == b"\xff\xd8" and not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        raise DatasetError(f"truncated JPEG (no end-of-image marker FFD9 at its end): {path}")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise DatasetError(f"cannot decode image (corrupt or unsupported format): {path}")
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
    if raw.ndim != 2:
        raise DatasetError(f"depth image must be single-channel, got shape {raw.shape}: {path}")
    if (
        raw.dtype == np.uint8
    ):  # 256 levels: a visualisation or a lossy conversion, not a sensor's depth
        raise DatasetError(f"depth image is 8-bit, expected 16-bit (or float) depth: {path}")
    depth = raw.astype(np.float32) / np.float32(depth_scale)
    if not np.isfinite(depth).all():
        raise DatasetError(f"depth image has non-finite values: {path}")
    if (depth < 0).any():
        raise DatasetError(f"depth image has negative values: {path}")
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


class RGBDDataset(abc.ABC):
    """A lazily loaded RGB-D sequence, already sliced, cropped and downscaled as `cfg` says.

    `len(ds)` frames; `ds[i]` is a `Frame` with `index = i` (position in the sliced sequence;
    `ds.raw_index(i)` gives the index in the full sequence). `ds.intrinsics` are those of the frames.
    Iterating (`for frame in ds`) uses `cfg.prefetch` background loading.
    """

    name: ClassVar[str] = ""  # registry name, set by register_dataset
    requires_root: ClassVar[bool] = True  # False for generated datasets that ignore cfg.root
    default_depth_scale: ClassVar[float] = 1.0  # raw depth units per metre when cfg has none

    def __init__(self, cfg: DataConfig):
        self.cfg = cfg
        self.root = Path(cfg.root).expanduser()
        if self.requires_root:
            if not cfg.root:
                raise DatasetError(f"data.root is empty: set the {self.name} dataset folder")
            if not self.root.is_dir():
                raise DatasetError(f"dataset folder not found: {self.root} (data.root)")
        self.depth_scale = (
            cfg.depth_scale if cfg.depth_scale is not None else self.default_depth_scale
        )
        self._open()
        n_raw = self._raw_len()
        if cfg.start >= n_raw:
            raise DatasetError(f"data.start={cfg.start} but {self.root} has only {n_raw} frames")
        indices = range(cfg.start, n_raw, cfg.stride)
        self._indices = indices if cfg.max_frames < 0 else indices[: cfg.max_frames]
        raw_k, source = self._raw_intrinsics()
        self._raw_k = self._apply_overrides(raw_k, source)
        self.intrinsics = self._final_intrinsics(self._raw_k, source)
        self._undistort_maps: tuple[np.ndarray, np.ndarray] | None = None

    # ---- what a loader implements (raw indices: 0 .. _raw_len() - 1) ------------------------------

    @abc.abstractmethod
    def _open(self) -> None:
        """Parse index files and check the sequence exists; raise DatasetError naming the file."""

    @abc.abstractmethod
    def _raw_len(self) -> int:
        """Number of frames in the full sequence."""

    @abc.abstractmethod
    def _raw_intrinsics(self) -> tuple[Intrinsics, str]:
        """Full-resolution intrinsics and where they came from (for error messages)."""

    @abc.abstractmethod
    def _read_images(self, raw_i: int) -> RawImages:
        """Images of raw frame raw_i (see RawImages), before any undistortion, crop or downscale."""

    def _raw_timestamp(self, raw_i: int) -> float:
        """Seconds; datasets without timestamps use the frame index."""
        return float(raw_i)

    def _raw_depth_timestamp(self, raw_i: int) -> float:
        """Seconds of the depth image; the colour image's unless the two are taken apart."""
        return self._raw_timestamp(raw_i)

    def _raw_pose(self, raw_i: int) -> np.ndarray | None:
        """(4, 4) float64 camera-to-world, OpenCV axes, or None where missing or non-finite."""
        return None

    def _raw_distortion(self) -> list[float] | None:
        """The dataset's own OpenCV distortion coefficients (None = none known)."""
        return None

    def _raw_files(self, raw_i: int) -> dict[str, str]:
        """Source files of raw frame raw_i by role ("rgb", "depth"), relative to the root."""
        return {}

    @property
    def has_gt(self) -> bool:
        """Whether the dataset provides ground-truth poses (individual ones may still be None)."""
        return False

    # ---- public interface ------------------------------------------------------------------------

    @property
    def sequence(self) -> str:
        """Human-readable sequence name (the dataset folder's name)."""
        return self.root.name

    @property
    def timestamps(self) -> np.ndarray:
        """(N,) float64 seconds of the sliced sequence."""
        return np.array([self._raw_timestamp(r) for r in self._indices], dtype=np.float64)

    @property
    def depth_timestamps(self) -> np.ndarray:
        """(N,) float64 seconds of the depth images (equal to `timestamps` unless taken apart)."""
        return np.array([self._raw_depth_timestamp(r) for r in self._indices], dtype=np.float64)

    def raw_index(self, i: int) -> int:
        """Index in the full sequence of frame i of the sliced sequence."""
        return self._indices[i]

    def frame_files(self, i: int) -> dict[str, str]:
        """Files frame i was read from, by role ("rgb", "depth"), relative to the dataset folder.

        POSIX separators, for the run folder's record; {} where the loader does not say.
        """
        return self._raw_files(self._indices[i])

    def gt_pose(self, i: int) -> np.ndarray | None:
        """(4, 4) float64 ground-truth camera-to-world of frame i, without loading images."""
        return self._raw_pose(self._indices[i])

    def __len__(self) -> int:
        return len(self._indices)

    def __getitem__(self, i: int) -> Frame:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for {len(self)} frames")
        i %= len(self)
        raw_i = self._indices[i]
        rgb, depth = self._process(self._read_images(raw_i))
        return Frame(
            index=i,
            timestamp=self._raw_timestamp(raw_i),
            depth_timestamp=self._raw_depth_timestamp(raw_i),
            rgb=rgb,
            depth=depth,
            c2w_gt=self._raw_pose(raw_i),
            intrinsics=self.intrinsics,
        )

    def __iter__(self) -> Iterator[Frame]:
        return self.frames(self.cfg.prefetch)

    def frames(self, prefetch: int = 0, start: int = 0) -> Iterator[Frame]:
        """Frames in order from index `start`; with prefetch > 0 a background thread keeps up to
        that many loaded ahead (data.prefetch: the runners read their frames through it).

        A loading error in the thread is re-raised here, at the frame it happened.
        """
        if prefetch <= 0:
            for i in range(start, len(self)):
                yield self[i]
            return
        q: queue.Queue = queue.Queue(maxsize=prefetch)
        stop = threading.Event()

        def put(item: object) -> bool:
            while not stop.is_set():
                try:
                    q.put(item, timeout=0.1)
                    return True
                except queue.Full:
                    continue
            return False

        def work() -> None:
            try:
                for i in range(start, len(self)):
                    if not put(("frame", self[i])):
                        return
                put(("end", None))
            except Exception as e:  # handed to the consumer, which re-raises it
                put(("error", e))

        thread = threading.Thread(target=work, daemon=True, name=f"prefetch-{self.name}")
        thread.start()
        try:
            while True:
                kind, item = q.get()
                if kind == "end":
                    return
                if kind == "error":
                    raise item
                yield item
        finally:
            stop.set()
            thread.join()

    # ---- shared processing -----------------------------------------------------------------------

    def _apply_overrides(self, k: Intrinsics, source: str) -> Intrinsics:
        c = self.cfg
        k = Intrinsics(
            c.fx if c.fx is not None else k.fx,
            c.fy if c.fy is not None else k.fy,
            c.cx if c.cx is not None else k.cx,
            c.cy if c.cy is not None else k.cy,
            k.width,
            k.height,
        )
        values = (k.fx, k.fy, k.cx, k.cy)
        if not all(math.isfinite(v) for v in values) or k.fx <= 0 or k.fy <= 0:
            raise DatasetError(
                f"invalid intrinsics from {source}: fx={k.fx} fy={k.fy} cx={k.cx} cy={k.cy} "
                "(expected finite values, fx and fy > 0)"
            )
        if k.width <= 0 or k.height <= 0:
            raise DatasetError(f"invalid image size {k.width}x{k.height} from {source}")
        return k

    def _final_intrinsics(self, k: Intrinsics, source: str) -> Intrinsics:
        c, ds = self.cfg.crop_edge, self.cfg.downscale
        w, h = k.width - 2 * c, k.height - 2 * c
        if w <= 0 or h <= 0:
            raise DatasetError(
                f"data.crop_edge={c} leaves nothing of the {k.width}x{k.height} images"
            )
        if w % ds or h % ds:
            raise DatasetError(
                f"data.downscale={ds} does not divide the image size {w}x{h} "
                f"({k.width}x{k.height} from {source}, minus crop_edge={c} per border)"
            )
        return Intrinsics(k.fx, k.fy, k.cx - c, k.cy - c, w, h).downscaled(ds)

    def _distortion(self) -> np.ndarray | None:
        coeffs = self.cfg.distortion if self.cfg.distortion is not None else self._raw_distortion()
        if not self.cfg.undistort or coeffs is None or not any(coeffs):
            return None
        return np.asarray(coeffs, dtype=np.float64)

    def _undistort(self, rgb: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        coeffs = self._distortion()
        if coeffs is None:
            return rgb, depth
        if self._undistort_maps is None:
            K = self._raw_k.matrix()
            size = (self._raw_k.width, self._raw_k.height)
            self._undistort_maps = cv2.initUndistortRectifyMap(
                K, coeffs, None, K, size, cv2.CV_32FC1
            )
        mx, my = self._undistort_maps
        rgb = cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        # Nearest for depth: interpolating across a depth edge would invent surfaces in between.
        depth = cv2.remap(depth, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT)
        return rgb, depth

    def _process(self, raw: RawImages) -> tuple[np.ndarray, np.ndarray]:
        rgb, depth = raw.rgb, raw.depth
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise DatasetError(
                f"expected a 3-channel colour image, got shape {rgb.shape}: {raw.rgb_path}"
            )
        if depth.shape != rgb.shape[:2]:
            raise DatasetError(
                f"depth image {raw.depth_path} is {depth.shape[1]}x{depth.shape[0]} but the colour "
                f"image {raw.rgb_path} is {rgb.shape[1]}x{rgb.shape[0]}"
            )
        k = self._raw_k
        if depth.shape != (k.height, k.width):
            raise DatasetError(
                f"image {raw.depth_path} is {depth.shape[1]}x{depth.shape[0]} but the intrinsics "
                f"are for {k.width}x{k.height}"
            )
        rgb, depth = self._undistort(rgb, depth)
        c = self.cfg.crop_edge
        if c:
            rgb, depth = rgb[c:-c, c:-c], depth[c:-c, c:-c]
        ds = self.cfg.downscale
        if ds > 1:
            h, w = depth.shape
            # INTER_AREA averages each k x k block: anti-aliased, centred like the scaled intrinsics.
            rgb = cv2.resize(rgb, (w // ds, h // ds), interpolation=cv2.INTER_AREA)
            # Depth takes one real sample per block (the one nearest its centre): averaging would mix
            # surfaces across depth edges into points that exist nowhere and pull holes (0) inwards.
            depth = depth[ds // 2 :: ds, ds // 2 :: ds]
        depth = np.ascontiguousarray(depth, dtype=np.float32)
        if self.cfg.max_depth > 0:
            depth[depth > self.cfg.max_depth] = 0.0
        if rgb.dtype == np.uint8:
            rgb = rgb.astype(np.float32) / np.float32(255.0)
        return np.ascontiguousarray(rgb, dtype=np.float32), depth
