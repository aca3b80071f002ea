"""Intel RealSense: a `.bag` recorded by RealSense Viewer, or a live camera (`data.root: live`, or
its serial number), through pyrealsense2 (`pip install 'neuv-slam[realsense]'`).

Depth is aligned to the colour camera by librealsense (rs.align), so both images have the colour
stream's intrinsics; the depth scale (raw units per metre) is the device's (1 / its
get_depth_scale(), 1000 on a D400) unless data.depth_scale is set, and data.fx/fy/cx/cy override the
intrinsics as in every loader. Timestamps are the frames' (librealsense milliseconds, as seconds).
The colour stream's own distortion model is not applied (D400 colour streams report none).

A recorded .bag is played back once when opened (not in real time) to count its framesets, and
then frame by frame as the run reads it (a backward read plays it again from the start). A live
camera is read as it delivers (datasets/live.py): each frame the run asks for is the newest
frameset, those that came while the run was busy are dropped and counted (`live_stats`, into
metrics.json), and the run ends after data.max_frames frames or at Ctrl-C, which for a live camera
is the end of the input, not an interruption. The frames taken are held in memory (raw, about
1 MB per 640x480 frameset) for the outputs that look at them again after the run.

All pyrealsense2 calls are in `PyRealSenseSource`, a thin seam yielding `RealSenseFrame`s: the
loader's frame assembly is tested with a fake source, without a camera.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from neuv_slam.datasets import register_dataset
from neuv_slam.datasets.base import DatasetError, RawImages, RGBDDataset
from neuv_slam.datasets.files import check_depth
from neuv_slam.datasets.frame import Intrinsics
from neuv_slam.datasets.live import LiveFeed, StreamEnded

__all__ = ["PyRealSenseSource", "RealSenseDataset", "RealSenseFrame", "is_live_root"]

_WAIT_MS = 2000  # a frameset not ready after this long: the recording has ended
_LIVE_TIMEOUT_S = 5.0  # a live camera that delivers nothing for this long has stopped


def is_live_root(root: str) -> bool:
    """Whether data.root names a live camera ("live" or a serial number) rather than a .bag."""
    return not root.lower().endswith(".bag")


@dataclass(frozen=True)
class RealSenseFrame:
    """One aligned frameset: color (H, W, 3) uint8 RGB; depth (H, W) uint16 raw units aligned to
    colour; intrinsics of the colour stream; depth_scale raw units per metre; times in seconds."""

    color: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    depth_scale: float
    timestamp: float
    depth_timestamp: float


class PyRealSenseSource:
    """pyrealsense2 behind one call: `stream()` plays the recording (or the camera) from the start."""

    def __init__(self, root: str) -> None:
        try:
            import pyrealsense2 as rs
        except ModuleNotFoundError as e:
            raise DatasetError(
                "data.dataset=realsense needs pyrealsense2: pip install 'neuv-slam[realsense]'"
            ) from e
        self.rs = rs
        self.root = root
        self.live = is_live_root(root)
        if not self.live and not Path(root).expanduser().is_file():
            raise DatasetError(f"RealSense recording not found: {root} (data.root)")

    def _start(self):
        rs = self.rs
        config = rs.config()
        if self.live:
            if self.root != "live":
                config.enable_device(self.root)
            config.enable_stream(rs.stream.depth, rs.format.z16, 30)
            config.enable_stream(rs.stream.color, rs.format.rgb8, 30)
        else:
            config.enable_device_from_file(str(Path(self.root).expanduser()), False)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(config)
        except RuntimeError as e:
            raise DatasetError(f"cannot open RealSense {self.root!r} (data.root): {e}") from e
        device = profile.get_device()
        if not self.live:
            device.as_playback().set_real_time(False)  # every frameset, as fast as it is read
        return pipeline, 1.0 / device.first_depth_sensor().get_depth_scale()

    def stream(self) -> Iterator[RealSenseFrame]:
        rs = self.rs
        pipeline, depth_scale = self._start()
        align = rs.align(rs.stream.color)
        try:
            while True:
                ok, frames = pipeline.try_wait_for_frames(_WAIT_MS)
                if not ok:
                    return
                frames = align.process(frames)
                color, depth = frames.get_color_frame(), frames.get_depth_frame()
                if not color or not depth:
                    continue
                yield RealSenseFrame(
                    self._rgb(color),
                    np.asanyarray(depth.get_data()).copy(),
                    self._intrinsics(color),
                    depth_scale,
                    color.get_timestamp() / 1000.0,
                    depth.get_timestamp() / 1000.0,
                )
        finally:
            pipeline.stop()

    def _rgb(self, color) -> np.ndarray:
        fmt = color.profile.format()
        pixels = np.asanyarray(color.get_data())
        if fmt == self.rs.format.rgb8:
            return pixels.copy()
        if fmt == self.rs.format.bgr8:
            return np.ascontiguousarray(pixels[:, :, ::-1])
        raise DatasetError(f"{self.root}: colour stream format {fmt}, expected rgb8 or bgr8")

    @staticmethod
    def _intrinsics(color) -> Intrinsics:
        k = color.profile.as_video_stream_profile().get_intrinsics()
        return Intrinsics(k.fx, k.fy, k.ppx, k.ppy, k.width, k.height)


@register_dataset("realsense")
class RealSenseDataset(RGBDDataset):
    """RealSense recordings and cameras (module docstring)."""

    requires_root = False  # a recording is a file, a camera is "live" or a serial number
    source_class = PyRealSenseSource  # the seam: tests put a fake source here

    def _open(self) -> None:
        if not self.cfg.root:
            raise DatasetError(
                "data.root is empty: set a RealSense .bag, 'live' or a serial number"
            )
        self._source = self.source_class(self.cfg.root)
        self._lock = threading.Lock()
        self._cursor: Iterator[RealSenseFrame] | None = None
        self._next = 0  # raw index of the frameset the cursor yields next
        self._current: RealSenseFrame | None = None
        self._cache: list[RealSenseFrame] | None = None
        self._feed: LiveFeed[RealSenseFrame] | None = None
        if self._source.live:
            self._open_live()
            return
        self._stamps: list[tuple[float, float]] = []
        first = None
        for f in self._source.stream():  # a recording is played through once: its length and times
            if first is None:
                first = f
            self._stamps.append((f.timestamp, f.depth_timestamp))
        if first is None:
            raise DatasetError(f"RealSense {self.cfg.root!r} gave no colour + depth frameset")
        self._first = first
        if self.cfg.depth_scale is None:
            self.depth_scale = first.depth_scale

    def _open_live(self) -> None:
        if self.cfg.max_frames < 1:
            raise DatasetError(
                "a live RealSense camera needs data.max_frames (the most frames the run takes; "
                "Ctrl-C ends it sooner)"
            )
        if self.cfg.start != 0 or self.cfg.stride != 1:
            raise DatasetError(
                f"a live RealSense camera takes the newest frameset each time: data.start "
                f"({self.cfg.start}) and data.stride ({self.cfg.stride}) apply to recordings only"
            )
        self._feed = LiveFeed(self._source.stream(), _LIVE_TIMEOUT_S)
        self._cache = []
        self._first = self._frameset(0)
        if self.cfg.depth_scale is None:
            self.depth_scale = self._first.depth_scale

    @property
    def sequence(self) -> str:
        return Path(self.cfg.root).stem

    @property
    def live(self) -> bool:
        return self._feed is not None

    def live_stats(self) -> dict | None:
        if self._feed is None:
            return None
        return self._feed.stats()

    def close(self) -> None:
        if self._feed is not None:
            self._feed.close()

    def _frameset(self, raw_i: int) -> RealSenseFrame:
        if self._feed is not None:
            with self._lock:
                while len(self._cache) <= raw_i:  # frames are taken in order, each the newest
                    try:
                        self._cache.append(self._feed.take())
                    except StreamEnded as e:
                        raise DatasetError(
                            f"RealSense {self.cfg.root!r} stopped after {len(self._cache)} "
                            f"frames: {e}"
                        ) from e
                if len(self._cache) == self.cfg.max_frames:
                    self._feed.close()  # the run has its frames: the rest are not dropped ones
                return self._cache[raw_i]
        with self._lock:
            if self._cursor is None or raw_i < self._next - 1:
                self._cursor, self._next = self._source.stream(), 0
            while self._next <= raw_i:
                self._current = next(self._cursor, None)
                self._next += 1
                if self._current is None:
                    self._cursor = None
                    raise DatasetError(f"RealSense {self.cfg.root!r} ended before frame {raw_i}")
            if self._current.timestamp != self._stamps[raw_i][0]:
                raise DatasetError(
                    f"RealSense {self.cfg.root!r}: playback gave frame {raw_i} at "
                    f"{self._current.timestamp} s, {self._stamps[raw_i][0]} s when indexed"
                )
            return self._current

    def _raw_len(self) -> int:
        return self.cfg.max_frames if self._feed is not None else len(self._stamps)

    def _raw_intrinsics(self) -> tuple[Intrinsics, str]:
        return self._first.intrinsics, f"the colour stream of RealSense {self.cfg.root!r}"

    def _read_images(self, raw_i: int) -> RawImages:
        f = self._frameset(raw_i)
        where = f"RealSense {self.cfg.root!r} frame {raw_i} ({f.timestamp:.6f} s)"
        return RawImages(f.color, check_depth(f.depth, self.depth_scale, where), where, where)

    def _raw_timestamp(self, raw_i: int) -> float:
        if self._feed is not None:
            return self._frameset(raw_i).timestamp
        return self._stamps[raw_i][0]

    def _raw_depth_timestamp(self, raw_i: int) -> float:
        if self._feed is not None:
            return self._frameset(raw_i).depth_timestamp
        return self._stamps[raw_i][1]
