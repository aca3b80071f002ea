"""Rendering losses against values computed by hand on tiny inputs; masks, empty terms, gradients."""

import math

import pytest
import torch

from neuv_slam.render.losses import (
    LossWeights,
    color_l1,
    color_mse,
    depth_l1,
    depth_noise_weights,
    free_space_loss,
    ray_losses,
    sdf_loss,
    total_loss,
)
from neuv_slam.render.volume import RenderOut

F64 = torch.float64
ST = 0.1


def _samples():
    """Two rays of 4 samples; ray 0 observed at 1.0 m, ray 1 at 2.0 m; ray 0's last sample is padding."""
    t = torch.tensor([[0.5, 0.95, 1.05, 1.2], [1.0, 1.85, 1.95, 2.05]], dtype=F64)
    sdf = torch.tensor([[0.3, 0.02, -0.1, 7.0], [0.2, 0.1, 0.0, -0.05]], dtype=F64)
    valid = torch.tensor([[True, True, True, False], [True, True, True, True]])
    depth_gt = torch.tensor([1.0, 2.0], dtype=F64)
    return sdf, t, valid, depth_gt


def _pk(sdf, t, valid):
    """The packed samples (sdf, t, ray) (N,) the losses take, from the padded (R, S) layout."""
    ray, col = torch.nonzero(valid, as_tuple=True)
    return sdf[ray, col], t[ray, col], ray


def test_sdf_loss_by_hand():
    sdf, t, valid, depth_gt = _samples()
    # Ray 0 band (|1 - t| < 0.1): t = 0.95 (target 0.05, s 0.02), 1.05 (target -0.05, s -0.1).
    ray0 = ((0.02 - 0.05) ** 2 + (-0.1 + 0.05) ** 2) / 2
    # Ray 1 band (|2 - t| < 0.1): t = 1.95 (0.05 vs 0.0), 2.05 (-0.05 vs -0.05); 1.85 is out.
    ray1 = ((0.0 - 0.05) ** 2 + 0.0) / 2
    got = sdf_loss(*_pk(sdf, t, valid), depth_gt, ST)
    assert math.isclose(float(got), (ray0 + ray1) / 2, rel_tol=1e-12)
    # A ray with valid depth but no band sample still counts in |R| (the paper's 1/|R|).
    t2 = t.clone()
    t2[1] = torch.tensor([0.2, 0.3, 0.4, 0.5])
    assert math.isclose(
        float(sdf_loss(*_pk(sdf, t2, valid), depth_gt, ST)), ray0 / 2, rel_tol=1e-12
    )


def test_free_space_loss_by_hand():
    sdf, t, valid, depth_gt = _samples()
    # In front of the band (t < gt - 0.1): ray 0 t = 0.5 (s 0.3); ray 1 t = 1.0 (0.2), 1.85 (0.1).
    expect = ((0.3 - ST) ** 2 + (0.2 - ST) ** 2 + (0.1 - ST) ** 2) / 3
    assert math.isclose(
        float(free_space_loss(*_pk(sdf, t, valid), depth_gt, ST)), expect, rel_tol=1e-12
    )


def test_invalid_depth_and_masked_rays_contribute_nothing():
    sdf, t, valid, depth_gt = _samples()
    only0 = sdf_loss(*_pk(sdf[:1], t[:1], valid[:1]), depth_gt[:1], ST)
    fs0 = free_space_loss(*_pk(sdf[:1], t[:1], valid[:1]), depth_gt[:1], ST)
    for gt, mask in (
        (torch.tensor([1.0, 0.0], dtype=F64), None),
        (depth_gt, torch.tensor([True, False])),
    ):
        sdf2 = sdf.clone()
        sdf2[1] = float("nan")  # whatever the masked ray holds, it must not leak in
        assert math.isclose(float(sdf_loss(*_pk(sdf2, t, valid), gt, ST, mask)), float(only0))
        assert math.isclose(float(free_space_loss(*_pk(sdf2, t, valid), gt, ST, mask)), float(fs0))
    d = torch.tensor([1.1, 5.0], dtype=F64)
    assert math.isclose(float(depth_l1(d, torch.tensor([1.0, 0.0], dtype=F64))), 0.1, rel_tol=1e-9)
    c = torch.tensor([[0.5, 0.5, 0.5], [float("nan")] * 3], dtype=F64)
    c_gt = torch.tensor([[0.2, 0.5, 0.8], [0.0, 0.0, 0.0]], dtype=F64)
    assert math.isclose(float(color_l1(c, c_gt, torch.tensor([True, False]))), 0.2, rel_tol=1e-12)
    # (0.3^2 + 0 + 0.3^2) / 3 over the one kept ray
    assert math.isclose(float(color_mse(c, c_gt, torch.tensor([True, False]))), 0.06, rel_tol=1e-12)


def test_empty_terms_are_zero_with_a_graph():
    sdf, t, valid, _ = _samples()
    sdf.requires_grad_(True)
    gt = torch.zeros(2, dtype=F64)
    loss = sdf_loss(*_pk(sdf, t, valid), gt, ST) + free_space_loss(*_pk(sdf, t, valid), gt, ST)
    assert float(loss.detach()) == 0.0
    loss.backward()
    assert bool((sdf.grad == 0).all())


def test_total_loss_weights_parts_and_gradients():
    sdf, t, valid, depth_gt = _samples()
    sdf.requires_grad_(True)
    color = torch.tensor([[0.5, 0.5, 0.5], [0.1, 0.2, 0.3]], dtype=F64, requires_grad=True)
    depth = torch.tensor([1.02, 1.9], dtype=F64, requires_grad=True)
    ok = torch.tensor([True, False])  # ray 1 rendered nothing: no colour or depth term
    render = RenderOut(depth, color, torch.zeros(2, 4, dtype=F64), torch.ones(2, dtype=F64), ok)
    color_gt = torch.tensor([[0.2, 0.5, 0.8], [1.0, 1.0, 1.0]], dtype=F64)
    w = LossWeights(rgb=0.5, depth=1.0, sdf=5000.0, free_space=10.0)
    loss, parts = total_loss(render, *_pk(sdf, t, valid), color_gt, depth_gt, ST, w)
    assert math.isclose(float(parts["rgb"]), 0.2, rel_tol=1e-12)
    assert math.isclose(float(parts["depth"]), 0.02, rel_tol=1e-9)
    assert math.isclose(
        float(parts["sdf"]), float(sdf_loss(*_pk(sdf, t, valid), depth_gt, ST).detach())
    )
    expect = 0.5 * 0.2 + 0.02 + 5000 * parts["sdf"] + 10 * parts["free_space"]
    assert math.isclose(float(loss.detach()), float(expect), rel_tol=1e-12)
    assert not any(p.requires_grad for p in parts.values())
    loss.backward()
    for g in (sdf.grad, color.grad, depth.grad):
        assert bool(torch.isfinite(g).all())
    assert bool((color.grad[1] == 0).all()) and float(depth.grad[1]) == 0.0
    assert float(depth.grad[0]) == pytest.approx(1.0)  # d|D - D_gt| / dD for D > D_gt
    assert bool(sdf.grad[0, 3] == 0)  # padding


def test_depth_noise_weights_by_hand():
    sdf, t, valid, depth_gt = _samples()
    # Rays at 1 m and 2 m, power 2: raw weights 1 and 1/4, normalised to mean 1 -> 1.6 and 0.4.
    w = depth_noise_weights(depth_gt, 2.0)
    torch.testing.assert_close(w, torch.tensor([1.6, 0.4], dtype=F64))
    torch.testing.assert_close(depth_noise_weights(depth_gt, 0.0), torch.ones(2, dtype=F64))
    # Invalid depth and masked rays get 0 and leave the others' mean at 1; below 0.3 m counts as 0.3.
    gt3 = torch.tensor([0.1, 0.6, 0.0, 1.2], dtype=F64)
    w3 = depth_noise_weights(gt3, 1.0, torch.tensor([True, True, True, False]))
    raw = torch.tensor([1 / 0.3, 1 / 0.6], dtype=F64)
    torch.testing.assert_close(w3, torch.cat([raw / raw.mean(), torch.zeros(2, dtype=F64)]))
    # The weighted terms, ray by ray: depth |D - D_gt| and the SDF per-ray mean, each times its weight.
    depth = torch.tensor([1.02, 1.9], dtype=F64)
    got = depth_l1(depth, depth_gt, ray_weight=w)
    assert math.isclose(float(got), (1.6 * 0.02 + 0.4 * 0.1) / 2, rel_tol=1e-9)
    ray0 = ((0.02 - 0.05) ** 2 + (-0.1 + 0.05) ** 2) / 2
    ray1 = ((0.0 - 0.05) ** 2 + 0.0) / 2
    got = sdf_loss(*_pk(sdf, t, valid), depth_gt, ST, ray_weight=w)
    assert math.isclose(float(got), (1.6 * ray0 + 0.4 * ray1) / 2, rel_tol=1e-12)
    # total_loss applies the same weights to both terms.
    ok = torch.ones(2, dtype=torch.bool)
    render = RenderOut(depth, torch.zeros(2, 3, dtype=F64), torch.zeros(2, 4, dtype=F64), ok, ok)
    _, parts = total_loss(
        render,
        *_pk(sdf, t, valid),
        torch.zeros(2, 3, dtype=F64),
        depth_gt,
        ST,
        LossWeights(depth_noise_power=2.0),
    )
    assert math.isclose(float(parts["depth"]), (1.6 * 0.02 + 0.4 * 0.1) / 2, rel_tol=1e-9)
    assert math.isclose(float(parts["sdf"]), (1.6 * ray0 + 0.4 * ray1) / 2, rel_tol=1e-12)
    with pytest.raises(ValueError, match="power"):
        depth_noise_weights(depth_gt, -1.0)


def test_gradients_match_finite_differences():
    sdf, t, valid, depth_gt = _samples()
    sdf.requires_grad_(True)

    def f(x):
        return sdf_loss(*_pk(x, t, valid), depth_gt, ST) + free_space_loss(
            *_pk(x, t, valid), depth_gt, ST
        )

    assert torch.autograd.gradcheck(f, (sdf,))


def test_bad_input_raises():
    sdf, t, valid, depth_gt = _samples()
    with pytest.raises(ValueError, match="depth_gt"):
        sdf_loss(*_pk(sdf, t, valid), depth_gt[:, None], ST)
    packed = _pk(sdf, t, valid)
    with pytest.raises(ValueError, match=r"equal \(N,\)"):
        sdf_loss(packed[0], packed[1][:-1], packed[2], depth_gt, ST)
    with pytest.raises(ValueError, match="int64"):
        free_space_loss(packed[0], packed[1], packed[2].int(), depth_gt, ST)
    with pytest.raises(ValueError, match="mask"):
        sdf_loss(*_pk(sdf, t, valid), depth_gt, ST, torch.tensor([1, 0]))
    with pytest.raises(ValueError, match=r"\(R, 3\)"):
        color_l1(torch.zeros(2, 2), torch.zeros(2, 2))
    with pytest.raises(ValueError, match=r"color_mse: .*\(R, 3\)"):
        color_mse(torch.zeros(2, 3), torch.zeros(2, 2))


def test_total_loss_colour_norm():
    sdf, t, valid, depth_gt = _samples()
    color = torch.tensor([[0.5, 0.5, 0.5], [0.1, 0.2, 0.3]], dtype=F64, requires_grad=True)
    ok = torch.tensor([True, False])
    render = RenderOut(depth_gt, color, torch.zeros(2, 4, dtype=F64), torch.ones(2, dtype=F64), ok)
    color_gt = torch.tensor([[0.2, 0.5, 0.8], [1.0, 1.0, 1.0]], dtype=F64)
    loss, parts = total_loss(
        render, *_pk(sdf, t, valid), color_gt, depth_gt, ST, LossWeights(rgb=2.0, color_norm="mse")
    )
    assert math.isclose(float(parts["rgb"]), 0.06, rel_tol=1e-12)
    loss.backward()
    # d/dc of 2 x mean over the 3 shown channels of (c - c_gt)^2 = 2 x 2 (c - c_gt) / 3
    expect = torch.tensor([[0.4, 0.0, -0.4], [0.0, 0.0, 0.0]], dtype=F64)
    torch.testing.assert_close(color.grad, expect)
    with pytest.raises(ValueError, match="color_norm"):
        total_loss(
            render, *_pk(sdf, t, valid), color_gt, depth_gt, ST, LossWeights(color_norm="l3")
        )


@pytest.mark.parametrize("color_norm", ["l1", "mse"])
@pytest.mark.parametrize("power", [0.0, 2.0])
def test_ray_losses_are_each_rays_share_of_total_loss(color_norm, power):
    """Random rays, some masked, some with nothing rendered or no observed depth: the shares sum to
    total_loss and the gradient of share r reaches ray r's inputs only."""
    gen = torch.Generator().manual_seed(0)
    r, s = 7, 5
    t = torch.sort(torch.rand(r, s, generator=gen, dtype=F64) * 3, dim=1).values
    sdf = (torch.rand(r, s, generator=gen, dtype=F64) - 0.5) * 0.4
    sdf.requires_grad_(True)
    valid = torch.rand(r, s, generator=gen) > 0.2
    depth_gt = torch.rand(r, generator=gen, dtype=F64) * 3
    depth_gt[2] = 0.0
    color = torch.rand(r, 3, generator=gen, dtype=F64, requires_grad=True)
    depth = torch.rand(r, generator=gen, dtype=F64) * 3
    depth.requires_grad_(True)
    ok = torch.tensor([True, True, True, False, True, True, True])
    render = RenderOut(depth, color, torch.zeros(r, s, dtype=F64), torch.ones(r, dtype=F64), ok)
    color_gt = torch.rand(r, 3, generator=gen, dtype=F64)
    mask = torch.tensor([True, True, True, True, False, True, True])
    w = LossWeights(depth_noise_power=power, color_norm=color_norm)
    args = (render, *_pk(sdf, t, valid), color_gt, depth_gt, ST, w)
    loss, _ = total_loss(*args, mask=mask)
    shares = ray_losses(*args, mask=mask)
    assert shares.shape == (r,) and float(shares[4].detach()) == 0.0
    torch.testing.assert_close(shares.sum(), loss, rtol=1e-12, atol=0)
    (grad_sdf, grad_color, grad_depth) = torch.autograd.grad(shares[1], [sdf, color, depth])
    others = torch.arange(r) != 1
    assert bool((grad_sdf[others] == 0).all()) and bool((grad_color[others] == 0).all())
    assert bool((grad_depth[others] == 0).all()) and float(grad_sdf[1].abs().sum()) > 0
