"""scripts/peer_open3d.py, the classical peer, on the Replica excerpt (noise-free depth, short motion).

Reference figures on all 20 frames (docs/results.md): frame-to-frame odometry 0.063 cm ATE,
frame-to-model 0.60 cm. A wrong pose composition (inverse or other side) drifts by centimetres.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from neuv_slam.runs.inputs import read_estimate

pytest.importorskip("open3d", reason="open3d is an eval dependency")
REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _peer():
    spec = importlib.util.spec_from_file_location("peer_open3d", REPO / "scripts/peer_open3d.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize(
    ("method", "frames", "bound_cm"), [("odometry", 20, 0.2), ("model", 8, 1.0)]
)
def test_peer_tracks_the_replica_excerpt(replica_dir, tmp_path, method, frames, bound_cm):
    out = tmp_path / method
    _peer().main(
        [
            str(REPO / "configs/replica/room0.yaml"),
            "--method",
            method,
            "--frames",
            str(frames),
            "--set",
            f"data.root={replica_dir}",
            "--output",
            str(out),
        ]
    )
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] and metrics["frames"] == frames
    assert metrics["ate"]["rmse_cm"] < bound_cm
    stamps, est = read_estimate(out)
    np.testing.assert_array_equal(stamps, np.arange(frames, dtype=float))
    assert np.abs(est[-1, :3, 3] - est[0, :3, 3]).max() > 0.01  # the camera did move


def test_peer_refuses_a_used_output_folder(replica_dir, tmp_path):
    (tmp_path / "old.txt").write_text("x")
    with pytest.raises(SystemExit, match="not empty"):
        config = str(REPO / "configs/replica/room0.yaml")
        _peer().main([config, "--set", f"data.root={replica_dir}", "--output", str(tmp_path)])
