"""scripts/bench_iter.py: every call of the timed frame does the same work, and the figures say so."""

from __future__ import annotations

import importlib.util

import pytest
import slam_fixtures as sf


def _module():
    spec = importlib.util.spec_from_file_location("bench_iter", sf.REPO / "scripts/bench_iter.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return sf.scene_cache(tmp_path_factory)


def test_iterations_are_timed_within_their_calls(cache):
    cfg = sf.slam_config(cache, "data.max_frames=3", "mapping.first_iters=10", "mapping.iters=3")
    t = _module().time_iterations(cfg, frames=2, tracks=2, maps=2)
    assert set(t) == {"track_call_ms", "track_iter_ms", "map_call_ms", "map_iter_ms"}
    assert 0 < t["track_iter_ms"] < t["track_call_ms"]
    # A mapping call runs mapping.iters iterations plus the integration of the frame.
    assert 0 < 3 * t["map_iter_ms"] < t["map_call_ms"]


def test_too_few_frames_is_a_clear_error(cache):
    cfg = sf.slam_config(cache, "data.max_frames=2")
    with pytest.raises(SystemExit, match="--frames 2 needs at least 3 frames"):
        _module().time_iterations(cfg, frames=2, tracks=1, maps=1)
