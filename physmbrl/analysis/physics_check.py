"""Is a learned Lagrangian model's physics right?  M(q) and dV/dq against Pinocchio, and a
DLNN's learned damping against the URDF's.

A low held-out one-step error does not show it: a model can fit the transitions it saw with a
wrong mass matrix elsewhere.  This compares the learned M(q) and dV/dq with Pinocchio's CRBA
and generalised gravity at configurations drawn uniformly over the configuration space
(revolute joints over [-pi, pi), prismatic joints over the task's rail, +-2 m).

Errors, per configuration:
- M: ||M_hat - M||_F / ||M||_F;
- dV/dq: ||g_hat - g|| / rms(||g||), normalised by the root mean square of the true gradient's
  norm over the sample (g vanishes at the upright and hanging poses, where a per-sample ratio
  would be meaningless).
Reported as median and 90th percentile.
"""

from __future__ import annotations

import numpy as np

CART_RANGE = 2.0


def configurations(system, n: int, seed: int = 0) -> np.ndarray:
    """(n, system.n) configurations, uniform over the configuration space."""
    rng = np.random.default_rng(seed)
    q = np.zeros((n, system.n))
    q[:, system.revolute_idx] = rng.uniform(-np.pi, np.pi, (n, len(system.revolute_idx)))
    q[:, system.prismatic_idx] = rng.uniform(-CART_RANGE, CART_RANGE, (n, len(system.prismatic_idx)))
    return q


def physics_errors(model, system, n: int = 1000, seed: int = 0) -> dict:
    """Median and p90 of the learned model's M(q) and dV/dq errors (module docstring); the
    model needs ``mass_matrix(q)`` and ``potential_grad(q)`` (the LNN and DLNN have them)."""
    import torch

    if not (hasattr(model, "mass_matrix") and hasattr(model, "potential_grad")):
        raise ValueError(f"{type(model).__name__} has no mass matrix or potential: only Lagrangian models do")
    q = configurations(system, n, seed)
    M = np.stack([system.mass_matrix(x) for x in q])
    g = np.stack([system.gravity_vector(x) for x in q])
    dtype = next(model.parameters()).dtype
    qt = torch.as_tensor(q, dtype=dtype)
    with torch.no_grad():
        M_hat = model.mass_matrix(qt).double().numpy()
    g_hat = model.potential_grad(qt).detach().double().numpy()
    m_err = np.linalg.norm(M_hat - M, axis=(1, 2)) / np.linalg.norm(M, axis=(1, 2))
    scale = np.sqrt(np.mean(np.sum(g * g, axis=1)))
    g_err = np.linalg.norm(g_hat - g, axis=1) / scale if scale > 0 else np.full(n, np.nan)
    return {"mass_matrix_median": float(np.median(m_err)), "mass_matrix_p90": float(np.percentile(m_err, 90)),
            "potential_grad_median": float(np.median(g_err)), "potential_grad_p90": float(np.percentile(g_err, 90)),
            "configurations": n}


def dissipation_errors(model, system, n: int = 1000, seed: int = 0) -> dict:
    """Did a DLNN identify the joints' viscous damping?  Its learned D(q) against the URDF's
    diag(d) at ``n`` uniform configurations: per joint the mean learned D_ii and its relative
    error against d_i (joints with d_i > 0), ``damping_error``: the largest of those;
    ``dissipation_matrix_median``: the median of ||D_hat(q) - diag(d)||_F / ||diag(d)||_F.
    The model needs ``dissipation_matrix(q)`` (the DLNN has it) and the system damping."""
    import torch

    if not hasattr(model, "dissipation_matrix"):
        raise ValueError(f"{type(model).__name__} learns no dissipation: only the DLNN does")
    d = np.asarray(system.friction.damping, dtype=float)
    if not (d > 0).any():
        raise ValueError(f"{system.name}: no joint has viscous damping to identify")
    q = configurations(system, n, seed)
    dtype = next(model.parameters()).dtype
    with torch.no_grad():
        D = model.dissipation_matrix(torch.as_tensor(q, dtype=dtype)).double().numpy()
    learned = np.diagonal(D, axis1=1, axis2=2).mean(0)
    damped = d > 0
    rel = np.abs(learned[damped] - d[damped]) / d[damped]
    frob = np.linalg.norm(D - np.diag(d), axis=(1, 2)) / np.linalg.norm(np.diag(d))
    return {"damping_true": d.tolist(), "damping_learned": learned.tolist(), "damping_error": float(rel.max()),
            "dissipation_matrix_median": float(np.median(frob)), "configurations": n}
