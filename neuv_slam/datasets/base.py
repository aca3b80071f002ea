"""The RGB-D sequence interface every loader implements (the checked readers: datasets/files.py).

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
from typing import ClassVar

import cv2
import numpy as np

from neuv_slam.config import DataConfig
from neuv_slam.datasets.files import (
    DatasetError,
    RawImages,
    check_rigid,
    read_depth,
    read_pose_lines,
    read_rgb,
    read_text,
)
from neuv_slam.datasets.frame import Frame, Intrinsics

__all__ = [
    "DatasetError",
    "RGBDDataset",
    "RawImages",
    "block_centres",
    "check_rigid",
    "downscale_rgbd",
    "read_depth",
    "read_pose_lines",
    "read_rgb",
    "read_text",
]


def block_centres(image: np.ndarray, factor: int) -> np.ndarray:
    """The pixel nearest the centre of each factor x factor block of image (H, W, ...):
    (H // factor, W // factor, ...), a last partial block dropped."""
    h, w = image.shape[:2]
    return image[factor // 2 :: factor, factor // 2 :: factor][: h // factor, : w // factor]


def downscale_rgbd(
    rgb: np.ndarray, depth: np.ndarray, factor: int
) -> tuple[np.ndarray, np.ndarray]:
    """An (H, W, 3) colour and (H, W) depth image shrunk by the integer factor, as the loaders
    shrink frames (data.downscale), to (H // factor, W // factor): a last partial block is dropped.

    INTER_AREA averages each block of colour: anti-aliased, centred like the scaled intrinsics.
    Depth takes one real sample per block (the one nearest its centre): averaging would mix
    surfaces across depth edges into points that exist nowhere and pull holes (0) inwards.
    """
    h, w = depth.shape
    rgb = cv2.resize(rgb, (w // factor, h // factor), interpolation=cv2.INTER_AREA)
    return rgb, block_centres(depth, factor)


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

    @property
    def distortion(self) -> list[float] | None:
        """OpenCV coefficients that still describe the frames: None once they are undistorted
        (data.undistort) or where none are known."""
        if self._distortion() is not None:
            return None
        coeffs = self.cfg.distortion if self.cfg.distortion is not None else self._raw_distortion()
        return [float(x) for x in coeffs] if coeffs is not None and any(coeffs) else None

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

    @property
    def live(self) -> bool:
        """Whether frames come from a live source (datasets/live.py): then a stop request ends
        the input, as the end of a recording would, and `live_stats` says what was dropped."""
        return False

    def live_stats(self) -> dict | None:
        """A live source's frame counts ("received", "taken", "dropped"); None for recordings."""
        return None

    def close(self) -> None:  # noqa: B027 - optional: only live sources hold a device
        """Release the source (a live camera); a no-op for files."""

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
        that many loaded ahead (data.prefetch: the runners read their frames through it). A live
        source is never read ahead: its own reader keeps the newest frame only, and frames queued
        ahead would be processed late.

        A loading error in the thread is re-raised here, at the frame it happened.
        """
        if prefetch <= 0 or self.live:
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
        if self.cfg.downscale > 1:
            rgb, depth = downscale_rgbd(rgb, depth, self.cfg.downscale)
        depth = np.ascontiguousarray(depth, dtype=np.float32)
        if self.cfg.max_depth > 0:
            depth[depth > self.cfg.max_depth] = 0.0
        if rgb.dtype == np.uint8:
            rgb = rgb.astype(np.float32) / np.float32(255.0)
        return np.ascontiguousarray(rgb, dtype=np.float32), depth
