"""Runs that stop on their way: an error at a frame, a signal, a frame without depth. Each leaves a
resumable run folder (outputs so far, a checkpoint, metrics.json saying why), never a traceback."""

from __future__ import annotations

import json
import signal
from pathlib import Path

import cv2
import numpy as np
import pytest
import slam_fixtures as sf
import torch

from neuv_slam.config import load_config
from neuv_slam.datasets import make_dataset
from neuv_slam.run import main
from neuv_slam.runs.folder import is_complete
from neuv_slam.slam.system import SlamSystem

REPO = Path(__file__).resolve().parent.parent


def _config(tmp_path: Path, root: Path, extra: str = "") -> Path:
    path = tmp_path / "mine.yaml"
    path.write_text(
        f"inherit_from: {REPO / 'configs' / 'base.yaml'}\ndata:\n  dataset: folder\n  root: {root}\n"
        "tracking:\n  iters: 2\n  rays: 64\n  border: 2\nmapping:\n  iters: 2\n  first_iters: 3\n"
        f"  rays: 128\n  final_iters: 4\noutput:\n  render_frames: 1\n{extra}"
    )
    return path


def _error_lines(capsys) -> list[str]:
    return [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("error:")]


def test_a_corrupt_frame_stops_resumably_and_resume_ends_as_a_clean_run(
    tmp_path, make_folder, capsys
):
    root = make_folder(n=8)
    cfg = _config(tmp_path, root)
    clean = tmp_path / "clean"
    assert main([str(cfg), "--output", str(clean)]) == 0

    bad = root / "depth" / "5.png"
    good = bad.read_bytes()
    bad.write_bytes(b"not a png")
    out = tmp_path / "run"
    capsys.readouterr()
    assert main([str(cfg), "--output", str(out)]) == 2  # bad input, as before the run
    err = _error_lines(capsys)
    assert len(err) == 1 and "frame 5" in err[0] and "depth/5.png" in err[0], err
    assert f"--resume {out}" in err[0]
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] is False and metrics["frames"] == 5
    assert (
        metrics["stopped"]["frame"] == 5 and metrics["stopped"]["files"]["depth"] == "depth/5.png"
    )
    assert (out / "checkpoint.pt").is_file() and (out / "traj_est.txt").is_file()

    bad.write_bytes(good)  # the user repairs the file
    assert main(["--resume", str(out)]) == 0
    assert is_complete(out) and json.loads((out / "metrics.json").read_text())["stopped"] is None
    assert (out / "traj_est.txt").read_bytes() == (clean / "traj_est.txt").read_bytes()


def test_a_frame_without_depth_is_skipped_with_the_predicted_pose(tmp_path, make_folder):
    root = make_folder(n=5)
    depth = root / "depth" / "2.png"
    zero = np.zeros(cv2.imread(str(depth), cv2.IMREAD_UNCHANGED).shape, np.uint16)
    assert cv2.imwrite(str(depth), zero)
    out = tmp_path / "run"
    assert main([str(_config(tmp_path, root)), "--output", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    skipped = metrics["skipped_frames"]
    assert skipped["count"] == 1 and skipped["frames"][0]["frame"] == 2
    assert "valid depth at 0 of" in skipped["frames"][0]["reason"]
    online = sf.poses(out)  # the poses as booked, exact
    np.testing.assert_array_equal(online[2], online[1])  # the prediction of tracking.motion: zero
    assert "frame 2 skipped" in (out / "log.txt").read_text()


def test_a_paused_refinement_resumes_to_the_same_end(tmp_path, make_folder):
    """Mapper.refine_keyframes stopped after 3 of 8 steps, checkpointed and resumed in a new system,
    ends bit for bit where the uninterrupted refinement ends."""
    root = make_folder(n=4)
    cfg = load_config(_config(tmp_path, root), ["mapping.final_iters=8"])
    ds = make_dataset(cfg.data)

    def mapped() -> SlamSystem:
        system = SlamSystem(cfg, "cpu")
        for i in range(len(ds)):
            system.process(ds[i])
        return system

    whole = mapped()
    assert whole.finish()
    assert whole.refinement_s > 0
    paused = mapped()
    steps = iter(range(100))
    assert not paused.finish(lambda: next(steps) >= 3)
    state = paused.state_dict()
    resumed = SlamSystem(cfg, "cpu")
    resumed.load_state_dict(state)
    assert state["mapper"]["paused_refinement"]["done"] == 3
    before = state["refinement_s"]
    assert before > 0 and resumed.refinement_s == before  # its time so far travels with it
    assert resumed.finish()
    assert resumed.refinement_s > before
    for a, b in zip(whole.mapper.keyframes, resumed.mapper.keyframes, strict=True):
        assert torch.equal(a.c2w, b.c2w)
    for (name, a), b in zip(
        whole.nmap.field.state_dict().items(), resumed.nmap.field.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), name
    assert resumed.mapper.state_dict()["paused_refinement"] is None
    # Without a refinement nothing is counted: online_fps is then fps (runs.outputs).
    none = SlamSystem(load_config(_config(tmp_path, root), ["mapping.final_iters=0"]), "cpu")
    none.process(ds[0])
    assert none.finish() and none.refinement_s == 0.0


@pytest.mark.slow
def test_sigint_during_the_refinement_leaves_a_resumable_run(tmp_path, make_folder):
    root = make_folder(n=4)
    cfg = _config(tmp_path, root).read_text()
    # Long enough (about 10 s here) for the signal to arrive during it.
    cfg = cfg.replace("final_iters: 4", "final_iters: 600\n  final_visits: 0\n  final_share: 0")
    (tmp_path / "long.yaml").write_text(cfg)
    out = tmp_path / "run"
    env = sf.cli_env()
    proc = sf.start_cli([str(tmp_path / "long.yaml"), "--output", str(out)], env, tmp_path / "a")
    sf.wait_for_log(out / "log.txt", r"final refinement: 600 iterations", proc, timeout=120)
    proc.send_signal(signal.SIGINT)
    code, err = sf.finish(proc, tmp_path / "a", timeout=60)
    assert code == 130, err
    assert "during the final refinement" in err and "Traceback" not in err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["complete"] is False and "final refinement" in metrics["stopped"]["reason"]
    code, err = sf.run_cli(["--resume", str(out)], env, tmp_path / "b", timeout=300)
    assert code == 0, err
    assert is_complete(out)
