"""Loaders on the real excerpts in ../shared/data: facts, geometry checks, slicing, downscale, prefetch."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

import neuv_slam.datasets as datasets_module
from neuv_slam.config import DataConfig, load_config
from neuv_slam.datasets import DatasetError, Frame, make_dataset, register_dataset
from neuv_slam.datasets.base import downscale_rgbd
from neuv_slam.datasets.frame import Intrinsics
from neuv_slam.datasets.tum import associate, read_tum_list, read_tum_trajectory
from neuv_slam.geometry import backproject_depth, transform_points

CONFIGS = Path(__file__).resolve().parent.parent / "configs"


def replica(root: Path, *overrides: str):
    cfg = load_config(CONFIGS / "replica" / "room0.yaml", [f"data.root={root}", *overrides])
    return make_dataset(cfg.data)


def tum(root: Path, *overrides: str):
    cfg = load_config(CONFIGS / "tum" / "fr1_xyz.yaml", [f"data.root={root}", *overrides])
    return make_dataset(cfg.data)


def world_points(frame: Frame) -> np.ndarray:
    """(P, 3) world points of the valid depth pixels, back-projected with the GT pose."""
    k = frame.intrinsics
    pts = backproject_depth(torch.from_numpy(frame.depth).double(), k.fx, k.fy, k.cx, k.cy)
    pts = transform_points(torch.from_numpy(frame.c2w_gt), pts)
    return pts[torch.from_numpy(frame.depth > 0)].numpy()


def overlap_distance(a: Frame, b: Frame, n: int = 20000) -> float:
    """Mean distance from frame a's points seen by b (in b's image, valid depth, not occluded by
    more than 10 cm) to their nearest neighbours in b's cloud, over n points chosen with a fixed seed."""
    pa, pb = world_points(a), world_points(b)
    w2c = np.linalg.inv(b.c2w_gt)
    pc = pa @ w2c[:3, :3].T + w2c[:3, 3]
    k = b.intrinsics
    z = pc[:, 2]
    front = z > 0.05
    zs = np.where(front, z, 1.0)
    u = np.round(pc[:, 0] / zs * k.fx + k.cx).astype(int)
    v = np.round(pc[:, 1] / zs * k.fy + k.cy).astype(int)
    ok = front & (u >= 0) & (u < k.width) & (v >= 0) & (v < k.height)
    db = np.zeros_like(z)
    db[ok] = b.depth[v[ok], u[ok]]
    ok &= (db > 0) & (db > z - 0.1)
    assert ok.mean() > 0.3, "the two frames should overlap"
    sel = np.random.default_rng(0).choice(np.flatnonzero(ok), min(n, int(ok.sum())), replace=False)
    return float(cKDTree(pb).query(pa[sel])[0].mean())


def test_all_names_import():
    for name in datasets_module.__all__:
        assert hasattr(datasets_module, name), name


# ---- Replica ----------------------------------------------------------------------------------------


def test_replica_excerpt_facts(replica_dir):
    ds = replica(replica_dir)
    assert (len(ds), ds.name, ds.has_gt) == (20, "replica", True)
    k = ds.intrinsics
    assert (k.width, k.height, k.fx, k.fy, k.cx, k.cy) == (1200, 680, 600.0, 600.0, 599.5, 339.5)
    f = ds[0]
    assert f.rgb.shape == (680, 1200, 3) and f.rgb.dtype == np.float32
    assert 0.0 <= f.rgb.min() and f.rgb.max() <= 1.0 and f.rgb.max() > 0.5
    assert f.depth.shape == (680, 1200) and f.depth.dtype == np.float32
    valid = f.depth[f.depth > 0]
    assert valid.size > 0.9 * f.depth.size
    assert 1.2 <= valid.min() and valid.max() <= 5.1
    line0 = np.array(
        [float(x) for x in (replica_dir / "traj.txt").read_text().split("\n")[0].split()]
    )
    assert f.c2w_gt.dtype == np.float64
    np.testing.assert_array_equal(f.c2w_gt, line0.reshape(4, 4))
    np.testing.assert_array_equal(ds.timestamps, np.arange(20.0))
    np.testing.assert_array_equal(ds.depth_timestamps, ds.timestamps)  # taken together
    assert f.depth_timestamp == f.timestamp == 0.0


def test_replica_geometry_frames_0_and_19(replica_dir):
    ds = replica(replica_dir)
    assert overlap_distance(ds[0], ds[19]) < 0.01


def test_replica_cam_params_intrinsics_without_config(replica_dir):
    ds = make_dataset(DataConfig(dataset="replica", root=str(replica_dir)))
    assert ds.intrinsics == replica(replica_dir).intrinsics
    assert ds.depth_scale == 6553.5  # from cam_params.json


def test_downscale_keeps_geometry(replica_dir):
    """Downscaled frames are the full frames seen by the scaled camera: depth sampled at the pixel
    centre nearest each block centre and rgb block-averaged."""
    full, small = replica(replica_dir)[3], replica(replica_dir, "data.downscale=4")[3]
    k = small.intrinsics
    assert (k.width, k.height, k.fx, k.cx) == (300, 170, 150.0, (599.5 + 0.5) / 4 - 0.5)
    np.testing.assert_array_equal(small.depth, full.depth[2::4, 2::4])
    block = full.rgb.reshape(170, 4, 300, 4, 3).mean(axis=(1, 3))
    np.testing.assert_allclose(small.rgb, block, atol=1 / 255 + 1e-6)
    pts_full = backproject_depth(torch.from_numpy(full.depth), *(600.0, 600.0, 599.5, 339.5))
    pts_small = backproject_depth(torch.from_numpy(small.depth), k.fx, k.fy, k.cx, k.cy)
    # Block centre (4u+1.5) vs the sampled pixel (4u+2): half a full-res pixel of ray offset.
    np.testing.assert_allclose(pts_small, pts_full[2::4, 2::4], atol=0.5 / 600 * 5.1 + 1e-6)


def test_slicing_and_crop(replica_dir):
    ds = replica(
        replica_dir, "data.start=2", "data.stride=5", "data.max_frames=3", "data.crop_edge=10"
    )
    assert len(ds) == 3 and [ds.raw_index(i) for i in range(3)] == [2, 7, 12]
    full = replica(replica_dir)
    f = ds[1]
    assert f.index == 1 and f.timestamp == 7.0
    np.testing.assert_array_equal(f.c2w_gt, full.gt_pose(7))
    np.testing.assert_array_equal(f.depth, full[7].depth[10:-10, 10:-10])
    assert (ds.intrinsics.width, ds.intrinsics.cx) == (1180, 589.5)
    with pytest.raises(IndexError):
        ds[3]
    assert ds[-1].index == 2


def test_max_depth_invalidates_far_pixels(replica_dir):
    f = replica(replica_dir, "data.max_depth=2.5")[0]
    assert f.depth.max() <= 2.5
    full = replica(replica_dir)[0].depth
    np.testing.assert_array_equal(f.depth == 0, (full == 0) | (full > 2.5))


def test_prefetch_yields_the_same_frames(replica_dir):
    ds = replica(replica_dir, "data.max_frames=4", "data.downscale=4", "data.prefetch=2")
    threaded = list(ds)
    assert [f.index for f in threaded] == [0, 1, 2, 3]
    for f in threaded:
        np.testing.assert_array_equal(f.depth, ds[f.index].depth)
    for prefetch in (0, 2):  # a resumed run reads from its next frame on
        assert [f.index for f in ds.frames(prefetch, start=2)] == [2, 3]
    it = ds.frames(prefetch=2)
    next(it)
    it.close()  # stopping early must not hang on the worker thread


# ---- TUM --------------------------------------------------------------------------------------------


def associate_slow(a, b, max_diff):
    """TUM associate.py, literally: all pairs under max_diff, accepted closest first, one use each."""
    candidates = sorted(
        (abs(ta - tb), i, j)
        for i, ta in enumerate(a)
        for j, tb in enumerate(b)
        if abs(ta - tb) < max_diff
    )
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in candidates:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    return sorted(pairs)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_associate_matches_the_tum_tool(seed):
    rng = np.random.default_rng(seed)
    a = np.sort(rng.uniform(0, 3, 90))
    b = np.sort(rng.uniform(0, 3, 100))
    ia, ib = associate(a, b, 0.02)
    assert list(zip(ia.tolist(), ib.tolist(), strict=True)) == associate_slow(a, b, 0.02)


def test_tum_excerpt_association(tum_dir):
    ds = tum(tum_dir)
    rgb_t, _ = read_tum_list(tum_dir / "rgb.txt")
    depth_t, _ = read_tum_list(tum_dir / "depth.txt")
    assert (len(rgb_t), len(depth_t)) == (150, 151)
    assert len(ds) == 144 == len(associate_slow(rgb_t, depth_t, 0.02))
    assert np.all(np.abs(ds.timestamps - ds.depth_timestamps) < 0.02)
    assert np.all(np.diff(ds.timestamps) > 0)
    assert len(tum(tum_dir, "data.max_time_diff=0.014")) == 98  # tighter tolerance, fewer pairs


def test_tum_excerpt_ground_truth(tum_dir):
    ds = tum(tum_dir)
    assert ds.has_gt
    gt_t, gt = read_tum_trajectory(tum_dir / "groundtruth.txt")
    for i in range(len(ds)):
        pose = ds.gt_pose(i)
        assert pose is not None, f"frame {i} has no GT"
        j = np.argmin(np.abs(gt_t - ds.timestamps[i]))
        assert abs(gt_t[j] - ds.timestamps[i]) < 0.01
        np.testing.assert_array_equal(pose, gt[j])
    R = ds.gt_pose(0)[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
    # first GT line: t 1.4276 0.6365 1.7614, q = (0.6610, 0.5863, -0.2988, -0.3605) (x, y, z, w)
    qx, qy, qz, qw = np.array([0.6610, 0.5863, -0.2988, -0.3605]) / np.linalg.norm(
        [0.6610, 0.5863, -0.2988, -0.3605]
    )
    R0 = np.array(
        [
            [1 - 2 * (qy * qy + qz * qz), 2 * (qx * qy - qz * qw), 2 * (qx * qz + qy * qw)],
            [2 * (qx * qy + qz * qw), 1 - 2 * (qx * qx + qz * qz), 2 * (qy * qz - qx * qw)],
            [2 * (qx * qz - qy * qw), 2 * (qy * qz + qx * qw), 1 - 2 * (qx * qx + qy * qy)],
        ]
    )
    np.testing.assert_allclose(gt[0][:3, :3], R0, atol=1e-12)
    np.testing.assert_allclose(gt[0][:3, 3], [1.4276, 0.6365, 1.7614])


def test_tum_excerpt_frame_facts(tum_dir):
    ds = tum(tum_dir)
    k = ds.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (517.3, 516.5, 318.6, 255.3, 640, 480)
    f = ds[0]
    assert f.rgb.shape == (480, 640, 3) and f.depth.shape == (480, 640)
    assert f.timestamp == pytest.approx(1305031102.175304)
    assert f.depth_timestamp == pytest.approx(1305031102.160407)  # depth.txt's first line
    assert ds[5].depth_timestamp == ds.depth_timestamps[5]
    assert 0.9 <= float(np.median(f.depth[f.depth > 0])) <= 1.5
    assert (f.depth == 0).mean() < 0.5  # holes exist but are a minority


def test_tum_geometry_frames_0_and_60(tum_dir):
    ds = tum(tum_dir)
    assert overlap_distance(ds[0], ds[60]) < 0.02


def test_tum_undistortion(tum_dir):
    raw = tum(tum_dir, "data.undistort=false")[0]
    und = tum(tum_dir)[0]
    assert not np.array_equal(raw.rgb, und.rgb)
    # The principal point does not move; the corners do (barrel distortion pulls them inwards).
    np.testing.assert_allclose(und.rgb[255, 318], raw.rgb[255, 318], atol=0.05)
    assert (und.depth[:5, :5] == 0).all()  # outside the distorted image: invalid, not invented
    same = tum(tum_dir, "data.distortion=[0, 0, 0, 0, 0]")[0]
    np.testing.assert_array_equal(same.rgb, raw.rgb)


def test_tum_intrinsics_from_folder_name(tmp_path, tum_dir):
    link = tmp_path / "rgbd_dataset_freiburg3_long_office_household"
    link.symlink_to(tum_dir)
    k = tum(link).intrinsics
    assert (k.fx, k.fy, k.cx, k.cy) == (535.4, 539.2, 320.1, 247.6)
    assert tum(link, "data.fx=500").intrinsics.fx == 500.0
    unnamed = tmp_path / "my_sequence"
    unnamed.symlink_to(tum_dir)
    with pytest.raises(DatasetError, match=r"freiburg 1/2/3.*data\.fx"):
        tum(unnamed)
    assert tum(unnamed, "data.fx=1", "data.fy=1", "data.cx=1", "data.cy=1").intrinsics.fx == 1.0


# ---- registry -----------------------------------------------------------------------------------------


def test_registry_rejects_unknown_names():
    cfg = DataConfig()
    object.__setattr__(cfg, "dataset", "kitti")  # past the config's own Literal check
    with pytest.raises(
        DatasetError, match=r"unknown dataset 'kitti'.*folder, realsense, replica, rosbag, scannet"
    ):
        make_dataset(cfg)


def test_register_dataset_rejects_non_datasets_and_duplicates():
    with pytest.raises(TypeError):
        register_dataset("thing")(int)
    from neuv_slam.datasets.replica import ReplicaDataset
    from neuv_slam.datasets.tum import TUMDataset

    assert register_dataset("replica")(ReplicaDataset) is ReplicaDataset
    with pytest.raises(ValueError, match="already registered"):
        register_dataset("replica")(TUMDataset)


def test_shrink_factor_is_the_smallest_dividing_factor_within_the_width():
    """Against a search over every factor: the previews, the live view and the model start all
    shrink frames with it. Sizes without a common divisor in reach (a 1241 x 376 camera) get the
    smallest factor that fits instead of a search without end."""
    for w, h, max_w in [(640, 480, 320), (640, 480, 160), (1200, 680, 320), (90, 60, 400)]:
        k = Intrinsics(500.0, 500.0, w / 2, h / 2, w, h)
        ref = next(f for f in range(1, w + 1) if w // f <= max_w and w % f == 0 and h % f == 0)
        assert k.shrink_factor(max_w) == ref
    k = Intrinsics(700.0, 700.0, 620.0, 188.0, 1241, 376)
    assert k.shrink_factor(320) == 4 and k.downscaled(4).width == 310


def test_downscale_rgbd_drops_a_partial_block():
    rgb = np.random.default_rng(0).uniform(size=(375, 1241, 3)).astype(np.float32)
    depth = np.arange(375 * 1241, dtype=np.float32).reshape(375, 1241)
    small_rgb, small_depth = downscale_rgbd(rgb, depth, 4)
    assert small_rgb.shape == (93, 310, 3) and small_depth.shape == (93, 310)
    assert small_depth[1, 2] == depth[2 + 4, 2 + 8]  # the sample nearest each block's centre
