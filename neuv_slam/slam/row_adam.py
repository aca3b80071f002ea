"""SparseAdam's update of the vertex rows a batch touched, written with row gathers and adds.

``torch.optim.SparseAdam`` builds three sparse tensors per parameter and step (the moments' and
the parameter's updates), coalesces the gradient and reads the moments with ``sparse_mask``. For
the mapper's few thousand rows that bookkeeping is the cost: 2.2 ms of an 18.7 ms fast-preset
mapping iteration on this CPU (docs/results.md, "2026-12-18 (fourth session)"). ``RowSparseAdam``
takes the gradient's rows once and updates them with ``index_select`` / ``index_add_``: the same
floating-point operations in the same order, so the same values bit for bit
(tests/test_row_adam.py), with SparseAdam's state and checkpoint layout.
"""

from __future__ import annotations

import math

import torch

__all__ = ["RowSparseAdam"]


def _rows(grad: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The rows (K,) int64 of a sparse COO gradient (V, ...) and their values (K, ...), each row
    once and in ascending order, as ``grad.coalesce()`` gives them. The field's gradients come from
    ``F.embedding`` of sorted unique rows, already in that form: checked, then used as they are."""
    idx, values = grad._indices()[0], grad._values()
    if grad.is_coalesced() or idx.numel() < 2 or bool((idx[1:] > idx[:-1]).all()):
        return idx, values
    grad = grad.coalesce()
    return grad._indices()[0], grad._values()


class RowSparseAdam(torch.optim.SparseAdam):
    """torch.optim.SparseAdam (same arguments, state and results) with its step on row indices."""

    @torch.no_grad()
    def step(self, closure=None):
        loss = None
        if closure is not None:
            with torch.enable_grad():
                loss = closure()
        for group in self.param_groups:
            beta1, beta2 = group["betas"]
            lr, eps = group["lr"], group["eps"]
            lr = float(lr) if torch.is_tensor(lr) else lr
            for p in group["params"]:
                if p.grad is None:
                    continue
                if not p.grad.is_sparse:
                    raise RuntimeError(
                        "RowSparseAdam does not support dense gradients, please consider Adam "
                        "instead"
                    )
                state = self.state[p]
                if len(state) == 0:
                    state["step"] = 0
                    state["exp_avg"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                    state["exp_avg_sq"] = torch.zeros_like(p, memory_format=torch.preserve_format)
                state["step"] += 1
                rows, grad = _rows(p.grad)
                if grad.numel() == 0:
                    continue
                if group.get("maximize", False):
                    grad = -grad
                self._update(p, rows, grad, state, beta1, beta2, lr, eps)
        return loss

    @staticmethod
    def _update(p, rows, grad, state, beta1, beta2, lr, eps) -> None:
        """SparseAdam's update (torch.optim._functional.sparse_adam) of rows (K,) of p, gradient
        grad (K, ...): old <- old + (1 - b) (new - old) for both moments, then the step."""
        exp_avg, exp_avg_sq = state["exp_avg"], state["exp_avg_sq"]
        old_avg = exp_avg.index_select(0, rows)
        avg_update = grad.sub(old_avg).mul_(1 - beta1)
        exp_avg.index_add_(0, rows, avg_update)
        old_sq = exp_avg_sq.index_select(0, rows)
        sq_update = grad.pow(2).sub_(old_sq).mul_(1 - beta2)
        exp_avg_sq.index_add_(0, rows, sq_update)
        numer = avg_update.add_(old_avg)
        denom = sq_update.add_(old_sq).sqrt_().add_(eps)
        step = state["step"]
        step_size = lr * math.sqrt(1 - beta2**step) / (1 - beta1**step)
        p.index_add_(0, rows, -step_size * numer.div_(denom))
