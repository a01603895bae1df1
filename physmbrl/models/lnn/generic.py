"""The LNN's acceleration for any torch callables q -> L(q), q -> V(q), by ``torch.func.jvp``.

The textbook formulas applied literally, each derivative one forward-mode jvp per
coordinate.  Two uses: the path of an LNN given its own ``l_net`` / ``v_net`` (a known L, V
or other networks), and the test oracle of the hand-derived fast path, with which it shares
no formula.  Forward mode needs no autograd graph, so this also runs under ``no_grad``.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import Tensor


def directional_derivatives(fn: Callable[[Tensor], Tensor], q: Tensor) -> list[Tensor]:
    """[d fn(q) / d q_k for k in range(n)] by forward mode, one jvp per coordinate.

    ``fn`` maps a batch (B, n) row-wise to (B, ...); the tangent e_k is the same for every
    row, so each jvp gives the per-sample partial derivative.
    """
    n = q.shape[-1]
    out = []
    for k in range(n):
        e = torch.zeros_like(q)
        e[..., k] = 1.0
        out.append(torch.func.jvp(fn, (q,), (e,))[1])
    return out


def mass_matrix_coriolis_generic(L_fn: Callable[[Tensor], Tensor], q: Tensor, v: Tensor
                                 ) -> tuple[Tensor, Tensor]:
    """M(q) = L L^T and C(q, v) v = (d(M v)/dq) v - 1/2 d(v^T M v)/dq, literally."""
    def M_fn(qq):
        L = L_fn(qq)
        return L @ L.transpose(-1, -2)

    def Mv_fn(qq):
        return (M_fn(qq) @ v.unsqueeze(-1)).squeeze(-1)

    def vMv_fn(qq):
        return (v * Mv_fn(qq)).sum(-1)

    M = M_fn(q)
    dMv = torch.stack(directional_derivatives(Mv_fn, q), dim=-1)  # (B, n, n): [.., i, k]
    dvMv = torch.stack(directional_derivatives(vMv_fn, q), dim=-1)  # (B, n)
    Cv = (dMv @ v.unsqueeze(-1)).squeeze(-1) - 0.5 * dvMv
    return M, Cv


def acceleration_generic(L_fn: Callable[[Tensor], Tensor], V_fn: Callable[[Tensor], Tensor],
                         q: Tensor, v: Tensor, tau: Tensor) -> Tensor:
    """q'' = M^{-1}(tau - C v - dV/dq) for arbitrary torch callables q -> L(q), q -> V(q).

    ``L_fn``: (B, n) -> (B, n, n) (any square matrix; M = L L^T), ``V_fn``: (B, n) -> (B,)
    or (B, 1).  The solve by ``torch.linalg.solve`` (not a Cholesky solve: L need not be
    triangular here).
    """
    M, Cv = mass_matrix_coriolis_generic(L_fn, q, v)

    def V_flat(qq):
        return V_fn(qq).reshape(qq.shape[:-1])

    dV = torch.stack(directional_derivatives(V_flat, q), dim=-1)
    return torch.linalg.solve(M, (tau - Cv - dV).unsqueeze(-1)).squeeze(-1)
