"""VDF: activations against closed forms, decoder shape, growth, set_sdf, sdf_from_depth, query_points."""

import math

import pytest
import torch
from torch import nn

from neuv_slam.field.vdf import ColorDecoder, VoxelField, sdf_from_depth
from neuv_slam.geometry import se3_exp
from neuv_slam.map.hashmv import HashMV
from neuv_slam.map.keys import CORNER_OFFSETS


def _weight(uvw, c):
    w = 1.0
    for a in range(3):
        w = w * (uvw[a] if CORNER_OFFSETS[c, a] == 1 else 1 - uvw[a])
    return w


def _field(activation="post", cap=16, dtype=torch.float64):
    torch.manual_seed(0)
    f = VoxelField(4, 8, 3, activation, cap, "cpu", dtype=dtype)
    with torch.no_grad():
        f.sdf_raw.copy_(torch.randn(cap, 1, dtype=dtype))
    return f


@pytest.mark.parametrize("activation", ["post", "pre", "none"])
def test_activation_closed_forms(activation):
    f = _field(activation)
    g = torch.Generator().manual_seed(1)
    ids = torch.randint(0, 16, (5, 8), generator=g)
    uvw = torch.rand(5, 3, generator=g, dtype=torch.float64)
    raw = f.sdf_raw.detach()[:, 0]
    expect = []
    for n in range(5):
        if activation == "pre":
            s = sum(_weight(uvw[n], c) * math.tanh(raw[ids[n, c]]) for c in range(8))
        else:
            s = sum(_weight(uvw[n], c) * raw[ids[n, c]] for c in range(8))
            s = math.tanh(s) if activation == "post" else s
        expect.append(float(s))
    torch.testing.assert_close(f.query_sdf(ids, uvw), torch.tensor(expect, dtype=torch.float64))


def test_activations_differ_away_from_corners():
    uvw = torch.full((1, 3), 0.5, dtype=torch.float64)
    ids = torch.arange(8)[None]
    out = {a: float(_field(a).query_sdf(ids, uvw).detach()) for a in ("post", "pre", "none")}
    assert len({round(v, 9) for v in out.values()}) == 3


def test_decoder_layers_and_range():
    d = ColorDecoder(16, 32, 3)
    linears = [m for m in d.modules() if isinstance(m, nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(16, 32), (32, 32), (32, 3)]
    rgb = d(100 * torch.randn(64, 16))
    assert rgb.shape == (64, 3) and bool((rgb >= 0).all()) and bool((rgb <= 1).all())
    assert len([m for m in ColorDecoder(16, 32, 1).modules() if isinstance(m, nn.Linear)]) == 1
    with pytest.raises(ValueError):
        ColorDecoder(16, 32, 0)


def test_decoder_equals_its_out_of_place_twin_with_gradients():
    """The in-place ReLUs give the values and gradients of a decoder with plain ReLUs."""
    d = ColorDecoder(16, 32, 3)
    twin = nn.Sequential(*(nn.ReLU() if isinstance(m, nn.ReLU) else m for m in d.net))
    x = torch.randn(200, 16, generator=torch.Generator().manual_seed(3))
    grads = []
    for net in (lambda f: d(f), lambda f: torch.sigmoid(twin(f))):
        f = x.clone().requires_grad_(True)
        out = net(f)
        params = list(d.parameters())
        grads.append((out.detach(), *torch.autograd.grad((out * out).sum(), [f, *params])))
    for a, b in zip(*grads, strict=True):
        assert torch.equal(a, b)


def test_query_color_is_decoder_of_interpolated_feature_and_gradcheck():
    f = _field("post")
    ids = torch.randint(0, 16, (3, 8))
    uvw = torch.rand(3, 3, dtype=torch.float64, requires_grad=True)
    feat = sum(
        torch.stack([_weight(uvw[n], c) * f.feat[ids[n, c]] for n in range(3)]) for c in range(8)
    )
    torch.testing.assert_close(f.query_color(ids, uvw), f.decoder(feat))
    for fn in (f.query_sdf, f.query_color):
        assert torch.autograd.gradcheck(lambda u, fn=fn: fn(ids, u), (uvw,))
    s, c = f.query(ids, uvw)
    (s.sum() + c.sum()).backward()
    assert f.sdf_raw.grad.abs().sum() > 0 and f.feat.grad.abs().sum() > 0
    assert all(p.grad is not None for p in f.decoder.parameters())


@pytest.mark.parametrize("activation", ["post", "pre", "none"])
@pytest.mark.parametrize("compact", [False, True])
def test_sparse_grad_matches_dense_values_and_gradients(activation, compact):
    # The dense field is the reference: same values, and the sparse gradient is the dense one.
    dense, sparse = _field(activation), _field(activation)
    sparse.sparse_grad = True
    g = torch.Generator().manual_seed(3)
    ids = torch.randint(0, 10, (40, 8), generator=g)  # rows 10.. untouched
    uvw = torch.rand(40, 3, generator=g, dtype=torch.float64)
    rows, local = torch.unique(ids, return_inverse=True)
    args = (local, uvw, rows) if compact else (ids, uvw)
    assert sparse.records_sparse and not dense.records_sparse
    w = torch.rand(40, 4, generator=g, dtype=torch.float64)
    for f, a in ((dense, (ids, uvw)), (sparse, args)):
        s, c = f.query(*a)
        (s @ w[:, 0] + (c * w[:, 1:]).sum()).backward()
    assert sparse.sdf_raw.grad.is_sparse and sparse.feat.grad.is_sparse
    for name in ("sdf_raw", "feat"):
        got = getattr(sparse, name).grad.to_dense()
        torch.testing.assert_close(got, getattr(dense, name).grad)
        assert bool((got[10:] == 0).all())
    for pd, ps in zip(dense.decoder.parameters(), sparse.decoder.parameters(), strict=True):
        torch.testing.assert_close(ps.grad, pd.grad)
    with torch.no_grad():
        assert not sparse.records_sparse
        torch.testing.assert_close(sparse.query_sdf(*args), dense.query_sdf(ids, uvw))


def test_sparse_adam_state_follows_growth():
    # SparseAdam keeps dense moment tensors; growth pads them as it does Adam's, and the old rows then
    # move exactly as without growth.
    a, b = _field(cap=8), _field(cap=8)
    for f in (a, b):
        f.sparse_grad = True
    opt_a = torch.optim.SparseAdam([a.sdf_raw, a.feat], lr=0.05)
    opt_b = torch.optim.SparseAdam([b.sdf_raw, b.feat], lr=0.05)
    ids = torch.tensor([[0, 1, 2, 3, 4, 5, 6, 7]] * 3)
    uvw = torch.rand(3, 3, generator=torch.Generator().manual_seed(4), dtype=torch.float64)

    def step(f, opt):
        opt.zero_grad()
        s, c = f.query(ids, uvw)
        (s.pow(2).sum() + c.sum()).backward()
        opt.step()

    step(a, opt_a)
    step(b, opt_b)
    assert a.ensure_capacity(20, opt_a) and a.capacity == 32
    assert opt_a.state[a.sdf_raw]["exp_avg"].shape == (32, 1)
    for _ in range(2):
        step(a, opt_a)
        step(b, opt_b)
    torch.testing.assert_close(a.sdf_raw[:8].detach(), b.sdf_raw.detach())
    torch.testing.assert_close(a.feat[:8].detach(), b.feat.detach())


@pytest.mark.parametrize("activation", ["post", "pre", "none"])
def test_set_sdf_reproduced_at_corners(activation):
    f = _field(activation, cap=8)
    target = torch.tensor([0.3, -0.2, 0.0, 0.05, -0.9, 0.7, 0.1, -0.01], dtype=torch.float64)
    f.set_sdf(torch.arange(8), target)
    ids = torch.arange(8).expand(8, 8).contiguous()
    got = f.query_sdf(ids, CORNER_OFFSETS.to(torch.float64))
    torch.testing.assert_close(got, target)
    # tanh cannot reach 1 m: clamped to just below, never inf/NaN.
    f.set_sdf(torch.tensor([0]), torch.tensor([5.0], dtype=torch.float64))
    assert torch.isfinite(f.sdf_raw).all()
    if activation != "none":
        assert 0.9999 < float(f.query_sdf(ids[:1], CORNER_OFFSETS[:1].double()).detach()) < 1.0


def test_set_sdf_errors():
    f = _field(cap=4)
    with pytest.raises(ValueError, match="ensure_capacity"):
        f.set_sdf(torch.tensor([4]), torch.tensor([0.1], dtype=torch.float64))
    with pytest.raises(ValueError, match="NaN"):
        f.set_sdf(torch.tensor([1]), torch.tensor([float("nan")], dtype=torch.float64))
    with pytest.raises(ValueError):
        f.set_sdf(torch.tensor([1, 2]), torch.tensor([0.1], dtype=torch.float64))
    with pytest.raises(ValueError):
        VoxelField(activation="relu")
    with pytest.raises(ValueError):
        f.query_sdf(torch.zeros(2, 8, dtype=torch.int64), torch.zeros(3, 3))


def test_ensure_capacity_keeps_values_and_optimizer():
    f = _field(cap=4, dtype=torch.float32)
    opt = torch.optim.Adam(f.parameters(), lr=0.01)
    ids = torch.randint(0, 4, (6, 8))
    uvw = torch.rand(6, 3)
    s, c = f.query(ids, uvw)
    (s.square().sum() + c.sum()).backward()
    opt.step()
    raw, feat = f.sdf_raw.detach().clone(), f.feat.detach().clone()
    avg = opt.state[f.feat]["exp_avg"].clone()
    assert not f.ensure_capacity(4, opt)
    assert f.ensure_capacity(9, opt) and f.capacity == 16
    torch.testing.assert_close(f.sdf_raw[:4].detach(), raw)
    torch.testing.assert_close(f.feat[:4].detach(), feat)
    assert bool((f.sdf_raw[4:] == 0).all())
    assert 0 < float(f.feat[4:].detach().std()) < 0.05  # new features: small random normal
    held = {id(p) for g in opt.param_groups for p in g["params"]}
    assert id(f.sdf_raw) in held and id(f.feat) in held
    torch.testing.assert_close(opt.state[f.feat]["exp_avg"][:4], avg)
    assert {n for n, _ in f.named_parameters()} >= {"sdf_raw", "feat"}


def test_state_dict_round_trip_across_capacity():
    a = _field(cap=32, dtype=torch.float32)
    b = VoxelField(4, 8, 3, "post", 4)
    b.load_state_dict(a.state_dict())
    assert b.capacity == 32
    torch.testing.assert_close(b.feat.detach(), a.feat.detach())
    torch.testing.assert_close(b.sdf_raw.detach(), a.sdf_raw.detach())
    with pytest.raises(ValueError, match="feat"):
        VoxelField(5, 8, 3).load_state_dict(a.state_dict())
    assert a.memory_bytes() >= 32 * 5 * 4


def _slow_sdf_from_depth(xyz, depth, fx, fy, cx, cy, c2w, band):
    w2c = torch.linalg.inv(c2w)
    out = []
    h, w = depth.shape
    for p in xyz:
        q = w2c[:3, :3] @ p + w2c[:3, 3]
        x, y, z = q.tolist()
        if z <= 1e-6:
            out.append(band)
            continue
        u, v = round(fx * x / z + cx), round(fy * y / z + cy)
        if not (0 <= u < w and 0 <= v < h) or depth[v, u] <= 0:
            out.append(band)
            continue
        t = (float(depth[v, u]) - z) * math.sqrt((x / z) ** 2 + (y / z) ** 2 + 1)
        out.append(min(max(t, -band), band))
    return torch.tensor(out, dtype=xyz.dtype)


def test_sdf_from_depth_against_loop_and_closed_form():
    h, w, fx, fy, cx, cy = 12, 16, 10.0, 10.0, 7.5, 5.5
    depth = torch.full((h, w), 2.0, dtype=torch.float64)
    depth[3, 4] = 0.0  # a hole
    c2w = torch.eye(4, dtype=torch.float64)
    # Closed form: on the optical axis the distance to the plane z = 2 is 2 - z.
    on_axis = torch.tensor(
        [[0.0, 0.0, 1.9], [0.0, 0.0, 2.15], [0.0, 0.0, 0.5]], dtype=torch.float64
    )
    got = sdf_from_depth(on_axis, depth, fx, fy, cx, cy, c2w, truncation=0.05)
    torch.testing.assert_close(got, torch.tensor([0.1, -0.15, 0.2], dtype=torch.float64))
    # Hole, behind the camera, outside the image: the documented +band default.
    special = torch.tensor(
        [[(4 - cx) / fx * 1.9, (3 - cy) / fy * 1.9, 1.9], [0.0, 0.0, -1.0], [5.0, 0.0, 1.0]],
        dtype=torch.float64,
    )
    got = sdf_from_depth(special, depth, fx, fy, cx, cy, c2w, truncation=0.05, band_scale=2.0)
    torch.testing.assert_close(got, torch.full((3,), 0.1, dtype=torch.float64))
    # Random vertices seen from a moved camera agree with the per-vertex loop.
    g = torch.Generator().manual_seed(3)
    c2w = se3_exp(torch.tensor([0.1, -0.2, 0.3, 0.05, -0.1, 0.02], dtype=torch.float64))
    depth = 1.5 + torch.rand(h, w, generator=g, dtype=torch.float64)
    depth[torch.rand(h, w, generator=g) < 0.2] = 0.0
    xyz = torch.rand(200, 3, generator=g, dtype=torch.float64) * torch.tensor([2.0, 2.0, 2.5]) - 1
    xyz[:, 2] += 1.5
    got = sdf_from_depth(xyz, depth, fx, fy, cx, cy, c2w, truncation=0.1)
    torch.testing.assert_close(got, _slow_sdf_from_depth(xyz, depth, fx, fy, cx, cy, c2w, 0.4))
    assert bool((got.abs() < 0.4).any()) and bool((got == 0.4).any())
    with pytest.raises(ValueError):
        sdf_from_depth(xyz, depth, fx, fy, cx, cy, c2w, truncation=0.0)


def test_query_points_uses_map_ownership():
    hmv = HashMV(voxel_size=0.2)
    pts = torch.tensor([[0.05, 0.05, 0.05], [0.35, 0.05, 0.05]])  # a dense and a sparse voxel
    hmv.allocate(pts, torch.tensor([True, False]))
    f = VoxelField(4, 8, 3, "none", 4)
    f.ensure_capacity(hmv.num_vertices)
    xyz = hmv.vertex_positions(torch.arange(hmv.num_vertices))
    f.set_sdf(torch.arange(hmv.num_vertices), xyz @ torch.tensor([0.2, -0.3, 0.5]) - 0.01)
    q = torch.tensor([[0.07, 0.02, 0.09], [0.31, 0.17, 0.13], [0.15, 0.15, 0.15], [-0.5, 0, 0]])
    sdf, rgb, valid = f.query_points(hmv, q)
    assert valid.tolist() == [True, True, False, False]
    # "none" reproduces a linear SDF exactly inside both levels.
    torch.testing.assert_close(sdf[:2], q[:2] @ torch.tensor([0.2, -0.3, 0.5]) - 0.01)
    assert bool((sdf[2:] == 0).all()) and bool((rgb[2:] == 0).all())
    assert bool((rgb[:2] > 0).all())


def test_initial_values_come_from_the_fields_generator():
    """Decoder weights and new features are drawn from the field's own generator: the same seed
    gives the same field, another seed another one, and torch's global random state is left alone."""
    before = torch.get_rng_state()

    def build(seed: int) -> VoxelField:
        f = VoxelField(initial_capacity=8, generator=torch.Generator().manual_seed(seed))
        f.ensure_capacity(20)  # growth draws the new rows' features
        return f

    a, b, c = build(3), build(3), build(4)
    assert torch.equal(torch.get_rng_state(), before)
    for (name, pa), pb, pc in zip(
        a.named_parameters(), b.parameters(), c.parameters(), strict=True
    ):
        assert torch.equal(pa, pb), name
        if name != "sdf_raw":  # zeros whatever the seed
            assert not torch.equal(pa, pc), name
    # nn.Linear's default scheme: weights and bias uniform within +-1/sqrt(fan_in).
    for layer in a.decoder.net:
        if isinstance(layer, torch.nn.Linear):
            bound = 1 / layer.in_features**0.5
            w, bias = layer.weight.detach().abs().max(), layer.bias.detach().abs().max()
            assert 0.8 * bound < float(w) <= bound and float(bias) <= bound
    assert 0.005 < float(a.feat.detach().std()) < 0.015  # feat_init_std = 0.01
