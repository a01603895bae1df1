"""Standard Lyapunov exponents by the variational method, for ODEs and discrete maps.

This module holds the method on plain callables (numpy arrays, optionally a torch policy);
everything about physmbrl Systems, tasks and episodes - the finite-time MLE under a policy,
the goal rule, the System's exact tangent map - is in :mod:`physmbrl.analysis.finite_time`,
which builds on this one.  The split keeps the method importable and testable against
closed forms (Lorenz, linear systems, the damped pendulum) without Pinocchio or a task.

The Lyapunov exponent of a separation vector u is ``lambda = (1/t) log(|u_t| / |u_0|)``.
Everything here follows the variational method (Skokos 2010, "The Lyapunov
characteristic exponents and their computation", Lect. Notes Phys. 790):

1. Evolve the state s and one tangent vector u (or k orthonormal ones) *jointly*: for an
   ODE ``ds/dt = f(s)`` the tangent obeys the variational equation ``du/dt = (df/ds)(s) u``;
   for a discrete map ``s' = Phi(s)`` it is ``u' = (dPhi/ds)(s) u``.
2. Every ``renorm_every`` steps, renormalise: ``g = |u|``, ``u <- u / g`` (for k vectors,
   ``U = Q R`` by QR and ``U <- Q``, ``g_i = |R_ii|`` - Benettin et al. 1980).
3. The running estimate after time t is ``sum(log g) / t``; for the standard MLE it is
   integrated until it stops changing (``tol`` over a ``window``) or until ``t_max``.

Integrating the joint system (s, U) with classic RK4 gives *exactly* the tangent map of
the RK4 step, ``U_next = (d RK4_step / ds) U``: the discrete and continuous views agree.

**Forced systems.**  For ``ds/dt = f(s, a)``, ``a = pi(s)``, the variational equation is
``du/dt = (df/ds + df/da . da/ds) u`` (the paper's eq. for the finite-time MLE;
:func:`closed_loop_ode`).  With the action held constant over a step of length h (zero-order
hold, as physmbrl's simulator does) the closed loop is the map ``s_{k+1} = Phi(s_k, pi(s_k))``
and its tangent map is ``dPhi/ds + dPhi/da . da/ds`` (:func:`zoh_tangent_step`).  In both,
``da/ds`` comes from torch autodiff through the policy (:func:`policy_jacobian`), which is
why that function lives here and not with the Systems.

The System-level estimators (``GoalRule``, ``FiniteTimeMLE``, ``finite_time_mle``,
``system_lyapunov``) live in :mod:`physmbrl.analysis.finite_time`, which builds on this module.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import ShapeError

Array = np.ndarray


# ---------------------------------------------------------------------------------------
# results
# ---------------------------------------------------------------------------------------
@dataclass
class LyapunovResult:
    """Lyapunov exponents of one or several trajectories (a batch B).

    exponents : (k,) the exponents averaged over the batch, in descending order.
    per_trajectory : (B, k) the exponents of each trajectory.
    times : (R,) elapsed time (after the transient) at each renormalisation.
    running : (R, B, k) the running estimates at those times.
    converged : whether the running estimate met the tolerance before t_max (standard MLE).
    """

    exponents: Array
    per_trajectory: Array
    times: Array
    running: Array
    converged: bool = False

    @property
    def mle(self) -> float:
        """The maximal exponent (mean over the batch)."""
        return float(self.exponents[0])


# ---------------------------------------------------------------------------------------
# the tangent-space loop shared by every variant
# ---------------------------------------------------------------------------------------
def _orthonormal_start(rng: np.random.Generator, B: int, d: int, k: int) -> Array:
    U = rng.standard_normal((B, d, k))
    Q, _ = np.linalg.qr(U)
    return Q


def _renormalise(U: Array) -> tuple[Array, Array]:
    """U (B, d, k) -> (orthonormal U, log growth (B, k))."""
    if U.shape[2] == 1:
        g = np.linalg.norm(U[:, :, 0], axis=1)
        if np.any(g <= 0) or not np.all(np.isfinite(g)):
            raise FloatingPointError("a tangent vector collapsed to zero or became non-finite; "
                                     "renormalise more often (smaller renorm_every)")
        return U / g[:, None, None], np.log(g)[:, None]
    Q, R = np.linalg.qr(U)
    diag = np.abs(np.diagonal(R, axis1=1, axis2=2))
    if np.any(diag <= 0) or not np.all(np.isfinite(diag)):
        raise FloatingPointError("the tangent vectors became degenerate or non-finite; "
                                 "renormalise more often (smaller renorm_every)")
    return Q, np.log(diag)


def _check_batch(s0, what="s0") -> tuple[Array, bool]:
    s = np.array(s0, dtype=float)
    single = s.ndim == 1
    if single:
        s = s[None]
    if s.ndim != 2:
        raise ShapeError(f"{what} must have shape (d,) or (B, d), got {np.shape(s0)}")
    if not np.all(np.isfinite(s)):
        raise ValueError(f"{what} contains NaN or inf")
    return s, single


def map_lyapunov(step: Callable[[Array, Array], tuple[Array, Array]], s0, dt: float, n_steps: int, *,
                 k: int = 1, transient_steps: int = 0, renorm_every: int = 1, tol: float | None = None,
                 window_steps: int | None = None, seed: int = 0, progress: bool = False,
                 desc: str = "Lyapunov") -> LyapunovResult:
    """Lyapunov exponents of a discrete map with its tangent map (the core of every variant).

    Parameters
    ----------
    step : ``step(S, U) -> (S_next, U_next)`` advances states S (B, d) by one step of length
        ``dt`` and tangent vectors U (B, d, k) by the tangent map at S.
    s0 : (d,) or (B, d) initial state(s).
    dt : time per step (exponents are per unit time).
    n_steps : maximum number of counted steps (after the transient).
    k : number of exponents (1 = the MLE; d = the full spectrum by repeated QR).
    transient_steps : steps run first, state and tangent, without counting (so the tangent
        aligns with the dominant direction and the state reaches its attractor).
    renorm_every : renormalise (QR) every this many steps.
    tol, window_steps : stop once the batch-mean leading estimate changed by less than
        ``tol`` over the last ``window_steps`` steps (checked every window); None = run all.
    """
    S, _ = _check_batch(s0)
    B, d = S.shape
    if not 1 <= k <= d:
        raise ValueError(f"k must be between 1 and the state dimension {d}, got {k}")
    if n_steps < 1 or renorm_every < 1:
        raise ValueError("n_steps and renorm_every must be at least 1")
    rng = np.random.default_rng(seed)
    U = _orthonormal_start(rng, B, d, k)
    for i in range(transient_steps):
        S, U = step(S, U)
        if (i + 1) % renorm_every == 0:
            U, _ = _renormalise(U)
    U, _ = _renormalise(U)
    window = window_steps or max(renorm_every, n_steps // 20)
    times, running = [], []
    total = np.zeros((B, k))
    converged = False
    bar = _progress(n_steps, desc) if progress else None
    last_check, last_value = 0, None
    for i in range(1, n_steps + 1):
        S, U = step(S, U)
        if i % renorm_every == 0 or i == n_steps:
            U, logg = _renormalise(U)
            total += logg
            times.append(i * dt)
            running.append(total / (i * dt))
        if bar is not None:
            bar.update(1)
        if tol is not None and i - last_check >= window and i % renorm_every == 0:
            value = float(np.mean(running[-1][:, 0]))
            if last_value is not None and abs(value - last_value) < tol:
                converged = True
                break
            last_check, last_value = i, value
    if bar is not None:
        bar.close()
    running = np.array(running)
    per = running[-1]
    order = np.argsort(-per.mean(axis=0))
    return LyapunovResult(per.mean(axis=0)[order], per[:, order], np.array(times), running[:, :, order],
                          converged)


def _progress(total: int, desc: str):
    from tqdm import tqdm
    return tqdm(total=total, desc=desc, unit="step", leave=False, mininterval=0.5)


# ---------------------------------------------------------------------------------------
# ODEs given f and its Jacobian
# ---------------------------------------------------------------------------------------
def rk4_tangent_step(f: Callable[[Array], Array], jac: Callable[[Array], Array], h: float):
    """The joint RK4 step of (s, U) for ds/dt = f(s), dU/dt = jac(s) U (batched).

    ``f(S)`` maps (B, d) -> (B, d) and ``jac(S)`` maps (B, d) -> (B, d, d).  U_next equals the
    exact derivative of the RK4 step applied to U.
    """
    def step(S, U):
        k1, K1 = f(S), jac(S) @ U
        S2, U2 = S + 0.5 * h * k1, U + 0.5 * h * K1
        k2, K2 = f(S2), jac(S2) @ U2
        S3, U3 = S + 0.5 * h * k2, U + 0.5 * h * K2
        k3, K3 = f(S3), jac(S3) @ U3
        S4, U4 = S + h * k3, U + h * K3
        k4, K4 = f(S4), jac(S4) @ U4
        return (S + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4),
                U + (h / 6.0) * (K1 + 2 * K2 + 2 * K3 + K4))
    return step


def ode_lyapunov(f, jac, s0, dt: float, t_max: float, *, k: int = 1, t_transient: float = 0.0,
                 renorm_every: int = 1, tol: float | None = None, window: float | None = None,
                 seed: int = 0, progress: bool = False) -> LyapunovResult:
    """Standard Lyapunov exponents of ds/dt = f(s) (RK4 on the system and its variational eq.).

    ``f`` and ``jac`` must be vectorised over a leading batch axis ((B, d) -> (B, d) and
    (B, d, d)); ``s0`` may be one state or a batch (the result averages the batch).
    Integrates ``t_transient`` first without counting, then up to ``t_max``, stopping early
    when the estimate changes by less than ``tol`` over ``window`` time units.
    """
    n_steps = int(round(t_max / dt))
    return map_lyapunov(rk4_tangent_step(f, jac, dt), s0, dt, n_steps, k=k,
                        transient_steps=int(round(t_transient / dt)), renorm_every=renorm_every,
                        tol=tol, window_steps=None if window is None else max(1, int(round(window / dt))),
                        seed=seed, progress=progress)


def closed_loop_ode(f, df_ds, df_da, policy, obs=None):
    """ds/dt = f(s, pi(s)) and its Jacobian df/ds + df/da . da/ds, the policy applied continuously.

    f(S, A) -> (B, d); df_ds(S, A) -> (B, d, d); df_da(S, A) -> (B, d, m); ``policy`` a torch
    callable on observations (``obs(S)``, a torch map of the state, default the identity).
    Returns (f_cl, jac_cl) for :func:`ode_lyapunov`.
    """
    def f_cl(S):
        A, _ = policy_jacobian(policy, S, obs, need_jacobian=False)
        return f(S, A)

    def jac_cl(S):
        A, dA = policy_jacobian(policy, S, obs)
        return df_ds(S, A) + df_da(S, A) @ dA
    return f_cl, jac_cl


def zoh_tangent_step(f, df_ds, df_da, policy, h: float, obs=None, integrator: str = "rk4",
                     clip: float | None = None):
    """The closed-loop map s_{k+1} = Phi(s_k, pi(s_k)), action held over the step, and its tangent.

    Phi is one step of ``integrator`` (classic RK4 or Ralston RK2) of ds/dt = f(s, a) with a
    constant; the tangent map is dPhi/ds + dPhi/da . da/ds with dPhi/ds, dPhi/da by the chain
    rule through the stages.  ``clip`` clips actions to [-clip, clip] (da/ds = 0 where clipped).
    """
    from ..physics.integrators import butcher_tableau
    Ab, b = butcher_tableau(integrator)

    def step(S, U):
        A, dA = policy_jacobian(policy, S, obs)
        if clip is not None:
            inside = np.abs(A) <= clip
            A = np.clip(A, -clip, clip)
            dA = dA * inside[:, :, None]
        Sn, Ps, Pa = rk_step_jacobians(f, df_ds, df_da, S, A, h, Ab, b)
        return Sn, (Ps + Pa @ dA) @ U
    return step


def rk_step_jacobians(f, df_ds, df_da, S, A, h, Ab, b):
    """An explicit Runge-Kutta step (tableau Ab, b) of ds/dt = f(s, a), a constant, and its Jacobians
    (:func:`physmbrl.physics.integrators.rk_step_jacobians` with f, df_ds, df_da at the action A)."""
    from ..physics.integrators import rk_step_jacobians as chain

    def stage(si):
        J, F = df_ds(si, A), df_da(si, A)
        return f(si, A), J, F
    return chain(stage, S, A.shape[1], h, Ab, b)


# ---------------------------------------------------------------------------------------
# policies: actions and da/ds by torch autodiff
# ---------------------------------------------------------------------------------------
def policy_jacobian(policy, S: Array, obs=None, need_jacobian: bool = True) -> tuple[Array, Array | None]:
    """Actions a = policy(obs(s)) (B, m) and da/ds (B, m, d) by reverse-mode autodiff.

    ``policy`` maps a torch tensor of observations (B, obs_dim) to actions (B, m) and must be
    deterministic and differentiable; it is evaluated in its own parameters' dtype (float32
    actors are fine).  ``obs`` maps a float64 torch tensor of states (B, d) to observations
    (default: the identity).  Rows are independent, so m backward passes of the summed
    outputs give every row's Jacobian.
    """
    import torch
    dtype = _policy_dtype(policy)
    St = torch.as_tensor(np.asarray(S, dtype=float), dtype=torch.float64).requires_grad_(need_jacobian)
    with torch.enable_grad() if need_jacobian else torch.no_grad():
        o = St if obs is None else obs(St)
        a = policy(o.to(dtype))
        if isinstance(a, (tuple, list)):
            raise TypeError("the policy must return one tensor of actions (B, m); wrap a stochastic "
                            "actor so that it returns its deterministic (mean, squashed) action")
        if a.ndim != 2 or a.shape[0] != St.shape[0]:
            raise ShapeError(f"the policy must map (B, obs_dim) to (B, m); got output shape {tuple(a.shape)} "
                             f"for input {tuple(o.shape)}")
        A = a.detach().to(torch.float64).numpy().copy()
        if not need_jacobian:
            return A, None
        m = a.shape[1]
        rows = []
        for j in range(m):
            (g,) = torch.autograd.grad(a[:, j].sum(), St, retain_graph=j < m - 1, allow_unused=True)
            rows.append(torch.zeros_like(St) if g is None else g)
        dA = torch.stack(rows, dim=1).to(torch.float64).numpy() if m else np.zeros((St.shape[0], 0, St.shape[1]))
    if not np.all(np.isfinite(A)):
        raise ValueError("the policy returned NaN or inf actions")
    return A, dA


def _policy_dtype(policy):
    import torch
    if isinstance(policy, torch.nn.Module):
        for p in policy.parameters():
            return p.dtype
    return torch.float64




# ---------------------------------------------------------------------------------------
# reference ODEs (used by the tests and the docs)
# ---------------------------------------------------------------------------------------
def lorenz(sigma: float = 10.0, rho: float = 28.0, beta: float = 8.0 / 3.0):
    """(f, jac) of the Lorenz system, vectorised over a leading batch axis."""
    def f(S):
        x, y, z = S[:, 0], S[:, 1], S[:, 2]
        return np.stack([sigma * (y - x), x * (rho - z) - y, x * y - beta * z], axis=1)

    def jac(S):
        x, y, z = S[:, 0], S[:, 1], S[:, 2]
        J = np.zeros((len(S), 3, 3))
        J[:, 0, 0], J[:, 0, 1] = -sigma, sigma
        J[:, 1, 0], J[:, 1, 1], J[:, 1, 2] = rho - z, -1.0, -x
        J[:, 2, 0], J[:, 2, 1], J[:, 2, 2] = y, x, -beta
        return J
    return f, jac


def linear(A):
    """(f, jac) of ds/dt = A s."""
    A = np.asarray(A, float)
    return (lambda S: S @ A.T), (lambda S: np.broadcast_to(A, (len(S),) + A.shape))


def damped_pendulum(g_over_l: float = 9.8, damping: float = 0.5):
    """(f, jac) of theta'' = -(g/l) sin(theta) - c theta'  (theta = 0 hanging down)."""
    def f(S):
        return np.stack([S[:, 1], -g_over_l * np.sin(S[:, 0]) - damping * S[:, 1]], axis=1)

    def jac(S):
        J = np.zeros((len(S), 2, 2))
        J[:, 0, 1] = 1.0
        J[:, 1, 0] = -g_over_l * np.cos(S[:, 0])
        J[:, 1, 1] = -damping
        return J
    return f, jac

