"""A lean fused AdamW step: ``opt.step()``'s kernel on its state, without its Python bookkeeping.

At batch 64 the bookkeeping of ``Optimizer.step`` (hooks, grouping, state lookups) is not small
beside a model step; :func:`lean_adamw_step` calls the same fused kernel on the same state
tensors (the same update, tested bitwise).  The native kernel's chunked learning loops need the
optimiser in this form too (one parameter per group, shared hyperparameters).
"""

from __future__ import annotations

import torch


def lean_adamw_applies(opt: torch.optim.Optimizer) -> bool:
    """True if :func:`lean_adamw_step` may replace ``opt.step()``: a fused AdamW, one
    parameter per group, every group with the same hyperparameters, no amsgrad/maximize."""
    if not isinstance(opt, torch.optim.AdamW):
        return False
    keys = ("lr", "betas", "eps", "weight_decay", "amsgrad", "maximize", "fused")
    g0 = opt.param_groups[0]
    return (bool(g0.get("fused")) and not g0["amsgrad"] and not g0["maximize"]
            and all(len(g["params"]) == 1 and all(g[k] == g0[k] for k in keys) for g in opt.param_groups))


def lean_adamw_step(opt: torch.optim.AdamW) -> None:
    """Exactly ``opt.step()`` (the same fused kernel on the same state tensors) without the
    Python bookkeeping of ``Optimizer.step``.  Falls back to ``opt.step()`` until the
    optimiser's state exists (its first step creates it)."""
    ps = [g["params"][0] for g in opt.param_groups]
    state = [opt.state.get(p) for p in ps]
    if not all(state):
        opt.step()
        return
    g0 = opt.param_groups[0]
    steps = [s["step"] for s in state]
    torch._foreach_add_(steps, 1)
    torch._fused_adamw_(ps, [p.grad for p in ps], [s["exp_avg"] for s in state], [s["exp_avg_sq"] for s in state],
                        [], steps, amsgrad=False, lr=g0["lr"], beta1=g0["betas"][0], beta2=g0["betas"][1],
                        weight_decay=g0["weight_decay"], eps=g0["eps"], maximize=False)
