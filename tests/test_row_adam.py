"""slam.row_adam.RowSparseAdam against torch.optim.SparseAdam: equal bit for bit."""

import pytest
import torch

from neuv_slam.slam.row_adam import RowSparseAdam


def _sparse_grad(rows: torch.Tensor, values: torch.Tensor, n: int) -> torch.Tensor:
    return torch.sparse_coo_tensor(
        rows[None], values, (n, *values.shape[1:]), check_invariants=True
    )


def _grads(gen: torch.Generator, n: int, c: int, kind: str) -> torch.Tensor:
    """A sparse gradient over rows of an (n, c) table: sorted unique rows (as F.embedding of
    torch.unique gives), shuffled rows with repeats (two reads accumulated), or no row."""
    k = int(torch.randint(1, n, (1,), generator=gen))
    if kind == "empty":
        rows = torch.zeros(0, dtype=torch.int64)
    elif kind == "unique":
        rows = torch.randperm(n, generator=gen)[:k].sort().values
    else:
        rows = torch.randint(0, n, (k,), generator=gen)
    values = torch.randn(rows.numel(), c, generator=gen)
    return _sparse_grad(rows, values, n)


@pytest.mark.parametrize("maximize", [False, True])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_equals_sparse_adam_bit_for_bit(maximize, dtype):
    gen = torch.Generator().manual_seed(0)
    shapes = [(50, 1), (40, 16)]
    init = [torch.randn(s, generator=gen, dtype=dtype) for s in shapes]
    ref = [torch.nn.Parameter(x.clone()) for x in init]
    new = [torch.nn.Parameter(x.clone()) for x in init]
    groups = lambda ps: [{"params": [ps[0]], "lr": 0.01}, {"params": [ps[1]], "lr": 0.05}]  # noqa: E731
    opt_ref = torch.optim.SparseAdam(groups(ref), betas=(0.8, 0.99), maximize=maximize)
    opt_new = RowSparseAdam(groups(new), betas=(0.8, 0.99), maximize=maximize)
    kinds = ["unique", "repeats", "unique", "empty", "repeats", "unique"] * 3
    for step, kind in enumerate(kinds):
        for a, b, (n, c) in zip(ref, new, shapes, strict=True):
            g = _grads(gen, n, c, kind).to(dtype)
            a.grad, b.grad = g.clone(), g.clone()
        if step == 7:  # one parameter without a gradient: left alone, its step count too
            ref[1].grad = new[1].grad = None
        opt_ref.step()
        opt_new.step()
        for a, b in zip(ref, new, strict=True):
            assert torch.equal(a, b)
            for key in ("exp_avg", "exp_avg_sq"):
                assert torch.equal(opt_ref.state[a][key], opt_new.state[b][key])
            assert opt_ref.state[a]["step"] == opt_new.state[b]["step"]
    # The checkpoint layout is SparseAdam's: each loads the other's state.
    opt_ref.load_state_dict(opt_new.state_dict())


def test_dense_gradient_is_an_error():
    p = torch.nn.Parameter(torch.zeros(3, 1))
    p.grad = torch.ones(3, 1)
    with pytest.raises(RuntimeError, match="dense gradients"):
        RowSparseAdam([p]).step()
