"""The run-folder evaluation library (neuv_slam/runs/evaluate.py and its parts) behind scripts/eval_run.py.

The end-to-end checks of the evaluation on a run of the built-in scene are in tests/test_tables.py
(they feed the tables); here: the script is only the command line, timestamp pairing against a loop,
and the run-folder errors.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from neuv_slam.metrics.trajectory import write_matrices, write_tum
from neuv_slam.runs import evaluate as run_eval
from neuv_slam.runs import inputs as run_folder
from neuv_slam.runs import render_eval
from neuv_slam.runs.inputs import TIMESTAMP_TOL, pair_timestamps, read_estimate

REPO = Path(__file__).resolve().parents[1]


def test_every_public_name_imports_and_the_script_is_the_library():
    for module in (run_folder, render_eval, run_eval):
        assert all(hasattr(module, name) for name in module.__all__), module.__name__
    spec = importlib.util.spec_from_file_location("eval_run", REPO / "scripts/eval_run.py")
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    assert script.evaluate is run_eval.evaluate and script.build_parser is run_eval.build_parser


def _pair_loop(ref: np.ndarray, query: np.ndarray) -> list[int]:
    """For each query the index of the nearest ref timestamp (the first of equals), if within tol."""
    out = []
    for q in query:
        best = min(range(len(ref)), key=lambda i: (abs(ref[i] - q), i))
        out.append(best if abs(ref[best] - q) < TIMESTAMP_TOL else -1)
    return out


def test_pair_timestamps_matches_a_loop():
    rng = np.random.default_rng(0)
    ref = np.round(rng.permutation(np.arange(40) * 0.1 + 3.0), 6)  # unsorted, as a file may be
    query = np.concatenate(
        [
            ref[rng.integers(0, 40, 25)] + rng.uniform(-0.5, 0.5, 25) * TIMESTAMP_TOL,  # matches
            ref[rng.integers(0, 40, 10)] + 0.05,  # half-way between frames: none
            [2.0, 10.0],  # outside the sequence
        ]
    )
    idx = pair_timestamps(ref, query)
    assert idx.tolist() == _pair_loop(ref, query)
    assert (idx[:25] >= 0).all() and (idx[25:] == -1).all()


def test_read_estimate_names_the_missing_or_inconsistent_file(tmp_path):
    with pytest.raises(ValueError, match=r"traj_est.txt is missing"):
        read_estimate(tmp_path)
    poses = np.tile(np.eye(4), (3, 1, 1))
    write_matrices(tmp_path / "traj_est.txt", poses)
    write_tum(tmp_path / "traj_est.tum", np.array([0.0, 0.1]), poses[:2])
    with pytest.raises(ValueError, match=r"traj_est.tum has 2 lines but traj_est.txt has 3"):
        read_estimate(tmp_path)
    write_tum(tmp_path / "traj_est.tum", np.array([0.0, 0.1, 0.2]), poses)
    stamps, est = read_estimate(tmp_path)
    assert stamps.tolist() == [0.0, 0.1, 0.2] and np.array_equal(est, poses)
