"""Ray-voxel sampling against brute-force references (fine march and per-ray grids with a per-point
``locate``) on random two-level maps, plus a hand-computed map."""

import dataclasses
import math

import pytest
import torch

from neuv_slam.map import HashMV
from neuv_slam.render.intervals import ray_intervals
from neuv_slam.render.raycast import lattice_segments
from neuv_slam.render.sampling import (
    packed_samples,
    relocate_samples,
    sample_points,
    sample_rays,
)

F64 = torch.float64


def _random_map(seed: int) -> HashMV:
    """Dense voxels from a first batch (half edge points), then sparse ones that may overlap them."""
    g = torch.Generator().manual_seed(seed)
    m = HashMV(0.2)
    a = (torch.rand(150, 3, generator=g, dtype=F64) - 0.5) * 1.2
    m.allocate(a, torch.rand(150, generator=g) < 0.5)
    b = (torch.rand(100, 3, generator=g, dtype=F64) - 0.5) * 1.2
    m.allocate(b, torch.zeros(100, dtype=torch.bool))
    assert m.num_dense > 10 and m.num_sparse > 10
    return m


def _rays(n: int, seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    o = (torch.rand(n, 3, generator=g, dtype=F64) - 0.5) * 2.4
    aim = (torch.rand(n, 3, generator=g, dtype=F64) - 0.5) * 0.8
    d = aim - o
    d[-4:] = torch.randn(4, 3, generator=g, dtype=F64)  # some rays that may miss everything
    d[:2] = torch.tensor([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0]], dtype=F64)  # axis-parallel
    d = d / d.norm(dim=1, keepdim=True)
    near = torch.rand(n, generator=g, dtype=F64) * 0.3
    far = near + 0.5 + 2.0 * torch.rand(n, generator=g, dtype=F64)
    return o, d, near, far


def _reference_samples(m, o, d, near, far, step_size, u):
    """Slow twin: for each ray and level, every grid depth (j + u) * step in [near, far) whose point the
    map's ``locate`` assigns to that level; both levels merged and sorted."""
    out = []
    for r in range(o.shape[0]):
        ts, levels, ids = [], [], []
        for level, edge in ((0, m.voxel_size), (1, m.dense_size)):
            s = step_size * edge
            j = torch.arange(math.ceil(near[r] / s - u[r]) - 1, math.floor(far[r] / s - u[r]) + 2)
            t = (j.to(F64) + u[r]) * s
            t = t[(t >= near[r]) & (t < far[r])]
            lv, vid = m.locate(o[r] + t[:, None] * d[r])
            keep = lv == level
            ts.append(t[keep])
            levels.append(lv[keep])
            ids.append(vid[keep])
        t, lv, vid = torch.cat(ts), torch.cat(levels), torch.cat(ids)
        order = torch.argsort(t)
        out.append((t[order], lv[order], vid[order]))
    return out


def test_intervals_match_a_fine_march():
    m = _random_map(0)
    o, d, near, far = _rays(40, seed=1)
    iv = ray_intervals(m, o, d, near, far)
    step = 1e-3
    for r in range(o.shape[0]):
        v = iv.valid[r]
        assert bool(v[: int(v.sum())].all())  # valid first
        t_in, t_out = iv.t_in[r][v], iv.t_out[r][v]
        level, vid = iv.level[r][v], iv.voxel_id[r][v]
        assert bool((t_out > t_in).all()) and bool((t_in[1:] >= t_out[:-1]).all())
        if v.any():
            assert t_in[0] >= near[r] and t_out[-1] <= far[r]
            # Merged: touching intervals belong to different voxels.
            touch = t_in[1:] == t_out[:-1]
            same = (level[1:] == level[:-1]) & (vid[1:] == vid[:-1])
            assert not bool((touch & same).any())
            # Each interval's midpoint is owned by the interval's voxel.
            lv, iv_id = m.locate(o[r] + (0.5 * (t_in + t_out))[:, None] * d[r])
            assert torch.equal(lv, level) and torch.equal(iv_id, vid)
        # Every point of a fine march is owned as the intervals say.
        n = int((far[r] - near[r]) / step)
        t = near[r] + (torch.arange(n, dtype=F64) + 0.5) * step
        ref_level, ref_id = m.locate(o[r] + t[:, None] * d[r])
        i = torch.searchsorted(t_in, t, right=True) - 1
        inside = (i >= 0) & (t < t_out[i.clamp_min(0)]) if v.any() else torch.zeros_like(t) > 0
        got_level = torch.where(inside, level[i.clamp_min(0)] if v.any() else -1, -1)
        got_id = torch.where(inside, vid[i.clamp_min(0)] if v.any() else -1, -1)
        assert torch.equal(got_level, ref_level)
        assert torch.equal(got_id, ref_id)


@pytest.mark.parametrize("seed", [0, 1])
def test_samples_equal_the_reference_grid(seed):
    m = _random_map(seed)
    o, d, near, far = _rays(40, seed=seed + 10)
    s = sample_rays(m, o, d, near, far, step_size=0.1, max_samples=10_000)
    ref = _reference_samples(m, o, d, near, far, 0.1, torch.full((40,), 0.5, dtype=F64))
    hit = [r for r in range(40) if ref[r][0].numel()]
    assert s.ray_index.tolist() == hit
    assert len(hit) < 40  # some rays miss and are dropped
    for row, r in enumerate(hit):
        v = s.valid[row]
        n = int(v.sum())
        assert bool(v[:n].all()) and not bool(v[n:].any())
        t_ref, lv_ref, id_ref = ref[r]
        assert n == t_ref.numel()
        assert torch.allclose(s.t[row][v], t_ref, rtol=0, atol=1e-12)
        assert torch.equal(s.level[row][v], lv_ref) and torch.equal(s.voxel_id[row][v], id_ref)
        assert bool((s.t[row][1:] >= s.t[row][:-1]).all())  # sorted, padding included
        assert bool((s.level[row][~v] == -1).all()) and bool((s.voxel_id[row][~v] == -1).all())
    # No sample outside allocated voxels: every sample's point is owned by its voxel.
    points = sample_points(s, o, d)
    lv, vid = m.locate(points[s.valid])
    assert torch.equal(lv, s.level[s.valid]) and torch.equal(vid, s.voxel_id[s.valid])
    for row, r in enumerate(hit):
        assert torch.allclose(points[row], o[r] + s.t[row, :, None] * d[r])


def test_owner_rule_and_cells_on_a_hand_built_map():
    m = HashMV(0.2)
    m.allocate(torch.tensor([[0.05, 0.05, 0.05]]), torch.tensor([True]))  # dense [0, 0.1)^3
    m.allocate(torch.tensor([[0.15, 0.15, 0.15]]), torch.tensor([False]))  # sparse [0, 0.2)^3
    o = torch.tensor([[-0.1, 0.05, 0.05], [-0.1, 0.15, 0.15]], dtype=F64)
    d = torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]], dtype=F64)
    s = sample_rays(m, o, d, torch.zeros(2, dtype=F64), torch.ones(2, dtype=F64))
    # Ray 0: dense x in [0, 0.1) at 1 cm, then the uncovered half of the sparse voxel at 2 cm.
    v = s.valid[0]
    expect_t = [0.105 + 0.01 * i for i in range(10)] + [0.21 + 0.02 * i for i in range(5)]
    assert torch.allclose(s.t[0][v], torch.tensor(expect_t, dtype=F64))
    assert s.level[0][v].tolist() == [1] * 10 + [0] * 5
    cells = [0.01] * 9 + [0.0125, 0.0175] + [0.02] * 4
    assert torch.allclose(s.delta[0][v], torch.tensor(cells, dtype=F64))
    assert math.isclose(float(s.delta[0].sum()), 0.2)
    # Ray 1 only crosses the sparse voxel: 10 samples at 2 cm.
    v = s.valid[1]
    assert torch.allclose(s.t[1][v], torch.tensor([0.11 + 0.02 * i for i in range(10)], dtype=F64))
    assert s.level[1][v].tolist() == [0] * 10


def _reference_cells(t_in, t_out, t):
    """Slow twin of the cell lengths: chains of touching intervals are runs; a sample's cell is the part
    of its run nearer to it than to the other samples of that run."""
    runs = []
    for a, b in zip(t_in.tolist(), t_out.tolist(), strict=True):
        if runs and runs[-1][1] == a:
            runs[-1][1] = b
        else:
            runs.append([a, b])
    run_of = [next(i for i, (a, b) in enumerate(runs) if a <= x < b) for x in t.tolist()]
    cells = []
    for k, x in enumerate(t.tolist()):
        lo, hi = runs[run_of[k]]
        if k > 0 and run_of[k - 1] == run_of[k]:
            lo = 0.5 * (x + t[k - 1].item())
        if k + 1 < len(run_of) and run_of[k + 1] == run_of[k]:
            hi = 0.5 * (x + t[k + 1].item())
        cells.append(hi - lo)
    covered = sum(b - a for i, (a, b) in enumerate(runs) if i in run_of)
    return torch.tensor(cells, dtype=F64), covered


def test_cap_thins_evenly_and_cells_tile_the_runs():
    m = _random_map(2)
    o, d, near, far = _rays(40, seed=3)
    iv = ray_intervals(m, o, d, near, far)
    full = sample_rays(m, o, d, near, far, max_samples=10_000)
    cap = 7
    s = sample_rays(m, o, d, near, far, max_samples=cap)
    assert s.t.shape[1] <= cap
    assert torch.equal(s.ray_index, full.ray_index)
    thinned = 0
    for row in range(s.t.shape[0]):
        t_full = full.t[row][full.valid[row]]
        n = t_full.numel()
        k = min(n, cap)
        expect = t_full if n <= cap else t_full[((2 * torch.arange(cap) + 1) * n) // (2 * cap)]
        assert int(s.valid[row].sum()) == k
        assert torch.equal(s.t[row][s.valid[row]], expect)
        thinned += n > cap
        r = int(s.ray_index[row])
        for got in (s, full):
            v = got.valid[row]
            cells, covered = _reference_cells(
                iv.t_in[r][iv.valid[r]], iv.t_out[r][iv.valid[r]], got.t[row][v]
            )
            assert torch.allclose(got.delta[row][v], cells, rtol=0, atol=1e-12)
            assert float(got.delta[row].sum()) == pytest.approx(covered, abs=1e-12)
    assert thinned > 5


@pytest.mark.parametrize("cap", [7, 10_000])
def test_packed_samples_are_the_valid_entries_in_order(cap):
    """RaySamples.packed, the flat lists sample_rays hands to rendering, equals the valid entries
    of the padded fields listed row by row (what packed_samples gathers without it)."""
    m = _random_map(2)
    o, d, near, far = _rays(40, seed=3)
    s = sample_rays(m, o, d, near, far, max_samples=cap, jitter=torch.Generator().manual_seed(1))
    assert s.packed is not None
    rows = torch.arange(s.t.shape[0])[:, None].expand_as(s.valid)
    fields = (rows, s.t, s.delta, s.level, s.voxel_id)
    for got, padded in zip(s.packed, fields, strict=True):
        assert torch.equal(got, padded[s.valid])
    gathered = packed_samples(dataclasses.replace(s, packed=None))
    for got, expect in zip(gathered, s.packed, strict=True):
        assert torch.equal(got, expect)


def test_jitter_is_deterministic_and_stays_inside_voxels():
    m = _random_map(4)
    o, d, near, far = _rays(30, seed=5)
    a = sample_rays(m, o, d, near, far, jitter=torch.Generator().manual_seed(7))
    b = sample_rays(m, o, d, near, far, jitter=torch.Generator().manual_seed(7))
    c = sample_rays(m, o, d, near, far, jitter=torch.Generator().manual_seed(8))
    fixed = sample_rays(m, o, d, near, far)
    assert torch.equal(a.t, b.t) and torch.equal(a.voxel_id, b.voxel_id)
    assert a.t.shape != c.t.shape or not torch.equal(a.t, c.t)
    assert a.t.shape != fixed.t.shape or not torch.equal(a.t, fixed.t)
    # The offset is torch.rand(R, generator=jitter), as documented.
    u = torch.rand(30, generator=torch.Generator().manual_seed(7), dtype=F64)
    ref = _reference_samples(m, o, d, near, far, 0.1, u)
    for row, r in enumerate(a.ray_index.tolist()):
        assert torch.allclose(a.t[row][a.valid[row]], ref[r][0], rtol=0, atol=1e-12)


class _CountingMap:
    """Wraps a HashMV and records how many keys each query receives."""

    def __init__(self, m: HashMV) -> None:
        self.m, self.voxel_size, self.coarse, self.fine = m, m.voxel_size, 0, 0

    def coarse_occupied(self, keys):
        self.coarse += keys.shape[0]
        return self.m.coarse_occupied(keys)

    def lookup_voxels(self, level, keys):
        self.fine += keys.shape[0]
        return self.m.lookup_voxels(level, keys)


def test_only_occupied_cells_are_subdivided_and_map_size_does_not_matter():
    m = _random_map(6)
    o, d, near, far = _rays(30, seed=7)
    spy = _CountingMap(m)
    s1 = sample_rays(spy, o, d, near, far)
    coarse = lattice_segments(o, d, near, far, m.voxel_size)
    assert spy.coarse == int(coarse.valid.sum())  # one lookup per sparse cell crossed
    occupied = int(m.coarse_occupied(coarse.keys[coarse.valid]).sum())
    assert spy.fine <= 2 * 4 * occupied  # <= 4 pieces per occupied cell, <= 2 levels each
    # A thousand voxels far away change neither the samples nor the work.
    far_pts = torch.rand(1000, 3, dtype=F64) * 20 + 100
    m.allocate(far_pts, torch.rand(1000) < 0.5)
    spy2 = _CountingMap(m)
    s2 = sample_rays(spy2, o, d, near, far)
    assert (spy2.coarse, spy2.fine) == (spy.coarse, spy.fine)
    assert torch.equal(s1.t, s2.t) and torch.equal(s1.voxel_id, s2.voxel_id)


def test_points_carry_gradients_to_the_rays():
    m = _random_map(8)
    o, d, near, far = _rays(20, seed=9)
    o.requires_grad_(True)
    d.requires_grad_(True)
    s = sample_rays(m, o, d, near, far)
    sample_points(s, o, d).sum().backward()
    kept = s.ray_index
    assert torch.equal(o.grad[kept], torch.full((kept.numel(), 3), float(s.t.shape[1]), dtype=F64))
    assert torch.allclose(d.grad[kept], s.t.sum(dim=1, keepdim=True).expand(-1, 3))
    assert s.t.requires_grad is False


def test_float32_samples_stay_in_their_voxels():
    m = _random_map(10)
    o, d, near, far = _rays(40, seed=11)
    s = sample_rays(m, o.float(), d.float(), near.float(), far.float())
    points = sample_points(s, o.float(), d.float())
    assert s.t.dtype == torch.float32 and points.dtype == torch.float32
    lv, vid = m.locate(points[s.valid])
    wrong = (lv != s.level[s.valid]) | (vid != s.voxel_id[s.valid])
    assert float(wrong.float().mean()) < 1e-3
    # Disagreements only where float32 rounding puts a point on a face.
    p = points[s.valid][wrong].double() / m.dense_size
    assert bool(((p - p.round()).abs() < 1e-4).any(dim=1).all())


def test_bad_input_raises():
    m = _random_map(0)
    o, d, near, far = _rays(4, seed=0)
    with pytest.raises(ValueError, match="step_size"):
        sample_rays(m, o, d, near, far, step_size=0.0)
    with pytest.raises(ValueError, match="max_samples"):
        sample_rays(m, o, d, near, far, max_samples=0)
    with pytest.raises(ValueError, match="near and far"):
        sample_rays(m, o, d, near[:2], far)


def test_empty_batches():
    m = _random_map(0)
    o = torch.tensor([[5.0, 5.0, 5.0]], dtype=F64)
    d = torch.tensor([[1.0, 0.0, 0.0]], dtype=F64)  # away from every voxel
    one = torch.ones(1, dtype=F64)
    for args in ((o, d, 0 * one, one), (o[:0], d[:0], one[:0], one[:0])):
        s = sample_rays(m, *args)
        assert s.ray_index.numel() == 0 and s.t.shape[0] == 0
        assert sample_points(s, args[0], args[1]).shape == (0, s.t.shape[1], 3)


def _moved_rays(o, d, degrees, shift):
    """The rays (o, d) after a rigid move: a rotation of `degrees` about a skew axis through the
    origin, then a translation by `shift` (3,) metres."""
    axis = torch.tensor([1.0, -2.0, 0.5], dtype=F64)
    k = axis / axis.norm()
    a = math.radians(degrees)
    skew = torch.tensor([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]], dtype=F64)
    rot = torch.eye(3, dtype=F64) + math.sin(a) * skew + (1 - math.cos(a)) * skew @ skew
    return o @ rot.T + torch.as_tensor(shift, dtype=F64), d @ rot.T


def test_relocated_samples_equal_a_per_sample_loop():
    """Moved rays keep each sample's depth; its owner is that of its new point, and samples (then
    rays) that leave the map are dropped, the rest packed in order with their delta."""
    m = _random_map(0)
    o, d, near, far = _rays(60, seed=3)
    s = sample_rays(m, o, d, near, far, step_size=0.1, max_samples=96)
    o2, d2 = _moved_rays(o, d, 4.0, [0.03, -0.05, 0.02])
    moved = relocate_samples(m, s, o2, d2)
    expected, dropped = [], 0
    for i, r in enumerate(s.ray_index.tolist()):
        n = int(s.valid[i].sum())
        t, delta = s.t[i, :n], s.delta[i, :n]
        level, vid = zip(*(m.locate((o2[r] + ti * d2[r])[None]) for ti in t), strict=True)
        level, vid = torch.cat(level), torch.cat(vid)
        keep = level >= 0
        dropped += int((~keep).sum())
        if keep.any():
            expected.append((r, t[keep], level[keep], vid[keep], delta[keep]))
    assert dropped > 0 and len(expected) > 10  # the move takes some samples off the map
    assert moved.ray_index.tolist() == [e[0] for e in expected]
    for i, (r, t, level, vid, delta) in enumerate(expected):
        n = t.shape[0]
        assert bool(moved.valid[i, :n].all()) and not bool(moved.valid[i, n:].any())
        assert torch.equal(moved.t[i, :n], t) and bool((moved.t[i, n:] == t[-1]).all())
        assert torch.equal(moved.level[i, :n], level) and bool((moved.level[i, n:] == -1).all())
        assert torch.equal(moved.voxel_id[i, :n], vid)
        assert torch.equal(moved.delta[i, :n], delta) and bool((moved.delta[i, n:] == 0).all())
        torch.testing.assert_close(sample_points(moved, o2, d2)[i, :n], o2[r] + t[:, None] * d2[r])


def test_relocating_unmoved_rays_gives_the_same_samples():
    m = _random_map(1)
    o, d, near, far = _rays(50, seed=4)
    s = sample_rays(m, o, d, near, far, step_size=0.1, max_samples=96)
    same = relocate_samples(m, s, o, d)
    for name in ("t", "valid", "level", "voxel_id", "ray_index", "delta"):
        assert torch.equal(getattr(same, name), getattr(s, name)), name


def test_relocated_points_carry_gradients_to_the_rays():
    m = _random_map(0)
    o, d, near, far = _rays(30, seed=5)
    s = sample_rays(m, o, d, near, far)
    o2 = o.clone().requires_grad_(True)
    moved = relocate_samples(m, s, o2, d)
    sample_points(moved, o2, d)[moved.valid].sum().backward()
    counts = torch.zeros(o.shape[0], dtype=F64).index_add_(
        0, moved.ray_index, moved.valid.sum(dim=1).to(F64)
    )
    torch.testing.assert_close(o2.grad, counts[:, None].expand(-1, 3))
