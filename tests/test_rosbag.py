"""The ROS bag loader (neuv_slam/datasets/rosbag.py) against the TUM loader on the same frames: bags
written here by scripts/tum_to_bag.py's writer (rosbags) in ROS 1, ROS 2 sqlite3 and ROS 2 mcap."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import REPO

from neuv_slam.config import load_config
from neuv_slam.datasets import DatasetError, make_dataset
from neuv_slam.datasets.ros_messages import decode_color, decode_depth
from neuv_slam.run import main

pytest.importorskip("rosbags", reason="the rosbag extra (pip install '.[rosbag]') is not installed")

FR1_XYZ = REPO / "configs" / "tum" / "fr1_xyz.yaml"
N_LINES = 6  # index lines of each TUM list kept: 5 or 6 associated frames


def _script():
    spec = importlib.util.spec_from_file_location("tum_to_bag", REPO / "scripts/tum_to_bag.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


tum_to_bag = _script()


@pytest.fixture
def tum_short(tmp_path, tum_dir) -> Path:
    """The first N_LINES colour and depth images of the TUM excerpt as a TUM folder (linked)."""
    root = tmp_path / "rgbd_dataset_freiburg1_xyz"
    root.mkdir()
    for name in ("rgb", "depth"):
        (root / name).symlink_to(tum_dir / name)
        lines = (tum_dir / f"{name}.txt").read_text().splitlines()
        kept = [line for line in lines if not line.startswith("#")][:N_LINES]
        (root / f"{name}.txt").write_text("\n".join(kept) + "\n")
    (root / "groundtruth.txt").symlink_to(tum_dir / "groundtruth.txt")
    return root


def _tum(root: Path):
    return make_dataset(load_config(FR1_XYZ, [f"data.root={root}"]).data)


def _bag(root: Path, *overrides: str):
    cfg = load_config(FR1_XYZ, ["data.dataset=rosbag", f"data.root={root}", *overrides])
    return make_dataset(cfg.data)


def assert_same_frames(bag, tum) -> None:
    assert len(bag) == len(tum) >= 4
    assert bag.intrinsics == tum.intrinsics
    np.testing.assert_array_equal(bag.timestamps, tum.timestamps)
    np.testing.assert_array_equal(bag.depth_timestamps, tum.depth_timestamps)
    for i in range(len(tum)):
        fb, ft = bag[i], tum[i]
        np.testing.assert_array_equal(fb.rgb, ft.rgb)
        np.testing.assert_array_equal(fb.depth, ft.depth)
        np.testing.assert_array_equal(fb.c2w_gt, ft.c2w_gt)


@pytest.mark.parametrize(
    "ros, storage, name",
    [(1, "sqlite3", "seq.bag"), (2, "sqlite3", "seq_ros2"), (2, "mcap", "seq_mcap")],
)
def test_bag_gives_the_tum_frames(tmp_path, tum_short, ros, storage, name):
    """Images exactly (undistorted with the CameraInfo's coefficients, as configs/tum does with
    freiburg1's), header stamps, intrinsics and ground truth from the pose topic."""
    bag = tmp_path / name
    tum_to_bag.write_tum_bag(tum_short, bag, ros, storage, compressed=False)
    ds = _bag(bag, f"data.rosbag.pose_topic={tum_to_bag.GT_TOPIC}")
    assert ds.has_gt and ds.sequence == ("seq" if ros == 1 else name)
    assert_same_frames(ds, _tum(tum_short))


def test_compressed_bag_and_gt_file(tmp_path, tum_short):
    """PNG CompressedImage colour and 16-bit depth; ground truth from a TUM file instead."""
    bag = tmp_path / "compressed.bag"
    tum_to_bag.write_tum_bag(tum_short, bag, 1, "sqlite3", compressed=True)
    ds = _bag(bag, f"data.rosbag.gt_file={tum_short / 'groundtruth.txt'}")
    assert_same_frames(ds, _tum(tum_short))
    assert not _bag(bag).has_gt  # no pose topic or file named: no ground truth


def test_metric_depth_and_default_scale(tmp_path, tum_short):
    """32FC1 depth is metres whatever data.depth_scale says; 16UC1 defaults to millimetres."""
    tum = _tum(tum_short)
    raw = tum._read_images(0)  # TUM's raw images: uint8 colour, float32 depth in metres
    bag = tmp_path / "metric.bag"
    t = float(tum.timestamps[0])
    with tum_to_bag.BagWriter(bag) as w:
        w.image("/color", t, raw.rgb, "rgb8")
        w.image("/depth", t, raw.depth, "32FC1")
        w.image("/depth_mm", t, np.round(raw.depth * 1000).astype(np.uint16), "16UC1")
        w.camera_info("/camera_info", t, (517.3, 516.5, 318.6, 255.3), (640, 480), [0] * 5)
    metric = _bag(bag, "data.rosbag.depth_topic=/depth", "data.max_depth=0")
    np.testing.assert_array_equal(metric._read_images(0).depth, raw.depth)
    mm = _bag(bag, "data.rosbag.depth_topic=/depth_mm", "data.depth_scale=null")
    assert mm.depth_scale == 1000.0
    np.testing.assert_allclose(mm._read_images(0).depth, raw.depth, atol=5e-4)


def test_message_decoding_encodings():
    """bgr8 with padded rows, mono8, big-endian 16UC1 and NaN in 32FC1, against hand-made arrays."""
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    padded = np.zeros((2, 12), np.uint8)
    padded[:, :9] = rgb[:, :, ::-1].reshape(2, 9)
    bgr = SimpleNamespace(encoding="bgr8", width=3, height=2, step=12, is_bigendian=0, data=padded)
    np.testing.assert_array_equal(decode_color("sensor_msgs/msg/Image", bgr, "t"), rgb)
    grey = SimpleNamespace(
        encoding="mono8", width=3, height=2, step=3, is_bigendian=0, data=rgb[:, :, 0].ravel()
    )
    np.testing.assert_array_equal(
        decode_color("sensor_msgs/msg/Image", grey, "t"), np.repeat(rgb[:, :, :1], 3, axis=2)
    )
    mm = np.array([[1000, 0, 2500]], dtype=">u2")
    be = SimpleNamespace(
        encoding="16UC1", width=3, height=1, step=6, is_bigendian=1, data=mm.view(np.uint8)
    )
    np.testing.assert_array_equal(
        decode_depth("sensor_msgs/msg/Image", be, 1000.0, "t"), [[1.0, 0.0, 2.5]]
    )
    f = np.array([[1.5, np.nan, np.inf]], dtype="<f4")
    fm = SimpleNamespace(
        encoding="32FC1", width=3, height=1, step=12, is_bigendian=0, data=f.view(np.uint8)
    )
    np.testing.assert_array_equal(
        decode_depth("sensor_msgs/msg/Image", fm, 1000.0, "t"), [[1.5, 0, 0]]
    )
    short = SimpleNamespace(encoding="rgb8", width=3, height=2, step=9, is_bigendian=0, data=rgb[0])
    with pytest.raises(DatasetError, match=r"t: rgb8 image of 3x2 needs 9 bytes per row"):
        decode_color("sensor_msgs/msg/Image", short, "t")


# ---- bad bags: one error: line each, exit 2, nothing written --------------------------------------


def _tiny_bag(path: Path, depth_topics: tuple[str, ...], info: bool = True) -> Path:
    rng = np.random.default_rng(0)
    with tum_to_bag.BagWriter(path) as w:
        for i in range(2):
            t = 10.0 + 0.1 * i
            w.image("/cam/color/image_raw", t, rng.integers(0, 255, (12, 16, 3), np.uint8), "rgb8")
            for topic in depth_topics:
                w.image(topic, t, np.full((12, 16), 2000, np.uint16), "16UC1")
            if info:
                w.camera_info("/cam/color/camera_info", t, (20, 20, 7.5, 5.5), (16, 12), [0] * 5)
    return path


def _run(tmp_path, bag: Path, capsys, *overrides: str) -> str:
    out = tmp_path / "run"
    args = [str(FR1_XYZ), "--output", str(out), "--set", "data.dataset=rosbag"]
    args += ["--set", f"data.root={bag}", "--set", "data.undistort=false"]
    for o in overrides:
        args += ["--set", o]
    assert main(args) == 2
    assert not out.exists()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ")
    return err[0]


def test_bag_without_depth_topic(tmp_path, capsys):
    bag = _tiny_bag(tmp_path / "nodepth.bag", ())
    err = _run(tmp_path, bag, capsys)
    assert "has no depth image topics (choose one with data.rosbag.depth_topic)" in err
    assert "its image topics: /cam/color/image_raw (Image rgb8)" in err


def test_bag_with_two_depth_topics(tmp_path, capsys):
    topics = ("/cam/aligned_depth_to_color/image_raw", "/cam/depth/image_rect_raw")
    bag = _tiny_bag(tmp_path / "two.bag", topics)
    err = _run(tmp_path, bag, capsys)
    assert "has 2 candidate depth image topics (choose one with data.rosbag.depth_topic)" in err
    for topic in topics:
        assert f"{topic} (Image 16UC1)" in err
    # Choosing one opens it (0.002 m = 2000 / 1e6: the scale hint is the next check).
    err = _run(
        tmp_path, bag, capsys, f"data.rosbag.depth_topic={topics[0]}", "data.depth_scale=1e6"
    )
    assert "median depth 0.002 m" in err


def test_bag_errors_name_what_was_expected(tmp_path, capsys):
    bag = _tiny_bag(tmp_path / "noinfo.bag", ("/cam/depth",), info=False)
    assert "has no CameraInfo topic: set data.fx, data.fy, data.cx, data.cy" in _run(
        tmp_path, bag, capsys
    )
    err = _run(tmp_path, bag, capsys, "data.rosbag.color_topic=/nope")
    assert "data.rosbag.color_topic='/nope': no such image topic" in err
    err = _run(tmp_path, bag, capsys, "data.rosbag.pose_topic=/cam/depth")
    assert "no PoseStamped or TransformStamped topic of that name" in err
    assert "ROS bag not found" in _run(tmp_path, tmp_path / "missing.bag", capsys)
    (tmp_path / "junk.bag").write_bytes(b"not a bag")
    assert "cannot read ROS bag" in _run(tmp_path, tmp_path / "junk.bag", capsys)
    assert "unknown config key 'data.rosbag.colour_topic'" in _run(
        tmp_path, bag, capsys, "data.rosbag.colour_topic=/x"
    )
