"""Mesh extraction: sphere accuracy and topology, exact planes inside allocated voxels, colours, PLY."""

import itertools

import numpy as np
import pytest
import torch
import trimesh

from neuv_slam.field.interp import interpolate
from neuv_slam.field.vdf import VoxelField
from neuv_slam.map.hashmv import HashMV
from neuv_slam.mesh.extract import extract_mesh, save_mesh

R = 0.5


def _set_sdf(hmv, field, fn):
    ids = torch.arange(hmv.num_vertices)
    field.ensure_capacity(hmv.num_vertices)
    field.set_sdf(ids, fn(hmv.vertex_positions(ids, torch.float64)).float())


def _sphere_map():
    """Voxels (both levels) around a sphere of radius R: dense where x > 0.1, overlapping sparse voxels.

    Every voxel whose cube can meet the sphere (|centre| within half a diagonal of R) is allocated; sparse
    voxels are allocated through a sub-cell no dense voxel covers, so sparse and dense overlap.
    """
    hmv = HashMV(voxel_size=0.2)
    d = hmv.dense_size
    r = np.arange(-8, 8)
    cells = np.stack(np.meshgrid(r, r, r, indexing="ij"), -1).reshape(-1, 3)

    def near(centres, edge):
        return np.abs(np.linalg.norm(centres, axis=1) - R) <= edge * np.sqrt(3) / 2

    dense_c = (cells + 0.5) * d
    dense_c = dense_c[near(dense_c, d) & (dense_c[:, 0] > 0.1)]
    dense_set = {tuple(k) for k in np.floor(dense_c / d).astype(int)}
    sparse_c = (cells + 0.5) * hmv.voxel_size
    reps = []
    for c in sparse_c[near(sparse_c, hmv.voxel_size)]:
        k = np.floor(c / hmv.voxel_size).astype(int)
        free = [
            2 * k + o
            for o in itertools.product((0, 1), repeat=3)
            if tuple(2 * k + o) not in dense_set
        ]
        if free:
            reps.append((free[0] + 0.5) * d)
    pts = torch.tensor(np.concatenate([dense_c, np.array(reps)]), dtype=torch.float32)
    is_edge = torch.arange(len(pts)) < len(dense_c)
    hmv.allocate(pts, is_edge)
    return hmv


@pytest.fixture(scope="module")
def sphere():
    torch.manual_seed(0)
    hmv = _sphere_map()
    field = VoxelField(activation="post", initial_capacity=64)
    _set_sdf(hmv, field, lambda x: x.norm(dim=1) - R)
    return hmv, field, extract_mesh(hmv, field, spacing=0.02)


def test_sphere_accuracy(sphere):
    hmv, _, mesh = sphere
    assert hmv.num_dense > 50 and hmv.num_sparse > 50
    v = np.asarray(mesh.vertices)
    err = np.linalg.norm(v, axis=1) - R
    # Trilinear interpolation of the convex |x| over-estimates it (Jensen), so the surface lies inside.
    assert err.max() < 1e-5
    level, _ = hmv.locate(torch.tensor(v, dtype=torch.float32))
    dense, sparse = level.numpy() == 1, level.numpy() == 0
    assert dense.sum() > 1000 and sparse.sum() > 1000 and (dense | sparse).all()
    # Closed forms for edge e on a sphere: mean error ~ e^2 / (6 R), max ~ e^2 / (4 R).
    # Dense (e = 0.1 m): the "within 5 mm" criterion, on the mean (3.3 mm); max 5 mm + curvature slack.
    assert np.abs(err[dense]).mean() < 0.005
    assert np.abs(err[dense]).max() < 0.006
    # Sparse (e = 0.2 m): 13 mm mean, 20 mm max, the representation's limit at that edge.
    assert np.abs(err[sparse]).mean() < 0.015
    assert np.abs(err[sparse]).max() < 1.1 * 0.2**2 / (4 * R)


def test_sphere_topology_and_orientation(sphere):
    _, _, mesh = sphere
    # Welded across blocks and across the sparse/dense border: one closed, consistently wound sphere.
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert mesh.euler_number == 2
    assert mesh.volume > 0  # normals point to positive SDF (outwards)
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * R**3, rel=0.1)


def test_block_size_does_not_change_the_mesh(sphere):
    hmv, field, mesh = sphere
    small = extract_mesh(hmv, field, spacing=0.02, with_color=False, block_voxels=2)
    assert small.is_watertight
    assert len(small.faces) == len(mesh.faces)
    # Vertex positions are recomputed in float64 from the lattice samples: identical for any block size.
    a = np.unique(np.asarray(mesh.vertices), axis=0)
    b = np.unique(np.asarray(small.vertices), axis=0)
    np.testing.assert_array_equal(a, b)


def _plane_map():
    """An L-shaped slab of sparse voxels (z in [0, 0.2)) plus dense voxels: some in a sparse hole,
    some overlapping the sparse voxel at the origin. Returns the map and the footprint area (m^2)."""
    hmv = HashMV(voxel_size=0.2)
    sparse = [(i, j) for i in range(-2, 2) for j in range(-2, 2) if (i, j) != (1, 1)]
    dense = [(2, 2, 0), (2, 2, 1), (3, 2, 0), (3, 2, 1), (0, 0, 0), (0, 0, 1)]
    edge_pts = [((np.array(k) + 0.5) * 0.1) for k in dense]
    # A sub-cell of each sparse voxel that no dense voxel covers.
    other = [np.array([i * 0.2 + 0.15, j * 0.2 + 0.15, 0.05]) for i, j in sparse]
    pts = torch.tensor(np.array(edge_pts + other), dtype=torch.float32)
    hmv.allocate(pts, torch.arange(len(pts)) < len(edge_pts))
    assert hmv.num_sparse == 15 and hmv.num_dense == 6
    return hmv, 15 * 0.04 + 0.2 * 0.1


# 0.1 x + 0.05 y - z + 0.1037 = 0: z in [0.06, 0.15] over the slab, and >= 0.3 mm from every lattice
# point at 2 cm spacing, so no sample needs the iso nudge and the plane comes out exact.
PLANE = np.array([0.1, 0.05, -1.0, 0.1037])


def _plane_sdf(x):
    n = torch.tensor(PLANE[:3], dtype=x.dtype)
    return -(x @ n + PLANE[3]) / n.norm()  # positive above the plane


@pytest.fixture(scope="module")
def plane():
    torch.manual_seed(1)
    hmv, area = _plane_map()
    field = VoxelField(activation="none", initial_capacity=8)
    _set_sdf(hmv, field, _plane_sdf)
    with torch.no_grad():
        field.feat.normal_(0.0, 1.0)
    return hmv, field, area, extract_mesh(hmv, field, spacing=0.02)


def test_plane_exact_and_only_inside_allocated_voxels(plane):
    hmv, _, area, mesh = plane
    v = np.asarray(mesh.vertices)
    # A linear SDF is reproduced exactly by both levels, so every vertex is on the plane (float32 field).
    np.testing.assert_allclose(v @ PLANE[:3] + PLANE[3], 0.0, atol=1e-6)
    # No faces outside the allocated voxels: every face centre is owned by a voxel ...
    level, _ = hmv.locate(torch.tensor(mesh.triangles_center, dtype=torch.float32))
    assert bool((level >= 0).all())
    # ... and the mesh covers exactly the footprint (no walls at the borders, no holes).
    tilt = np.linalg.norm(PLANE[:3]) / abs(PLANE[2])
    assert mesh.area == pytest.approx(area * tilt, rel=1e-6)


def test_plane_boundary_only_on_footprint_border(plane):
    hmv, _, _, mesh = plane
    edges = mesh.edges_sorted
    uniq, counts = np.unique(edges, axis=0, return_counts=True)
    assert counts.max() == 2
    mids = np.asarray(mesh.vertices)[uniq[counts == 1]].mean(axis=1)
    # Open edges must have unallocated space right next to them (the slab's outline), never inside.
    probes = mids[:, None, :] + np.array(
        [[0.005, 0, 0], [-0.005, 0, 0], [0, 0.005, 0], [0, -0.005, 0]]
    )
    level, _ = hmv.locate(torch.tensor(probes.reshape(-1, 3), dtype=torch.float32))
    assert bool((level.reshape(-1, 4) < 0).any(dim=1).all())


def _slow_owner_color(hmv, field, p):
    """Brute force: scan all voxels, dense first, closed cubes; decoder colour of the first owner."""
    for keys, verts, edge in (
        (hmv.dense_keys, hmv.dense_vertices, hmv.dense_size),
        (hmv.sparse_keys, hmv.sparse_vertices, hmv.voxel_size),
    ):
        for k, ids in zip(keys.tolist(), verts, strict=True):
            uvw = p / edge - np.array(k)
            if (uvw >= -1e-6).all() and (uvw <= 1 + 1e-6).all():
                f = interpolate(
                    field.feat.detach(), ids[None], torch.tensor(uvw.clip(0, 1))[None].float()
                )
                return field.decoder(f)[0].detach().numpy()
    raise AssertionError(f"vertex {p} outside every voxel")


def test_vertex_colors_match_decoder(plane):
    hmv, field, _, mesh = plane
    colors = np.asarray(mesh.visual.vertex_colors)
    assert colors.dtype == np.uint8 and colors.shape == (len(mesh.vertices), 4)
    assert (colors[:, 3] == 255).all() and colors[:, :3].std() > 1  # not a constant colour
    idx = np.random.default_rng(0).choice(len(mesh.vertices), 60, replace=False)
    for i in idx:
        expect = np.round(_slow_owner_color(hmv, field, np.asarray(mesh.vertices[i])) * 255)
        assert np.abs(colors[i, :3].astype(float) - expect).max() <= 1


def test_empty_cases():
    field = VoxelField(initial_capacity=4)
    mesh = extract_mesh(HashMV(), field)
    assert len(mesh.vertices) == 0 and len(mesh.faces) == 0
    hmv, _ = _plane_map()
    field = VoxelField(activation="none", initial_capacity=4)
    _set_sdf(hmv, field, lambda x: torch.full((x.shape[0],), 0.3, dtype=x.dtype))
    assert len(extract_mesh(hmv, field).faces) == 0


def test_bad_arguments(plane):
    hmv, field, _, _ = plane
    with pytest.raises(ValueError, match="divide"):
        extract_mesh(hmv, field, spacing=0.03)
    with pytest.raises(ValueError, match="field holds"):
        extract_mesh(hmv, VoxelField(initial_capacity=4))


def test_package_exports():
    import neuv_slam.field
    import neuv_slam.mesh

    for pkg in (neuv_slam.field, neuv_slam.mesh):
        for name in pkg.__all__:
            assert getattr(pkg, name) is not None


def test_save_mesh_round_trip(plane, tmp_path):
    mesh = plane[3]
    path = save_mesh(mesh, tmp_path / "out" / "mesh.ply")
    back = trimesh.load(path, process=False)
    assert len(back.vertices) == len(mesh.vertices) and len(back.faces) == len(mesh.faces)
    np.testing.assert_array_equal(back.visual.vertex_colors, mesh.visual.vertex_colors)
    with pytest.raises(ValueError, match="ply"):
        save_mesh(mesh, tmp_path / "mesh.obj")
