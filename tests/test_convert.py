"""`python -m neuv_slam.convert`: a ROS bag written as an own-data folder reads back as the same
frames, and SLAM on the folder tracks the same trajectory as on the bag."""

from __future__ import annotations

import numpy as np
import pytest
import yaml
from conftest import REPO
from test_rosbag import FR1_XYZ, tum_short, tum_to_bag  # noqa: F401 (tum_short: a fixture)

from neuv_slam.config import load_config
from neuv_slam.convert import main as convert
from neuv_slam.datasets import make_dataset
from neuv_slam.run import main as run

# Tiny SLAM settings: both runs take seconds and must agree bit for bit, not be accurate.
TINY = [
    "data.downscale=4",
    "tracking.iters=3",
    "mapping.iters=2",
    "mapping.first_iters=5",
    "mapping.final_iters=0",
    "output.render_frames=0",
    "output.save_checkpoint=false",
]


@pytest.fixture
def bag(tmp_path, tum_short):  # noqa: F811 (the fixture imported above)
    path = tmp_path / "seq.bag"
    tum_to_bag.write_tum_bag(tum_short, path, 1, "sqlite3", compressed=False)
    return path


def _sets(*overrides: str) -> list[str]:
    return [a for o in overrides for a in ("--set", o)]


def _bag_sets(bag) -> list[str]:
    return _sets("data.dataset=rosbag", f"data.root={bag}", "data.rosbag.pose_topic=/groundtruth")


def test_folder_from_bag_reads_back_the_same_frames(tmp_path, bag):
    out = tmp_path / "folder"
    assert convert([str(FR1_XYZ), str(out), *_bag_sets(bag)]) == 0
    src = make_dataset(
        load_config(
            FR1_XYZ,
            ["data.dataset=rosbag", f"data.root={bag}", "data.rosbag.pose_topic=/groundtruth"],
        ).data
    )
    back = make_dataset(load_config(FR1_XYZ, ["data.dataset=folder", f"data.root={out}"]).data)
    assert sorted(p.name for p in out.iterdir()) == [
        "depth",
        "intrinsics.yaml",
        "poses.txt",
        "rgb",
        "timestamps.txt",
    ]
    assert len(back) == len(src) and back.intrinsics == src.intrinsics
    assert back.distortion is None  # the bag's frames were undistorted (configs/tum: undistort)
    np.testing.assert_array_equal(back.timestamps, src.timestamps)
    np.testing.assert_array_equal(back.depth_timestamps, src.depth_timestamps)
    for i in range(len(src)):
        a, b = src[i], back[i]
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.c2w_gt, b.c2w_gt)


def test_distortion_kept_when_not_undistorted(tmp_path, bag):
    """Frames left distorted keep their coefficients, so the folder can still be undistorted."""
    out = tmp_path / "raw"
    sets = [*_bag_sets(bag), *_sets("data.undistort=false", "data.max_frames=2")]
    assert convert([str(FR1_XYZ), str(out), *sets]) == 0
    coeffs = [0.2624, -0.9531, -0.0054, 0.0026, 1.1633]
    assert yaml.safe_load((out / "intrinsics.yaml").read_text())["distortion"] == coeffs
    cfg = load_config(FR1_XYZ, ["data.dataset=folder", f"data.root={out}", "data.undistort=false"])
    assert make_dataset(cfg.data).distortion == coeffs


def test_slam_on_the_folder_tracks_as_on_the_bag(tmp_path, bag):
    folder = tmp_path / "folder"
    assert convert([str(FR1_XYZ), str(folder), *_bag_sets(bag)]) == 0
    runs = {}
    for name, sets in (
        ("bag", _bag_sets(bag)),
        ("folder", _sets("data.dataset=folder", f"data.root={folder}")),
    ):
        runs[name] = tmp_path / f"run_{name}"
        args = [str(FR1_XYZ), "--preset", "fast", "--output", str(runs[name]), *sets, *_sets(*TINY)]
        assert run(args) == 0
    for file in ("traj_est.txt", "traj_est.tum", "traj_gt.tum"):
        assert (runs["bag"] / file).read_text() == (runs["folder"] / file).read_text(), file


def test_convert_refuses_bad_input(tmp_path, bag, capsys):
    out = tmp_path / "taken"
    out.mkdir()
    (out / "x").write_text("")
    assert convert([str(FR1_XYZ), str(out), *_bag_sets(bag)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"error: output folder {out} exists and is not an empty folder"]
    new = tmp_path / "new"
    assert (
        convert([str(FR1_XYZ), str(new), *_sets("data.dataset=rosbag", "data.root=nope.bag")]) == 2
    )
    assert "ROS bag not found" in capsys.readouterr().err and not new.exists()
    assert (REPO / "neuv_slam" / "convert.py").is_file()
