"""Trilinear interpolation against a per-point loop, corner reproduction and float64 gradcheck."""

import pytest
import torch

from neuv_slam.field.interp import blend, interpolate, interpolate_corners, trilinear_weights
from neuv_slam.map.keys import CORNER_OFFSETS


def _slow_interpolate(values, vertex_ids, uvw):
    """One point at a time, textbook formula over the 8 offsets."""
    out = []
    for n in range(vertex_ids.shape[0]):
        acc = torch.zeros(values.shape[1], dtype=values.dtype)
        for c in range(8):
            w = torch.ones((), dtype=uvw.dtype)
            for a in range(3):
                w = w * (uvw[n, a] if CORNER_OFFSETS[c, a] == 1 else 1 - uvw[n, a])
            acc = acc + w * values[vertex_ids[n, c]]
        out.append(acc)
    return torch.stack(out)


def _random_case(n=7, v=20, c=4, dtype=torch.float64, seed=0):
    g = torch.Generator().manual_seed(seed)
    values = torch.randn(v, c, generator=g, dtype=dtype)
    ids = torch.randint(0, v, (n, 8), generator=g)
    uvw = torch.rand(n, 3, generator=g, dtype=dtype)
    return values, ids, uvw


def test_matches_slow_loop_values_and_gradients():
    values, ids, uvw = _random_case()
    a_vals, a_uvw = values.clone().requires_grad_(), uvw.clone().requires_grad_()
    b_vals, b_uvw = values.clone().requires_grad_(), uvw.clone().requires_grad_()
    fast = interpolate(a_vals, ids, a_uvw)
    slow = _slow_interpolate(b_vals, ids, b_uvw)
    torch.testing.assert_close(fast, slow)
    g = torch.randn_like(fast)
    (fast * g).sum().backward()
    (slow * g).sum().backward()
    torch.testing.assert_close(a_vals.grad, b_vals.grad)
    torch.testing.assert_close(a_uvw.grad, b_uvw.grad)


def test_corners_reproduce_vertex_values():
    values = torch.randn(8, 3, dtype=torch.float64)
    ids = torch.arange(8).expand(8, 8).contiguous()
    uvw = CORNER_OFFSETS.to(torch.float64)  # point c sits on corner c
    torch.testing.assert_close(interpolate(values, ids, uvw), values)


def test_weights_sum_to_one_and_reproduce_linear_functions():
    uvw = torch.rand(50, 3, dtype=torch.float64)
    w = trilinear_weights(uvw)
    torch.testing.assert_close(w.sum(1), torch.ones(50, dtype=torch.float64))
    assert bool((w >= 0).all())
    # A linear function of the corner positions is interpolated exactly.
    corner_pos = CORNER_OFFSETS.to(torch.float64)
    f = corner_pos @ torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64) + 0.5
    torch.testing.assert_close(
        w @ f, uvw @ torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64) + 0.5
    )


def test_gradcheck_float64():
    values, ids, uvw = _random_case(n=4, v=10, c=2)
    values.requires_grad_()
    uvw.requires_grad_()
    assert torch.autograd.gradcheck(lambda v, u: interpolate(v, ids, u), (values, uvw))


def test_corners_variant_equals_gather():
    values, ids, uvw = _random_case()
    torch.testing.assert_close(interpolate_corners(values[ids], uvw), interpolate(values, ids, uvw))


@pytest.mark.parametrize("channels", [1, 5])
@pytest.mark.parametrize("needs", ["both", "values", "weights"])
def test_blend_matches_gather_and_sum(needs, channels):
    """The fused blend against the plain-autograd gather, multiply and sum, values and gradients,
    with each input alone requiring grad (the backward computes only what is asked), for one
    channel (the SDF, its own backward branch) and several."""
    values, ids, uvw = _random_case(n=9, v=12, c=channels)
    w = trilinear_weights(uvw) * 1.3  # any weights, not only a partition of unity
    a_v, a_w = values.clone(), w.clone()
    b_v, b_w = values.clone(), w.clone()
    inputs_a, inputs_b = [], []
    if needs in ("both", "values"):
        inputs_a.append(a_v.requires_grad_())
        inputs_b.append(b_v.requires_grad_())
    if needs in ("both", "weights"):
        inputs_a.append(a_w.requires_grad_())
        inputs_b.append(b_w.requires_grad_())
    fused = blend(a_v, ids, a_w)
    ref = (b_w[:, :, None] * b_v[ids]).sum(1)
    torch.testing.assert_close(fused, ref)
    g = torch.randn_like(ref)
    for x, y in zip(
        torch.autograd.grad(fused, inputs_a, g), torch.autograd.grad(ref, inputs_b, g), strict=True
    ):
        torch.testing.assert_close(x, y)


@pytest.mark.parametrize("channels", [1, 3])
def test_blend_gradcheck_float64(channels):
    values, ids, uvw = _random_case(n=5, v=9, c=channels)
    w = trilinear_weights(uvw).requires_grad_()
    values.requires_grad_()
    assert torch.autograd.gradcheck(lambda v, ww: blend(v, ids, ww), (values, w))


def test_blend_gradient_reaches_a_sparse_embedding_table():
    """The mapper's sparse path: the blended table is F.embedding(rows, param, sparse=True)."""
    param = torch.randn(30, 4, dtype=torch.float64, requires_grad=True)
    rows = torch.tensor([3, 7, 11, 29])
    _, ids, uvw = _random_case(n=6, v=4, c=4)
    table = torch.nn.functional.embedding(rows, param, sparse=True)
    blend(table, ids, trilinear_weights(uvw)).sum().backward()
    ref = param.detach().clone().requires_grad_()
    (trilinear_weights(uvw)[:, :, None] * ref[rows][ids]).sum().backward()
    torch.testing.assert_close(param.grad.to_dense(), ref.grad)


def test_blend_rejects_weights_of_another_shape_or_dtype():
    values, ids, uvw = _random_case()
    with pytest.raises(ValueError, match="blend: weights"):
        blend(values, ids, trilinear_weights(uvw).float())
    with pytest.raises(ValueError, match="blend: weights"):
        blend(values, ids, trilinear_weights(uvw)[:, :4])


def test_float32_dtype_and_empty_batch():
    values, ids, uvw = _random_case(dtype=torch.float32)
    assert interpolate(values, ids, uvw).dtype == torch.float32
    empty = interpolate(values, ids[:0], uvw[:0])
    assert empty.shape == (0, values.shape[1])


@pytest.mark.parametrize(
    "args",
    [
        (torch.zeros(5), torch.zeros(2, 8, dtype=torch.int64), torch.zeros(2, 3)),
        (torch.zeros(5, 1), torch.zeros(2, 4, dtype=torch.int64), torch.zeros(2, 3)),
        (torch.zeros(5, 1), torch.zeros(2, 8, dtype=torch.int32), torch.zeros(2, 3)),
        (torch.zeros(5, 1), torch.zeros(2, 8, dtype=torch.int64), torch.zeros(3, 3)),
        (torch.zeros(5, 1), torch.zeros(2, 8, dtype=torch.int64), torch.zeros(2, 2)),
    ],
)
def test_bad_shapes_raise(args):
    with pytest.raises(ValueError):
        interpolate(*args)
