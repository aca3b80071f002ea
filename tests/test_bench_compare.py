"""scripts/bench_compare.py: the run order, the summary's figures, and each tree running its own code.

The trees here are stubs whose `neuv_slam.run` and `scripts/peer_open3d.py` write a metrics.json
(FPS named by the tree) and a trajectory, so the test runs in about a second.
"""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location(
        "bench_compare", REPO / "scripts/bench_compare.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _write_run(folder: Path, fps: float, traj: str, ate: float = 1.0) -> None:
    folder.mkdir(parents=True)
    (folder / "metrics.json").write_text(
        json.dumps({"timing": {"fps": fps}, "ate": {"rmse_cm": ate}})
    )
    (folder / "traj_est.txt").write_text(traj)


def test_schedule_puts_the_peer_around_interleaved_pairs():
    bc = _module()
    assert bc.schedule(2) == [
        ("peer", 0),
        ("old", 1),
        ("new", 1),
        ("old", 2),
        ("new", 2),
        ("peer", 3),
    ]
    with pytest.raises(ValueError, match="rounds"):
        bc.schedule(0)


def test_summary_ratios_peer_share_and_identity(tmp_path):
    bc = _module()
    _write_run(tmp_path / "peer0", 4.0, "")
    _write_run(tmp_path / "peer3", 6.0, "")
    _write_run(tmp_path / "old1", 1.0, "a 1\n")
    _write_run(tmp_path / "new1", 1.5, "a 1\n")
    _write_run(tmp_path / "old2", 2.0, "a 1\n")
    _write_run(tmp_path / "new2", 2.2, "a 2\n")  # another trajectory
    s = bc.summarise(tmp_path, 2)
    assert s["peer_fps_mean"] == 5.0
    assert [p["new_over_old"] for p in s["rounds"]] == pytest.approx([1.5, 1.1])
    assert [p["identical_trajectory"] for p in s["rounds"]] == [True, False]
    assert s["new_over_old_median"] == pytest.approx(1.3)
    assert s["trees"]["old"] == pytest.approx({"fps_median": 1.5, "over_peer": 0.3})
    assert s["trees"]["new"] == pytest.approx({"fps_median": 1.85, "over_peer": 0.37})


def test_a_missing_run_names_its_folder(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"old1: no metrics\.json"):
        _module().read_run(tmp_path / "old1")


_RUN_STUB = """
import json, sys
from pathlib import Path
args = sys.argv[1:]
out = Path(args[args.index("--output") + 1])
out.mkdir(parents=True)
(out / "metrics.json").write_text(json.dumps({"timing": {"fps": FPS}, "ate": {"rmse_cm": 1.0}}))
(out / "traj_est.txt").write_text(" ".join(a for a in args if a != str(out)))
"""


def _stub_tree(root: Path, fps: float) -> Path:
    (root / "neuv_slam").mkdir(parents=True)
    (root / "neuv_slam" / "__init__.py").write_text("")
    (root / "neuv_slam" / "run.py").write_text(_RUN_STUB.replace("FPS", str(fps)))
    (root / "scripts").mkdir()
    (root / "scripts" / "peer_open3d.py").write_text(_RUN_STUB.replace("FPS", "10.0"))
    return root


def test_each_tree_runs_its_own_code_with_the_same_arguments(tmp_path):
    old, new = _stub_tree(tmp_path / "old", 1.0), _stub_tree(tmp_path / "new", 2.0)
    out = tmp_path / "out"
    cmd = [sys.executable, str(REPO / "scripts/bench_compare.py"), str(old), str(new)]
    cmd += ["--out", str(out), "--rounds", "2", "--", "configs/x.yaml", "--set", "a=1"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 0, done.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["peer_fps_mean"] == 10.0
    assert [p["new_over_old"] for p in s["rounds"]] == [2.0, 2.0]
    assert all(p["identical_trajectory"] for p in s["rounds"])  # the same arguments reached both
    assert (out / "new1" / "traj_est.txt").read_text() == "configs/x.yaml --set a=1 --output"
    assert "new / old, median of the rounds: 2.000" in done.stdout


def test_a_failing_run_stops_with_its_log(tmp_path):
    old, new = _stub_tree(tmp_path / "old", 1.0), _stub_tree(tmp_path / "new", 2.0)
    (old / "neuv_slam" / "run.py").write_text("raise SystemExit(3)")
    cmd = [sys.executable, str(REPO / "scripts/bench_compare.py"), str(old), str(new)]
    cmd += ["--out", str(tmp_path / "out"), "--", "configs/x.yaml"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 1
    assert "old1 failed (3)" in done.stderr and "old1.log" in done.stderr


def test_an_out_folder_with_runs_in_it_is_refused(tmp_path):
    old, new = _stub_tree(tmp_path / "old", 1.0), _stub_tree(tmp_path / "new", 2.0)
    (tmp_path / "out" / "new1").mkdir(parents=True)
    cmd = [sys.executable, str(REPO / "scripts/bench_compare.py"), str(old), str(new)]
    cmd += ["--out", str(tmp_path / "out"), "--", "configs/x.yaml"]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=tmp_path)
    assert done.returncode == 2 and "already holds new1" in done.stderr
    assert not (tmp_path / "out" / "peer0").exists()
