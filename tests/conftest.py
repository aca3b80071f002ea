"""Shared fixtures: paths of the real data excerpts, and writers of tiny on-disk dataset fixtures."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

# One intra-op thread: on a shared 2-core machine the default pool makes the many small tensor ops of
# these tests up to two orders of magnitude slower, and it keeps results independent of the core count.
torch.set_num_threads(1)

REPO = Path(__file__).resolve().parent.parent
SHARED_DATA = REPO.parent / "shared" / "data"

# Tiny fixture camera: a fronto-parallel wall FIXTURE_DEPTH metres in front of every frame.
FIXTURE_W, FIXTURE_H = 16, 12
FIXTURE_K = (20.0, 20.0, 7.5, 5.5)
FIXTURE_DEPTH = 2.0


def _data_dir(name: str) -> Path:
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"real data excerpt {path} not present (see ../shared/data/README.md)")
    return path


@pytest.fixture(scope="session")
def replica_dir() -> Path:
    """Frames 0-19 of Replica room0 (NICE-SLAM layout)."""
    return _data_dir("replica_room0_first20")


@pytest.fixture(scope="session")
def tum_dir() -> Path:
    """The first 150 RGB frames of TUM freiburg1_xyz."""
    return _data_dir("tum_fr1_xyz_first150")


def fixture_pose(i: int) -> np.ndarray:
    """Camera-to-world of fixture frame i: a 5 cm step along x per frame."""
    c2w = np.eye(4)
    c2w[0, 3] = 0.05 * i
    return c2w


def write_rgbd(rgb_path: Path, depth_path: Path, depth_scale: float, seed: int) -> None:
    """One fixture frame: random colour and a flat wall at FIXTURE_DEPTH, 16-bit depth PNG."""
    rng = np.random.default_rng(seed)
    rgb_path.parent.mkdir(parents=True, exist_ok=True)
    depth_path.parent.mkdir(parents=True, exist_ok=True)
    rgb = rng.integers(0, 256, (FIXTURE_H, FIXTURE_W, 3), dtype=np.uint8)
    depth = np.full((FIXTURE_H, FIXTURE_W), round(FIXTURE_DEPTH * depth_scale), dtype=np.uint16)
    assert cv2.imwrite(str(rgb_path), rgb)
    assert cv2.imwrite(str(depth_path), depth)


def _pose_line(c2w: np.ndarray) -> str:
    return " ".join(f"{x:.6f}" for x in c2w.reshape(-1))


@pytest.fixture
def make_replica(tmp_path: Path) -> Callable[..., Path]:
    """make_replica(n=3) -> folder in NICE-SLAM's Replica layout with cam_params.json."""

    def make(n: int = 3) -> Path:
        root = tmp_path / "Replica" / "room0"
        for i in range(n):
            write_rgbd(
                root / "results" / f"frame{i:06d}.jpg",
                root / "results" / f"depth{i:06d}.png",
                6553.5,
                i,
            )
        (root / "traj.txt").write_text(
            "".join(_pose_line(fixture_pose(i)) + "\n" for i in range(n))
        )
        fx, fy, cx, cy = FIXTURE_K
        cam = {"w": FIXTURE_W, "h": FIXTURE_H, "fx": fx, "fy": fy, "cx": cx, "cy": cy}
        (root / "cam_params.json").write_text(json.dumps({"camera": {**cam, "scale": 6553.5}}))
        return root

    return make


@pytest.fixture
def make_scannet(tmp_path: Path) -> Callable[..., Path]:
    """make_scannet(layout='plain'|'frames', n=3, bad_pose=1) -> ScanNet export; pose bad_pose is -inf.

    Colour is written at twice the depth resolution, as ScanNet's colour is larger than its depth.
    """

    def make(layout: str = "plain", n: int = 3, bad_pose: int | None = 1) -> Path:
        root = tmp_path / f"scannet_{layout}" / "scene0000_00"
        base = root / "frames" if layout == "frames" else root
        rng = np.random.default_rng(0)
        for i in range(n):
            write_rgbd(base / "color" / f"{i}.jpg", base / "depth" / f"{i}.png", 1000.0, i)
            big = rng.integers(0, 256, (2 * FIXTURE_H, 2 * FIXTURE_W, 3), dtype=np.uint8)
            assert cv2.imwrite(str(base / "color" / f"{i}.jpg"), big)
            pose = np.full((4, 4), -np.inf) if i == bad_pose else fixture_pose(i)
            (base / "pose").mkdir(parents=True, exist_ok=True)
            (base / "pose" / f"{i}.txt").write_text(
                "\n".join(" ".join(str(x) for x in row) for row in pose) + "\n"
            )
        fx, fy, cx, cy = FIXTURE_K
        K = np.array([[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        (base / "intrinsic").mkdir(parents=True, exist_ok=True)
        np.savetxt(base / "intrinsic" / "intrinsic_depth.txt", K)
        return root

    return make


@pytest.fixture
def make_folder(tmp_path: Path) -> Callable[..., Path]:
    """make_folder(n=3, poses=True, bad_pose=None) -> folder in the own-data format (README)."""

    def make(n: int = 3, poses: bool = True, bad_pose: int | None = None) -> Path:
        root = tmp_path / "mydata"
        for i in range(n):
            write_rgbd(root / "rgb" / f"{i}.png", root / "depth" / f"{i}.png", 1000.0, i)
        fx, fy, cx, cy = FIXTURE_K
        (root / "intrinsics.yaml").write_text(
            f"fx: {fx}\nfy: {fy}\ncx: {cx}\ncy: {cy}\ndepth_scale: 1000.0\n"
        )
        if poses:
            lines = [
                " ".join(["nan"] * 16) if i == bad_pose else _pose_line(fixture_pose(i))
                for i in range(n)
            ]
            (root / "poses.txt").write_text("\n".join(lines) + "\n")
        return root

    return make
