"""ScanNet and folder loaders on tiny generated fixtures, and every bad-input case with its error."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest
from conftest import FIXTURE_DEPTH, FIXTURE_H, FIXTURE_K, FIXTURE_W, fixture_pose

from neuv_slam.config import DataConfig
from neuv_slam.datasets import DatasetError, make_dataset
from neuv_slam.datasets.base import read_depth


def open_ds(dataset: str, root, **kw):
    return make_dataset(DataConfig(dataset=dataset, root=str(root), **kw))


def check_fixture_frame(frame, w=FIXTURE_W, h=FIXTURE_H):
    assert frame.rgb.shape == (h, w, 3) and frame.rgb.dtype == np.float32
    assert frame.depth.shape == (h, w) and frame.depth.dtype == np.float32
    np.testing.assert_allclose(frame.depth, FIXTURE_DEPTH, atol=1e-3)


# ---- ScanNet ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("layout", ["plain", "frames"])
def test_scannet_both_layouts(make_scannet, layout):
    ds = open_ds("scannet", make_scannet(layout=layout, n=3, bad_pose=1))
    assert len(ds) == 3 and ds.has_gt
    k = ds.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (*FIXTURE_K, FIXTURE_W, FIXTURE_H)
    f0, f1, f2 = ds[0], ds[1], ds[2]
    for f in (f0, f1, f2):
        check_fixture_frame(f)  # colour was twice the depth size: resized to it
    np.testing.assert_array_equal(f0.c2w_gt, fixture_pose(0))
    assert f1.c2w_gt is None  # -inf pose: missing, not garbage
    np.testing.assert_array_equal(f2.c2w_gt, fixture_pose(2))


def test_scannet_crop_edge(make_scannet):
    ds = open_ds("scannet", make_scannet(), crop_edge=2)
    k = ds.intrinsics
    assert (k.width, k.height, k.cx, k.cy) == (FIXTURE_W - 4, FIXTURE_H - 4, 5.5, 3.5)
    check_fixture_frame(ds[0], FIXTURE_W - 4, FIXTURE_H - 4)


def test_scannet_missing_depth_mid_sequence(make_scannet):
    root = make_scannet(n=4)
    (root / "depth" / "2.png").unlink()
    with pytest.raises(DatasetError, match=r"missing depth file: .*depth/2\.png"):
        open_ds("scannet", root)


def test_scannet_missing_intrinsics(make_scannet):
    root = make_scannet()
    shutil.rmtree(root / "intrinsic")
    with pytest.raises(DatasetError, match=r"intrinsic_depth\.txt"):
        open_ds("scannet", root)
    assert open_ds("scannet", root, fx=1.0, fy=1.0, cx=1.0, cy=1.0).intrinsics.fx == 1.0


# ---- folder -------------------------------------------------------------------------------------------


def test_folder_format(make_folder):
    ds = open_ds("folder", make_folder(n=12, bad_pose=4))
    assert len(ds) == 12 and ds.has_gt and ds.depth_scale == 1000.0
    assert [p.name for p in ds._rgb[:3]] == [
        "0.png",
        "1.png",
        "2.png",
    ]  # numeric order, not 0, 1, 10
    check_fixture_frame(ds[11])
    np.testing.assert_array_equal(ds[10].c2w_gt, fixture_pose(10))
    assert ds[4].c2w_gt is None


def test_folder_distortion_is_used_when_undistorting(make_folder):
    root = make_folder(n=1)
    with (root / "intrinsics.yaml").open("a") as f:
        f.write("distortion: [0.3, 0, 0, 0, 0]\n")
    plain = open_ds("folder", root)[0]
    undistorted = open_ds("folder", root, undistort=True)[0]
    assert not np.array_equal(plain.rgb, undistorted.rgb)
    np.testing.assert_array_equal(open_ds("folder", root, undistort=False)[0].rgb, plain.rgb)


def test_folder_timestamps(make_folder):
    """timestamps.txt: colour time, optionally the depth time; else the frame index."""
    root = make_folder(n=3)
    assert list(open_ds("folder", root).timestamps) == [0.0, 1.0, 2.0]
    (root / "timestamps.txt").write_text("10.5\n11.25 11.3\n\n12.0 11.99\n")
    ds = open_ds("folder", root)
    np.testing.assert_array_equal(ds.timestamps, [10.5, 11.25, 12.0])
    np.testing.assert_array_equal(ds.depth_timestamps, [10.5, 11.3, 11.99])
    assert ds[1].timestamp == 11.25 and ds[1].depth_timestamp == 11.3
    (root / "timestamps.txt").write_text("1\n2\n")
    with pytest.raises(DatasetError, match=r"timestamps.txt: has 2 lines but the sequence has 3"):
        open_ds("folder", root)
    (root / "timestamps.txt").write_text("1\n2 x\n3\n")
    with pytest.raises(DatasetError, match=r"timestamps.txt:2: expected 'colour_time \[depth_time"):
        open_ds("folder", root)


def test_folder_without_poses(make_folder):
    ds = open_ds("folder", make_folder(poses=False))
    assert not ds.has_gt and ds[0].c2w_gt is None


def test_folder_intrinsics_file_errors(make_folder):
    root = make_folder()
    path = root / "intrinsics.yaml"
    path.write_text("fx: 20\nfy: 20\ncx: 7.5\ncy: 5.5\ndepth_scale: 1000\nfocal: 3\n")
    with pytest.raises(DatasetError, match=r"intrinsics.yaml: unknown key 'focal'"):
        open_ds("folder", root)
    path.write_text("fx: 20\nfy: 20\ncx: 7.5\ncy: 5.5\ndepth_scale: 1000\ndistortion: [0.1]\n")
    with pytest.raises(DatasetError, match="distortion must be 4, 5 or 8 numbers"):
        open_ds("folder", root)
    path.write_text("fx: 20\nfy: 20\ncx: 7.5\ncy: 5.5\n")
    with pytest.raises(DatasetError, match="depth_scale must be a number"):
        open_ds("folder", root)
    path.unlink()
    with pytest.raises(DatasetError, match="missing intrinsics file"):
        open_ds("folder", root)


def test_folder_unpaired_image(make_folder):
    root = make_folder(n=3)
    (root / "depth" / "1.png").unlink()
    with pytest.raises(DatasetError, match=r"missing image file: .*depth/1\.\*"):
        open_ds("folder", root)


# ---- bad input, one case each (Replica layout unless the case is loader-specific) ----------------------


def test_missing_dataset_folder(tmp_path):
    for name in ("replica", "scannet", "tum", "folder"):
        with pytest.raises(DatasetError, match=r"dataset folder not found: .*nowhere"):
            open_ds(name, tmp_path / "nowhere")
    with pytest.raises(DatasetError, match=r"data\.root is empty"):
        open_ds("replica", "")


def test_missing_image_mid_sequence(make_replica):
    root = make_replica(n=5)
    (root / "results" / "frame000002.jpg").unlink()
    with pytest.raises(DatasetError, match=r"missing image file: .*frame000002\.jpg"):
        open_ds("replica", root)


def test_image_deleted_after_opening_names_the_file(make_replica):
    root = make_replica(n=3)
    ds = open_ds("replica", root)
    (root / "results" / "depth000001.png").unlink()
    ds[0]
    with pytest.raises(DatasetError, match=r"missing depth file: .*depth000001\.png"):
        ds[1]


def test_corrupt_png(make_replica):
    root = make_replica(n=3)
    (root / "results" / "depth000001.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"garbage" * 10)
    ds = open_ds("replica", root)
    with pytest.raises(DatasetError, match=r"cannot decode depth image.*depth000001\.png"):
        ds[1]
    (root / "results" / "frame000002.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(DatasetError, match=r"cannot decode image.*frame000002\.jpg"):
        ds[2]


def test_depth_size_differs_from_rgb(make_replica):
    root = make_replica(n=2)
    small = np.zeros((FIXTURE_H // 2, FIXTURE_W // 2), dtype=np.uint16)
    cv2.imwrite(str(root / "results" / "depth000001.png"), small)
    with pytest.raises(
        DatasetError, match=r"depth image .*depth000001\.png is 8x6 but the colour image"
    ):
        open_ds("replica", root)[1]


def test_frame_size_differs_from_intrinsics(make_replica):
    root = make_replica(n=1)
    cam = json.loads((root / "cam_params.json").read_text())
    cam["camera"]["w"] = 32
    (root / "cam_params.json").write_text(json.dumps(cam))
    with pytest.raises(DatasetError, match="intrinsics are for 32x12"):
        open_ds("replica", root)[0]


def test_multichannel_depth(make_replica):
    root = make_replica(n=1)
    cv2.imwrite(str(root / "results" / "depth000000.png"), np.zeros((12, 16, 3), np.uint16))
    with pytest.raises(DatasetError, match="single-channel"):
        open_ds("replica", root)[0]


@pytest.mark.parametrize(
    ("content", "pattern"),
    [
        ("", r"pose file is empty: .*traj\.txt"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n" * 3, r"traj\.txt:1: expected 16 numbers.*got 12"),
        ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 x\n" * 3, r"traj\.txt:1: expected 16 numbers"),
        ("1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1\n" * 2, r"traj\.txt: has 2 poses but the sequence has 3"),
    ],
    ids=["empty", "short-line", "not-a-number", "too-few-lines"],
)
def test_bad_traj_txt(make_replica, content, pattern):
    root = make_replica(n=3)
    (root / "traj.txt").write_text(content)
    with pytest.raises(DatasetError, match=pattern):
        open_ds("replica", root)


def test_missing_traj_txt(make_replica):
    root = make_replica(n=2)
    (root / "traj.txt").unlink()
    with pytest.raises(DatasetError, match=r"missing pose file: .*traj\.txt"):
        open_ds("replica", root)


def test_non_finite_intrinsics(make_replica, make_folder):
    root = make_replica(n=2)
    cam = json.loads((root / "cam_params.json").read_text())
    cam["camera"]["fx"] = float("nan")
    (root / "cam_params.json").write_text(json.dumps(cam))
    with pytest.raises(DatasetError, match=r"invalid intrinsics from .*cam_params\.json: fx=nan"):
        open_ds("replica", root)
    folder = make_folder()
    (folder / "intrinsics.yaml").write_text(
        "fx: .inf\nfy: 20\ncx: 7.5\ncy: 5.5\ndepth_scale: 1000\n"
    )
    with pytest.raises(DatasetError, match=r"invalid intrinsics from .*intrinsics\.yaml: fx=inf"):
        open_ds("folder", folder)


def test_non_finite_depth(tmp_path):
    depth = np.full((FIXTURE_H, FIXTURE_W), 2.0, np.float32)
    depth[3, 3] = np.nan
    path = tmp_path / "depth.tiff"
    cv2.imwrite(str(path), depth)
    with pytest.raises(DatasetError, match=r"non-finite values: .*depth\.tiff"):
        read_depth(path, 1.0)


@pytest.mark.parametrize("factor", [3, 5])
def test_downscale_must_divide_the_image(make_replica, factor):
    root = make_replica(n=1)  # 16 x 12
    with pytest.raises(DatasetError, match=f"data.downscale={factor} does not divide.*16x12"):
        open_ds("replica", root, downscale=factor)
    assert open_ds("replica", root, downscale=4).intrinsics.width == 4


def test_start_beyond_sequence(make_replica):
    with pytest.raises(DatasetError, match=r"data\.start=5 but .* has only 3 frames"):
        open_ds("replica", make_replica(n=3), start=5)


def test_prefetch_reraises_loading_errors(make_replica):
    root = make_replica(n=4)
    ds = open_ds("replica", root, prefetch=2)
    (root / "results" / "frame000002.jpg").unlink()
    got = []
    with pytest.raises(DatasetError, match=r"frame000002\.jpg"):
        for f in ds:
            got.append(f.index)
    assert got == [0, 1]
