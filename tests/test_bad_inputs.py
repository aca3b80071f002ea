"""Bad input refused up front (issue 18): one catalogue case per defect, each exits 2 with one line.

Every case runs `neuv_slam.run.main` on a tiny sequence built in tmp_path and checks the exit status,
that stderr is exactly one `error: ` line naming the key or file, and that nothing was written (the
whole tmp_path tree, the current folder included, is unchanged). The cases that already held before
issue 18 come from tests/test_cli.py and are run here too, under their own names.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import NamedTuple

import cv2
import numpy as np
import pytest
import torch
from conftest import FIXTURE_H, FIXTURE_W, fixture_pose, write_rgbd
from test_cli import _bad_input_cases

from neuv_slam.config import DataConfig
from neuv_slam.datasets import make_dataset
from neuv_slam.datasets.folder import natural_key
from neuv_slam.run import main

REPO = Path(__file__).resolve().parent.parent
TUM_FRAMES = 3  # frames of the TUM excerpt copied into a test sequence

# Few iterations: the cases are about refusing input, and the one that runs SLAM runs 4 tiny frames.
_QUICK = (
    "tracking:\n  iters: 2\n  rays: 64\nmapping:\n  iters: 2\n  first_iters: 2\n  rays: 128\n"
    "  final_iters: 0\noutput:\n  render_frames: 1\n"
)


class Env(NamedTuple):
    """What a case builds on: tmp_path, the own-folder sequence (4 frames) and its config."""

    tmp: Path
    folder: Path
    cfg: Path
    make_replica: Callable[..., Path]
    make_scannet: Callable[..., Path]


def write_config(path: Path, dataset: str, root: Path) -> Path:
    path.write_text(
        f"inherit_from: {REPO / 'configs' / 'base.yaml'}\n"
        f"data:\n  dataset: {dataset}\n  root: {root}\n{_QUICK}"
    )
    return path


def make_tum(tmp: Path, tum_dir: Path) -> Path:
    """The first TUM_FRAMES colour and depth images of the excerpt with their ground truth."""
    root = tmp / "tum" / "rgbd_dataset_freiburg1_xyz"  # the name selects freiburg1 intrinsics
    stamps = []
    for index in ("rgb.txt", "depth.txt"):
        lines = [x for x in (tum_dir / index).read_text().splitlines() if not x.startswith("#")]
        for line in lines[:TUM_FRAMES]:
            stamp, name = line.split()
            (root / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(tum_dir / name, root / name)
            stamps.append(float(stamp))
        (root / index).write_text("\n".join(lines[:TUM_FRAMES]) + "\n")
    gt = [x for x in (tum_dir / "groundtruth.txt").read_text().splitlines() if x[0] != "#"]
    near = [x for x in gt if min(stamps) - 0.1 < float(x.split()[0]) < max(stamps) + 0.1]
    (root / "groundtruth.txt").write_text("\n".join(near) + "\n")
    return root


def _case_needing_tum(env: Env) -> Path:
    tum_dir = REPO.parent / "shared" / "data" / "tum_fr1_xyz_first150"
    if not tum_dir.is_dir():
        pytest.skip(f"real data excerpt {tum_dir} not present (see ../shared/data/README.md)")
    return make_tum(env.tmp, tum_dir)


def _pose_text(c2w: np.ndarray, sep: str = " ") -> str:
    return sep.join(" ".join(repr(float(x)) for x in row) for row in c2w)


# ---- the cases: each returns (argv without --output, text the error line must contain) ------------


def stray_file(env: Env):
    write_rgbd(env.folder / "rgb" / "thumb.png", env.folder / "depth" / "thumb.png", 1000.0, 9)
    return [
        str(env.cfg)
    ], "do not follow the sequence's naming '<n>' (<n> = frame number): thumb.png"


def png_and_jpg_of_one_frame(env: Env):
    shutil.copy(env.folder / "rgb" / "1.png", env.folder / "rgb" / "1.jpg")
    return [str(env.cfg)], "ambiguous frame '1'"


def folder_pose_of_zeros(env: Env):
    lines = (env.folder / "poses.txt").read_text().splitlines()
    lines[1] = " ".join(["0"] * 16)
    (env.folder / "poses.txt").write_text("\n".join(lines) + "\n")
    return [str(env.cfg)], "poses.txt:2: not a rigid transform"


def replica_pose_scaled(env: Env):
    root = env.make_replica(n=3)
    c2w = fixture_pose(2)
    c2w[:3, :3] *= 1.01  # a scale, not a rotation
    lines = (root / "traj.txt").read_text().splitlines()
    (root / "traj.txt").write_text("\n".join([*lines[:2], _pose_text(c2w)]) + "\n")
    return [str(write_config(env.tmp / "replica.yaml", "replica", root))], "traj.txt:3: not a rigid"


def replica_pose_mirrored(env: Env):
    root = env.make_replica(n=3)
    c2w = np.diag([1.0, 1.0, -1.0, 1.0])  # orthonormal, det -1
    lines = (root / "traj.txt").read_text().splitlines()
    (root / "traj.txt").write_text("\n".join([_pose_text(c2w), *lines[1:]]) + "\n")
    return [str(write_config(env.tmp / "replica.yaml", "replica", root))], "traj.txt:1: not a rigid"


def scannet_pose_bad_last_row(env: Env):
    root = env.make_scannet(n=3, bad_pose=1)  # pose 1 is -inf: no ground truth, not an error
    c2w = fixture_pose(2)
    c2w[3, 0] = 0.5
    (root / "pose" / "2.txt").write_text(_pose_text(c2w, "\n") + "\n")
    cfg = write_config(env.tmp / "scannet.yaml", "scannet", root)
    return [str(cfg)], "pose/2.txt: not a rigid transform"


def tum_zero_quaternion(env: Env):
    root = _case_needing_tum(env)
    lines = (root / "groundtruth.txt").read_text().splitlines()
    lines[3] = " ".join([*lines[3].split()[:4], "0", "0", "0", "0"])
    (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    cfg = write_config(env.tmp / "tum.yaml", "tum", root)
    return [str(cfg)], "groundtruth.txt:4: quaternion qx qy qz qw has norm 0"


def depth_8bit(env: Env):
    cv2.imwrite(str(env.folder / "depth" / "0.png"), np.full((FIXTURE_H, FIXTURE_W), 2, np.uint8))
    return [str(env.cfg)], "depth image is 8-bit, expected 16-bit (or float) depth: "


def truncated_jpeg(env: Env):
    rgb = env.folder / "rgb"
    data = cv2.imencode(".jpg", cv2.imread(str(rgb / "0.png")))[1].tobytes()
    (rgb / "0.png").unlink()
    # Cut inside the entropy-coded data: OpenCV's imread only warns and fills the rest with grey.
    (rgb / "0.jpg").write_bytes(data[:-100])
    return [str(env.cfg)], "truncated JPEG (no end-of-image marker FFD9 at its end): "


def _set(key_value: str, text: str):
    return lambda env: ([str(env.cfg), "--set", key_value], text)


def mps_absent(env: Env):
    return [str(env.cfg), "--set", "device=mps"], "device=mps but torch.backends.mps.is_available()"


def tum_index_outside_root(env: Env):
    root = _case_needing_tum(env)
    outside = env.tmp / "elsewhere.png"
    lines = (root / "rgb.txt").read_text().splitlines()
    shutil.copy(root / lines[1].split()[1], outside)
    lines[1] = f"{lines[1].split()[0]} ../../elsewhere.png"
    (root / "rgb.txt").write_text("\n".join(lines) + "\n")
    cfg = write_config(env.tmp / "tum.yaml", "tum", root)
    return [str(cfg)], "rgb.txt:2: '../../elsewhere.png' points outside the sequence folder"


def output_is_a_file(env: Env):
    (env.tmp / "taken").write_text("not a folder\n")
    return [str(env.cfg), "--output", str(env.tmp / "taken")], "taken is an existing file"


def output_under_a_file(env: Env):
    (env.tmp / "taken").write_text("not a folder\n")
    argv = [str(env.cfg), "--output", str(env.tmp / "taken" / "run")]
    return argv, "cannot create output folder"


def config_not_utf8(env: Env):
    bad = env.tmp / "latin1.yaml"
    bad.write_bytes(env.cfg.read_bytes() + "# caf\u00e9\n".encode("latin-1"))
    return [str(bad)], "latin1.yaml: not UTF-8 text"


def index_not_utf8(env: Env):
    root = _case_needing_tum(env)
    with (root / "depth.txt").open("ab") as f:
        f.write("# caf\u00e9\n".encode("latin-1"))
    return [str(write_config(env.tmp / "tum.yaml", "tum", root))], "depth.txt: not UTF-8 text"


def _unfinished_run(env: Env) -> Path:
    """A run folder marked unfinished, so that --resume accepts it."""
    run = env.tmp / "first_run"
    assert main([str(env.cfg), "--output", str(run)]) == 0
    metrics = run / "metrics.json"
    metrics.write_text(metrics.read_text().replace('"complete": true', '"complete": false'))
    return run


def resume_changes_data(env: Env):
    run = _unfinished_run(env)
    argv = ["--resume", str(run), "--set", "data.stride=2", "--set", "mapping.iters=3"]
    return argv, "--resume cannot change data.stride (saved: 1, given: 2)"


def yaml_syntax_error(env: Env):
    bad = env.tmp / "broken.yaml"
    bad.write_text(env.cfg.read_text() + "eval:\n  render_every: [1, 2\n")
    return [str(bad)], "broken.yaml: invalid YAML: line "


def missing_inherit_from(env: Env):
    child = env.tmp / "child.yaml"
    child.write_text("inherit_from: no_such_parent.yaml\nseed: 1\n")
    return [str(child)], "child.yaml: inherit_from: 'no_such_parent.yaml' not found"


def depth_in_millimetres_read_as_metres(env: Env):
    argv = [str(env.cfg), "--set", "data.depth_scale=1"]
    return argv, (
        "median depth 2000 m, expected 0.3-20 m: check data.depth_scale (raw units per metre, "
        "now 1); data.depth_scale=1000 would give 2 m"
    )


def depth_scale_too_large(env: Env):
    argv = [str(env.cfg), "--set", "data.depth_scale=1e6"]
    return argv, "data.depth_scale=1000 would give 2 m"


def first_frame_without_depth(env: Env):
    cv2.imwrite(str(env.folder / "depth" / "0.png"), np.zeros((FIXTURE_H, FIXTURE_W), np.uint16))
    return [str(env.cfg)], "depth/0.png) has no valid depth"


def live_camera_in_two_processes(env: Env):
    sets = ["data.dataset=realsense", "data.root=live", "slam.mode=multiprocess"]
    argv = [str(env.cfg), *[a for x in sets for a in ("--set", x)]]
    return (
        argv,
        "slam.mode=multiprocess: a live camera (data.root='live') needs slam.mode=sequential",
    )


def live_camera_resumed(env: Env):
    run = _unfinished_run(env)
    argv = ["--resume", str(run), "--set", "data.dataset=realsense", "--set", "data.root=live"]
    return argv, "a live camera's run cannot be continued"


CASES: dict[str, Callable[[Env], tuple[list[str], str]]] = {
    # 5: own-folder naming
    "stray file among numbered frames": stray_file,
    # 6: poses that are not rigid transforms, in every loader that reads poses
    "folder pose of zeros": folder_pose_of_zeros,
    "replica pose with a scale": replica_pose_scaled,
    "replica pose with det -1": replica_pose_mirrored,
    "scannet pose with a bad last row": scannet_pose_bad_last_row,
    "tum zero quaternion": tum_zero_quaternion,
    # 7: images
    "8-bit depth": depth_8bit,
    "truncated jpeg": truncated_jpeg,
    "png and jpg of one frame": png_and_jpg_of_one_frame,
    # 8: config values
    "render.max_depth 0": _set("render.max_depth=0", "render.max_depth: expected > 0"),
    "render.max_depth negative": _set("render.max_depth=-1", "render.max_depth: expected > 0"),
    "mapping.lr_field negative": _set("mapping.lr_field=-0.01", "mapping.lr_field: expected >= 0"),
    "mapping.lr_feature negative": _set("mapping.lr_feature=-1", "mapping.lr_feature: expected"),
    "mapping.lr_decoder negative": _set("mapping.lr_decoder=-1", "mapping.lr_decoder: expected"),
    "mapping.lr_pose negative": _set("mapping.lr_pose=-1e-3", "mapping.lr_pose: expected >= 0"),
    "field.decoder_layers 0": _set("field.decoder_layers=0", "field.decoder_layers: expected >= 1"),
    "seed negative": _set("seed=-1", "seed: expected an integer in [0, 2**64), got -1"),
    "seed 2**64": _set(f"seed={2**64}", f"seed: expected an integer in [0, 2**64), got {2**64}"),
    "mapping.window 0": _set("mapping.window=0", "mapping.window: expected >= 1, got 0"),
    "device mps absent": mps_absent,
    "name with ..": _set("name=../escape", "name: expected a plain folder name"),
    "name absolute": _set("name=/tmp/escape", "name: expected a plain folder name"),
    "name with a separator": _set("name=a/b", "name: expected a plain folder name"),
    "tum index outside root": tum_index_outside_root,
    # 9: output folder, encodings, resume
    "output is a file": output_is_a_file,
    "output under a file": output_under_a_file,
    "config not utf-8": config_not_utf8,
    "index file not utf-8": index_not_utf8,
    "resume changes data": resume_changes_data,
    "live camera resumed": live_camera_resumed,
    "live camera in two processes": live_camera_in_two_processes,
    # 10: YAML errors
    "yaml syntax error": yaml_syntax_error,
    "missing inherit_from": missing_inherit_from,
    # 4: first frame's depth
    "depth scale too small": depth_in_millimetres_read_as_metres,
    "depth scale too large": depth_scale_too_large,
    "first frame without depth": first_frame_without_depth,
}
# Refused before issue 18 (tests/test_cli.py); built on the same 4-frame folder and config.
EXISTING = list(_bad_input_cases(Path("unused"), Path("unused")))


def _tree(root: Path) -> dict[str, int]:
    return {str(p): p.stat().st_mtime_ns for p in root.rglob("*")}


@pytest.fixture
def env(tmp_path, make_folder, make_replica, make_scannet, monkeypatch) -> Env:
    monkeypatch.chdir(tmp_path)  # a default outputs/<name>/ would appear here
    # This machine has no MPS either way; patched so the case means the same on a Mac.
    monkeypatch.setattr(torch.backends.mps, "is_available", lambda: False)
    folder = make_folder(n=4)
    return Env(
        tmp_path,
        folder,
        write_config(tmp_path / "mine.yaml", "folder", folder),
        make_replica,
        make_scannet,
    )


def _check_refused(env: Env, argv: list[str], text: str, capsys) -> None:
    if "--output" not in argv and "--resume" not in argv:
        argv = [*argv, "--output", str(env.tmp / "run")]
    capsys.readouterr()
    before = _tree(env.tmp)
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: "), err
    assert text in err[0], err[0]
    assert _tree(env.tmp) == before  # no run folder, nothing touched


@pytest.mark.parametrize("case", list(CASES))
def test_refused_with_one_error_line(case, env, capsys):
    argv, text = CASES[case](env)
    _check_refused(env, argv, text, capsys)


@pytest.mark.parametrize("case", EXISTING)
def test_refused_before_issue_18(case, env, capsys):
    argv, text = _bad_input_cases(env.tmp, env.cfg)[case]
    _check_refused(env, argv, text, capsys)


def test_unwritable_output_folder(env, capsys):
    if os.geteuid() == 0:
        pytest.skip("root may write into a read-only folder")
    locked = env.tmp / "locked"
    locked.mkdir(mode=0o555)
    _check_refused(env, [str(env.cfg), "--output", str(locked / "run")], "is not writable", capsys)


# ---- loader behaviour the catalogue cannot show through one error line -----------------------------


def test_folder_frames_in_natural_order_with_their_poses(tmp_path, make_folder):
    root = make_folder(n=1, poses=False)
    for p in (*root.glob("rgb/*"), *root.glob("depth/*")):
        p.unlink()
    order = [7, 11, 0, 10, 2, 1, 9, 3, 8, 5, 4, 6]  # written in no particular order
    for i in order:
        write_rgbd(root / "rgb" / f"frame_{i}.png", root / "depth" / f"frame_{i}.png", 1000.0, i)
    # poses.txt lists the frames in their natural order, frame_0 ... frame_11.
    (root / "poses.txt").write_text("".join(_pose_text(fixture_pose(i)) + "\n" for i in range(12)))
    ds = make_dataset(DataConfig(dataset="folder", root=str(root)))
    assert [ds.frame_files(i) for i in range(12)] == [
        {"rgb": f"rgb/frame_{i}.png", "depth": f"depth/frame_{i}.png"} for i in range(12)
    ]
    for i in range(12):
        np.testing.assert_array_equal(ds.gt_pose(i), fixture_pose(i))
    assert sorted(["f10_b2", "f2_b10", "f2_b9", "f10_b1"], key=natural_key) == [
        "f2_b9",
        "f2_b10",
        "f10_b1",
        "f10_b2",
    ]


def test_frame_files_of_the_sliced_sequence(make_replica):
    ds = make_dataset(DataConfig(dataset="replica", root=str(make_replica(n=3)), start=1))
    assert ds.frame_files(1) == {
        "rgb": "results/frame000002.jpg",
        "depth": "results/depth000002.png",
    }


def test_tum_ground_truth_outside_the_frames_is_a_warning(tmp_path, tum_dir, caplog):
    root = make_tum(tmp_path, tum_dir)
    lines = (root / "groundtruth.txt").read_text().splitlines()
    shifted = [" ".join([f"{float(x.split()[0]) + 1000:.4f}", *x.split()[1:]]) for x in lines]
    (root / "groundtruth.txt").write_text("\n".join(shifted) + "\n")
    with caplog.at_level(logging.WARNING, logger="neuv_slam"):
        ds = make_dataset(DataConfig(dataset="tum", root=str(root)))
    assert not ds.has_gt and ds.gt_pose(0) is None
    (record,) = [r for r in caplog.records if r.name == "neuv_slam"]
    assert record.levelno == logging.WARNING and "groundtruth.txt" in record.getMessage()
    assert "running without ground truth" in record.getMessage()
