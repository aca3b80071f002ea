"""Rendering under the same training volume (paper Table 5): metrics.json `same_volume`.

Short sequential runs of the small synthetic scene: the rendered frames are every n-th processed
one; the value at the last of them is recomputed from the final checkpoint with rays and PSNR built
here in numpy; a resumed run keeps the frames rendered before it stopped; the renders leave the
run's poses and map bit for bit as without them (0 = off); the two-process mode says it did not
measure it.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import slam_fixtures as sf
import torch

from neuv_slam.datasets import make_dataset
from neuv_slam.runs.outputs import write_run_outputs
from neuv_slam.runs.runner import run_slam
from neuv_slam.slam.system import SlamSystem

EVERY = 5
FRAMES = 11  # processed frames 0..10: renders after frames 0, 5 and 10, the last one


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return sf.scene_cache(tmp_path_factory)


def _run(out, cache, *extra: str, resume: bool = False) -> dict:
    # Without the final refinement: the checkpoint then holds the map the last render saw, and a
    # finished 6-frame run extended to 11 frames matches an 11-frame run (the refinement runs once,
    # at the end of a run, so an extended run would have had it in its middle).
    cfg = sf.slam_config(
        cache,
        f"output.dir={out}",
        f"eval.same_volume_every={EVERY}",
        "mapping.final_iters=0",
        *extra,
    )
    out.mkdir(parents=True, exist_ok=True)
    return run_slam(cfg, make_dataset(cfg.data), out, resume=resume)


@pytest.fixture(scope="module")
def run11(tmp_path_factory, cache):
    out = tmp_path_factory.mktemp("same_volume")
    return out, _run(out, cache, f"data.max_frames={FRAMES}")


def _psnr_from_checkpoint(run_dir, cache, position: int) -> float:
    """The last processed frame (at `position`) rendered from the final checkpoint: rays through the
    pixel centres built here in float64 numpy, the map's ray renderer, PSNR in numpy."""
    cfg = sf.slam_config(cache)
    system = SlamSystem(cfg, "cpu")
    system.load_state_dict(sf.final_state(run_dir))
    assert system.frames_done == position + 1
    frame = make_dataset(cfg.data)[position]
    k = frame.intrinsics
    c2w = np.asarray(system.traj.c2w[position], dtype=np.float64)
    v, u = np.mgrid[0 : k.height, 0 : k.width]
    d_cam = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones(u.shape)], -1).reshape(-1, 3)
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    d = torch.as_tensor(d_cam @ c2w[:3, :3].T, dtype=torch.float32)
    o = torch.as_tensor(np.broadcast_to(c2w[:3, 3], d.shape).copy(), dtype=torch.float32)
    with torch.no_grad():
        rr = system.nmap.render(o, d, torch.full((d.shape[0],), cfg.render.max_depth))
    rgb = np.zeros((d.shape[0], 3))
    hit = rr.out.ok.numpy()
    rgb[rr.kept.numpy()[hit]] = rr.out.color[hit].numpy()
    rgb = np.clip(rgb.reshape(k.height, k.width, 3), 0, 1)
    mse = np.mean((rgb - np.asarray(frame.rgb, dtype=np.float64)) ** 2)
    return float(10 * np.log10(1.0 / mse))


@pytest.mark.slow
def test_frames_are_every_nth_and_the_value_recomputes(run11, cache):
    run_dir, metrics = run11
    sv = json.loads((run_dir / "metrics.json").read_text())["same_volume"]
    assert sv == metrics["same_volume"]
    assert [p["frame"] for p in sv["per_frame"]] == [0, 5, 10]
    assert all(p["mapped"] for p in sv["per_frame"]) and sv["every"] == EVERY
    values = [p["psnr"] for p in sv["per_frame"]]
    assert sv["psnr"] == pytest.approx(np.mean(values), abs=1e-12)
    assert 5 < min(values) and sv["render_s"] > 0
    assert "every 5-th processed frame" in sv["protocol"] and "estimated pose" in sv["protocol"]
    ref = _psnr_from_checkpoint(run_dir, cache, FRAMES - 1)
    print(f"same-volume PSNR at frame 10: {values[-1]:.4f} dB, recomputed {ref:.4f} dB")
    assert values[-1] == pytest.approx(ref, abs=1e-3)


@pytest.mark.slow
def test_resumed_run_keeps_the_frames_rendered_before(tmp_path, run11, cache):
    """A run of the first 6 frames continued to 11 (as --resume does after Ctrl-C) ends with the
    frames and values of the uninterrupted run: sequential runs are deterministic."""
    out = tmp_path / "run"
    first = _run(out, cache, "data.max_frames=6")
    assert [p["frame"] for p in first["same_volume"]["per_frame"]] == [0, 5]
    resumed = _run(out, cache, f"data.max_frames={FRAMES}", resume=True)
    assert resumed["same_volume"]["per_frame"] == run11[1]["same_volume"]["per_frame"]


@pytest.mark.slow
def test_frames_not_mapped_are_flagged(tmp_path, cache):
    metrics = _run(tmp_path, cache, "data.max_frames=6", "mapping.every=2")
    sv = metrics["same_volume"]
    assert [(p["frame"], p["mapped"]) for p in sv["per_frame"]] == [(0, True), (5, False)]
    assert "not a multiple of mapping.every=2" in sv["protocol"]


@pytest.mark.slow
def test_zero_turns_it_off_and_the_renders_leave_the_run_unchanged(tmp_path, run11, cache):
    off = _run(tmp_path, cache, f"data.max_frames={FRAMES}", "eval.same_volume_every=0")
    assert "same_volume" not in off
    a, b = sf.final_state(tmp_path), sf.final_state(run11[0])
    np.testing.assert_array_equal(np.stack(a["traj"]["c2w"]), np.stack(b["traj"]["c2w"]))
    for part in ("hmv", "field"):
        for key, value in b["nmap"][part].items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(a["nmap"][part][key], value), (part, key)


def test_multiprocess_records_not_measured(tmp_path, cache):
    off = _run(tmp_path / "off", cache, "data.max_frames=1", "eval.same_volume_every=0")
    assert "same_volume" not in off
    cfg = sf.slam_config(cache, "slam.mode=multiprocess", f"eval.same_volume_every={EVERY}")
    system = SlamSystem(cfg, "cpu")
    system.load_state_dict(sf.final_state(tmp_path / "off"))
    (tmp_path / "mp").mkdir()
    metrics = write_run_outputs(
        system, make_dataset(cfg.data), cfg, tmp_path / "mp", 1.0, complete=True
    )
    assert metrics["same_volume"]["psnr"] is None
    assert "not measured: slam.mode=multiprocess" in metrics["same_volume"]["protocol"]
