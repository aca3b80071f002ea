"""Trilinear interpolation against a per-point loop, corner reproduction and float64 gradcheck."""

import pytest
import torch

from neuv_slam.field.interp import interpolate, interpolate_corners, trilinear_weights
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


def test_corners_variant_equals_gather():
    values, ids, uvw = _random_case()
    torch.testing.assert_close(interpolate_corners(values[ids], uvw), interpolate(values, ids, uvw))


@pytest.mark.parametrize("channels", [1, 5])
@pytest.mark.parametrize("needs", ["both", "values", "uvw"])
def test_backward_matches_the_slow_loop_per_input(needs, channels):
    """The hand-written backward against the per-point loop, with each input alone requiring grad
    (the backward computes only what is asked), for one channel (the SDF, its own branch of the
    values' gradient) and several (corner by corner); points outside [0, 1]^3 too, where the
    weights extrapolate."""
    values, ids, uvw = _random_case(n=9, v=12, c=channels)
    uvw = uvw * 1.4 - 0.2
    a_v, a_u = values.clone(), uvw.clone()
    b_v, b_u = values.clone(), uvw.clone()
    inputs_a, inputs_b = [], []
    if needs in ("both", "values"):
        inputs_a.append(a_v.requires_grad_())
        inputs_b.append(b_v.requires_grad_())
    if needs in ("both", "uvw"):
        inputs_a.append(a_u.requires_grad_())
        inputs_b.append(b_u.requires_grad_())
    fast = interpolate(a_v, ids, a_u)
    slow = _slow_interpolate(b_v, ids, b_u)
    torch.testing.assert_close(fast, slow)
    g = torch.randn_like(slow)
    for x, y in zip(
        torch.autograd.grad(fast, inputs_a, g), torch.autograd.grad(slow, inputs_b, g), strict=True
    ):
        torch.testing.assert_close(x, y)


@pytest.mark.parametrize("channels", [1, 3])
def test_gradcheck_float64_per_channel_count(channels):
    values, ids, uvw = _random_case(n=5, v=9, c=channels)
    values.requires_grad_()
    uvw.requires_grad_()
    assert torch.autograd.gradcheck(lambda v, u: interpolate(v, ids, u), (values, uvw))


def test_gradient_reaches_a_sparse_embedding_table():
    """The mapper's sparse path: the interpolated table is F.embedding(rows, param, sparse=True)."""
    param = torch.randn(30, 4, dtype=torch.float64, requires_grad=True)
    rows = torch.tensor([3, 7, 11, 29])
    _, ids, uvw = _random_case(n=6, v=4, c=4)
    table = torch.nn.functional.embedding(rows, param, sparse=True)
    interpolate(table, ids, uvw).sum().backward()
    ref = param.detach().clone().requires_grad_()
    _slow_interpolate(ref[rows], ids, uvw).sum().backward()
    torch.testing.assert_close(param.grad.to_dense(), ref.grad)


def test_mixed_dtypes_give_the_values_dtype_and_uvw_its_gradient():
    values, ids, uvw = _random_case(dtype=torch.float32)
    uvw = uvw.double().requires_grad_()
    out = interpolate(values.requires_grad_(), ids, uvw)
    assert out.dtype == torch.float32
    out.sum().backward()
    assert uvw.grad.dtype == torch.float64
    ref = uvw.detach().float().requires_grad_()
    _slow_interpolate(values.detach(), ids, ref).sum().backward()
    torch.testing.assert_close(uvw.grad.float(), ref.grad)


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
