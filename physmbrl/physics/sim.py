"""The true simulator: classic RK4 (or Ralston RK2, :mod:`physmbrl.physics.integrators`) on Pinocchio's ABA.

The torque is held constant over a step (zero-order hold), so the work the actuators do
over a step is exactly ``tau . (q_next - q)`` with the *unwrapped* positions: the energy
balance ``E(t) - E(0) = W(t)`` then holds up to the integrator's error alone.

Joint friction (the URDF's ``<dynamics damping friction>``, :mod:`physmbrl.physics.friction`) enters
as the torque ``tau_friction(v)`` added at every stage; the work it dissipates over a step is
integrated with the same stages and weights (``h sum_i b_i P(v_i)``), so the balance
``E(t) - E(0) = W_actuators(t) - W_dissipated(t)`` also holds up to the integrator's error.

Angles are wrapped to [-pi, pi) after each step.  A state that becomes non-finite raises
:class:`~physmbrl.errors.SimulationError` rather than propagating NaNs silently.

Divergence.  :func:`divergence_cause` says why a step diverged (a state beyond
:data:`DIVERGED`, or non-finite): joint friction too stiff for the explicit step; else the step
is redone from the same state in :data:`SUBSTEPS` sub-steps, and only if that stays bounded is
the time step blamed (a smaller ``--dt`` would help); else the dynamics itself runs away within
one step, and the actuated joint with the largest acceleration ``effort / M_ii`` is named.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from ..errors import ShapeError, SimulationError
from .friction import DEFAULT_COULOMB_SMOOTHING, check_smoothing
from .integrators import BUTCHER_TABLEAUX, STEPS, check_integrator
from .system import System, check_time_step


@dataclass
class StepResult:
    q: np.ndarray  # wrapped positions after the step
    v: np.ndarray
    work: np.ndarray | float  # work done by the actuators over the step
    dissipated: np.ndarray | float = 0.0  # work dissipated by joint friction over the step (>= 0)


DIVERGED = 1e8  # |q| or |v| beyond this is reported as a diverging simulation
SUBSTEPS = 64  # divergence_cause redoes a diverged step in this many sub-steps


def _default_threads() -> int:
    """One thread: abaInParallel spin-waits, so on a busy 2-core machine more threads are slower."""
    return 1


class Simulator:
    """Integrates a :class:`System` with a fixed step.

    ``step`` advances one state (arrays of shape (n,)); ``step_batch`` advances a batch
    (arrays of shape (B, n)) with Pinocchio's ``abaInParallel`` over a ``ModelPool``.
    """

    def __init__(self, system: System, dt: float | None = None, integrator: str = "rk4",
                 threads: int | None = None, coulomb_smoothing: float = DEFAULT_COULOMB_SMOOTHING):
        check_integrator(integrator)
        self.system = system
        self.dt = check_time_step(dt) if dt is not None else system.dt  # PhysicsError if not > 0, finite
        self.integrator = integrator
        self.coulomb_smoothing = check_smoothing(coulomb_smoothing)  # eps of f tanh(v / eps)
        self.threads = threads or _default_threads()
        self._model, self._data = system.model, system.data
        self._pool = None
        self._shape = (system.n,)  # what step() takes, checked on every call

    # -- continuous dynamics ----------------------------------------------------------
    def _acc(self, q, v, tau):
        s = self.system
        qp = s.to_pinocchio(q) if s.has_continuous else q
        return pin.aba(self._model, self._data, qp, v, tau)

    def _acc_batch(self, q, v, tau):
        """ABA over a batch of states (B, n) -> (B, n)."""
        if self._pool is None:
            self._pool = pin.ModelPool(self._model, self.threads)
        s = self.system
        qp = s.to_pinocchio(q) if s.has_continuous else q
        acc = pin.abaInParallel(self.threads, self._pool, np.asfortranarray(qp.T),
                                np.asfortranarray(v.T), np.asfortranarray(tau.T))
        return np.reshape(acc, (s.n, q.shape[0])).T  # eigenpy returns a vector when n == 1

    # -- one step ---------------------------------------------------------------------
    def _integrate(self, q, v, tau, acc):
        """(q_next, v_next, dissipated work): the step, friction added at every stage."""
        step = STEPS[self.integrator]
        friction = self.system.friction
        if not friction.any:  # frictionless: exactly the plain step
            q_next, v_next = step(acc, q, v, tau, self.dt)
            return q_next, v_next, 0.0
        eps, powers = self.coulomb_smoothing, []

        def acc_with_friction(qs, vs, ts):
            tf = friction.torque(vs, eps)
            powers.append(-np.einsum("...i,...i->...", tf, vs))  # dissipated power at this stage
            return acc(qs, vs, ts + tf)

        q_next, v_next = step(acc_with_friction, q, v, tau, self.dt)
        weights = BUTCHER_TABLEAUX[self.integrator][1]  # the stages are evaluated in tableau order
        return q_next, v_next, self.dt * sum(b * p for b, p in zip(weights, powers))

    def step(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray) -> StepResult:
        """Advance one state by one step with joint torques ``tau`` (n,).

        q, v, tau may be any array-likes of shape (n,), else :class:`ShapeError`.  Non-finite
        inputs are not checked up front (this is the per-step path): they make the next state
        non-finite, and the :class:`SimulationError` then names the non-finite input."""
        q = np.asarray(q, float)  # a float array itself, no copy: with the shape check ~0.4 us a step
        v = np.asarray(v, float)
        tau = np.asarray(tau, float)
        shape = self._shape
        if q.shape != shape or v.shape != shape or tau.shape != shape:
            raise self._shape_error(q=q, v=v, tau=tau)
        q_next, v_next, dissipated = self._integrate(q, v, tau, self._acc)
        if not (np.isfinite(q_next).all() and np.isfinite(v_next).all()):
            raise self._non_finite_error(q, v, tau)
        work = float(tau @ (q_next - q))
        self.system.wrap_in_place(q_next)
        return StepResult(q_next, v_next, work, float(dissipated))

    def _shape_error(self, **arrays) -> ShapeError:
        s = self.system
        name, a = next((k, a) for k, a in arrays.items() if a.shape != self._shape)
        return ShapeError(f"{s.name}: step expects {name} of shape {self._shape} "
                          f"({', '.join(s.joint_names)}), got shape {a.shape}")

    def _non_finite_error(self, q, v, tau) -> SimulationError:
        """The step's non-finite result: an input already was (say which), or the state became so."""
        bad = [k for k, a in (("q", q), ("v", v), ("tau", tau)) if not np.isfinite(a).all()]
        if bad:
            what = ("state is" if "tau" not in bad else "torque is" if len(bad) == 1
                    else "state and torque are")
            return SimulationError(f"{self.system.name}: the input {what} non-finite, in "
                                   f"{', '.join(bad)} (q={q}, v={v}, tau={tau})")
        return SimulationError(f"{self.system.name}: state became non-finite (q={q}, v={v}, tau={tau})")

    def step_batch(self, q: np.ndarray, v: np.ndarray, tau: np.ndarray, check: bool = True) -> StepResult:
        """Advance a batch of states (B, n) by one step; returns arrays (B, n) and work (B,)."""
        n = self.system.n
        q = np.asarray(q, float)
        v = np.asarray(v, float)
        tau = np.asarray(tau, float)
        if q.ndim != 2 or q.shape[1] != n or v.shape != q.shape or tau.shape != q.shape:
            raise ShapeError(f"step_batch expects q, v, tau of shape (B, {n}); "
                             f"got {q.shape}, {v.shape}, {tau.shape}")
        q_next, v_next, dissipated = self._integrate(q, v, tau, self._acc_batch)
        res = self.finish_batch(q, tau, q_next, v_next, check)
        res.dissipated = dissipated
        return res

    def finish_batch(self, q, tau, q_next, v_next, check: bool = True) -> StepResult:
        """What follows any batched integration (this one or a compiled step): the
        non-finite check, the actuators' work over the step, and angle wrapping (in place)."""
        if check and not (np.isfinite(q_next).all() and np.isfinite(v_next).all()):
            bad = np.flatnonzero(~(np.isfinite(q_next).all(1) & np.isfinite(v_next).all(1)))
            raise SimulationError(f"{self.system.name}: {len(bad)} state(s) of the batch became "
                                  f"non-finite (first index {bad[0]})")
        work = np.einsum("bi,bi->b", tau, q_next - q)
        self.system.wrap_in_place(q_next)
        return StepResult(q_next, v_next, work)


def rollout(sim: Simulator, q0, v0, torques) -> dict[str, np.ndarray]:
    """Simulate from (q0, v0) under a sequence of torques (T, n); returns arrays over time.

    Keys: q, v (T+1, n), tau (T, n), work (T,) (actuators), dissipated (T,) (joint friction),
    energy (T+1,): E[t] - E[0] = sum(work[:t]) - sum(dissipated[:t]) up to the integrator's error.
    """
    s = sim.system
    q = s.check_q(q0, "q0", single=True).copy()
    v = s.check_q(v0, "v0", single=True).copy()
    torques = np.asarray(torques, float)
    T = len(torques)
    Q = np.empty((T + 1, s.n))
    V = np.empty((T + 1, s.n))
    W = np.empty(T)
    D = np.empty(T)
    Q[0], V[0] = q, v
    for t in range(T):
        res = sim.step(q, v, torques[t])
        q, v = res.q, res.v
        Q[t + 1], V[t + 1], W[t], D[t] = q, v, res.work, res.dissipated
    E = np.array([s.energy(a, b) for a, b in zip(Q, V)])
    return {"q": Q, "v": V, "tau": torques, "work": W, "dissipated": D, "energy": E}


def beyond(q, v, bound: float = DIVERGED) -> bool:
    """True if the state is non-finite or some |q|, |v| exceeds ``bound`` (NaN compares false,
    so the test is written as "not within")."""
    return not (np.abs(q).max(initial=0.0) <= bound and np.abs(v).max(initial=0.0) <= bound)


def friction_advice(system: System, q, dt: float, integrator: str, coulomb_smoothing: float) -> str | None:
    """Where joint friction is too stiff for the explicit step at ``q`` (see
    :meth:`~physmbrl.physics.friction.JointFriction.rates`): the joint and a time step that would be
    stable, and the Coulomb smoothing where the Coulomb part dominates; else None."""
    from .friction import REAL_AXIS_STABILITY

    fr = system.friction
    if not fr.any:
        return None
    minv = np.diag(np.linalg.inv(system.mass_matrix(q)))
    rates = fr.rates(minv, coulomb_smoothing)
    i = int(np.argmax(rates))
    limit = REAL_AXIS_STABILITY[integrator]
    if not rates[i] * dt > limit:
        return None
    coulomb_part = fr.coulomb[i] / coulomb_smoothing > fr.damping[i]
    return (f"the friction of joint {system.joint_names[i]!r} is too stiff for dt = {dt:g} s: it damps "
            f"the joint at about {rates[i]:.3g} 1/s (its (d + f/eps) over its inertia), which "
            f"{integrator.upper()} follows only for dt below about {limit / rates[i]:.2g} s; use a "
            f"smaller --dt" + (" or a larger --coulomb-smoothing" if coulomb_part else ""))


def divergence_advice(system: System, q, dt: float, integrator: str, coulomb_smoothing: float) -> str:
    """What to change after a divergence: where joint friction is too stiff for the explicit step
    (:func:`friction_advice`), the joint and a time step that would be stable, and the Coulomb
    smoothing where the Coulomb part dominates; else a smaller --dt."""
    return friction_advice(system, q, dt, integrator, coulomb_smoothing) or f"try a smaller --dt than {dt}"


def divergence_cause(sim: Simulator, q, v, tau, duration: float | None = None) -> str:
    """Why the step from (q, v) under ``tau`` diverged, as advice for the user; ``duration`` is
    the simulated time of the whole run (default: one step).

    Friction too stiff for the step (:func:`friction_advice`) first.  Else the step is redone in
    :data:`SUBSTEPS` sub-steps: if that stays bounded, the time step is the cause.  Else, if an
    actuated joint's ``<limit effort>`` over its diagonal mass-matrix entry accelerates it beyond
    :data:`DIVERGED` within ``duration``, no time step helps: that joint and its effort are named.
    Else the advice is a much smaller time step."""
    s = sim.system
    q, v, tau = (np.asarray(x, float) for x in (q, v, tau))
    with np.errstate(all="ignore"):
        if not beyond(q, v):
            advice = friction_advice(s, q, sim.dt, sim.integrator, sim.coulomb_smoothing)
            if advice:
                return advice
        fine = Simulator(s, dt=sim.dt / SUBSTEPS, integrator=sim.integrator, coulomb_smoothing=sim.coulomb_smoothing)
        qs, vs, ok = q, v, not beyond(q, v)
        for _ in range(SUBSTEPS if ok else 0):
            try:
                r = fine.step(qs, vs, tau)
            except SimulationError:
                ok = False
                break
            qs, vs = r.q, r.v
            if beyond(qs, vs):
                ok = False
                break
        if ok:
            return f"try a smaller --dt than {sim.dt:g} (the same step in {SUBSTEPS} sub-steps stays bounded)"
        if s.n_actuators:
            try:
                m = np.diag(s.mass_matrix(q if np.isfinite(q).all() else np.zeros(s.n)))[s.actuated_idx]
            except Exception:  # noqa: BLE001 - a diagnosis must not hide the error it explains
                m = np.full(s.n_actuators, np.nan)
            acc = np.where(m > 0, s.scales / m, np.inf)
            k = int(np.argmax(acc))
            t = max(duration or 0.0, sim.dt)
            if acc[k] * t > DIVERGED:
                j = s.joints[s.actuated_idx[k]]
                unit, per = ("N m", "rad/s") if j.kind == "revolute" else ("N", "m/s")
                return (f"joint {j.name!r} has <limit effort=\"{j.scale:g}\"> {unit}, which accelerates "
                        f"it at up to {acc[k]:.3g} {per}^2, beyond {DIVERGED:g} {per} within {t:g} s: a "
                        "smaller --dt does not help; check the URDF's effort, mass and inertia values")
        return (f"try a much smaller --dt than {sim.dt:g} (even {SUBSTEPS} sub-steps of the step "
                "diverge), and check the URDF's mass, inertia and effort values and the initial state")
