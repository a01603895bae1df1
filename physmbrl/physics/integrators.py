"""The explicit Runge-Kutta schemes of physmbrl: classic RK4 and Ralston's RK2 (alpha = 2/3).

Every step in the package integrates a second-order system ``q'' = acc(q, v, tau)`` with
the torque held over the step (zero-order hold): the simulator (:mod:`physmbrl.physics.sim`, on
Pinocchio's ABA), the CasADi step (:mod:`physmbrl.physics.symbolic`, on its symbolic ABA) and the
Lagrangian network (on its learned dynamics).  :func:`rk4_step` and :func:`ralston_step`
are written once for all of them: they use only ``+``, ``-`` and ``*`` by Python floats on
``q``, ``v`` and the accelerations, so the same code runs on numpy arrays, torch tensors
and CasADi ``SX``.  The order of the floating-point operations is part of the contract
(the simulator's energy bookkeeping and the tests compare to the last bit): do not
"simplify" the expressions.

In first-order form, with ``s = (q, v)`` and slopes ``k_i = (v_i, a_i)``, the two steps are
the tableaux of :data:`BUTCHER_TABLEAUX`; the position stages only ever need the velocity
of the previous stage, so the second-order form evaluates ``acc`` and nothing else.
:func:`rk_step_jacobians` differentiates a tableau step of a first-order system by the
chain rule through its stages (the exact Jacobians of :mod:`physmbrl.physics.derivatives` and the
Lyapunov analysis).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

INTEGRATORS = ("rk4", "rk2")
RALSTON_ALPHA = 2.0 / 3.0


def check_integrator(integrator: str) -> str:
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
    return integrator


def rk4_step(acc: Callable, q, v, tau, h: float):
    """One classic RK4 step of q'' = acc(q, v, tau) over h; returns (q_next, v_next), unwrapped."""
    a1 = acc(q, v, tau)
    v2 = v + 0.5 * h * a1
    a2 = acc(q + 0.5 * h * v, v2, tau)
    v3 = v + 0.5 * h * a2
    a3 = acc(q + 0.5 * h * v2, v3, tau)
    v4 = v + h * a3
    a4 = acc(q + h * v3, v4, tau)
    q_next = q + (h / 6.0) * (v + 2.0 * (v2 + v3) + v4)
    v_next = v + (h / 6.0) * (a1 + 2.0 * (a2 + a3) + a4)
    return q_next, v_next


def ralston_step(acc: Callable, q, v, tau, h: float):
    """One Ralston RK2 step (second stage at alpha h, weights 1 - 1/(2 alpha), 1/(2 alpha) =
    1/4, 3/4): the RK2 scheme of minimal error bound; returns (q_next, v_next), unwrapped."""
    al = RALSTON_ALPHA
    a1 = acc(q, v, tau)
    v2 = v + al * h * a1
    a2 = acc(q + al * h * v, v2, tau)
    w2 = 1.0 / (2.0 * al)
    w1 = 1.0 - w2
    q_next = q + h * (w1 * v + w2 * v2)
    v_next = v + h * (w1 * a1 + w2 * a2)
    return q_next, v_next


STEPS = {"rk4": rk4_step, "rk2": ralston_step}


def rk_step(integrator: str, acc: Callable, q, v, tau, h: float):
    """:func:`rk4_step` (``"rk4"``) or :func:`ralston_step` (``"rk2"``)."""
    return STEPS[check_integrator(integrator)](acc, q, v, tau, h)


# Butcher tableaux (A, b) of the same two schemes, for code that needs the stages spelled out.
BUTCHER_TABLEAUX = {
    "rk4": (np.array([[0.0, 0.0, 0.0, 0.0],
                      [0.5, 0.0, 0.0, 0.0],
                      [0.0, 0.5, 0.0, 0.0],
                      [0.0, 0.0, 1.0, 0.0]]),
            np.array([1.0, 2.0, 2.0, 1.0]) / 6.0),
    "rk2": (np.array([[0.0, 0.0],
                      [RALSTON_ALPHA, 0.0]]),
            np.array([1.0 - 1.0 / (2.0 * RALSTON_ALPHA), 1.0 / (2.0 * RALSTON_ALPHA)])),
}


def butcher_tableau(integrator: str) -> tuple[np.ndarray, np.ndarray]:
    """(A, b) of ``"rk4"`` (classic) or ``"rk2"`` (Ralston, alpha = 2/3), as fresh copies."""
    A, b = BUTCHER_TABLEAUX[check_integrator(integrator)]
    return A.copy(), b.copy()


def rk_step_jacobians(stage: Callable, S: np.ndarray, m: int, h: float, A: np.ndarray, b: np.ndarray):
    """A tableau step (A, b) of ds/dt = f(s, a), a held constant, and its Jacobians, batched.

    ``stage(s_i) -> (f, df/ds, df/da)`` at a stage state (B, d), the action fixed by the
    caller; shapes (B, d), (B, d, d), (B, d, m).  With stage states
    ``s_i = s + h sum_j A_ij k_j`` and slopes ``k_i = f(s_i, a)``:

        dk_i/ds = J_i (I + h sum_j A_ij dk_j/ds),   dk_i/da = J_i h sum_j A_ij dk_j/da + F_i,
        ds'/ds  = I + h sum_i b_i dk_i/ds,          ds'/da  = h sum_i b_i dk_i/da.

    Returns (s_next (B, d), ds_next/ds (B, d, d), ds_next/da (B, d, m)).  ``s_next`` is the
    tableau's sum, equal to :func:`rk4_step` / :func:`ralston_step` up to rounding.
    """
    nb, d = S.shape
    eye = np.broadcast_to(np.eye(d), (nb, d, d))
    ks, dks, dka = [], [], []
    for i in range(len(b)):
        si, dsi, dai = S.copy(), eye.copy(), np.zeros((nb, d, m))
        for j in range(i):
            if A[i, j] != 0.0:
                si = si + h * A[i, j] * ks[j]
                dsi = dsi + h * A[i, j] * dks[j]
                dai = dai + h * A[i, j] * dka[j]
        fi, Ji, Fi = stage(si)
        ks.append(fi)
        dks.append(Ji @ dsi)
        dka.append(Ji @ dai + Fi)
    s_next = S + h * sum(bi * ki for bi, ki in zip(b, ks))
    return s_next, eye + h * sum(bi * x for bi, x in zip(b, dks)), h * sum(bi * x for bi, x in zip(b, dka))
