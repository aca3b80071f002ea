"""Row-growable parameters: capacity doubling with the optimizer state carried over.

The map only grows, so per-vertex parameters are kept in ``nn.Parameter`` tensors with spare rows; when
more rows are needed the tensor is replaced by one of (at least) double the capacity. Replacing a Parameter
silently breaks an optimizer that still points at the old one, so ``grow_parameter`` also swaps it in the
optimizer's ``param_groups`` and moves its per-parameter state, zero-padding every state tensor shaped
like the parameter (Adam's ``exp_avg``/``exp_avg_sq``/``max_exp_avg_sq``, SGD's ``momentum_buffer``, ...)
and keeping the rest (Adam's ``step``) as it is.

Adam's ``step`` is one count per tensor, not per row, so a row added after t steps gets the bias
correction of step t with zero moments: its first update is ``lr * (1 - b1) / (1 - b1**t) /
sqrt((1 - b2) / (1 - b2**t))`` times sign(g), i.e. ``lr`` at t = 1 rising to ~3.2 ``lr`` for large t with
the default betas. Rows that get no gradient are not moved (zero moments give a zero update).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import nn

__all__ = ["grow_parameter", "grown_capacity"]


def grown_capacity(capacity: int, required: int) -> int:
    """Smallest ``capacity * 2**k`` (k >= 0) that holds ``required`` rows; ``capacity`` must be >= 1."""
    if capacity < 1:
        raise ValueError(f"grown_capacity: capacity must be >= 1, got {capacity}")
    if required < 0:
        raise ValueError(f"grown_capacity: required must be >= 0, got {required}")
    while capacity < required:
        capacity *= 2
    return capacity


def grow_parameter(
    param: nn.Parameter,
    capacity: int,
    fill: Callable[[int, nn.Parameter], torch.Tensor],
    optimizer: torch.optim.Optimizer | None = None,
) -> nn.Parameter:
    """A copy of ``param`` with ``capacity`` rows, swapped into ``optimizer`` with its state.

    param: (R, ...) parameter whose first dimension counts rows; capacity: new row count (>= R).
    fill: ``fill(n, param) -> (n, ...)`` initial values of the n new rows (same dtype/device as param).
    optimizer: if given, every param group holding ``param`` now holds the new parameter and its state
    moves over, state tensors shaped like ``param`` zero-padded to the new rows.
    Returns the new parameter (the caller stores it, e.g. ``module.x = grow_parameter(module.x, ...)``).
    """
    rows = param.shape[0]
    if capacity < rows:
        raise ValueError(f"grow_parameter: capacity {capacity} is below the current {rows} rows")
    extra = fill(capacity - rows, param)
    if extra.shape != (capacity - rows, *param.shape[1:]):
        raise ValueError(
            f"grow_parameter: fill returned {tuple(extra.shape)}, expected "
            f"{(capacity - rows, *param.shape[1:])}"
        )
    with torch.no_grad():
        data = torch.cat([param.detach(), extra.to(param.dtype, copy=False)], dim=0)
    new = nn.Parameter(data, requires_grad=param.requires_grad)
    if optimizer is not None:
        _swap_in_optimizer(optimizer, param, new)
    return new


def _swap_in_optimizer(
    optimizer: torch.optim.Optimizer, old: nn.Parameter, new: nn.Parameter
) -> None:
    found = False
    for group in optimizer.param_groups:
        for i, p in enumerate(group["params"]):
            if p is old:
                group["params"][i] = new
                found = True
    if not found:
        raise ValueError("grow_parameter: the optimizer does not hold the parameter being grown")
    state = optimizer.state.pop(old, None)
    if not state:
        return
    pad_rows = new.shape[0] - old.shape[0]
    moved = {}
    for key, value in state.items():
        if torch.is_tensor(value) and value.shape == old.shape:
            pad = value.new_zeros((pad_rows, *value.shape[1:]))
            moved[key] = torch.cat([value, pad], dim=0)
        else:
            moved[key] = value
    optimizer.state[new] = moved
