"""Lyapunov exponents: standard (unforced) and finite-time under a policy (forced).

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
``du/dt = (df/ds + df/da . da/ds) u`` (the paper's eq. for the finite-time MLE).  physmbrl's
simulator holds the action constant over a control step (zero-order hold), so the closed
loop is the map ``s_{k+1} = Phi(s_k, pi(s_k))`` and its tangent map is

    dPhi/ds + dPhi/da . da/ds,

with ``dPhi/ds``, ``dPhi/da`` the exact Jacobians of the simulator's RK4 (or RK2) step
(:func:`physmbrl.derivatives.step_jacobians`, from Pinocchio's analytic ABA derivatives) and
``da/ds = da/dobs . dobs/ds`` by torch autodiff through the deterministic actor and the
observation map ``s -> [x, cos q, sin q, v]``.  The simulator clips actions to [-1, 1]; the
clip is part of the map, so ``da/ds = 0`` for a clipped component.

**Finite-time MLE and "reaching the goal"** (:class:`GoalRule`).  An episode starts in the
task's initial state and runs under the policy for the task's episode length (1000 steps).
The goal is *reached at step t** when the task's ``upright`` reward term (the mean over
links of (1 + cos theta_i)/2) is at least ``upright`` (0.95) at every state
s_t*, s_t*+1, ..., s_t*+K-1, with ``K = ceil(hold_time / dt)`` (hold_time = 0.5 s): the links
get near upright and *stay* there, rather than swinging through.  t* >= 1 is the first such
step.  The finite-time MLE of the episode is the running estimate at time t* dt, i.e. the
log-growth of the tangent over steps 0..t*-1 divided by t* dt.  If the goal is never
reached (the K-step window must fit in the episode), the whole episode is used and the
episode is flagged ``reached = False``.  A passive system (no policy) hanging down never
reaches it: its finite-time MLE is over the whole episode.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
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


@dataclass
class GoalRule:
    """When an episode has "reached the goal" (see the module docstring).

    upright : threshold on the task's upright term, in (0, 1].
    hold_time : the term must stay at or above the threshold for K = ceil(hold_time/dt) states.
    """

    upright: float = 0.95
    hold_time: float = 0.5

    def hold_steps(self, dt: float) -> int:
        return max(1, int(math.ceil(self.hold_time / dt - 1e-9)))

    def goal_step(self, upright_terms: Array, dt: float) -> tuple[int, bool]:
        """(t*, reached) for one episode; ``upright_terms[t]`` is the term at state s_t, t = 0..T.

        t* is the first t >= 1 with ``upright_terms[t:t+K] >= upright`` (all K of them); if none,
        (T, False).
        """
        u = np.asarray(upright_terms) >= self.upright
        T = len(u) - 1
        K = self.hold_steps(dt)
        if T - K + 1 >= 1:
            # windows[t] = number of ok states in u[t:t+K]
            c = np.concatenate([[0], np.cumsum(u)])
            win = c[K:] - c[:-K]  # win[t] for t = 0..T-K+1
            ok = np.flatnonzero(win[1:] == K)
            if len(ok):
                return int(ok[0] + 1), True
        return T, False

    def describe(self) -> str:
        return (f"goal reached at the first step t >= 1 from which the upright term stays >= "
                f"{self.upright:g} for {self.hold_time:g} s; else the whole episode")


@dataclass
class FiniteTimeMLE:
    """Finite-time Lyapunov exponents of E episodes of a system under a policy.

    mle : (E,) finite-time MLE of each episode (up to its goal step).
    exponents : (E, k) the k leading finite-time exponents (k = 1 unless asked).
    reached : (E,) whether each episode reached the goal.
    goal_step : (E,) t* (the number of steps the estimate covers).
    running : (E, T) running MLE estimate after each step (NaN after t*).
    returns : (E,) episode returns (sum of task rewards over the whole episode).
    dt : the control step; ``goal`` : the rule used.
    whole_episode : (E,) the MLE over the whole episode, ignoring the goal (for comparison).
    """

    mle: Array
    exponents: Array
    reached: Array
    goal_step: Array
    running: Array
    returns: Array
    dt: float
    goal: GoalRule = field(default_factory=GoalRule)
    whole_episode: Array | None = None

    @property
    def mean(self) -> float:
        return float(np.mean(self.mle))

    @property
    def std(self) -> float:
        return float(np.std(self.mle))

    @property
    def solved_fraction(self) -> float:
        return float(np.mean(self.reached))

    def summary(self) -> str:
        return (f"finite-time MLE {self.mean:+.4f} +- {self.std:.4f} 1/s over {len(self.mle)} episodes; "
                f"goal reached in {int(self.reached.sum())}/{len(self.reached)} "
                f"(mean t* = {np.mean(self.goal_step) * self.dt:.2f} s); "
                f"mean return {np.mean(self.returns):.1f}")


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
    from ..derivatives import butcher_tableau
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
    """An explicit Runge-Kutta step (tableau Ab, b) of ds/dt = f(s, a), a constant, and its Jacobians."""
    B, d = S.shape
    m = A.shape[1]
    eye = np.broadcast_to(np.eye(d), (B, d, d))
    ks, dks, dka = [], [], []
    for i in range(len(b)):
        si, dsi, dai = S.copy(), eye.copy(), np.zeros((B, d, m))
        for j in range(i):
            if Ab[i, j] != 0.0:
                si = si + h * Ab[i, j] * ks[j]
                dsi = dsi + h * Ab[i, j] * dks[j]
                dai = dai + h * Ab[i, j] * dka[j]
        J, F = df_ds(si, A), df_da(si, A)
        ks.append(f(si, A))
        dks.append(J @ dsi)
        dka.append(J @ dai + F)
    Sn = S + h * sum(bi * ki for bi, ki in zip(b, ks))
    return Sn, eye + h * sum(bi * x for bi, x in zip(b, dks)), h * sum(bi * x for bi, x in zip(b, dka))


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


def observation_torch(system, S):
    """The task observation [x, (cos q_i, sin q_i) per revolute joint, v] of states S (B, 2n), in torch.

    The same map as :meth:`physmbrl.tasks.SwingUpTask.observation`, differentiable.
    """
    import torch
    n = system.n
    q, v = S[:, :n], S[:, n:]
    qr = q[:, system.revolute_idx]
    trig = torch.stack([torch.cos(qr), torch.sin(qr)], dim=-1).reshape(S.shape[0], -1)
    return torch.cat([q[:, system.prismatic_idx], trig, v], dim=-1)


# ---------------------------------------------------------------------------------------
# physmbrl Systems (Pinocchio's exact Jacobians, the simulator's integrator)
# ---------------------------------------------------------------------------------------
def _system_step(system, integrator: str, dt: float, policy=None, action=None):
    """Closed-loop (or passive / constant-action) simulator step with its exact tangent map."""
    from ..derivatives import step_jacobians
    m = system.n_actuators
    rev = system.revolute_idx
    obs = (lambda St: observation_torch(system, St))

    def step(S, U):
        B = S.shape[0]
        if policy is not None:
            A, dA = policy_jacobian(policy, S, obs)
            if A.shape[1] != m:
                raise ShapeError(f"{system.name}: the policy returns {A.shape[1]} actions, the system has "
                                 f"{m} actuators")
            inside = np.abs(A) <= 1.0
            A = np.clip(A, -1.0, 1.0)
            dA = dA * inside[:, :, None]
        else:
            A = np.zeros((B, m)) if action is None else np.broadcast_to(np.clip(action, -1, 1), (B, m)).astype(float)
            dA = None
        Sn, Ps, Pa = step_jacobians(system, S, A, integrator=integrator, dt=dt)
        J = Ps if dA is None else Ps + Pa @ dA
        if not np.all(np.isfinite(Sn)):
            from ..errors import SimulationError
            raise SimulationError(f"{system.name}: the state became non-finite")
        Sn = Sn.copy()
        Sn[:, rev] = np.mod(Sn[:, rev] + np.pi, 2 * np.pi) - np.pi  # as the simulator does
        return Sn, J @ U
    return step


def system_lyapunov(system, s0, t_max: float, *, k: int = 1, integrator: str = "rk4", dt: float | None = None,
                    policy=None, action=None, t_transient: float = 0.0, renorm_every: int = 1,
                    tol: float | None = None, window: float | None = None, seed: int = 0,
                    progress: bool = False) -> LyapunovResult:
    """Standard Lyapunov exponents of a physmbrl System: the simulator's step and its exact tangent map.

    s0 is ``concat(q, v)`` (2n,) or a batch (B, 2n).  Passive by default; ``action`` holds a
    constant action; ``policy`` (torch, obs -> action) closes the loop as in
    :func:`finite_time_mle`.  The tangent map is the derivative of the RK4 (or RK2) step of
    :class:`physmbrl.sim.Simulator`, from :func:`physmbrl.derivatives.step_jacobians`.
    """
    from ..env import load_system
    system = load_system(system)
    h = float(dt if dt is not None else system.dt)
    S, _ = _check_batch(s0)
    if S.shape[1] != 2 * system.n:
        raise ShapeError(f"{system.name}: s0 must have 2n = {2 * system.n} entries (q then v), got {S.shape[1]}")
    return map_lyapunov(_system_step(system, integrator, h, policy, action), S, h, int(round(t_max / h)), k=k,
                        transient_steps=int(round(t_transient / h)), renorm_every=renorm_every, tol=tol,
                        window_steps=None if window is None else max(1, int(round(window / h))), seed=seed,
                        progress=progress, desc=f"{system.name} Lyapunov")


def finite_time_mle(system, policy=None, *, task=None, episodes: int = 10, seed: int = 0, k: int = 1,
                    integrator: str = "rk4", goal: GoalRule | None = None, episode_length: int | None = None,
                    initial_states: tuple[Array, Array] | None = None, tangent0: Array | None = None,
                    progress: bool = False) -> FiniteTimeMLE:
    """Finite-time MLE of a System under a deterministic torch policy (obs -> action), per episode.

    All ``episodes`` run together as a batch, from the task's initial states (drawn with
    ``numpy.random.default_rng(seed)``, one ``task.initial_state`` per episode) or from
    ``initial_states = (Q, V)``.  Each step is the simulator's: clip, zero-order hold, RK4
    (or RK2), wrap; the tangent map is that step's exact derivative including the policy
    term (module docstring).  The tangent is renormalised every step and the log growths
    kept, so each episode's estimate is cut at its own goal step (:class:`GoalRule`).
    ``policy=None`` gives the passive (zero-action) finite-time MLE.  ``tangent0`` (E, 2n, k)
    sets the initial tangent vectors (default: random orthonormal, from the same rng).
    """
    from ..env import load_system
    from ..tasks import SwingUpTask
    system = load_system(system)
    task = task or SwingUpTask(system)
    goal = goal or GoalRule()
    T = int(episode_length or task.episode_length)
    dt = system.dt
    n = system.n
    d = 2 * n
    if not 1 <= k <= d:
        raise ValueError(f"k must be between 1 and 2n = {d}, got {k}")
    if episodes < 1:
        raise ValueError(f"episodes must be at least 1, got {episodes}")
    rng = np.random.default_rng(seed)
    if initial_states is None:
        qs, vs = zip(*(task.initial_state(rng) for _ in range(episodes)))
        Q0, V0 = np.array(qs), np.array(vs)
    else:
        Q0, V0 = (np.atleast_2d(np.asarray(x, float)) for x in initial_states)
        episodes = len(Q0)
    S = np.concatenate([Q0, V0], axis=1)
    U = _orthonormal_start(rng, episodes, d, k)
    if tangent0 is not None:
        U = np.array(tangent0, dtype=float).reshape(episodes, d, k)
        U, _ = _renormalise(U)
    step = _system_step(system, integrator, dt, policy)
    logg = np.empty((episodes, T, k))
    upr = np.empty((episodes, T + 1))
    rewards = np.empty((episodes, T))
    upr[:, 0] = task.upright(S[:, :n])
    bar = _progress(T, f"{system.name} finite-time MLE") if progress else None
    for t in range(T):
        S, U = step(S, U)
        U, logg[:, t] = _renormalise(U)
        q, v = S[:, :n], S[:, n:]
        upr[:, t + 1] = task.upright(q)
        rewards[:, t] = task.reward(q, v)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    csum = np.cumsum(logg, axis=1)  # (E, T, k)
    steps_t = np.arange(1, T + 1) * dt
    running = csum[:, :, 0] / steps_t
    tstar = np.empty(episodes, int)
    reached = np.empty(episodes, bool)
    expo = np.empty((episodes, k))
    for e in range(episodes):
        tstar[e], reached[e] = goal.goal_step(upr[e], dt)
        expo[e] = np.sort(csum[e, tstar[e] - 1] / (tstar[e] * dt))[::-1]
        running[e, tstar[e]:] = np.nan
    whole = csum[:, T - 1, :].max(axis=1) / (T * dt)
    return FiniteTimeMLE(expo[:, 0].copy(), expo, reached, tstar, running, rewards.sum(axis=1), dt, goal, whole)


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
