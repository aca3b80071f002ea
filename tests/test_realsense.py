"""The RealSense loader (neuv_slam/datasets/realsense.py) through a fake source in place of its
pyrealsense2 seam: frame assembly, depth scale and intrinsics from the device, overrides, playback
order, live capture; and the real seam where pyrealsense2 is installed."""

from __future__ import annotations

import dataclasses
import importlib.util
import itertools
import time

import numpy as np
import pytest

from neuv_slam.config import DataConfig
from neuv_slam.datasets import DatasetError, Intrinsics, make_dataset
from neuv_slam.datasets.realsense import RealSenseDataset, RealSenseFrame

K = Intrinsics(380.5, 381.0, 319.25, 239.75, 64, 48)
N = 6


def _frames() -> list[RealSenseFrame]:
    rng = np.random.default_rng(0)
    return [
        RealSenseFrame(
            color=rng.integers(0, 256, (48, 64, 3), dtype=np.uint8),
            depth=rng.integers(0, 4000, (48, 64), dtype=np.uint16),
            intrinsics=K,
            depth_scale=1000.0,  # a D400's 0.001 m per unit
            timestamp=1000.0 + i / 30,
            depth_timestamp=1000.0 + i / 30 + 0.001,
        )
        for i in range(N)
    ]


class FakeSource:
    """Plays _frames(); counts its playbacks. root 'live' or a serial number: a live camera."""

    plays = 0

    def __init__(self, root: str) -> None:
        self.live = not root.endswith(".bag")
        self.frames = _frames()

    def stream(self):
        FakeSource.plays += 1
        yield from self.frames


@pytest.fixture
def fake(monkeypatch):
    monkeypatch.setattr(RealSenseDataset, "source_class", FakeSource)
    FakeSource.plays = 0
    return _frames()


def _open(root: str = "rec.bag", **kw):
    return make_dataset(DataConfig(dataset="realsense", root=root, **kw))


def test_frames_from_the_device(fake):
    ds = _open()
    assert len(ds) == N and ds.intrinsics == K and ds.depth_scale == 1000.0
    assert ds.sequence == "rec"
    np.testing.assert_array_equal(ds.timestamps, [f.timestamp for f in fake])
    np.testing.assert_array_equal(ds.depth_timestamps, [f.depth_timestamp for f in fake])
    for i, frame in enumerate(ds):
        np.testing.assert_array_equal(frame.rgb, fake[i].color.astype(np.float32) / np.float32(255))
        np.testing.assert_array_equal(
            frame.depth, fake[i].depth.astype(np.float32) / np.float32(1000)
        )
        assert frame.c2w_gt is None
    assert FakeSource.plays == 2  # once to index, once to read in order


def test_playback_restarts_only_for_backward_reads(fake):
    ds = _open()
    ds[3], ds[3], ds[5]
    assert FakeSource.plays == 2
    np.testing.assert_array_equal(ds[1].depth, fake[1].depth / np.float32(1000))
    assert FakeSource.plays == 3


def test_overrides_and_processing(fake):
    ds = _open(fx=400.0, depth_scale=500.0, downscale=2, stride=2)
    assert len(ds) == 3 and ds.depth_scale == 500.0
    assert (ds.intrinsics.fx, ds.intrinsics.fy) == (200.0, K.fy / 2)
    assert ds.intrinsics.width == 32 and ds[1].timestamp == fake[2].timestamp
    np.testing.assert_array_equal(ds[1].depth, fake[2].depth[1::2, 1::2] / np.float32(500))


class FakeCamera(FakeSource):
    """A live camera: _frames() over and over at `rate` framesets per second, new timestamps."""

    rate = 500.0
    opened = 0
    closed = 0

    def stream(self):
        FakeCamera.opened += 1
        try:
            for i in itertools.count():
                time.sleep(1.0 / self.rate)
                f = self.frames[i % N]
                yield dataclasses.replace(f, timestamp=1000.0 + i / self.rate)
        finally:
            FakeCamera.closed += 1


@pytest.fixture
def camera(monkeypatch):
    monkeypatch.setattr(RealSenseDataset, "source_class", FakeCamera)
    FakeCamera.opened = FakeCamera.closed = 0
    return _frames()


def test_live_camera_takes_the_newest_frameset_and_counts_the_dropped(camera):
    with pytest.raises(DatasetError, match=r"live RealSense camera needs data.max_frames"):
        _open("live")
    with pytest.raises(DatasetError, match=r"data.start \(0\) and data.stride \(2\) apply to"):
        _open("live", max_frames=4, stride=2)
    ds = _open("123456789012", max_frames=5)
    assert ds.live and len(ds) == 5 and ds.depth_scale == 1000.0
    stamps = []
    for frame in ds:
        time.sleep(0.05)  # a slow run: about 25 framesets arrive meanwhile
        stamps.append(frame.timestamp)
    assert np.all(np.diff(stamps) > 0)
    assert ds[2].timestamp == stamps[2]  # taken frames are kept for the outputs
    stats = ds.live_stats()
    assert stats["taken"] == 5 and stats["dropped"] >= 40
    assert stats["received"] >= stats["taken"] + stats["dropped"]
    # every frameset delivered up to the last one taken was taken or dropped
    assert round((stamps[-1] - 1000.0) * FakeCamera.rate) + 1 <= stats["taken"] + stats["dropped"]
    ds.close()
    deadline = time.time() + 2
    while FakeCamera.closed == 0 and time.time() < deadline:
        time.sleep(0.01)
    assert FakeCamera.opened == FakeCamera.closed == 1  # the camera is released


def test_empty_recording(monkeypatch):
    class Empty(FakeSource):
        def stream(self):
            return iter(())

    monkeypatch.setattr(RealSenseDataset, "source_class", Empty)
    with pytest.raises(DatasetError, match=r"RealSense 'rec.bag' gave no colour \+ depth frameset"):
        _open()


def test_without_pyrealsense2():
    if importlib.util.find_spec("pyrealsense2") is not None:
        pytest.skip("pyrealsense2 is installed: the missing-package message cannot be seen")
    with pytest.raises(
        DatasetError, match=r"needs pyrealsense2: pip install 'neuv-slam\[realsense\]'"
    ):
        _open()


def test_real_seam_refuses_a_missing_recording(tmp_path):
    pytest.importorskip(
        "pyrealsense2", reason="pyrealsense2 (the realsense extra) is not installed"
    )
    with pytest.raises(DatasetError, match=r"RealSense recording not found"):
        _open(str(tmp_path / "missing.bag"))
