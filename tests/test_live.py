"""Live input (neuv_slam/datasets/live.py): the newest item to a slow reader, the rest counted as
dropped; and a run on a (fake) live camera, which Ctrl-C ends as the end of its input."""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import signal
import threading
import time
from typing import ClassVar

import numpy as np
import pytest
import slam_fixtures as sf

from neuv_slam.datasets import make_dataset
from neuv_slam.datasets.live import LiveFeed, StreamEnded
from neuv_slam.datasets.realsense import RealSenseDataset, RealSenseFrame
from neuv_slam.runs.runner import run_slam


def _paced(n: int, every_s: float):
    for i in range(n):
        time.sleep(every_s)
        yield i


def test_a_slow_reader_gets_the_newest_items_and_the_rest_are_counted():
    feed = LiveFeed(_paced(200, 0.001), timeout_s=5.0)
    taken = []
    with pytest.raises(StreamEnded, match="the stream ended"):
        while True:
            taken.append(feed.take())
            time.sleep(0.01)
    stats = feed.stats()
    assert taken == sorted(set(taken)) and taken[-1] == 199  # in order, up to the last one
    assert stats == {"received": 200, "taken": len(taken), "dropped": 200 - len(taken)}
    assert 5 < len(taken) < 100


def test_a_fast_reader_drops_nothing_and_close_stops_the_count():
    feed = LiveFeed(_paced(1000, 0.005), timeout_s=5.0)
    taken = [feed.take() for _ in range(20)]
    assert taken == list(range(20)) and feed.stats()["dropped"] == 0
    feed.close()
    time.sleep(0.1)
    assert feed.stats()["received"] <= 21


def test_a_failing_or_silent_stream_ends_the_feed_with_the_reason():
    def failing():
        yield 1
        raise OSError("USB disconnected")

    feed = LiveFeed(failing(), timeout_s=5.0)
    assert feed.take() == 1
    with pytest.raises(StreamEnded, match="USB disconnected") as e:
        feed.take()
    assert isinstance(e.value.__cause__, OSError)

    gate = threading.Event()

    def silent():
        yield 1
        gate.wait()
        yield 2

    feed = LiveFeed(silent(), timeout_s=0.2)
    assert feed.take() == 1
    with pytest.raises(StreamEnded, match=r"no new frame for 0\.2 s"):
        feed.take()
    gate.set()


class _Camera:
    """A live camera showing the built-in scene's frames over and over, at 100 framesets per second
    (faster than this CPU runs SLAM, so frames are dropped)."""

    frames: ClassVar[list[RealSenseFrame]] = []

    def __init__(self, root: str) -> None:
        self.live = True

    def stream(self):
        for i in itertools.count():
            time.sleep(0.01)
            yield dataclasses.replace(self.frames[i % len(self.frames)], timestamp=i / 100.0)


@pytest.fixture
def camera(tmp_path_factory, monkeypatch):
    """The scene cache; RealSense sources are _Camera meanwhile."""
    cache = sf.scene_cache(tmp_path_factory)
    scene = make_dataset(sf.slam_config(cache).data)
    _Camera.frames = [
        RealSenseFrame(
            color=np.round(f.rgb * 255).astype(np.uint8),
            depth=np.round(f.depth * 1000).astype(np.uint16),
            intrinsics=scene.intrinsics,
            depth_scale=1000.0,
            timestamp=0.0,
            depth_timestamp=0.0,
        )
        for f in (scene[i] for i in range(6))
    ]
    monkeypatch.setattr(RealSenseDataset, "source_class", _Camera)
    return cache


def test_ctrl_c_ends_a_live_run_complete_with_the_dropped_frames_counted(
    camera, tmp_path, monkeypatch
):
    read = RealSenseDataset._read_images
    pressed = []

    def read_then_ctrl_c(self, raw_i):
        if raw_i == 3 and not pressed:  # the user presses Ctrl-C while frame 3 is processed
            pressed.append(raw_i)
            os.kill(os.getpid(), signal.SIGINT)
        return read(self, raw_i)

    monkeypatch.setattr(RealSenseDataset, "_read_images", read_then_ctrl_c)
    cfg = sf.slam_config(
        camera,
        "data.dataset=realsense",
        "data.root=live",
        "data.max_frames=50",
    )
    ds = make_dataset(cfg.data)
    metrics = run_slam(cfg, ds, tmp_path)
    ds.close()
    assert metrics["complete"] is True and metrics["stopped"] is None
    assert metrics["frames"] == 4  # frames 0-3: the one in progress is finished
    live = metrics["live"]
    assert live["taken"] == 4 and live["dropped"] > 10
    # counting stopped with the input: the refinement and outputs took long enough for hundreds more
    assert live["received"] <= live["taken"] + live["dropped"] + 1
    assert json.loads((tmp_path / "metrics.json").read_text())["live"] == live
    assert (tmp_path / "mesh.ply").stat().st_size > 0


def test_a_live_source_is_not_read_ahead(camera, monkeypatch):
    """data.prefetch does not apply to a live camera: a frame read ahead would be processed late."""
    read = RealSenseDataset._read_images
    calls = []

    def counted(self, raw_i):
        calls.append(raw_i)
        return read(self, raw_i)

    monkeypatch.setattr(RealSenseDataset, "_read_images", counted)
    cfg = sf.slam_config(
        camera, "data.dataset=realsense", "data.root=live", "data.max_frames=10", "data.prefetch=2"
    )
    ds = make_dataset(cfg.data)
    frames = ds.frames(cfg.data.prefetch)
    try:
        next(frames)
        time.sleep(0.3)  # a prefetching thread would have read two more frames by now
        assert len(calls) == 1
    finally:
        frames.close()
        ds.close()
