"""Roll a learned one-step model and the true RK2 step side by side; measure how they part.

Why.  A learned dynamics model is used by the agent to *imagine* T-step trajectories
(the paper's Algorithm 1, T = 16).  Its one-step loss says little about how far those
imagined trajectories drift from what the real system would do, nor whether they respect
the energy balance.  This module answers both, against the exact step (the CasADi-compiled
Ralston RK2 step of :mod:`physmbrl.physics.symbolic`, the same integrator the LNN uses).

Protocol (:func:`compare_trajectories`).  From start observations ``obs0`` (B, obs_dim):

- the model is rolled on its own predictions: ``o_{t+1} = model(o_t, a_t)`` (imagination);
- the true system starts at the state of ``obs0`` (angles by atan2) and is stepped with the
  *same* actions, clipped to [-1, 1] as the environment does (``tau = B clip(a)``);
- actions come from ``actions`` (T, B, m), or from ``policy(obs) -> action`` evaluated on the
  model's observation (``policy_input="model"``, the imagination setting, default) or on the
  true one (``"true"``); the actions used are returned.

Definitions (t = 1..T, b over the batch, k over observation components):

- state error          e_t = (1/B) sum_b sum_k |o^model_{t,b,k} - o^true_{t,b,k}|
  (the L1 norm of the observation difference, averaged over the batch);
- trajectory error     sum_t e_t (the batch mean of each trajectory's summed L1 errors);
- energy error         (1/B) sum_b |E(x_{t}) - E(x_{t-1}) - W_{t-1}| on the model's trajectory,
  with x = (q, v) recovered from the predicted observation (angles by atan2 of the
  predicted (cos, sin), which need not be normalised), E = T + V from
  :meth:`physmbrl.physics.system.System.energy` and W_{t-1} = tau_{t-1} . dq_{t-1} the actuators'
  work under a zero-order hold, dq the unwrapped position change (revolute differences
  wrapped to [-pi, pi)).  The same quantity on the true trajectory,
  ``energy_error_true``, is the RK2 integrator's own residual: the floor any model is
  measured against.  ``energy_error_cumulative`` is |E_t - E_0 - sum_{s<t} W_s|.  With joint
  friction W_t also subtracts the work friction dissipates (trapezoid rule on its power).

The reference itself is checked (:func:`reference_agrees`, ``reference_ok``): at dt = 0.01 s
the RK2 step is only conditionally stable, and from a start spinning a link at ~150 rad/s its
"truth" grows without bound while the environment's RK4 step does not.  Such starts are
marked, counted in :meth:`TrajectoryComparison.summary` and warned about
(:class:`UnreliableReferenceWarning`); their errors measure the reference, not the model.

Inputs may be numpy arrays or torch tensors; outputs are numpy arrays.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from ..errors import ShapeError
from ..physics.system import System
from ..tasks import SwingUpTask

__all__ = ["TrajectoryComparison", "UnreliableReferenceWarning", "compare_trajectories", "energy_balance_error",
           "reference_agrees", "rk2_step_misses", "REFERENCE_RTOL"]

# the RK2 reference's velocities may differ from the environment's RK4 step's by this much
# (relative to 1 + |v|) at every step; at the paper's speeds they agree to ~1e-4
REFERENCE_RTOL = 0.05


class UnreliableReferenceWarning(RuntimeWarning):
    """Some starts' RK2 reference left the environment's RK4 step (:func:`reference_agrees`):
    their errors measure the reference integrator's failure, not the model."""


@dataclass
class TrajectoryComparison:
    """Both trajectories and the errors between them; arrays are indexed [time, batch, ...].

    ``obs_*`` (T+1, B, obs_dim), ``q_*``/``v_*`` (T+1, B, n) with wrapped angles, ``actions``
    (T, B, m) as used (before clipping), ``work_*`` (T, B).  Error arrays of shape (T,) are
    batch means at steps 1..T; ``*_per_trajectory`` keep the batch axis (T, B).
    """

    obs_model: np.ndarray
    obs_true: np.ndarray
    q_model: np.ndarray
    v_model: np.ndarray
    q_true: np.ndarray
    v_true: np.ndarray
    actions: np.ndarray
    work_model: np.ndarray
    work_true: np.ndarray
    state_error_per_trajectory: np.ndarray
    energy_error_per_trajectory: np.ndarray
    energy_error_true_per_trajectory: np.ndarray
    energy_error_cumulative: np.ndarray
    reference_ok: np.ndarray | None = None  # (B,) the reference holds there; None: not checked
    extra: dict = field(default_factory=dict)

    @property
    def horizon(self) -> int:
        return self.actions.shape[0]

    @property
    def state_error(self) -> np.ndarray:
        """(T,) batch-mean L1 observation error after each step."""
        return self.state_error_per_trajectory.mean(axis=1)

    @property
    def trajectory_error(self) -> float:
        """Batch mean of the per-trajectory sum of L1 state errors over the horizon."""
        return float(self.state_error_per_trajectory.sum(axis=0).mean())

    @property
    def energy_error(self) -> np.ndarray:
        """(T,) batch-mean |dE - W| per step on the model's trajectory."""
        return self.energy_error_per_trajectory.mean(axis=1)

    @property
    def energy_error_true(self) -> np.ndarray:
        """(T,) the same on the true RK2 trajectory (the integrator's residual)."""
        return self.energy_error_true_per_trajectory.mean(axis=1)

    def summary(self) -> dict[str, float]:
        """Scalars for logs and tables (over all starts; ``unreliable_starts`` counts those
        whose reference failed, when it was checked)."""
        out = {
            "horizon": int(self.horizon),
            "batch": int(self.actions.shape[1]),
            "state_error_mean": float(self.state_error.mean()),
            "state_error_final": float(self.state_error[-1]),
            "trajectory_error": self.trajectory_error,
            "energy_error_mean": float(self.energy_error.mean()),
            "energy_error_true_mean": float(self.energy_error_true.mean()),
            "energy_error_cumulative_final": float(self.energy_error_cumulative[-1]),
        }
        if self.reference_ok is not None:
            out["unreliable_starts"] = int((~self.reference_ok).sum())
        return out


def _to_numpy(x) -> np.ndarray:
    if hasattr(x, "detach"):  # torch tensor
        x = x.detach().cpu().numpy()
    return np.asarray(x, dtype=float)


def energy_balance_error(system: System, q: np.ndarray, v: np.ndarray, tau: np.ndarray,
                         dq: np.ndarray | None = None, dt: float | None = None
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-step |E_{t+1} - E_t - W_t| along trajectories q, v (T+1, B, n) under torques (T, B, n).

    ``dq`` (T, B, n) is the unwrapped position change per step; default: consecutive
    differences with revolute ones wrapped to [-pi, pi).  For a system with joint friction W_t
    is the actuators' work minus the dissipated work, the latter by the trapezoid rule on the
    friction's power at the two ends of the step (``dt``, default ``system.dt``): an O(dt^3)
    approximation per step, of the order of the RK2 step's own residual.  Returns (error
    (T, B), work (T, B), cumulative error (T, B)).
    """
    T1, nb, n = q.shape
    if dq is None:
        dq = system.wrap_in_place(np.diff(q, axis=0))
    E = system.energy(q.reshape(-1, n), v.reshape(-1, n)).reshape(T1, nb)
    W = np.einsum("tbi,tbi->tb", tau, dq)
    if system.has_friction:
        P = system.friction.power(v)  # (T+1, B), the system's default Coulomb smoothing
        W = W - 0.5 * float(dt if dt is not None else system.dt) * (P[:-1] + P[1:])
    err = np.abs(np.diff(E, axis=0) - W)
    cum = np.abs(E[1:] - E[0] - np.cumsum(W, axis=0))
    return err, W, cum


def _follows_rk4(v: np.ndarray, v_rk4: np.ndarray, rtol: float) -> np.ndarray:
    """(...) True where velocities ``v`` are finite and within ``rtol`` (1 + |v_rk4|) of the
    environment's RK4 velocities ``v_rk4`` (max over joints): the one tolerance rule of
    :func:`rk2_step_misses` and :func:`reference_agrees`."""
    gap = np.abs(v - v_rk4).max(-1)
    return np.isfinite(v).all(-1) & np.isfinite(v_rk4).all(-1) & (gap <= rtol * (1.0 + np.abs(v_rk4).max(-1)))


def rk2_step_misses(system: System, q: np.ndarray, v: np.ndarray, tau: np.ndarray, v_next: np.ndarray,
                    rtol: float = REFERENCE_RTOL) -> np.ndarray:
    """(B,) True where one Ralston RK2 step of the exact dynamics at the system's dt, from
    (q, v) (B, n) under the torques tau (B, n), ends with velocities farther than
    ``rtol`` (1 + |v_next|) from ``v_next``, the velocities the environment's RK4 step reached
    (or not finite).  There a model that integrates with RK2 at this dt (the LNN, the DLNN)
    cannot fit the transition without learning wrong dynamics: on the acrobot at dt = 0.01 s,
    a link spinning at ~60 rad/s and faster.  At the paper's speeds the two steps agree to ~1e-4."""
    from ..physics.sim import Simulator

    v_next = np.asarray(v_next, dtype=float)
    with np.errstate(all="ignore"):
        r = Simulator(system, integrator="rk2").step_batch(np.asarray(q, dtype=float), np.asarray(v, dtype=float),
                                                           np.asarray(tau, dtype=float), check=False)
        return ~_follows_rk4(r.v, v_next, rtol)


def reference_agrees(system: System, q_true: np.ndarray, v_true: np.ndarray, actions: np.ndarray,
                     rtol: float = REFERENCE_RTOL) -> np.ndarray:
    """(B,) True where the RK2 reference trajectories (T+1, B, n) follow the environment's own
    RK4 step under the same actions (T, B, m): every step's velocities within ``rtol`` of it
    (relative to 1 + |v|), and finite.  False marks a start whose "truth" is the reference
    integrator's own failure, not the system's motion."""
    from ..physics.sim import Simulator

    sim = Simulator(system)  # the environment's integrator and friction law
    q, v = np.array(q_true[0], dtype=float), np.array(v_true[0], dtype=float)
    ok = np.isfinite(q).all(-1) & np.isfinite(v).all(-1)
    with np.errstate(all="ignore"):
        for t in range(actions.shape[0]):
            r = sim.step_batch(np.nan_to_num(q), np.nan_to_num(v), system.torques(actions[t]), check=False)
            q, v = r.q, r.v
            ok &= _follows_rk4(v_true[t + 1], v, rtol)
    return ok


def compare_trajectories(system: System, model, obs0, actions=None, policy: Callable | None = None,
                         horizon: int = 16, *, task: SwingUpTask | None = None, true_step=None,
                         policy_input: str = "model", dtype=None, device=None,
                         compile: bool | str = "auto", check_reference: bool = True) -> TrajectoryComparison:
    """Roll ``model`` and the true RK2 step for ``horizon`` steps from ``obs0``; compare.

    Parameters
    ----------
    system : the true System.
    model : a torch module (or callable) ``model(obs (B, obs_dim), action (B, m)) -> next_obs``
        on torch tensors, actions in [-1, 1]^m, as the paper's DNN and LNN.
    obs0 : start observations (B, obs_dim) or (obs_dim,), numpy or torch, in the layout of
        :class:`physmbrl.tasks.SwingUpTask`.
    actions : (T, B, m) (or (T, m) for one start), numpy or torch.  Exactly one of
        ``actions`` and ``policy`` is given.
    policy : ``policy(obs tensor (B, obs_dim)) -> actions (B, m)`` (tensor or array).
    horizon : T when ``policy`` is used (with ``actions`` it is their length).
    task : observation layout; default ``SwingUpTask(system)``.
    true_step : a :class:`physmbrl.physics.symbolic.CompiledStep` (RK2) to reuse; default compiled
        (or loaded from the cache) with ``compile``.
    policy_input : ``"model"`` (act on the imagined observation) or ``"true"``.
    dtype, device : for the model's inputs; default the model's first parameter's, else
        float64 on the CPU.
    check_reference : roll the environment's RK4 step beside the RK2 reference and mark the
        starts where they part (``reference_ok``; :class:`UnreliableReferenceWarning` if any).
    """
    import torch

    from ..physics.symbolic import compile_step

    task = task or SwingUpTask(system)
    if (actions is None) == (policy is None):
        raise ValueError("give exactly one of actions (T, B, m) and policy (obs -> action)")
    if policy_input not in ("model", "true"):
        raise ValueError(f"policy_input must be 'model' or 'true', got {policy_input!r}")
    o0 = _to_numpy(obs0)
    if o0.ndim == 1:
        o0 = o0[None]
    if o0.ndim != 2 or o0.shape[1] != task.obs_dim:
        raise ShapeError(f"{system.name}: obs0 must have shape (B, {task.obs_dim}), got {o0.shape}")
    nb, m, n = o0.shape[0], system.n_actuators, system.n
    if actions is not None:
        acts = _to_numpy(actions)
        if acts.ndim == 2 and nb == 1:
            acts = acts[:, None]
        if acts.ndim != 3 or acts.shape[1:] != (nb, m):
            raise ShapeError(f"{system.name}: actions must have shape (T, {nb}, {m}), got {acts.shape}")
        T = acts.shape[0]
    else:
        T = int(horizon)
        acts = np.empty((T, nb, m))
    if T < 1:
        raise ValueError(f"horizon must be at least 1, got {T}")
    if true_step is None:
        true_step = compile_step(system, "rk2", compile=compile)
    elif getattr(true_step, "integrator", "rk2") != "rk2":
        raise ValueError(f"true_step must be an RK2 step, got {true_step.integrator}")

    params = list(model.parameters()) if hasattr(model, "parameters") else []
    dtype = dtype or (params[0].dtype if params else torch.float64)
    device = device or (params[0].device if params else torch.device("cpu"))

    def tt(x):
        return torch.as_tensor(x, dtype=dtype, device=device)

    obs_m = np.empty((T + 1, nb, task.obs_dim))
    q_t = np.empty((T + 1, nb, n))
    v_t = np.empty((T + 1, nb, n))
    dq_t = np.empty((T, nb, n))
    obs_m[0] = o0
    q_t[0], v_t[0] = task.state_from_observation(o0)
    om = tt(o0)
    with torch.no_grad():
        for t in range(T):
            if policy is not None:
                src = om if policy_input == "model" else tt(task.observation(q_t[t], v_t[t]))
                acts[t] = _to_numpy(policy(src)).reshape(nb, m)
            om = model(om, tt(acts[t]))
            obs_m[t + 1] = _to_numpy(om)
            s_next = true_step.step(np.concatenate([q_t[t], v_t[t]], axis=1), np.clip(acts[t], -1, 1))
            dq_t[t] = s_next[:, :n] - q_t[t]
            q_t[t + 1], v_t[t + 1] = system.wrap(s_next[:, :n]), s_next[:, n:]
    obs_t = task.observation(q_t, v_t)
    tau = system.torques(acts)  # clipped as the environment does
    q_m, v_m = task.state_from_observation(obs_m)
    state_err = np.abs(obs_m[1:] - obs_t[1:]).sum(axis=-1)
    e_m, w_m, cum_m = energy_balance_error(system, q_m, v_m, tau)
    e_t, w_t, _ = energy_balance_error(system, q_t, v_t, tau, dq=dq_t)
    ok = reference_agrees(system, q_t, v_t, acts) if check_reference else None
    if ok is not None and not ok.all():
        warnings.warn(f"{system.name}: at {int((~ok).sum())} of {nb} starts the RK2 reference leaves the "
                      f"environment's RK4 step (by more than {REFERENCE_RTOL:g} of 1 + |v|, or non-finite): "
                      "there the errors measure the reference, not the model (see reference_ok)",
                      UnreliableReferenceWarning, stacklevel=2)
    return TrajectoryComparison(obs_model=obs_m, obs_true=obs_t, q_model=q_m, v_model=v_m,
                                q_true=q_t, v_true=v_t, actions=acts, work_model=w_m, work_true=w_t,
                                state_error_per_trajectory=state_err,
                                energy_error_per_trajectory=e_m,
                                energy_error_true_per_trajectory=e_t,
                                energy_error_cumulative=cum_m.mean(axis=1), reference_ok=ok)
