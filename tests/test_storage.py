"""Capacity doubling keeps stored values and the optimizer state (Adam updates unchanged)."""

import pytest
import torch
from torch import nn

from neuv_slam.field.storage import grow_parameter, grown_capacity


def _zeros(n, p):
    return p.new_zeros(n, *p.shape[1:])


def _loss(p, rows):
    # Any smooth loss over the first `rows` rows; rows beyond get no gradient.
    w = torch.linspace(-1.0, 2.0, p[:rows].numel(), dtype=p.dtype).reshape(p[:rows].shape)
    return ((p[:rows] - w) ** 2 * w).sum()


def test_grown_capacity_doubles():
    assert grown_capacity(4, 3) == 4
    assert grown_capacity(4, 5) == 8
    assert grown_capacity(4, 33) == 64
    assert grown_capacity(1, 0) == 1
    with pytest.raises(ValueError):
        grown_capacity(0, 3)


@pytest.mark.parametrize("amsgrad", [False, True])
def test_adam_state_survives_growth(amsgrad):
    torch.manual_seed(0)
    init = torch.randn(4, 3, dtype=torch.float64)
    a = nn.Parameter(init.clone())
    b = nn.Parameter(init.clone())
    other = nn.Parameter(torch.ones(2, dtype=torch.float64))  # shares the group, must be untouched
    opt_a = torch.optim.Adam([a, other], lr=0.1, amsgrad=amsgrad)
    opt_b = torch.optim.Adam([b], lr=0.1, amsgrad=amsgrad)
    for _ in range(3):
        for p, opt in ((a, opt_a), (b, opt_b)):
            opt.zero_grad()
            _loss(p, 4).backward()
            opt.step()
    before = a.detach().clone()
    a2 = grow_parameter(a, 16, _zeros, opt_a)
    assert a2.shape == (16, 3) and a2.requires_grad
    torch.testing.assert_close(a2[:4].detach(), before)
    assert bool((a2[4:] == 0).all())
    assert opt_a.param_groups[0]["params"][0] is a2
    assert opt_a.param_groups[0]["params"][1] is other
    assert a not in opt_a.state
    st = opt_a.state[a2]
    assert st["exp_avg"].shape == (16, 3) and bool((st["exp_avg"][4:] == 0).all())
    torch.testing.assert_close(st["exp_avg"][:4], opt_b.state[b]["exp_avg"])
    torch.testing.assert_close(st["exp_avg_sq"][:4], opt_b.state[b]["exp_avg_sq"])
    assert float(st["step"]) == float(opt_b.state[b]["step"]) == 3.0
    # Two more steps: the old rows move exactly as they do without growth, new rows stay put.
    for _ in range(2):
        for p, opt in ((a2, opt_a), (b, opt_b)):
            opt.zero_grad()
            _loss(p, 4).backward()
            opt.step()
    torch.testing.assert_close(a2[:4].detach(), b.detach())
    assert bool((a2[4:] == 0).all())


def test_growth_twice_without_state_and_fill_values():
    p = nn.Parameter(torch.arange(6.0).reshape(3, 2))
    p = grow_parameter(p, 6, lambda n, q: torch.full((n, 2), 7.0), None)
    p = grow_parameter(p, 12, lambda n, q: torch.full((n, 2), -1.0), None)
    assert p.shape == (12, 2)
    torch.testing.assert_close(p[:3].detach(), torch.arange(6.0).reshape(3, 2))
    assert bool((p[3:6] == 7).all()) and bool((p[6:] == -1).all())


def test_optimizer_before_first_step_and_sgd_momentum():
    p = nn.Parameter(torch.ones(2, 2))
    opt = torch.optim.SGD([p], lr=0.1, momentum=0.9)
    p2 = grow_parameter(p, 4, _zeros, opt)  # no state yet
    assert opt.param_groups[0]["params"][0] is p2 and len(opt.state) == 0
    _loss(p2, 2).backward()
    opt.step()
    p3 = grow_parameter(p2, 8, _zeros, opt)
    buf = opt.state[p3]["momentum_buffer"]
    assert buf.shape == (8, 2) and bool((buf[4:] == 0).all()) and bool((buf[:2] != 0).any())


def test_errors():
    p = nn.Parameter(torch.ones(4, 2))
    with pytest.raises(ValueError, match="below"):
        grow_parameter(p, 2, _zeros)
    with pytest.raises(ValueError, match="fill returned"):
        grow_parameter(p, 8, lambda n, q: torch.zeros(n, 3))
    opt = torch.optim.Adam([nn.Parameter(torch.ones(1))])
    with pytest.raises(ValueError, match="does not hold"):
        grow_parameter(p, 8, _zeros, opt)
