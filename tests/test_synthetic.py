"""The built-in synthetic scene: geometry against its GT mesh, determinism, path, cache and options.

References: Open3D ray casting / distances on the tessellated GT mesh (an independent ray-triangle
implementation) for the analytic ray caster, and per-point loops for the textures.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from neuv_slam.config import DataConfig, SyntheticConfig
from neuv_slam.datasets import DatasetError, make_dataset
from neuv_slam.datasets import synthetic as syn
from neuv_slam.datasets.synthetic import generator as gen
from neuv_slam.datasets.synthetic import scene as scn
from neuv_slam.geometry import backproject_depth, pose_distance, transform_points

o3d = pytest.importorskip("open3d")

SMALL = dict(
    seed=0, n_frames=8, width=80, height=60, fov_deg=70.0, depth_noise=0.0, hole_fraction=0.0
)


def _generate(root: Path, **changes: object) -> Path:
    return syn.generate_scene(**{**SMALL, **changes}, out_dir=root)


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _generate(tmp_path_factory.mktemp("synthetic"))


def _depths(folder: Path) -> np.ndarray:
    files = sorted((folder / "depth").glob("*.png"))
    return np.stack([cv2.imread(str(f), cv2.IMREAD_UNCHANGED) for f in files]) / syn.DEPTH_SCALE


def _raycasting_scene(mesh) -> o3d.t.geometry.RaycastingScene:
    legacy = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(mesh.vertices)),
        o3d.utility.Vector3iVector(np.asarray(mesh.faces)),
    )
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(legacy))
    return scene


def _mesh_scene(folder: Path) -> o3d.t.geometry.RaycastingScene:
    legacy = o3d.io.read_triangle_mesh(str(folder / "mesh.ply"))
    assert len(legacy.triangles) > 0
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(legacy))
    return scene


def _world_points(folder: Path, i: int, c2w: np.ndarray) -> np.ndarray:
    k = json.loads((folder / "intrinsics.json").read_text())
    depth = torch.from_numpy(_depths(folder)[i])
    pts = backproject_depth(depth, k["fx"], k["fy"], k["cx"], k["cy"])[depth > 0]
    return transform_points(torch.from_numpy(c2w), pts).numpy()


def test_depth_backprojected_with_gt_poses_lies_on_gt_mesh(small_scene: Path) -> None:
    poses = np.loadtxt(small_scene / "poses.txt").reshape(-1, 4, 4)
    mesh = _mesh_scene(small_scene)
    dist = np.concatenate(
        [
            mesh.compute_distance(
                o3d.core.Tensor(_world_points(small_scene, i, c2w), o3d.core.float32)
            ).numpy()
            for i, c2w in enumerate(poses)
        ]
    )
    assert dist.mean() < 1e-3
    assert dist.max() < 2e-3  # every pixel: the chord error and 16-bit quantisation, no outliers
    # The check can fail: a 1 cm pose error is seen.
    shifted = poses[3].copy()
    shifted[0, 3] += 0.01
    off = mesh.compute_distance(
        o3d.core.Tensor(_world_points(small_scene, 3, shifted), o3d.core.float32)
    )
    assert off.numpy().mean() > 3e-3


def test_rendered_depth_matches_mesh_ray_casting(small_scene: Path) -> None:
    """Nearest hit, not just some surface: z-depth equals Open3D's ray cast of the GT mesh."""
    poses = np.loadtxt(small_scene / "poses.txt").reshape(-1, 4, 4)
    k = json.loads((small_scene / "intrinsics.json").read_text())
    mesh = _mesh_scene(small_scene)
    v, u = np.mgrid[0 : k["height"], 0 : k["width"]].astype(np.float64)
    d_cam = np.stack([(u - k["cx"]) / k["fx"], (v - k["cy"]) / k["fy"], np.ones_like(u)], -1)
    d_cam /= np.linalg.norm(d_cam, axis=-1, keepdims=True)
    depths = _depths(small_scene)
    for i, c2w in enumerate(poses):
        d = d_cam.reshape(-1, 3) @ c2w[:3, :3].T
        rays = np.concatenate([np.broadcast_to(c2w[:3, 3], d.shape), d], axis=1)
        t = mesh.cast_rays(o3d.core.Tensor(rays, o3d.core.float32))["t_hit"].numpy()
        err = np.abs(t * d_cam[..., 2].ravel() - depths[i].ravel())
        assert np.median(err) < 2e-4
        assert (err > 2e-3).mean() < 0.01  # only silhouette pixels of the tessellated curves


def _random_rays(
    rng: np.random.Generator, n: int, origin: np.ndarray, target: np.ndarray, spread: float
):
    d = target + rng.uniform(-spread, spread, (n, 3)) - origin
    return d / np.linalg.norm(d, axis=1, keepdims=True)


def _tex() -> scn.Texture:
    return scn.Texture("checker", (0.9, 0.2, 0.1), (0.1, 0.2, 0.8), 0.2, 0.3, 7)


@pytest.mark.parametrize(
    "prim",
    [
        scn.Box(np.array([0.3, -0.2, 0.5]), gen._rot_z(0.7), np.array([0.4, 0.25, 0.5]), _tex()),
        scn.Sphere(np.array([0.1, 0.2, 0.3]), 0.35, _tex()),
        scn.Cylinder(np.array([0.0, 0.0, 0.4]), np.eye(3), 0.3, 0.4, _tex()),
        scn.Cylinder(
            np.array([0.2, 0.1, 0.3]),
            gen._rot_z(0.4) @ np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),
            0.15,
            0.45,
            _tex(),
        ),
    ],
    ids=["rotated_box", "sphere", "cylinder", "lying_cylinder"],
)
def test_primitive_intersection_and_normals_match_mesh(prim: scn.Primitive) -> None:
    rng = np.random.default_rng(1)
    origin = np.array([2.0, -1.5, 1.2])
    d = _random_rays(rng, 4000, origin, prim.center, 1.2 * prim.bound_radius)
    t = prim.intersect(origin, d)
    mesh = _raycasting_scene(prim.mesh())
    rays = np.concatenate([np.broadcast_to(origin, d.shape), d], 1)
    ref = mesh.cast_rays(o3d.core.Tensor(rays, o3d.core.float32))
    t_ref, n_ref = ref["t_hit"].numpy(), ref["primitive_normals"].numpy()
    both = np.isfinite(t) & np.isfinite(t_ref)
    assert 0.1 < both.mean() < 0.95  # the rays do hit and miss
    assert (np.isfinite(t) != np.isfinite(t_ref)).mean() < 0.01  # silhouettes only
    hits = origin + t[both, None] * d[both]
    on_mesh = mesh.compute_distance(o3d.core.Tensor(hits, o3d.core.float32)).numpy()
    assert on_mesh.max() < scn.MESH_TOL + 2e-5
    normals, albedo = prim.surface(hits)
    incidence = -(normals * d[both]).sum(1)
    assert (incidence > 0).all()  # front faces
    # The chord gap (<= MESH_TOL along the normal) stretches to MESH_TOL / incidence along the ray;
    # a ray slipping through the gap at a rim reaches the next facet a little further on.
    dt = np.abs(t[both] - t_ref[both])
    assert np.quantile(dt * incidence, 0.99) < 1.2 * scn.MESH_TOL
    assert dt.max() < 0.01  # never another surface (the far side is >= 0.2 m away here)
    assert np.allclose(np.linalg.norm(normals, axis=1), 1.0)
    cos = (normals * n_ref[both]).sum(1)
    assert (cos > 0.998).mean() > 0.99  # facets tilt by <= acos(1 - tol / r); rim rays aside
    assert albedo.min() >= 0 and albedo.max() <= 1


def test_room_seen_from_inside_matches_mesh() -> None:
    room = scn.Room(np.array([5.5, 4.5, 2.8]), tuple(_tex() for _ in range(6)))
    rng = np.random.default_rng(2)
    origin = np.array([0.4, -0.3, 1.4])
    d = rng.normal(size=(3000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t = room.intersect(origin, d)
    rays = np.concatenate([np.broadcast_to(origin, d.shape), d], 1)
    ref = _raycasting_scene(room.mesh()).cast_rays(o3d.core.Tensor(rays, o3d.core.float32))
    assert np.abs(t - ref["t_hit"].numpy()).max() < 1e-4
    normals, _ = room.surface(origin + t[:, None] * d)
    assert np.allclose((normals * ref["primitive_normals"].numpy()).sum(1), 1.0, atol=1e-4)
    assert ((normals * d).sum(1) < 0).all()  # inward, facing the camera


def test_texture_patterns_against_per_point_loops() -> None:
    rng = np.random.default_rng(3)
    st = rng.uniform(-2, 2, (500, 2))
    a, b = np.array([0.9, 0.5, 0.1]), np.array([0.1, 0.3, 0.7])
    for kind, parity in (
        ("checker", lambda x, y: (math.floor(x) + math.floor(y)) % 2),
        ("stripes", lambda x, y: math.floor(x) % 2),
    ):
        tex = scn.Texture(kind, tuple(a), tuple(b), 0.3, 0.5, 1)
        got = tex.albedo(st)
        c, s = math.cos(0.5), math.sin(0.5)
        for (x, y), rgb in zip(st, got, strict=True):
            ref = b if parity((c * x + s * y) / 0.3, (c * y - s * x) / 0.3) else a
            assert np.allclose(rgb, ref)
    # plain: a smooth gradient (no jumps between neighbouring points), blobs: two colours + shading
    plain = scn.Texture("plain", tuple(a), tuple(0.75 * a), 2.0, 0.0, 5)
    line = np.stack([np.linspace(0, 4, 4001), np.zeros(4001)], 1)
    assert np.abs(np.diff(plain.albedo(line), axis=0)).max() < 2e-3
    blobs = scn.Texture("blobs", tuple(a), tuple(b), 0.4, 0.0, 5).albedo(st)
    hue = blobs / blobs.sum(1, keepdims=True)
    assert np.isclose(hue, a / a.sum(), atol=1e-6).all(1).mean() > 0.15
    assert np.isclose(hue, b / b.sum(), atol=1e-6).all(1).mean() > 0.15


def test_same_seed_gives_byte_identical_output(small_scene: Path, tmp_path: Path) -> None:
    again = _generate(tmp_path)
    names = sorted(str(p.relative_to(small_scene)) for p in small_scene.rglob("*") if p.is_file())
    assert names == sorted(str(p.relative_to(again)) for p in again.rglob("*") if p.is_file())
    assert len(names) == 2 * SMALL["n_frames"] + 5  # + poses, intrinsics, scene, mesh, done
    for name in names:
        assert (small_scene / name).read_bytes() == (again / name).read_bytes(), name


def test_different_seed_gives_different_scene(small_scene: Path, tmp_path: Path) -> None:
    other = _generate(tmp_path, seed=1)
    assert other.name != small_scene.name
    a = json.loads((small_scene / "scene.json").read_text())
    b = json.loads((other / "scene.json").read_text())
    assert a["room_size"] != b["room_size"] and a["primitives"] != b["primitives"]
    assert not np.allclose(np.loadtxt(small_scene / "poses.txt"), np.loadtxt(other / "poses.txt"))
    assert (small_scene / "mesh.ply").read_bytes() != (other / "mesh.ply").read_bytes()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_camera_path_stays_inside_and_moves_like_a_handheld_camera(seed: int) -> None:
    scene, path = syn.make_scene(seed)
    poses = path.poses(400)  # longer than a default sequence: the whole loop and some
    size = scene.room.size
    pos = poses[:, :3, 3]
    assert (np.abs(pos[:, :2]) <= size[:2] / 2 - 0.5).all()
    assert (pos[:, 2] >= 0.5).all() and (pos[:, 2] <= size[2] - 0.5).all()
    mesh_dist = _raycasting_scene(scene.mesh()).compute_distance(
        o3d.core.Tensor(pos, o3d.core.float32)
    )
    assert mesh_dist.numpy().min() >= 0.5  # walls and every object
    R = poses[:, :3, :3]
    assert np.allclose(R.transpose(0, 2, 1) @ R, np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert (R[:, 2, 1] < 0).all()  # OpenCV camera y points down in the z-up world
    trans, rot = pose_distance(torch.from_numpy(poses[:-1]), torch.from_numpy(poses[1:]))
    assert 0.01 <= trans.min() and trans.max() <= 0.03
    assert math.radians(0.5) <= rot.min() and rot.max() <= math.radians(1.5)
    accel = np.linalg.norm(pos[2:] - 2 * pos[1:-1] + pos[:-2], axis=1)
    assert accel.max() < 0.1 * trans.mean().item()  # smooth: no kinks
    kinds = {type(p).__name__ for p in scene.objects}
    assert kinds == {"Box", "Sphere", "Cylinder"}
    assert 9 <= len(scene.objects) <= 12  # 5-8 objects; the table is a top and 4 legs


def test_views_are_open_and_have_edges_and_smooth_regions(tmp_path: Path) -> None:
    folder = _generate(tmp_path, n_frames=3, width=320, height=240)
    depths = _depths(folder)
    assert (depths > 0).all()  # every ray hits a wall
    assert (depths > 0.3).mean() > 0.95
    for i in range(3):
        gray = cv2.cvtColor(cv2.imread(str(folder / "rgb" / f"{i:06d}.png")), cv2.COLOR_BGR2GRAY)
        edges = cv2.Canny(gray, 30, 60) > 0
        assert 0.01 <= edges.mean() <= 0.2
        far = cv2.distanceTransform((~edges).astype(np.uint8), cv2.DIST_L2, 3) > 5
        assert far.mean() > 0.2  # smooth regions too


def test_cache_is_reused_and_an_incomplete_folder_regenerated(tmp_path: Path) -> None:
    folder = _generate(tmp_path)
    rgb0 = folder / "rgb" / "000000.png"
    os.utime(rgb0, ns=(10**9, 10**9))
    assert _generate(tmp_path) == folder
    assert rgb0.stat().st_mtime_ns == 10**9  # not rewritten
    (folder / "done").unlink()
    (folder / "junk.txt").write_text("half-written")
    assert _generate(tmp_path) == folder
    assert (folder / "done").is_file() and not (folder / "junk.txt").exists()
    assert rgb0.stat().st_mtime_ns != 10**9
    assert not list(tmp_path.glob("*.partial-*"))


def test_depth_noise_and_holes_change_depth_as_asked(small_scene: Path, tmp_path: Path) -> None:
    clean = _depths(small_scene)
    noisy = _generate(tmp_path, depth_noise=0.01)
    diff = _depths(noisy) - clean
    assert abs(diff.std() - 0.01) < 5e-4 and abs(diff.mean()) < 3e-4
    holed = _generate(tmp_path, hole_fraction=0.1)
    depth = _depths(holed)
    holes = depth == 0
    assert np.abs(holes.mean(axis=(1, 2)) - 0.1).max() < 0.01
    assert np.array_equal(depth[~holes], clean[~holes])
    inner = holes[:, 1:-1, 1:-1] & holes[:, :-2, 1:-1] & holes[:, 2:, 1:-1]
    inner &= holes[:, 1:-1, :-2] & holes[:, 1:-1, 2:]
    assert inner.sum() > 0.2 * holes.sum()  # blobs: salt noise gives 0.1**4 = 0.01%
    for name in ("poses.txt", "mesh.ply", "rgb/000003.png"):
        assert (holed / name).read_bytes() == (small_scene / name).read_bytes()


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("width", 0),
        ("n_frames", 0),
        ("fov_deg", 0.0),
        ("depth_noise", -0.1),
        ("hole_fraction", 1.0),
    ],
)
def test_bad_parameters_are_rejected_by_name(tmp_path: Path, key: str, value: object) -> None:
    with pytest.raises(DatasetError, match=rf"data\.synthetic\.{key}"):
        _generate(tmp_path, **{key: value})
    assert not any(tmp_path.iterdir())


def test_dataset_loads_frames_lazily_with_gt(small_scene: Path) -> None:
    cache = small_scene.parent
    cfg = DataConfig(
        dataset="synthetic",
        synthetic=SyntheticConfig(**{**SMALL, "cache_dir": str(cache)}),
        stride=2,
    )
    ds = make_dataset(cfg)
    assert isinstance(ds, syn.SyntheticDataset) and ds.root == small_scene and ds.has_gt
    assert len(ds) == 4 and ds.mesh_path.is_file()
    f = math.tan(math.radians(35.0))
    k = ds.intrinsics
    assert (k.fx, k.fy, k.cx, k.cy, k.width, k.height) == (40 / f, 40 / f, 39.5, 29.5, 80, 60)
    frame = ds[1]
    assert frame.rgb.shape == (60, 80, 3) and frame.rgb.dtype == np.float32
    assert 0 <= frame.rgb.min() and frame.rgb.max() <= 1
    assert frame.depth.dtype == np.float32 and np.allclose(frame.depth, _depths(small_scene)[2])
    assert np.array_equal(frame.c2w_gt, np.loadtxt(small_scene / "poses.txt")[2].reshape(4, 4))
    half = make_dataset(dataclasses.replace(cfg, downscale=2))
    assert half[0].depth.shape == (30, 40) and half.intrinsics.fx == pytest.approx(k.fx / 2)


def test_public_names_import() -> None:
    for module in (syn, scn):
        for name in module.__all__:
            assert hasattr(module, name), f"{module.__name__}.{name}"
