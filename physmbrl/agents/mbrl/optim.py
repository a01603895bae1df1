"""One flat parameter buffer per network.

At batch 64 a learning step is dominated by per-tensor overhead, not arithmetic: with each
network's parameters in one contiguous buffer, gradient clipping and AdamW are a handful of
ops per network instead of a few per parameter tensor.  It gives the same update as the
stock ``clip_grad_norm_`` and ``AdamW.step()`` over the separate tensors (tested bitwise).
"""

from __future__ import annotations

import torch
from torch import nn


class FlatParams:
    """Re-points a network's parameters into one contiguous buffer, and their gradients into another.

    The module keeps working as before (its parameters are views of ``param``); the optimiser
    sees one tensor per network, so clipping the network's gradient norm and the AdamW update
    cost a handful of ops instead of a few per parameter tensor.  The update is the same as
    AdamW / ``clip_grad_norm_`` over the separate tensors.  Gradients must be zeroed with
    :meth:`zero_grad` (never ``set_to_none``, which would detach the views).
    """

    def __init__(self, module: nn.Module, exclude: set[str] = frozenset()):
        # Parameters that never receive a gradient (``exclude``, e.g. the LNN's V-net output
        # bias: only dV/dq matters) stay outside: AdamW skips a parameter whose grad is None,
        # so they must not get a zero gradient (and weight decay) here.
        params = [p for name, p in module.named_parameters() if name not in exclude]
        self.excluded = sorted(exclude)
        n = sum(p.numel() for p in params)
        dtype, device = params[0].dtype, params[0].device  # the network's: on whatever device it lives
        self.param = nn.Parameter(torch.zeros(n, dtype=dtype, device=device))
        self.param.grad = torch.zeros(n, dtype=dtype, device=device)
        o = 0
        with torch.no_grad():
            for p in params:
                k = p.numel()
                self.param[o:o + k].copy_(p.reshape(-1))
                p.data = self.param.data[o:o + k].view_as(p)
                p.grad = self.param.grad[o:o + k].view_as(p)
                o += k

    def zero_grad(self) -> None:
        self.param.grad.zero_()

    def clip_grad_norm_(self, max_norm: float) -> torch.Tensor:
        """As ``torch.nn.utils.clip_grad_norm_``: scale by min(1, max_norm / (norm + 1e-6))."""
        g = self.param.grad
        norm = torch.linalg.vector_norm(g)
        g.mul_(torch.clamp(max_norm / (norm + 1e-6), max=1.0))
        return norm

