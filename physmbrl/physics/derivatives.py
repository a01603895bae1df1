"""Exact Jacobians of the true dynamics and of its discrete steps, from Pinocchio.

The continuous dynamics in minimal coordinates, with state ``s = (q, v)`` (2n,) and action
``a`` (m = ``system.n_actuators``), is

    f(s, a) = (v, qdd),   qdd = ABA(q, v, tau),   tau = B a,   B = system.actuation_matrix.

``pin.computeABADerivatives`` gives ``dqdd/dq``, ``dqdd/dv`` and ``dqdd/dtau = M^-1``
analytically (Carpentier & Mansard 2018), so

    df/ds = [[0, I], [dqdd/dq, dqdd/dv]],   df/da = [[0], [M^-1 B]].

The action scaling and the zero torque on passive joints are in ``B``.  Joint friction
(:mod:`physmbrl.physics.friction`) adds ``tau_friction(v)`` (diagonal in v) to the torque, so by the
chain rule ``dqdd/dv`` gains ``M^-1 diag(d tau_friction / dv)``, with ABA's derivatives taken
at the total torque ``B a + tau_friction(v)``.  The actions are
**not clipped** here: the Jacobians are those of the unclipped map ``a -> B a`` (the
environment clips to [-1, 1] before applying; inside the box the two coincide).

The discrete steps (classic RK4 and Ralston RK2, exactly as :class:`physmbrl.physics.sim.Simulator`
integrates them; Butcher tableaux in :mod:`physmbrl.physics.integrators`) are differentiated by the
chain rule through their stages (:func:`physmbrl.physics.integrators.rk_step_jacobians`): with stage
states ``s_i = s + h sum_j A_ij k_j`` and slopes ``k_i = f(s_i, a)``,

    dk_i/ds = J_i (I + h sum_j A_ij dk_j/ds),   dk_i/da = J_i h sum_j A_ij dk_j/da + F_i,
    ds'/ds  = I + h sum_i b_i dk_i/ds,          ds'/da  = h sum_i b_i dk_i/da,

with ``J_i, F_i`` the Jacobians of f at stage i.  Wrapping the angles to [-pi, pi) after a
step is a translation by a multiple of 2 pi and does not change the Jacobians, so the state
returned here is the *unwrapped* one.

Continuous joints (Pinocchio stores ``(cos q, sin q)``) are handled in physmbrl's minimal
angle coordinates: Pinocchio differentiates in its tangent space, whose coordinate for such
a joint is exactly the angle increment, so ``ddq_dq`` is already the derivative with respect
to the angle.

Everything accepts one state (s (2n,), a (m,)) or a batch (s (B, 2n), a (B, m)); batches
loop over Pinocchio calls from Python (about 10 us per state and stage) and do the chain
rule vectorised.  For very large batches of *step* Jacobians,
``physmbrl.physics.symbolic.compile_step(system, integrator).jacobians(s, a)`` (CasADi AD, compiled;
equal to these to 1e-9 in the tests) is faster: 8x (cart3pole) to 40x (acrobot) for RK4
at batch 1000 on the development machine.  These are the inputs of the forced variational
equation of the Lyapunov analysis (``physmbrl.analysis``).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ..errors import ShapeError
from .friction import DEFAULT_COULOMB_SMOOTHING, check_smoothing
from .integrators import butcher_tableau, rk_step_jacobians
from .system import System


def _as_batch(system: System, s, a) -> tuple[np.ndarray, np.ndarray, bool]:
    """Validate shapes; return (S (B, 2n), A (B, m), was_single)."""
    n, m = system.n, system.n_actuators
    s = np.asarray(s, dtype=float)
    a = np.asarray(a, dtype=float)
    single = s.ndim == 1
    if single:
        s, a = s[None], a[None]
    if s.ndim != 2 or s.shape[1] != 2 * n:
        raise ShapeError(f"{system.name}: state s must have shape (2n,) or (B, 2n) with 2n = {2 * n} "
                         f"(q then v), got {s.shape if not single else s.shape[1:]}")
    if a.ndim != 2 or a.shape != (s.shape[0], m):
        raise ShapeError(f"{system.name}: action a must have shape ({m},) or (B, {m}) matching s, "
                         f"got {a.shape if not single else a.shape[1:]}")
    return s, a, single


def dynamics_jacobians(system: System, s, a, coulomb_smoothing: float = DEFAULT_COULOMB_SMOOTHING):
    """The continuous dynamics f(s, a) = (v, qdd) and its exact Jacobians.

    Parameters
    ----------
    system : the System (its model, actuation matrix and gravity).
    s : state(s) ``concat(q, v)``, shape (2n,) or (B, 2n); q in minimal coordinates.
    a : action(s) in [-1, 1]^m (not clipped here), shape (m,) or (B, m).
    coulomb_smoothing : eps of the smoothed Coulomb friction f tanh(v / eps) (no effect on a
        system without Coulomb friction).

    Returns
    -------
    f : (2n,) or (B, 2n)
    df_ds : (2n, 2n) or (B, 2n, 2n)
    df_da : (2n, m) or (B, 2n, m)
    """
    S, Aa, single = _as_batch(system, s, a)
    f, J, F = _dynamics_jacobians_batch(system, S, Aa @ system.actuation_matrix.T, check_smoothing(coulomb_smoothing))
    if single:
        return f[0], J[0], F[0]
    return f, J, F


def _dynamics_jacobians_batch(system: System, S: np.ndarray, TAU: np.ndarray, eps: float):
    """f, df/ds, df/da for a batch, torques already applied (TAU = A B^T), joint friction added."""
    n = system.n
    model, data = system.model, system.data
    Bmat = system.actuation_matrix
    nb = S.shape[0]
    Q, V = S[:, :n], S[:, n:]
    QP = system.to_pinocchio(Q)
    friction = system.friction.any
    if friction:
        TAU = TAU + system.friction.torque(V, eps)
        dtf_dv = system.friction.torque_derivative(V, eps)  # (B, n): the diagonal of d tau_f / dv
    f = np.empty((nb, 2 * n))
    J = np.zeros((nb, 2 * n, 2 * n))
    F = np.zeros((nb, 2 * n, Bmat.shape[1]))
    f[:, :n] = V
    J[:, :n, n:] = np.eye(n)
    for k in range(nb):
        ddq_dq, ddq_dv, minv = pin.computeABADerivatives(model, data, QP[k], V[k], TAU[k])
        f[k, n:] = data.ddq
        J[k, n:, :n] = ddq_dq
        J[k, n:, n:] = ddq_dv + minv * dtf_dv[k] if friction else ddq_dv
        F[k, n:] = minv @ Bmat
    return f, J, F


def step_jacobians(system: System, s, a, integrator: str = "rk4", dt: float | None = None,
                   coulomb_smoothing: float = DEFAULT_COULOMB_SMOOTHING):
    """One integrator step and its exact Jacobians by the chain rule through the stages.

    Parameters
    ----------
    system, s, a : as :func:`dynamics_jacobians` (actions not clipped).
    integrator : ``"rk4"`` (classic, the simulator's default) or ``"rk2"`` (Ralston, alpha = 2/3).
    dt : step length; default ``system.dt``.
    coulomb_smoothing : as :func:`dynamics_jacobians`.

    Returns
    -------
    s_next : the state after the step, **unwrapped** (angles not mapped to [-pi, pi)),
        (2n,) or (B, 2n); equals :meth:`physmbrl.physics.sim.Simulator.step` up to the wrapping.
    ds_next_ds : (2n, 2n) or (B, 2n, 2n)
    ds_next_da : (2n, m) or (B, 2n, m)
    """
    A, b = butcher_tableau(integrator)
    h = float(dt if dt is not None else system.dt)
    S, Aa, single = _as_batch(system, s, a)
    TAU = Aa @ system.actuation_matrix.T
    eps = check_smoothing(coulomb_smoothing)
    s_next, ds_ds, ds_da = rk_step_jacobians(lambda si: _dynamics_jacobians_batch(system, si, TAU, eps),
                                             S, Aa.shape[1], h, A, b)
    if single:
        return s_next[0], ds_ds[0], ds_da[0]
    return s_next, ds_ds, ds_da
