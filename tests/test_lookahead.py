"""Odometry measured one frame ahead (slam.lookahead) against the same odometry measured inline."""

from __future__ import annotations

import itertools
import threading

import pytest
import slam_fixtures as sf
import torch

from neuv_slam.datasets import make_dataset
from neuv_slam.slam import system as system_module
from neuv_slam.slam.lookahead import AheadOdometry, odometry_ahead
from neuv_slam.slam.odometry import frame_to_frame
from neuv_slam.slam.system import SlamSystem


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    cfg = sf.slam_config(
        sf.scene_cache(tmp_path_factory),
        "tracking.method=gauss_newton",
        "tracking.motion=odometry",
        "tracking.iters=3",
    )
    return cfg, make_dataset(cfg.data)


def _workers() -> list[str]:
    return [t.name for t in threading.enumerate() if t.name.startswith("odometry-ahead")]


def test_each_frame_comes_with_its_odometry_against_the_one_before(scene):
    _, ds = scene
    # consumed as the runners do: each frame's odometry taken before the next frame is asked for
    got = [
        (frame, ahead and ahead.motion()) for frame, ahead in odometry_ahead(ds.frames(2, 3), "cpu")
    ]
    assert [f.index for f, _ in got] == list(range(3, len(ds)))
    assert got[0][1] is None
    for (before, _), (frame, motion) in itertools.pairwise(got):
        expect, _ = frame_to_frame(
            torch.as_tensor(frame.depth), torch.as_tensor(before.depth), frame.intrinsics
        )
        assert torch.equal(motion, expect)
    assert _workers() == []


def test_a_loading_error_comes_where_its_frame_is_asked_for(scene):
    _, ds = scene

    def frames():
        yield ds[0]
        yield ds[1]
        raise OSError("frame 2: unreadable")

    it = odometry_ahead(frames(), "cpu")
    assert next(it)[0].index == 0
    frame, ahead = next(it)  # frame 2 was read (and failed) before frame 1 was handed out
    assert frame.index == 1 and ahead.reference == 0
    with pytest.raises(OSError, match="frame 2"):
        next(it)
    assert _workers() == []


def test_closing_early_stops_the_worker(scene):
    _, ds = scene
    it = odometry_ahead(ds.frames(0, 0), "cpu")
    next(it)
    next(it)
    it.close()
    assert _workers() == []


def test_tracking_takes_the_odometry_ahead_only_against_its_reference(scene, monkeypatch):
    """Against the frame it was measured from, the odometry ahead replaces the inline one and
    gives the same track, bit for bit; against another frame it is not used."""
    cfg, ds = scene
    first = SlamSystem(cfg, "cpu")
    first.process(ds[0])
    state = first.state_dict()

    def after_frame_0() -> SlamSystem:
        system = SlamSystem(cfg, "cpu")
        system.load_state_dict(state)
        return system

    frame = first.to_device(ds[1])
    expect = after_frame_0().track(frame)
    calls = []

    def counted(*args):
        calls.append(args)
        return frame_to_frame(*args)

    monkeypatch.setattr(system_module, "frame_to_frame", counted)
    ahead = next(a for f, a in odometry_ahead(ds.frames(0, 0), "cpu") if f.index == 1)
    assert ahead.reference == 0
    res = after_frame_0().track(frame, ahead)
    assert calls == []
    assert torch.equal(res.c2w, expect.c2w) and torch.equal(res.start, expect.start)
    elsewhere = AheadOdometry(5, ahead.future)
    assert torch.equal(after_frame_0().track(frame, elsewhere).c2w, expect.c2w)
    assert len(calls) == 1


@pytest.mark.parametrize(
    "option, ahead",
    [(None, True), ("tracking.odometry_ahead=false", False), ("tracking.motion=zero", False)],
)
def test_the_runners_read_ahead_only_where_odometry_starts_tracking(
    tmp_path_factory, option, ahead
):
    extra = ["tracking.method=gauss_newton"] + ([option] if option else [])
    cfg = sf.slam_config(sf.scene_cache(tmp_path_factory), *extra)
    frames = SlamSystem(cfg, "cpu").frames(make_dataset(cfg.data), 0)
    got = [next(frames)[1] for _ in range(3)]
    frames.close()
    assert got[0] is None
    assert all(isinstance(a, AheadOdometry) == ahead for a in got[1:])
