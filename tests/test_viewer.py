"""The rerun live view (neuv_slam/runs/viewer.py): a short run with output.rerun_file writes a
recording that rerun reads back with the expected entities and one pose per frame; a run without
the viewer imports no rerun module."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from conftest import REPO

from neuv_slam.run import main

N_FRAMES = 5
# The built-in scene, tiny: the recording's content matters here, not the map.
TINY = [
    f"data.synthetic.n_frames={N_FRAMES}",
    "data.synthetic.width=64",
    "data.synthetic.height=48",
    "tracking.iters=2",
    "mapping.iters=1",
    "mapping.first_iters=3",
    "mapping.final_iters=0",
    "output.render_frames=0",
    "output.save_checkpoint=false",
    "output.viewer_render_every=2",
    "output.viewer_voxels_every=2",
]


def _sets(*overrides: str) -> list[str]:
    return [a for o in overrides for a in ("--set", o)]


def _rows(path) -> dict[str, list[int]]:
    """Entity path -> frame indices of its rows in the recording (static rows: -1)."""
    from rerun.chunk import RrdReader

    rows: dict[str, list[int]] = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        frames = batch.column("frame").to_pylist() if "frame" in batch.schema.names else None
        rows.setdefault(chunk.entity_path, []).extend(frames or [-1] * chunk.num_rows)
    return rows


def test_recording_has_every_frame(tmp_path):
    pytest.importorskip("rerun", reason="the viewer extra (pip install '.[viewer]') is missing")
    out = tmp_path / "run"
    args = [str(REPO / "configs/demo.yaml"), "--output", str(out), "--preset", "fast"]
    assert main([*args, *_sets(*TINY, "output.rerun_file=run.rrd")]) == 0
    rows = _rows(out / "run.rrd")
    every = list(range(N_FRAMES))
    for entity in (
        "/world/camera",
        "/world/camera/image/rgb",
        "/world/camera/image/depth",
        "/world/trajectory/estimate",
        "/world/trajectory/ground_truth",
    ):
        assert sorted(rows[entity]) == every, entity
    assert rows["/world/camera/image"] == [-1]  # the Pinhole, static
    assert sorted(rows["/tracking/loss"]) == every[1:]  # frame 0 is the anchor, not tracked
    assert sorted(rows["/timing/fps"]) == every[1:]
    for entity in ("/render/rgb", "/render/depth", "/world/voxels/sparse", "/world/voxels/dense"):
        assert sorted(rows[entity]) == [0, 2, 4], entity


def test_poses_in_the_recording_are_the_online_trajectory(tmp_path):
    pytest.importorskip("rerun", reason="the viewer extra (pip install '.[viewer]') is missing")
    from rerun.chunk import RrdReader

    from neuv_slam.metrics.trajectory import read_tum

    out = tmp_path / "run"
    args = [str(REPO / "configs/demo.yaml"), "--output", str(out), "--preset", "fast"]
    assert main([*args, *_sets(*TINY, "output.rerun_file=run.rrd")]) == 0
    translations = {}
    for chunk in RrdReader(out / "run.rrd").stream():
        if chunk.entity_path != "/world/camera":
            continue
        batch = chunk.to_record_batch()
        column = next(n for n in batch.schema.names if n.endswith("translation"))
        for frame, t in zip(
            batch.column("frame").to_pylist(), batch.column(column).to_pylist(), strict=True
        ):
            translations[frame] = np.asarray(t, dtype=np.float64).reshape(3)
    _, online = read_tum(out / "traj_online.tum")  # the poses as tracked, when they were logged
    got = np.stack([translations[i] for i in range(N_FRAMES)])
    np.testing.assert_allclose(got, online[:, :3, 3], atol=1e-6)  # logged as float32


def test_no_rerun_import_without_the_viewer(tmp_path):
    code = (
        "import sys; from neuv_slam.run import main; "
        f"rc = main({[str(REPO / 'configs/demo.yaml'), '--output', str(tmp_path / 'run'), '--preset', 'fast', *_sets(*TINY)]!r}); "
        "assert rc == 0, rc; "
        "loaded = sorted(m for m in sys.modules if m == 'rerun' or m.startswith(('rerun.', 'rerun_'))); "
        "print('RERUN', loaded)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO)
    assert res.returncode == 0, res.stderr[-2000:]
    assert "RERUN []" in res.stdout


def test_viewer_options_checked():
    from neuv_slam.config import ConfigError, load_config

    demo = REPO / "configs/demo.yaml"
    with pytest.raises(ConfigError, match=r"output.rerun_file: expected off / empty with slam"):
        load_config(demo, ["slam.mode=multiprocess", "output.rerun_file=run.rrd"])
    with pytest.raises(ConfigError, match=r"output.viewer_render_every: expected >= 0"):
        load_config(demo, ["output.viewer_render_every=-1"])
