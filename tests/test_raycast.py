"""Lattice traversal against a brute-force fine march with a per-point floor, and hand-computed rays."""

import math

import pytest
import torch

from neuv_slam.render.raycast import clip_to_box, lattice_segments, pack_valid, split_segments

CELL = 0.2


def _random_rays(n: int, seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    o = (torch.rand(n, 3, generator=g, dtype=torch.float64) - 0.5) * 2.0
    d = torch.randn(n, 3, generator=g, dtype=torch.float64)
    d[:4, 1:] = 0.0  # axis-parallel rays, both signs
    d[2:4, 0] = -1.0
    d[4:6, 0] = 0.0  # rays inside a plane x = const
    d = d / d.norm(dim=1, keepdim=True)
    near = torch.rand(n, generator=g, dtype=torch.float64) * 0.5
    far = near + 0.3 + torch.rand(n, generator=g, dtype=torch.float64) * 1.5
    return o, d, near, far


def _march_keys(o, d, near, far, cell, step=1e-3):
    """Slow twin: fine uniform march along one ray, floor of every point."""
    n = math.floor((far - near) / step)
    t = near + (torch.arange(n, dtype=o.dtype) + 0.5) * step
    return t, torch.floor((o + t[:, None] * d) / cell).to(torch.int64)


def test_segments_match_fine_march():
    o, d, near, far = _random_rays(24, seed=0)
    seg = lattice_segments(o, d, near, far, CELL)
    for r in range(o.shape[0]):
        v = seg.valid[r]
        t_in, t_out, keys = seg.t_in[r][v], seg.t_out[r][v], seg.keys[r][v]
        # Contiguous cover of [near, far], in order.
        assert t_in[0] == near[r] and t_out[-1] == far[r]
        assert torch.equal(t_out[:-1], t_in[1:])
        assert bool((t_out > t_in).all())
        # Every inner boundary lies on a lattice plane.
        p = o[r] + t_in[1:, None] * d[r]
        on_plane = ((p / CELL - torch.round(p / CELL)).abs() < 1e-9).any(dim=1)
        assert bool(on_plane.all())
        # Neighbouring segments are different cells.
        assert bool(((keys[1:] - keys[:-1]).abs().sum(dim=1) >= 1).all())
        # The fine march sees the same cell at every point.
        t, ref = _march_keys(o[r], d[r], float(near[r]), float(far[r]), CELL)
        i = torch.searchsorted(t_in, t, right=True) - 1
        assert torch.equal(keys[i], ref)


def test_hand_computed_axis_ray_on_a_plane():
    # Along +x through y = 0.2 (a lattice plane: cell 1 by floor), z in cell -1.
    o = torch.tensor([[0.05, 0.2, -0.1], [0.05, 0.2, -0.1]], dtype=torch.float64)
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], dtype=torch.float64)
    near = torch.tensor([0.0, 0.0], dtype=torch.float64)
    far = torch.tensor([0.5, 0.35], dtype=torch.float64)
    seg = lattice_segments(o, d, near, far, CELL)
    v = seg.valid[0]
    assert torch.allclose(seg.t_in[0][v], torch.tensor([0.0, 0.15, 0.35], dtype=torch.float64))
    assert torch.allclose(seg.t_out[0][v], torch.tensor([0.15, 0.35, 0.5], dtype=torch.float64))
    assert seg.keys[0][v].tolist() == [[0, 1, -1], [1, 1, -1], [2, 1, -1]]
    v = seg.valid[1]  # down z from -0.1 to -0.45: planes z = -0.2 (t 0.1) and -0.4 (t 0.3)
    assert torch.allclose(seg.t_in[1][v], torch.tensor([0.0, 0.1, 0.3], dtype=torch.float64))
    assert seg.keys[1][v].tolist() == [[0, 1, -1], [0, 1, -2], [0, 1, -3]]


def test_far_not_beyond_near_gives_no_segment():
    o = torch.zeros(2, 3)
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    seg = lattice_segments(o, d, torch.tensor([1.0, 1.0]), torch.tensor([1.0, 0.5]), CELL)
    assert not bool(seg.valid.any())


def test_split_equals_traversal_of_the_fine_lattice():
    o, d, near, far = _random_rays(24, seed=1)
    coarse = lattice_segments(o, d, near, far, CELL)
    fine = lattice_segments(o, d, near, far, CELL / 2)
    split = split_segments(coarse, o, d, CELL)
    for r in range(o.shape[0]):
        a, b = split.valid[r], fine.valid[r]
        assert int(a.sum()) == int(b.sum())
        assert torch.allclose(split.t_in[r][a], fine.t_in[r][b], atol=1e-12)
        assert torch.allclose(split.t_out[r][a], fine.t_out[r][b], atol=1e-12)
        assert torch.equal(split.keys[r][a], fine.keys[r][b])
        # Each child lies in its parent.
        assert torch.equal(split.keys[r][a] >> 1, coarse.keys[r].repeat_interleave(4, 0)[a])


def test_pack_valid_matches_a_loop():
    g = torch.Generator().manual_seed(2)
    valid = torch.rand(7, 9, generator=g) < 0.4
    valid[3] = False
    index, packed = pack_valid(valid)
    assert index.shape[1] == int(valid.sum(dim=1).max())
    for r in range(7):
        cols = torch.nonzero(valid[r]).squeeze(1)
        assert torch.equal(index[r][packed[r]], cols)
        assert int(packed[r].sum()) == cols.numel()
        assert bool(packed[r][: cols.numel()].all())


def test_float32_agrees_with_float64():
    o, d, near, far = _random_rays(16, seed=3)
    a = lattice_segments(o, d, near, far, CELL)
    b = lattice_segments(o.float(), d.float(), near.float(), far.float(), CELL)
    assert b.t_in.dtype == torch.float32
    long = a.valid & b.valid & (a.t_out - a.t_in > 1e-4)
    assert torch.equal(a.keys[long], b.keys[long])
    assert torch.allclose(a.t_in[long], b.t_in[long].double(), atol=1e-5)


def _clip_one(o, d, near, far, lo, hi):
    """Slow twin of clip_to_box: one ray, one axis at a time, in Python floats."""
    start, end = near, far
    for a in range(3):
        if d[a] == 0:
            if not lo[a] <= o[a] <= hi[a]:
                return near, near
            continue
        t0, t1 = (lo[a] - o[a]) / d[a], (hi[a] - o[a]) / d[a]
        start, end = max(start, min(t0, t1)), min(end, max(t0, t1))
    return (start, end) if start <= end else (near, near)


def test_clip_to_box_matches_a_per_ray_loop():
    o, d, near, far = _random_rays(64, seed=3)
    o[6] = torch.tensor([5.0, 0.0, 0.0], dtype=o.dtype)  # outside, parallel to two axes, missing
    d[6] = torch.tensor([0.0, 1.0, 0.0], dtype=o.dtype)
    lo = torch.tensor([-0.7, -0.6, -0.8], dtype=o.dtype)
    hi = torch.tensor([0.8, 0.5, 0.4], dtype=o.dtype)
    cut_near, cut_far = clip_to_box(o, d, near, far, lo, hi)
    hits = 0
    for r in range(o.shape[0]):
        want = _clip_one(
            o[r].tolist(), d[r].tolist(), float(near[r]), float(far[r]), lo.tolist(), hi.tolist()
        )
        assert (float(cut_near[r]), float(cut_far[r])) == pytest.approx(want, abs=1e-12)
        hits += want[1] > want[0]
    assert 10 < hits < 60  # both cases are exercised
    assert float(cut_far[6]) == float(cut_near[6])


def test_bad_input_raises():
    o, d = torch.zeros(3, 3), torch.ones(3, 3) / math.sqrt(3)
    with pytest.raises(ValueError, match="near and far"):
        lattice_segments(o, d, torch.zeros(2), torch.ones(3), CELL)
    with pytest.raises(ValueError, match="NaN"):
        lattice_segments(o, d, torch.zeros(3), torch.tensor([1.0, float("nan"), 1.0]), CELL)
    with pytest.raises(ValueError, match="cell"):
        lattice_segments(o, d, torch.zeros(3), torch.ones(3), 0.0)
    with pytest.raises(ValueError, match=r"\(R, 3\)"):
        lattice_segments(o[:, :2], d[:, :2], torch.zeros(3), torch.ones(3), CELL)


def test_every_public_name_of_the_package_imports():
    import neuv_slam.render as render

    for name in render.__all__:
        assert getattr(render, name) is not None, name
