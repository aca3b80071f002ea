"""SDF volume rendering: a per-ray loop twin (values and gradients), the weight's peak, padding and empty
rays, and depth of an analytic plane rendered through hashMV samples (analytic SDF, then the real VDF)."""

import itertools
import math

import pytest
import torch

from neuv_slam.field.vdf import VoxelField
from neuv_slam.map import HashMV
from neuv_slam.render.sampling import gather_packed, packed_index, sample_points, sample_rays
from neuv_slam.render.volume import (
    first_crossing,
    first_crossing_packed,
    render_packed,
    render_rays,
    render_samples,
    sdf_weights,
)

F64 = torch.float64


def _slow_render(sdf, rgb, t, valid, st, delta=None, band=None):
    """Per-ray loop over the valid samples, written from the formulas in the module docstring."""
    depths, colors = [], []
    for r in range(sdf.shape[0]):
        idx = [i for i in range(sdf.shape[1]) if valid[r, i]]
        t_cross = None
        for a, b in itertools.pairwise(idx):
            if sdf[r, a] > 0 >= sdf[r, b]:
                s_a, s_b = sdf[r, a].detach(), sdf[r, b].detach()
                t_cross = t[r, a] + (t[r, b] - t[r, a]) * s_a / (s_a - s_b)
                break
        w_sum, wt, wc = 0.0, 0.0, 0.0
        for i in idx:
            x = sdf[r, i] / st
            w = torch.sigmoid(x) * torch.sigmoid(-x)
            q = 1.0 if delta is None else float(delta[r, i])
            if band is not None and t_cross is not None:
                if delta is None:
                    q *= float(abs(float(t[r, i] - t_cross)) <= band)
                else:
                    lo = max(float(t[r, i]) - q / 2, float(t_cross) - band)
                    hi = min(float(t[r, i]) + q / 2, float(t_cross) + band)
                    q *= min(max((hi - lo) / q, 0.0), 1.0)
            w = w * q
            w_sum = w_sum + w
            wt = wt + w * t[r, i]
            wc = wc + w * rgb[r, i]
        depths.append(wt / w_sum)
        colors.append(wc / w_sum)
    return torch.stack(depths), torch.stack(colors)


def _random_batch(seed: int, r: int = 6, s: int = 12):
    g = torch.Generator().manual_seed(seed)
    t = torch.sort(torch.rand(r, s, generator=g, dtype=F64) * 2, dim=1).values
    crossing = 0.5 + torch.rand(r, 1, generator=g, dtype=F64)
    sdf = (crossing - t) * 0.3 + 0.01 * torch.randn(r, s, generator=g, dtype=F64)
    rgb = torch.rand(r, s, 3, generator=g, dtype=F64)
    n_valid = torch.randint(3, s + 1, (r,), generator=g)
    valid = torch.arange(s)[None] < n_valid[:, None]
    delta = 0.05 + 0.1 * torch.rand(r, s, generator=g, dtype=F64)
    return sdf, rgb, t, valid, delta


@pytest.mark.parametrize("use_delta", [False, True])
@pytest.mark.parametrize("band", [None, 0.15])
def test_matches_the_loop_twin_in_values_and_gradients(use_delta, band):
    sdf, rgb, t, valid, delta = _random_batch(0)
    delta = delta if use_delta else None
    sdf.requires_grad_(True)
    rgb.requires_grad_(True)
    out = render_rays(sdf, rgb, t, valid, 0.05, delta, band)
    ref_d, ref_c = _slow_render(sdf, rgb, t, valid, 0.05, delta, band)
    assert torch.allclose(out.depth, ref_d, atol=1e-12)
    assert torch.allclose(out.color, ref_c, atol=1e-12)
    assert bool(out.ok.all())
    g1 = torch.autograd.grad((out.depth.sum() + out.color.sum()), (sdf, rgb))
    g2 = torch.autograd.grad((ref_d.sum() + ref_c.sum()), (sdf, rgb))
    assert torch.allclose(g1[0], g2[0], atol=1e-10) and torch.allclose(g1[1], g2[1], atol=1e-10)
    assert bool((g1[0][~valid] == 0).all())


def test_weight_peaks_at_the_zero_crossing():
    s = torch.linspace(-0.2, 0.2, 401, dtype=F64)
    w = sdf_weights(s, 0.05)
    assert int(torch.argmax(w)) == 200 and float(w[200]) == 0.25
    assert torch.allclose(w, w.flip(0))  # symmetric in s
    assert bool((w[1:201] > w[:200]).all())  # rising towards the surface
    # On a ray with a linear SDF the heaviest sample is the one nearest the crossing.
    t = torch.linspace(0.0, 2.0, 97, dtype=F64)[None]
    for z in (0.51, 0.777, 1.333):
        out = render_rays(z - t, torch.zeros(1, 97, 3, dtype=F64), t, t > -1, 0.05)
        assert int(torch.argmax(out.weights[0])) == int(torch.argmin((t[0] - z).abs()))
        assert abs(float(out.depth[0]) - z) < 1e-3


def test_padding_is_ignored_even_when_nan():
    sdf, rgb, t, valid, delta = _random_batch(1)
    a = render_rays(sdf, rgb, t, valid, 0.05, delta, 0.2)
    sdf2, rgb2, t2 = sdf.clone(), rgb.clone(), t.clone()
    sdf2[~valid], rgb2[~valid], t2[~valid] = float("nan"), float("nan"), 1e9
    sdf2.requires_grad_(True)
    b = render_rays(sdf2, rgb2, t2, valid, 0.05, delta, 0.2)
    assert torch.equal(a.depth, b.depth) and torch.equal(a.color, b.color)
    b.depth.sum().backward()
    assert bool(torch.isfinite(sdf2.grad).all())


def test_rays_without_samples_are_flagged_and_underflow_still_renders():
    sdf = torch.tensor([[0.0, 0.1], [100.0, 100.2], [100.0, 0.0]], requires_grad=True)
    rgb = torch.tensor([[[1.0, 1.0, 1.0]] * 2, [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], [[0.5] * 3] * 2])
    t = torch.tensor([[1.0, 1.1], [1.0, 1.1], [1.0, 1.1]])
    # Ray 0: no valid sample. Ray 1: float32 weights underflow to 0 (|s| / st = 1e4), yet the ratio is
    # defined: the nearer sample is e^20 times heavier. Ray 2: padding beyond the valid sample.
    valid = torch.tensor([[False, False], [True, True], [True, False]])
    out = render_rays(sdf, rgb, t, valid, 0.01)
    out_d = out._replace(depth=out.depth.detach(), color=out.color.detach())
    assert out.ok.tolist() == [False, True, True]
    assert float(out.weight_sum[1].detach()) == 0.0  # the raw weights did underflow
    assert float(out_d.depth[0]) == 0.0 and bool((out_d.color[0] == 0).all())
    assert float(out_d.depth[1]) == pytest.approx(1.0 + 0.1 / (1 + math.exp(20)), abs=1e-6)
    assert float(out_d.color[1, 0]) == pytest.approx(1 / (1 + math.exp(20)), abs=1e-6)
    assert float(out_d.depth[2]) == 1.0
    (out.depth.sum() + out.color.sum()).backward()
    assert bool(torch.isfinite(sdf.grad).all()) and bool((sdf.grad[0] == 0).all())


def test_first_crossing_matches_a_loop():
    sdf, _, t, valid, _ = _random_batch(2)
    sdf[0] = 1.0  # no crossing
    t_cross, found = first_crossing(sdf, t, valid)
    for r in range(sdf.shape[0]):
        idx = [i for i in range(sdf.shape[1]) if valid[r, i]]
        hits = [(a, b) for a, b in itertools.pairwise(idx) if sdf[r, a] > 0 >= sdf[r, b]]
        assert bool(found[r]) == bool(hits)
        if hits:
            a, b = hits[0]
            z = t[r, a] + (t[r, b] - t[r, a]) * sdf[r, a] / (sdf[r, a] - sdf[r, b])
            assert math.isclose(float(t_cross[r]), float(z), rel_tol=1e-12)


@pytest.mark.parametrize("trailing", [(), (3,)])
def test_gather_packed_lists_the_valid_entries_ray_by_ray(trailing):
    """Against a loop over rows and columns: the valid entries, row by row, in column order."""
    g = torch.Generator().manual_seed(3)
    valid = torch.rand(5, 7, generator=g) < 0.5
    x = torch.randn(5, 7, *trailing, generator=g, dtype=F64)
    ref = [x[r, c] for r in range(5) for c in range(7) if valid[r, c]]
    assert torch.equal(gather_packed(x, packed_index(valid)), torch.stack(ref))


def test_packed_crossing_never_pairs_samples_of_two_rays():
    """Ray 0 ends in front of a surface (last sample +), ray 1 starts behind one (first sample -):
    adjacent in the packed list, they must not make a crossing; ray 2 has no sample at all."""
    sdf = torch.tensor([0.3, 0.2, -0.1, -0.2, 0.4, -0.3], dtype=F64)
    t = torch.tensor([1.0, 1.1, 2.0, 2.1, 3.0, 3.1], dtype=F64)
    ray = torch.tensor([0, 0, 1, 1, 3, 3])
    t_cross, found = first_crossing_packed(sdf, t, ray, 4)
    assert found.tolist() == [False, False, False, True]
    assert math.isclose(float(t_cross[3]), 3.0 + 0.1 * 0.4 / 0.7, rel_tol=1e-12)
    assert t_cross[:3].tolist() == [0.0, 0.0, 0.0]
    out = render_packed(sdf, torch.ones(6, 3, dtype=F64), t, ray, 4, 0.05, surface_band=0.1)
    assert out.ok.tolist() == [True, True, False, True] and float(out.depth[2]) == 0.0


@pytest.mark.parametrize("use_delta", [False, True])
def test_precomputed_crossing_gives_the_identical_render(use_delta):
    """render_rays(crossing=first_crossing(...)) is bit for bit the render that finds it itself, with
    raw padding (NaN sdf, huge t) and a ray without a crossing."""
    sdf, rgb, t, valid, delta = _random_batch(4)
    delta = delta if use_delta else None
    sdf[1] = 1.0  # no crossing: every sample is kept
    sdf[~valid], t[~valid] = float("nan"), 1e9
    crossing = first_crossing(sdf, t, valid)
    assert not bool(crossing[1][1]) and bool(crossing[1][0])
    renders, grads = [], []
    for given in (None, crossing):
        x = sdf.clone().requires_grad_(True)
        out = render_rays(x, rgb, t, valid, 0.05, delta, 0.15, crossing=given)
        renders.append(out)
        grads.append(torch.autograd.grad(out.depth.sum() + out.color.sum(), x)[0])
    for a, b in zip(renders[0], renders[1], strict=True):
        assert torch.equal(a.detach(), b.detach())
    assert torch.equal(grads[0], grads[1])
    # The crossing handed over is the one used: "no crossing anywhere" keeps every sample.
    none = (torch.zeros_like(crossing[0]), torch.zeros_like(crossing[1]))
    unbanded = render_rays(sdf, rgb, t, valid, 0.05, delta)
    told = render_rays(sdf, rgb, t, valid, 0.05, delta, 0.15, crossing=none)
    assert torch.equal(told.depth, unbanded.depth)
    assert not torch.equal(told.depth, renders[0].depth.detach())


def test_surface_band_renders_the_first_surface():
    # An occluder [1.0, 1.3] in front of a wall at 2.0: the paper's sums see three crossings.
    t = torch.linspace(0.5, 2.3, 181, dtype=F64)[None]
    sdf = torch.minimum(torch.maximum(1.0 - t, t - 1.3), 2.0 - t)
    rgb = torch.zeros(1, 181, 3, dtype=F64)
    delta = torch.full_like(t, 0.01)
    plain = render_rays(sdf, rgb, t, t > 0, 0.02, delta)
    banded = render_rays(sdf, rgb, t, t > 0, 0.02, delta, surface_band=0.1)
    assert abs(float(plain.depth[0]) - 1.0) > 0.2
    assert abs(float(banded.depth[0]) - 1.0) < 1e-3


# ---- an analytic plane through hashMV samples ----------------------------------------------------

NORMAL = torch.tensor([0.3, -0.2, 1.0], dtype=F64) / math.sqrt(1.13)
ORIGIN = torch.tensor([0.013, -0.021, 0.037], dtype=F64)
DIST = 1.5


def _plane_map(multires: bool, seed: int = 0) -> tuple[HashMV, torch.Tensor]:
    """Voxels of a 3 x 3 m patch of the plane and up to 0.3 m off it on both sides, so that samples cover
    the weight's tails in front of and behind the surface. Random edge points make the dense voxels;
    then the centre of every dense cell of the slab, as a non-edge point, fills the rest with sparse
    voxels (random non-edge points could leave a sparse cell whose points all fell into dense voxels)."""
    g = torch.Generator().manual_seed(seed)
    basis = torch.linalg.svd(torch.eye(3, dtype=F64) - NORMAL[:, None] * NORMAL[None]).U[:, :2]
    uv = (torch.rand(3000, 2, generator=g, dtype=F64) - 0.5) * 3
    off = (torch.rand(3000, 1, generator=g, dtype=F64) - 0.5) * 0.6
    m = HashMV(0.2, multires=multires)
    m.allocate(ORIGIN + uv @ basis.T + off * NORMAL, torch.ones(3000, dtype=torch.bool))
    axis = torch.arange(-20, 20, dtype=F64) * 0.1 + 0.05
    centres = torch.cartesian_prod(axis, axis, axis)
    p = centres - ORIGIN
    in_slab = ((p @ NORMAL).abs() < 0.3) & ((p @ basis).abs() < 1.5).all(dim=1)
    m.allocate(centres[in_slab], torch.zeros(int(in_slab.sum()), dtype=torch.bool))
    return m, basis


def _plane_rays(basis: torch.Tensor, deg: float, n: int, seed: int):
    """Rays hitting the plane at `deg` from its normal, DIST metres from their origin."""
    g = torch.Generator().manual_seed(seed)
    phi = torch.rand(n, generator=g, dtype=F64) * 2 * math.pi
    side = torch.cos(phi)[:, None] * basis[:, 0] + torch.sin(phi)[:, None] * basis[:, 1]
    d = -math.cos(math.radians(deg)) * NORMAL + math.sin(math.radians(deg)) * side
    hit = ORIGIN + ((torch.rand(n, 2, generator=g, dtype=F64) - 0.5) * 1.0) @ basis.T
    near = torch.full((n,), 0.1, dtype=F64)
    return hit - DIST * d, d, near, near + DIST + 0.2  # far: observed depth + margin


@pytest.fixture(scope="module")
def plane_maps():
    return {True: _plane_map(True), False: _plane_map(False)}


@pytest.mark.parametrize("deg", [0, 30, 45, 60])
def test_plane_depth_with_an_analytic_sdf(plane_maps, deg):
    m, basis = plane_maps[True]
    o, d, near, far = _plane_rays(basis, deg, 96, seed=deg)
    s = sample_rays(m, o, d, near, far, jitter=torch.Generator().manual_seed(deg))
    assert s.ray_index.numel() == 96
    sdf = (sample_points(s, o, d) - ORIGIN) @ NORMAL
    rgb = torch.zeros(*sdf.shape, 3, dtype=F64)
    for st, band in ((0.02, None), (0.05, 0.1)):
        out = render_rays(sdf, rgb, s.t, s.valid, st, s.delta, band)
        assert float((out.depth - DIST).abs().max()) < 5e-3, (st, band)
    # Without the quadrature weights the 1 cm / 2 cm mix pulls the depth off by more.
    plain = render_rays(sdf, rgb, s.t, s.valid, 0.02)
    assert float((plain.depth - DIST).abs().max()) > 5e-3


@pytest.mark.parametrize("deg", [0, 60])
def test_plane_depth_single_level_with_the_papers_sums(plane_maps, deg):
    m, basis = plane_maps[False]
    o, d, near, far = _plane_rays(basis, deg, 64, seed=deg + 1)
    s = sample_rays(m, o, d, near, far)
    sdf = (sample_points(s, o, d) - ORIGIN) @ NORMAL
    out = render_rays(sdf, torch.zeros(*sdf.shape, 3, dtype=F64), s.t, s.valid, 0.02)
    assert float((out.depth - DIST).abs().max()) < 5e-3


@pytest.mark.parametrize("deg", [0, 45, 60])
def test_plane_depth_through_the_voxel_field(plane_maps, deg):
    m, basis = plane_maps[True]
    field = VoxelField(activation="post")
    field.ensure_capacity(m.num_vertices)
    ids = torch.arange(m.num_vertices)
    field.set_sdf(ids, ((m.vertex_positions(ids, F64) - ORIGIN) @ NORMAL).float())
    o, d, near, far = _plane_rays(basis, deg, 64, seed=deg + 2)
    o, d = o.float().requires_grad_(True), d.float()
    s = sample_rays(m, o.detach(), d, near.float(), far.float())
    out, sdf, packed = render_samples(m, field, s, o, d, 0.02)
    assert sdf.dtype == torch.float32 and sdf.shape == (int(s.valid.sum()),)
    assert torch.equal(s.valid.nonzero()[:, 0], packed.ray)
    assert torch.equal(s.t[s.valid], packed.t)
    assert float((out.depth.detach() - DIST).abs().max()) < 5e-3
    out.depth.sum().backward()
    assert field.sdf_raw.grad is not None and bool(torch.isfinite(field.sdf_raw.grad).all())
    assert o.grad is not None and float(o.grad.abs().sum()) > 0  # gradients reach the rays


@pytest.mark.parametrize("band", [None, 0.02])
def test_render_samples_equals_the_field_queried_everywhere(plane_maps, band):
    """render_samples against its reference: every valid sample queried at o + t d, then render_rays.
    With a band it decodes colour only near the first crossing; skipping the rest changes nothing."""
    m, basis = plane_maps[True]
    field = VoxelField(activation="post")
    field.ensure_capacity(m.num_vertices)
    ids = torch.arange(m.num_vertices)
    field.set_sdf(ids, ((m.vertex_positions(ids, F64) - ORIGIN) @ NORMAL).float())
    o, d, near, far = _plane_rays(basis, 30, 64, seed=7)
    o, d = o.float(), d.float()
    s = sample_rays(m, o, d, near.float(), far.float())
    out, sdf, _ = render_samples(m, field, s, o, d, 0.02, band)

    v = s.valid
    points = o[s.ray_index][:, None] + s.t[..., None] * d[s.ray_index][:, None]
    vid = m.voxel_vertex_ids(s.level[v], s.voxel_id[v])
    uvw = m.local_coords(points[v], s.level[v], s.voxel_id[v])
    ref_sdf = torch.zeros_like(s.t).index_put((v,), field.query_sdf(vid, uvw))
    ref_rgb = torch.zeros(*s.t.shape, 3).index_put((v,), field.query_color(vid, uvw))
    ref = render_rays(ref_sdf, ref_rgb, s.t, v, 0.02, s.delta, surface_band=band)
    torch.testing.assert_close(torch.zeros_like(s.t).index_put((v,), sdf), ref_sdf)
    torch.testing.assert_close(out.depth, ref.depth)
    torch.testing.assert_close(out.color, ref.color)
    assert torch.equal(out.ok, ref.ok)


def test_bad_input_raises():
    sdf, rgb, t, valid, delta = _random_batch(3)
    with pytest.raises(ValueError, match="truncation"):
        render_rays(sdf, rgb, t, valid, 0.0)
    with pytest.raises(ValueError, match="rgb"):
        render_rays(sdf, rgb[..., :2], t, valid, 0.05)
    with pytest.raises(ValueError, match="delta"):
        render_rays(sdf, rgb, t, valid, 0.05, delta[:, :3])
    with pytest.raises(ValueError, match="bool"):
        render_rays(sdf, rgb, t, valid.float(), 0.05)
    crossing = first_crossing(sdf, t, valid)
    with pytest.raises(ValueError, match="crossing is only used with a surface_band"):
        render_rays(sdf, rgb, t, valid, 0.05, crossing=crossing)
    with pytest.raises(ValueError, match=r"crossing must be \(t_cross, found\)"):
        render_rays(sdf, rgb, t, valid, 0.05, surface_band=0.1, crossing=crossing[:1])
    with pytest.raises(ValueError, match=r"t_cross must be \(6,\) torch.float64"):
        render_rays(sdf, rgb, t, valid, 0.05, surface_band=0.1, crossing=(t[:, 0:1], crossing[1]))
    with pytest.raises(ValueError, match=r"found must be \(6,\) bool"):
        render_rays(
            sdf, rgb, t, valid, 0.05, surface_band=0.1, crossing=(crossing[0], valid[:, 0].float())
        )
