"""The command line: a good run writes config + completion marker; bad input exits 2 and leaves nothing."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml

from neuv_slam.config import load_config
from neuv_slam.run import main
from neuv_slam.runs.folder import is_complete

REPO = Path(__file__).resolve().parent.parent


@pytest.fixture
def folder_config(tmp_path, make_folder) -> Path:
    root = make_folder(n=4)
    path = tmp_path / "mine.yaml"
    path.write_text(
        f"inherit_from: {REPO / 'configs' / 'base.yaml'}\ndata:\n  dataset: folder\n  root: {root}\n"
        # Few iterations: these tests are about the command line, not about accuracy.
        "tracking:\n  iters: 2\n  rays: 64\nmapping:\n  iters: 2\n  first_iters: 3\n  rays: 128\n"
        "output:\n  render_frames: 1\n"
    )
    return path


def test_run_writes_resolved_config_and_marker(tmp_path, folder_config, capsys):
    out = tmp_path / "run"
    assert main([str(folder_config), "--output", str(out), "--set", "mapping.iters=3"]) == 0
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["mapping"]["iters"] == 3 and saved["name"] == "mine"
    assert saved["output"]["dir"] == str(out)
    assert len(saved["_run"]["git_commit"]) >= 7 and "mapping.iters=3" in saved["_run"]["command"]
    assert json.loads((out / "metrics.json").read_text())["frames"] == 4 and is_complete(out)
    assert load_config(out / "config.yaml").mapping.iters == 3  # the saved config is loadable
    assert "4 frames" in capsys.readouterr().out


def test_default_output_folder(tmp_path, folder_config, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main([str(folder_config), "--preset", "fast"]) == 0
    (run,) = (tmp_path / "outputs" / "mine").iterdir()
    assert len(run.name) == len("YYYYmmdd-HHMMSS") and is_complete(run)
    saved = yaml.safe_load((run / "config.yaml").read_text())
    preset = yaml.safe_load((REPO / "configs" / "presets" / "fast.yaml").read_text())
    assert saved["tracking"]["iters"] == preset["tracking"]["iters"] != 30  # base: 30


def _bad_input_cases(tmp_path: Path, cfg: Path) -> dict[str, tuple[list[str], str]]:
    """case -> (argv, text the one-line error must contain)."""
    return {
        "missing config": ([str(tmp_path / "nope.yaml")], "not found"),
        "unknown key": ([str(cfg), "--set", "mapping.iterz=3"], "'mapping.iterz'"),
        "wrong type": ([str(cfg), "--set", "data.stride=fast"], "expected int"),
        "missing dataset folder": (
            [str(cfg), "--set", f"data.root={tmp_path / 'gone'}"],
            "dataset folder not found",
        ),
        "downscale": ([str(cfg), "--set", "data.downscale=3"], "does not divide"),
        "cuda absent": ([str(cfg), "--set", "device=cuda:7"], "cuda:7"),
        "unknown preset": ([str(cfg), "--preset", "nope"], "unknown preset"),
        "start beyond the end": ([str(cfg), "--set", "data.start=9"], "has only 4 frames"),
    }


def test_bad_input_exits_2_and_writes_nothing(tmp_path, folder_config, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for case, (argv, text) in _bad_input_cases(tmp_path, folder_config).items():
        out = tmp_path / "out" / case.replace(" ", "_")
        assert main([*argv, "--output", str(out)]) == 2, case
        assert not out.exists(), case
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("error: ") and text in err[0], (case, err)
    assert not (tmp_path / "outputs").exists()


def test_corrupt_first_frame_exits_2_and_writes_nothing(tmp_path, folder_config, capsys):
    root = Path(yaml.safe_load(folder_config.read_text())["data"]["root"])
    (root / "rgb" / "0.png").write_bytes(b"not a png")
    out = tmp_path / "run"
    assert main([str(folder_config), "--output", str(out)]) == 2
    assert "0.png" in capsys.readouterr().err and not out.exists()


def test_error_mid_sequence_leaves_an_unfinished_folder(tmp_path, folder_config, capsys):
    root = Path(yaml.safe_load(folder_config.read_text())["data"]["root"])
    (root / "rgb" / "2.png").write_bytes(b"broken")
    out = tmp_path / "run"
    assert main([str(folder_config), "--output", str(out)]) == 2
    assert "2.png" in capsys.readouterr().err
    assert (out / "config.yaml").is_file() and not is_complete(out)
    assert (out / "checkpoint.pt").is_file()  # resumable (tests/test_failures.py)


def test_output_folder_holding_a_run_is_refused(tmp_path, folder_config):
    out = tmp_path / "run"
    assert main([str(folder_config), "--output", str(out)]) == 0
    assert main([str(folder_config), "--output", str(out)]) == 2


def test_resume(tmp_path, folder_config):
    out = tmp_path / "run"
    assert main([str(folder_config), "--output", str(out)]) == 0
    assert main(["--resume", str(out)]) == 2  # already finished
    metrics = json.loads((out / "metrics.json").read_text())
    (out / "metrics.json").write_text(json.dumps({**metrics, "complete": False}))
    assert main(["--resume", str(out)]) == 0
    assert is_complete(out)
    assert main(["--resume", str(tmp_path / "not_a_run")]) == 2
    assert main([]) == 2


def test_help_documents_every_option():
    result = subprocess.run(
        [sys.executable, "-m", "neuv_slam.run", "--help"],
        capture_output=True,
        text=True,
        check=True,
    )
    for option in ("config", "--output", "--set", "--preset", "--resume", "KEY=VALUE"):
        assert option in result.stdout


class _Payload:
    """Unpickling this calls `marker.touch()`: what a crafted checkpoint would do with os.system."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_resume_refuses_a_crafted_checkpoint(tmp_path, folder_config, capsys):
    out = tmp_path / "run"
    assert main([str(folder_config), "--output", str(out), "--set", "data.max_frames=2"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    (out / "metrics.json").write_text(json.dumps({**metrics, "complete": False}))
    state = torch.load(out / "checkpoint.pt", weights_only=True)  # a real one loads safely
    marker = tmp_path / "executed"
    torch.save({**state, "extra": _Payload(marker)}, out / "checkpoint.pt")
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    capsys.readouterr()
    assert main(["--resume", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "checkpoint.pt" in err[0]
    assert "refused" in err[0]
    assert not marker.exists()  # nothing ran
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before  # nothing touched


def test_resume_refuses_a_truncated_checkpoint(tmp_path, folder_config, capsys):
    out = tmp_path / "run"
    assert main([str(folder_config), "--output", str(out), "--set", "data.max_frames=2"]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    (out / "metrics.json").write_text(json.dumps({**metrics, "complete": False}))
    ckpt = out / "checkpoint.pt"
    ckpt.write_bytes(ckpt.read_bytes()[: ckpt.stat().st_size // 2])
    capsys.readouterr()
    assert main(["--resume", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and "not a readable checkpoint" in err[0]
