"""hashMV against slow references: a per-point sequential allocator with dicts, brute-force voxel search,
closed-form corner coordinates; plus the frame helpers (edge mask, back-projection)."""

import io
import math

import cv2
import numpy as np
import pytest
import torch

from neuv_slam.map import CORNER_OFFSETS, HashMV, edge_mask, frame_points
from neuv_slam.map.voxel_index import VoxelIndex, decode_owners

V = 0.2
DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])


class RefMap:
    """The allocation rule written as the obvious per-point loop (docs/conventions.md, section 2)."""

    def __init__(self, voxel_size: float, multires: bool) -> None:
        self.v, self.ds, self.multires = voxel_size, voxel_size / 2, multires
        self.sparse: dict[tuple, int] = {}
        self.dense: dict[tuple, int] = {}
        self.verts: dict[tuple, int] = {}
        self.sparse_vertices: list[list[int]] = []
        self.dense_vertices: list[list[int]] = []

    def _corners(self, corners: list[tuple]) -> list[int]:
        for c in corners:
            self.verts.setdefault(c, len(self.verts))
        return [self.verts[c] for c in corners]

    def allocate(self, points: list, is_edge: list) -> None:
        order = [i for i, e in enumerate(is_edge) if e] + [
            i for i, e in enumerate(is_edge) if not e
        ]
        offsets = CORNER_OFFSETS.tolist()
        for i in order:
            dk = tuple(math.floor(c / self.ds) for c in points[i])
            sk = tuple(math.floor(c / self.v) for c in points[i])  # independent of dk on purpose
            if dk in self.dense or sk in self.sparse:
                continue
            if self.multires and is_edge[i]:
                self.dense[dk] = len(self.dense)
                corners = [tuple(k + o for k, o in zip(dk, off, strict=True)) for off in offsets]
                self.dense_vertices.append(self._corners(corners))
            else:
                self.sparse[sk] = len(self.sparse)
                corners = [
                    tuple(2 * k + 2 * o for k, o in zip(sk, off, strict=True)) for off in offsets
                ]
                self.sparse_vertices.append(self._corners(corners))

    def assert_equal(self, m: HashMV) -> None:
        assert m.sparse_keys.tolist() == [list(k) for k in self.sparse]
        assert m.dense_keys.tolist() == [list(k) for k in self.dense]
        assert m.sparse_vertices.tolist() == self.sparse_vertices
        assert m.dense_vertices.tolist() == self.dense_vertices
        assert m.vertex_coords.tolist() == [list(c) for c in self.verts]


def jittered_points(g: torch.Generator, n: int, span: int, ds: float = V / 2) -> torch.Tensor:
    """float64 points kept >= 5% of a dense cell away from any cell face, so that floor(p / ds) and
    floor(p / (2 ds)) of the reference and the map cannot disagree through rounding."""
    cell = torch.randint(-span, span, (n, 3), generator=g, dtype=torch.float64)
    return (cell + 0.05 + 0.9 * torch.rand(n, 3, generator=g, dtype=torch.float64)) * ds


def brute_force_locate(m: HashMV, points: torch.Tensor) -> tuple[list, list]:
    """Ownership rule by testing every voxel's box."""

    def inside(keys, edge):
        lo = keys.to(points.dtype)[None] * edge
        p = points[:, None, :]
        return ((p >= lo) & (p < lo + edge)).all(dim=2)

    in_dense = inside(m.dense_keys.cpu(), m.dense_size)
    in_sparse = inside(m.sparse_keys.cpu(), m.voxel_size)
    level, ids = [], []
    for i in range(points.shape[0]):
        d = torch.nonzero(in_dense[i]).flatten().tolist()
        s = torch.nonzero(in_sparse[i]).flatten().tolist()
        assert len(d) <= 1 and len(s) <= 1
        if d:
            level.append(1), ids.append(d[0])
        elif s:
            level.append(0), ids.append(s[0])
        else:
            level.append(-1), ids.append(-1)
    return level, ids


# -- allocation against the sequential reference ----------------------------------------------------
@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("multires", [True, False])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vectorised_allocate_equals_sequential_reference(device, multires, seed):
    g = torch.Generator().manual_seed(seed)
    m = HashMV(V, multires=multires, device=device, initial_capacity=8)
    ref = RefMap(V, multires)
    for batch in range(4):
        n = int(torch.randint(1, 600, (1,), generator=g))
        span = 3 + 2 * batch  # later batches reach past earlier ones and also land inside them
        points = jittered_points(g, n, span)
        is_edge = torch.rand(n, generator=g) < [0.05, 0.3, 0.6, 0.9][batch]
        counts = (m.num_sparse, m.num_dense, m.num_vertices)
        result = m.allocate(points.to(device), is_edge.to(device))
        ref.allocate(points.tolist(), is_edge.tolist())
        ref.assert_equal(m)
        for ids, start, now in zip(
            result, counts, (m.num_sparse, m.num_dense, m.num_vertices), strict=True
        ):
            assert ids.tolist() == list(range(start, now))
    if not multires:
        assert m.num_dense == 0


def test_edge_and_non_edge_point_in_one_new_sparse_cell():
    # Sparse cell (0, 0, 0) spans dense cells 0..1 per axis.
    e = torch.tensor([[0.05, 0.05, 0.05]], dtype=torch.float64)  # dense (0, 0, 0)
    inside = torch.tensor([[0.07, 0.02, 0.09]], dtype=torch.float64)  # same dense cell
    beside = torch.tensor([[0.15, 0.05, 0.05]], dtype=torch.float64)  # dense (1, 0, 0)
    m = HashMV(V)
    # Non-edge point listed first: edge points still go first, so the non-edge one is covered.
    m.allocate(torch.cat([inside, e]), torch.tensor([False, True]))
    assert (m.num_dense, m.num_sparse) == (1, 0)
    m = HashMV(V)
    m.allocate(torch.cat([beside, e]), torch.tensor([False, True]))
    assert (m.num_dense, m.num_sparse) == (1, 1)  # overlapping levels, dense owns its octant
    level, vid = m.locate(torch.cat([e, beside]))
    assert level.tolist() == [1, 0] and vid.tolist() == [0, 0]
    # An edge point inside an existing sparse voxel creates nothing.
    m = HashMV(V)
    m.allocate(beside, torch.tensor([False]))
    m.allocate(e, torch.tensor([True]))
    assert (m.num_dense, m.num_sparse) == (0, 1)


def test_dense_voxels_exactly_where_edge_points_are():
    g = torch.Generator().manual_seed(5)
    points = jittered_points(g, 800, 8)
    is_edge = torch.rand(800, generator=g) < 0.2
    m = HashMV(V)
    m.allocate(points, is_edge)
    edge_cells = {tuple(math.floor(c / (V / 2)) for c in p) for p in points[is_edge].tolist()}
    assert {tuple(k) for k in m.dense_keys.tolist()} == edge_cells
    # every non-edge point outside the dense voxels got its sparse voxel, and no other sparse voxel exists
    level, _ = m.locate(points[~is_edge])
    outside = points[~is_edge][level != 1]
    want = {tuple(math.floor(c / V) for c in p) for p in outside.tolist()}
    assert {tuple(k) for k in m.sparse_keys.tolist()} == want


def test_allocating_twice_adds_nothing():
    g = torch.Generator().manual_seed(6)
    points = jittered_points(g, 500, 6).float()
    is_edge = torch.rand(500, generator=g) < 0.4
    m = HashMV(V)
    m.allocate(points, is_edge)
    before = m.state_dict()
    again = m.allocate(points, is_edge)
    assert all(ids.numel() == 0 for ids in again)
    # the same points with the edge flags flipped are covered as well
    assert all(ids.numel() == 0 for ids in m.allocate(points, ~is_edge))
    after = m.state_dict()
    assert all(
        torch.equal(before[k], after[k]) for k in before if isinstance(before[k], torch.Tensor)
    )


def test_allocate_over_the_limit_changes_nothing_and_counts():
    g = torch.Generator().manual_seed(7)
    points = jittered_points(g, 400, 6).float()
    is_edge = torch.rand(400, generator=g) < 0.4
    free = HashMV(V)
    created = free.allocate(points, is_edge)
    n = created.new_sparse.numel() + created.new_dense.numel()
    capped = HashMV(V)
    before = capped.state_dict()
    assert capped.allocate(points, is_edge, limit=n - 1) == n
    after = capped.state_dict()
    assert all(
        torch.equal(before[k], after[k]) for k in before if isinstance(before[k], torch.Tensor)
    )
    at_limit = capped.allocate(points, is_edge, limit=n)  # a limit that is met allocates
    assert all(torch.equal(a, b) for a, b in zip(at_limit, created, strict=True))


# -- shared vertices ---------------------------------------------------------------------------------
def test_face_adjacent_sparse_voxels_share_four_vertices():
    m = HashMV(V)
    m.allocate(torch.tensor([[0.1, 0.1, 0.1], [0.3, 0.1, 0.1]]), torch.tensor([False, False]))
    a, b = m.sparse_vertices.tolist()
    assert len(set(a) & set(b)) == 4
    assert a[4:] == b[:4]  # a's x = 1 face is b's x = 0 face, corner for corner
    m.allocate(torch.tensor([[0.3, 0.3, 0.1], [0.3, 0.3, 0.3]]), torch.tensor([False, False]))
    c, d = m.sparse_vertices[2:].tolist()
    assert len(set(a) & set(c)) == 2  # edge neighbours
    assert len(set(a) & set(d)) == 1  # corner neighbours
    assert m.num_vertices == len(set(a) | set(b) | set(c) | set(d))


def test_dense_voxel_touching_sparse_voxel_shares_coinciding_corners():
    m = HashMV(V)
    m.allocate(
        torch.tensor([[0.1, 0.1, 0.1]]), torch.tensor([False])
    )  # sparse (0,0,0): x in [0, .2)
    # dense voxels on the +x face of the sparse voxel, and one touching only its far corner
    edge_pts = torch.tensor([[0.25, 0.05, 0.05], [0.25, 0.15, 0.15], [0.25, 0.25, 0.25]])
    m.allocate(edge_pts, torch.tensor([True, True, True]))
    assert m.num_dense == 3
    sparse_ids = dict(
        zip(
            map(tuple, m.vertex_coords[m.sparse_vertices[0]].tolist()),
            m.sparse_vertices[0].tolist(),
            strict=True,
        )
    )
    shared = 0
    for d in range(3):
        for coord, vid in zip(
            m.vertex_coords[m.dense_vertices[d]].tolist(), m.dense_vertices[d].tolist(), strict=True
        ):
            if tuple(coord) in sparse_ids:
                assert sparse_ids[tuple(coord)] == vid
                shared += 1
    assert shared == 3  # (2,0,0), (2,2,2) twice: the only coinciding lattice points


def test_corner_ids_are_one_to_one_with_lattice_points():
    g = torch.Generator().manual_seed(7)
    m = HashMV(V)
    for _ in range(3):
        m.allocate(jittered_points(g, 300, 5), torch.rand(300, generator=g) < 0.5)
    coords = m.vertex_coords
    assert torch.unique(coords, dim=0).shape[0] == m.num_vertices
    want_sparse = 2 * m.sparse_keys[:, None, :] + 2 * CORNER_OFFSETS
    want_dense = m.dense_keys[:, None, :] + CORNER_OFFSETS
    assert torch.equal(coords[m.sparse_vertices], want_sparse)
    assert torch.equal(coords[m.dense_vertices], want_dense)
    pos = m.vertex_positions(m.dense_vertices[:, 0], dtype=torch.float64)
    assert torch.allclose(pos, m.dense_keys.double() * m.dense_size)


# -- queries -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("device", DEVICES)
def test_locate_agrees_with_brute_force(device):
    g = torch.Generator().manual_seed(8)
    m = HashMV(V, device=device)
    for _ in range(3):
        m.allocate(
            jittered_points(g, 200, 5).to(device), (torch.rand(200, generator=g) < 0.4).to(device)
        )
    queries = (torch.rand(1500, 3, generator=g, dtype=torch.float64) - 0.5) * 1.4
    level, vid = m.locate(queries.to(device))
    ref_level, ref_id = brute_force_locate(m, queries)
    assert level.tolist() == ref_level and vid.tolist() == ref_id
    assert {0, 1, -1} <= set(ref_level)
    # per-level lookups and coarse occupancy from the same boxes
    dense_keys = torch.floor(queries / m.dense_size).long()
    dense_ids = m.lookup_voxels(1, dense_keys.to(device)).cpu()
    table = {tuple(k): i for i, k in enumerate(m.dense_keys.tolist())}
    assert dense_ids.tolist() == [table.get(tuple(k), -1) for k in dense_keys.tolist()]
    sparse_keys = torch.floor(queries / m.voxel_size).long()
    table = {tuple(k): i for i, k in enumerate(m.sparse_keys.tolist())}
    assert m.lookup_voxels(0, sparse_keys.to(device)).tolist() == [
        table.get(tuple(k), -1) for k in sparse_keys.tolist()
    ]
    occupied = set(table) | {tuple(k) for k in (m.dense_keys >> 1).tolist()}
    assert m.coarse_occupied(sparse_keys.to(device)).tolist() == [
        tuple(k) in occupied for k in sparse_keys.tolist()
    ]


def test_bounds_are_the_box_of_every_voxel():
    m = HashMV(voxel_size=V, device="cpu")
    assert m.bounds() is None
    g = torch.Generator().manual_seed(4)
    pts = jittered_points(g, 300, 6)
    m.allocate(pts, torch.rand(300, generator=g) < 0.3)
    lo, hi = m.bounds()
    boxes_lo = torch.cat([m.sparse_keys * V, m.dense_keys * (V / 2)]).double()
    boxes_hi = torch.cat([(m.sparse_keys + 1) * V, (m.dense_keys + 1) * (V / 2)]).double()
    assert torch.allclose(lo.double(), boxes_lo.min(dim=0).values, atol=1e-9)
    assert torch.allclose(hi.double(), boxes_hi.max(dim=0).values, atol=1e-9)


def test_far_and_empty_queries_are_absent_not_errors():
    m = HashMV(V)
    empty_level, empty_id = m.locate(torch.rand(5, 3))
    assert empty_level.tolist() == [-1] * 5 and empty_id.tolist() == [-1] * 5
    m.allocate(torch.tensor([[0.05, 0.05, 0.05]]), torch.tensor([True]))
    far = torch.tensor([[1e9, 0.0, 0.0], [0.05, 0.05, 0.05]], dtype=torch.float64)
    assert m.locate(far)[0].tolist() == [-1, 1]
    huge = torch.tensor([[2**40, 0, 0], [0, 0, 0]])
    assert m.lookup_voxels(1, huge).tolist() == [-1, 0]
    assert m.coarse_occupied(huge).tolist() == [False, True]


def test_local_coords_in_unit_cube_and_reconstruct_points():
    g = torch.Generator().manual_seed(9)
    m = HashMV(V)
    m.allocate(jittered_points(g, 400, 4), torch.rand(400, generator=g) < 0.5)
    points = (torch.rand(3000, 3, generator=g, dtype=torch.float64) - 0.5) * 0.8
    level, vid = m.locate(points)
    keep = level >= 0
    points, level, vid = points[keep].requires_grad_(True), level[keep], vid[keep]
    uvw = m.local_coords(points, level, vid)
    assert bool((uvw >= 0).all()) and bool((uvw <= 1).all())
    corner0 = m.vertex_positions(m.voxel_vertex_ids(level, vid)[:, 0], dtype=torch.float64)
    edge = m.dense_size * (2 - level).double()[:, None]  # voxel edge: v / 2 dense, v sparse
    assert torch.allclose(corner0 + uvw * edge, points, atol=1e-12)
    # the far corner (c = 7) is one edge further along every axis
    corner7 = m.vertex_positions(m.voxel_vertex_ids(level, vid)[:, 7], dtype=torch.float64)
    assert torch.allclose(corner7 - corner0, edge.expand(-1, 3))
    uvw[:, 0].sum().backward()
    assert torch.allclose(points.grad[:, 0], 1 / edge[:, 0])
    assert torch.count_nonzero(points.grad[:, 1:]) == 0


def test_voxel_vertex_ids_gathers_each_level():
    g = torch.Generator().manual_seed(10)
    m = HashMV(V)
    m.allocate(jittered_points(g, 300, 4), torch.rand(300, generator=g) < 0.5)
    level = torch.tensor([0, 1, 1, 0])
    vid = torch.tensor([0, 0, m.num_dense - 1, m.num_sparse - 1])
    got = m.voxel_vertex_ids(level, vid)
    want = torch.stack(
        [m.sparse_vertices[0], m.dense_vertices[0], m.dense_vertices[-1], m.sparse_vertices[-1]]
    )
    assert torch.equal(got, want)
    for bad_level, bad_id in (([2], [0]), ([1], [m.num_dense]), ([0], [-1])):
        with pytest.raises(ValueError, match="not an allocated voxel"):
            m.voxel_vertex_ids(torch.tensor(bad_level), torch.tensor(bad_id))


def test_voxel_vertex_rows_is_a_compact_form_of_voxel_vertex_ids():
    g = torch.Generator().manual_seed(12)
    m = HashMV(V)
    m.allocate(jittered_points(g, 300, 4), torch.rand(300, generator=g) < 0.5)
    # Many repeats, as one entry per sample along rays, over both levels.
    level = torch.randint(0, 2, (500,), generator=g)
    n_at = torch.where(level == 1, m.num_dense, m.num_sparse)
    vid = (torch.rand(500, generator=g) * n_at).long()
    # ... in runs, as a ray's samples inside one voxel come (merged before the sort).
    reps = torch.randint(1, 6, (500,), generator=g)
    level, vid = level.repeat_interleave(reps), vid.repeat_interleave(reps)
    rows, local = m.voxel_vertex_rows(level, vid)
    full = m.voxel_vertex_ids(level, vid)
    assert torch.equal(rows[local], full)
    assert torch.equal(rows, torch.tensor(sorted(set(full.reshape(-1).tolist()))))
    with pytest.raises(ValueError, match="not an allocated voxel"):
        m.voxel_vertex_rows(torch.tensor([1]), torch.tensor([m.num_dense]))


# -- persistence, growth, devices ---------------------------------------------------------------------
def test_state_dict_round_trip():
    g = torch.Generator().manual_seed(11)
    m = HashMV(V)
    m.allocate(jittered_points(g, 500, 5), torch.rand(500, generator=g) < 0.3)
    buf = io.BytesIO()
    torch.save(m.state_dict(), buf)
    buf.seek(0)
    loaded = HashMV.from_state_dict(torch.load(buf), device="cpu")
    for name in ("sparse_keys", "dense_keys", "sparse_vertices", "dense_vertices", "vertex_coords"):
        assert torch.equal(getattr(loaded, name), getattr(m, name))
    queries = (torch.rand(1000, 3, generator=g, dtype=torch.float64) - 0.5) * 1.2
    assert all(
        torch.equal(a, b) for a, b in zip(m.locate(queries), loaded.locate(queries), strict=True)
    )
    # both maps keep growing identically
    more, flags = jittered_points(g, 300, 7), torch.rand(300, generator=g) < 0.5
    m.allocate(more, flags)
    loaded.allocate(more, flags)
    assert torch.equal(loaded.vertex_coords, m.vertex_coords)
    assert torch.equal(loaded.dense_vertices, m.dense_vertices)
    bad = m.state_dict()
    bad["dense_vertices"] = bad["dense_vertices"].flip(1)
    with pytest.raises(ValueError, match="dense_vertices"):
        HashMV.from_state_dict(bad)
    with pytest.raises(ValueError, match="missing"):
        HashMV.from_state_dict({"voxel_size": V})


def test_growth_across_many_batches_keeps_every_key_and_id():
    g = torch.Generator().manual_seed(12)
    m = HashMV(V, initial_capacity=1)
    ref = RefMap(V, True)
    for batch in range(25):
        points = jittered_points(g, 150, 2 + batch)
        is_edge = torch.rand(150, generator=g) < 0.3
        m.allocate(points, is_edge)
        ref.allocate(points.tolist(), is_edge.tolist())
    ref.assert_equal(m)
    assert m.num_dense > 500 and m.num_sparse > 500  # far past initial_capacity=1
    assert torch.equal(m.lookup_voxels(0, m.sparse_keys), torch.arange(m.num_sparse))
    assert torch.equal(m.lookup_voxels(1, m.dense_keys), torch.arange(m.num_dense))
    stats = m.memory_stats()
    assert stats["sparse_voxels"] == m.num_sparse and stats["dense_voxels"] == m.num_dense
    assert stats["vertices"] == m.num_vertices and stats["index_mb"] > 0


def test_voxel_index_numbers_vertices_in_first_occurrence_order_and_decodes_owners():
    """VoxelIndex, the storage under HashMV, against a dict twin: known coordinates keep their id,
    new ones are numbered in order of first occurrence, across calls."""
    index = VoxelIndex(torch.device("cpu"), 1)
    g = torch.Generator().manual_seed(4)
    ref: dict[tuple, int] = {}
    for _ in range(5):
        coords = torch.randint(-6, 6, (40, 3), generator=g)
        expect = [ref.setdefault(tuple(c), len(ref)) for c in coords.tolist()]
        assert index.number_vertices(coords).tolist() == expect
    assert index.vertex_coords.tolist() == [list(c) for c in ref]
    codes = torch.tensor([-1, 0, 1, 6, 7, 2**40 + 1])
    levels, ids = decode_owners(codes)
    assert levels.tolist() == [-1 if c < 0 else c % 2 for c in codes.tolist()]
    assert ids.tolist() == [-1 if c < 0 else c // 2 for c in codes.tolist()]


def test_to_device_moves_everything():
    m = HashMV(V)
    m.allocate(torch.tensor([[0.05, 0.05, 0.05], [0.5, 0.1, 0.1]]), torch.tensor([True, False]))
    target = "cuda" if torch.cuda.is_available() else "cpu"
    moved = m.to(target)
    assert moved is m and m.dense_keys.device.type == target
    level, vid = m.locate(torch.tensor([[0.05, 0.05, 0.05], [0.5, 0.1, 0.1]], device=target))
    assert level.tolist() == [1, 0] and vid.tolist() == [0, 0]


def test_allocate_input_errors():
    m = HashMV(V)
    with pytest.raises(ValueError, match="beyond"):
        m.allocate(torch.tensor([[2e5, 0.0, 0.0]], dtype=torch.float64), torch.tensor([False]))
    with pytest.raises(ValueError, match="NaN"):
        m.allocate(torch.tensor([[float("nan"), 0.0, 0.0]]), torch.tensor([False]))
    with pytest.raises(ValueError, match="is_edge"):
        m.allocate(torch.zeros(3, 3), torch.zeros(2, dtype=torch.bool))
    with pytest.raises(ValueError, match="points"):
        m.allocate(torch.zeros(3, 2), torch.zeros(3, dtype=torch.bool))
    assert m.num_sparse == m.num_dense == m.num_vertices == 0


# -- frame helpers -----------------------------------------------------------------------------------
def test_edge_mask_finds_the_square_outline():
    rgb = np.ones((40, 50, 3), np.float32)
    rgb[10:30, 15:35] = 0.0
    edges = edge_mask(rgb)
    assert edges.dtype == bool and edges.shape == (40, 50)
    ys, xs = np.nonzero(edges)
    assert len(ys) > 0
    # every edge pixel lies within a pixel of the square's outline
    dist = np.minimum(
        np.minimum(np.abs(ys - 9.5), np.abs(ys - 29.5)),
        np.minimum(np.abs(xs - 14.5), np.abs(xs - 34.5)),
    )
    assert dist.max() <= 1.0
    assert edges[20, 15] or edges[20, 14]  # the left side is found
    as_tensor = edge_mask(torch.from_numpy(rgb))
    assert isinstance(as_tensor, torch.Tensor) and np.array_equal(as_tensor.numpy(), edges)
    # a flat image has no edges; thresholds above the contrast find none either
    assert not edge_mask(np.full((20, 20, 3), 0.5, np.float32)).any()
    faint = np.ones((40, 50, 3), np.float32)
    faint[10:30, 15:35] = 0.9  # a step of ~25 grey levels
    assert edge_mask(faint, low=10, high=20).any() and not edge_mask(faint, low=100, high=200).any()
    with pytest.raises(ValueError):
        edge_mask(np.ones((4, 4), np.float32))
    with pytest.raises(ValueError):
        edge_mask(np.full((4, 4, 3), 2.0, np.float32))
    assert cv2 is not None


def test_frame_points_matches_per_pixel_loop():
    g = torch.Generator().manual_seed(13)
    h, w = 7, 9
    depth = 1.0 + torch.rand(h, w, generator=g, dtype=torch.float64)
    depth[2, 4] = 0.0
    depth[0, 0] = 0.0
    edge = torch.rand(h, w, generator=g) < 0.3
    edge[2, 4] = True  # an edge pixel without depth is dropped
    fx, fy, cx, cy = 8.0, 7.5, 4.0, 3.2
    angle = 0.3
    c2w = torch.eye(4, dtype=torch.float64)
    c2w[:3, :3] = torch.tensor(
        [[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]]
    )
    c2w[:3, 3] = torch.tensor([0.5, -1.0, 2.0])
    points, is_edge = frame_points(depth, edge, fx, fy, cx, cy, c2w, stride=3)
    want, want_edge = [], []
    for v in range(h):
        for u in range(w):
            z = float(depth[v, u])
            keep = (u % 3 == 0 and v % 3 == 0) or bool(edge[v, u])
            if z > 0 and keep:
                cam = torch.tensor(
                    [(u - cx) / fx * z, (v - cy) / fy * z, z, 1.0], dtype=torch.float64
                )
                want.append((c2w @ cam)[:3])
                want_edge.append(bool(edge[v, u]))
    assert torch.allclose(points, torch.stack(want), atol=1e-12)
    assert is_edge.tolist() == want_edge
    # float32 depth with a float64 pose: points come back in float32
    p32, _ = frame_points(depth.float(), edge.numpy(), fx, fy, cx, cy, c2w, stride=1)
    assert p32.dtype == torch.float32 and p32.shape[0] == int((depth > 0).sum())
    with pytest.raises(ValueError, match="stride"):
        frame_points(depth, edge, fx, fy, cx, cy, c2w, stride=0)
    bad = depth.clone()
    bad[1, 1] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        frame_points(bad, edge, fx, fy, cx, cy, c2w)
