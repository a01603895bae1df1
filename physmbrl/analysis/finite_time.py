"""Lyapunov exponents of physmbrl Systems under a policy: the finite-time MLE and the goal rule.

The method (variational equation, renormalisation, running estimate) and the generic
closed-loop tangent maps are in :mod:`physmbrl.analysis.variational`; this module applies it
to a :class:`physmbrl.physics.system.System` stepped exactly as :class:`physmbrl.physics.sim.Simulator`
steps it, with the task's initial states, observation and reward.  It is separate because
it needs the System, the task and Pinocchio's derivatives, which the method does not.

**The forced closed loop of a System.**  physmbrl's simulator holds the action constant over
a control step (zero-order hold), so the closed loop is the map
``s_{k+1} = Phi(s_k, pi(s_k))`` and its tangent map is

    dPhi/ds + dPhi/da . da/ds,

with ``dPhi/ds``, ``dPhi/da`` the exact Jacobians of the simulator's RK4 (or RK2) step
(:func:`physmbrl.physics.derivatives.step_jacobians`, from Pinocchio's analytic ABA derivatives) and
``da/ds = da/dobs . dobs/ds`` by torch autodiff through the deterministic actor
(:func:`physmbrl.analysis.variational.policy_jacobian`) and the observation map
``s -> [x, cos q, sin q, v]`` (:func:`observation_torch`).  The simulator clips actions to
[-1, 1]; the clip is part of the map, so ``da/ds = 0`` for a clipped component.  The
continuous-time form of the same closed loop, ``du/dt = (df/ds + df/da . da/ds) u``, is the
paper's equation for the finite-time MLE.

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

:func:`system_lyapunov` runs the same System tangent map (passive, constant action or under
a policy) to the standard, long-time exponents.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import ShapeError
# the method's private helpers are shared on purpose: one tangent loop for both modules
from .variational import (LyapunovResult, _check_batch, _orthonormal_start, _progress, _renormalise, map_lyapunov,
                       policy_jacobian)

Array = np.ndarray


# ---------------------------------------------------------------------------------------
# results and the goal rule
# ---------------------------------------------------------------------------------------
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

    def summary(self) -> str:
        return (f"finite-time MLE {self.mean:+.4f} +- {self.std:.4f} 1/s over {len(self.mle)} episodes; "
                f"goal reached in {int(self.reached.sum())}/{len(self.reached)} "
                f"(mean t* = {np.mean(self.goal_step) * self.dt:.2f} s); "
                f"mean return {np.mean(self.returns):.1f}")

    def write_csv(self, path) -> None:
        """The per-episode results as CSV (``physmbrl lyapunov --csv``): one row per episode with
        its MLE, goal, return, whole-episode MLE and its k leading exponents."""
        import csv

        k = self.exponents.shape[1]
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["episode", "mle", "reached", "goal_step", "goal_time_s", "return", "mle_whole_episode"]
                       + [f"exponent_{i}" for i in range(k)])
            for e in range(len(self.mle)):
                w.writerow([e, f"{self.mle[e]:.6g}", int(self.reached[e]), int(self.goal_step[e]),
                            f"{self.goal_step[e] * self.dt:.4g}", f"{self.returns[e]:.6g}",
                            f"{self.whole_episode[e]:.6g}"]
                           + [f"{x:.6g}" for x in self.exponents[e]])


# ---------------------------------------------------------------------------------------
# the task observation, differentiable
# ---------------------------------------------------------------------------------------
def observation_torch(system, S, codec=None):
    """The task observation [x, (cos q_i, sin q_i) per revolute joint, v] of states S (B, 2n), in torch.

    :class:`physmbrl.physics.observation.ObservationCodec` (``codec``, default built from ``system``)
    on ``(q, v) = (S[:, :n], S[:, n:])``: the map of
    :meth:`physmbrl.tasks.SwingUpTask.observation`, differentiable.
    """
    from ..physics.observation import ObservationCodec
    n = system.n
    codec = codec if codec is not None else ObservationCodec(system)
    return codec.encode(S[:, :n], S[:, n:])


# ---------------------------------------------------------------------------------------
# physmbrl Systems (Pinocchio's exact Jacobians, the simulator's integrator)
# ---------------------------------------------------------------------------------------
def _system_step(system, integrator: str, dt: float, policy=None, action=None):
    """Closed-loop (or passive / constant-action) simulator step with its exact tangent map."""
    from ..physics.derivatives import step_jacobians
    from ..physics.observation import ObservationCodec
    m = system.n_actuators
    codec = ObservationCodec(system)
    obs = (lambda St: observation_torch(system, St, codec))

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
        system.wrap_in_place(Sn[:, :system.n])  # as the simulator does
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
    :class:`physmbrl.physics.sim.Simulator`, from :func:`physmbrl.physics.derivatives.step_jacobians`.
    """
    from ..physics.system import load_system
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
    from ..physics.system import load_system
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
