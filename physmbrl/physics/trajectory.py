"""The simulated trajectory: :func:`simulate` runs the true simulator on a System under a
simple open-loop policy, :func:`load_trajectory` reads its file back (``physmbrl simulate
--out`` writes it, ``physmbrl replay`` reads it).

Trajectory file (``--out``, NumPy ``.npz``, format version 1):

=============  ===========  ===================================================
key            shape        meaning
=============  ===========  ===================================================
t              (T+1,)       time [s]
q, v           (T+1, n)     joint positions (angles wrapped to [-pi, pi)) and velocities
action         (T, m)       actions in [-1, 1] per actuator (m may be 0)
tau            (T, n)       joint torques / forces applied over each step
work           (T,)         work done by the actuators over each step [J]
dissipated     (T,)         work dissipated by joint friction over each step [J] (>= 0)
energy         (T+1,)       total mechanical energy T + V [J]
reward         (T,)         task reward of the state reached by each step
joint_names    (n,)         joint names, root to tip
urdf, system   ()           the URDF path and the robot's name
dt, format     ()           the time step and the format version (1)
=============  ===========  ===================================================

Checks.  ``steps`` is at most :data:`MAX_STEPS` (refused before anything is allocated, with
the memory the run would need).  ``q0``/``v0`` must be finite, one per joint
(:meth:`physmbrl.physics.system.System.check_initial`).  A state that diverges (beyond
:data:`physmbrl.physics.sim.DIVERGED`) or becomes non-finite, or an energy, work or reward that
overflows (:func:`physmbrl.physics.energy.check_finite_accounting`), ends the run with a
:class:`~physmbrl.errors.SimulationError` naming the step and the likely cause
(:func:`physmbrl.physics.sim.divergence_cause`).  The messages name the CLI's options
(``--steps``, ``--q0``), which is what every caller passes on.

Nothing heavy is imported at module level (``physmbrl simulate --help`` reads :data:`MAX_STEPS`
and :data:`POLICIES` from here and stays fast).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from .friction import DEFAULT_COULOMB_SMOOTHING

POLICIES = ("zero", "random", "sine")
MAX_STEPS = 10_000_000  # 0.9 GB of trajectory for the acrobot, 3.2 GB for the 9-DoF Panda
# What a replay source may be (the end of load_trajectory's refusals).
ACCEPTS = ("replay accepts a trajectory .npz written by `physmbrl simulate --out`, or a run "
           "directory (or its checkpoint.pt) of `physmbrl train`")


def policy_actions(policy: str, steps: int, m: int, dt: float, rng: np.random.Generator) -> np.ndarray:
    """The actions (steps, m) of one of :data:`POLICIES`: zero, uniform in [-1, 1], or a 0.5 Hz
    sine phase-shifted by a quarter period per actuator."""
    if policy == "zero" or m == 0:
        return np.zeros((steps, m))
    if policy == "random":
        return rng.uniform(-1.0, 1.0, (steps, m))
    t = np.arange(steps)[:, None] * dt
    return np.sin(2 * np.pi * 0.5 * t + np.arange(m)[None, :] * np.pi / 2)


def simulate(system, steps: int, policy: str = "zero", seed: int = 0, q0=None, v0=None,
             dt: float | None = None, integrator: str = "rk4",
             coulomb_smoothing: float = DEFAULT_COULOMB_SMOOTHING) -> dict:
    """Simulate and return the trajectory dictionary described in the module docstring."""
    from ..errors import ShapeError, SimulationError
    from ..tasks import SwingUpTask
    from .energy import check_finite_accounting
    from .sim import DIVERGED, Simulator, beyond, divergence_cause

    if steps < 1:
        raise ShapeError(f"--steps must be at least 1, got {steps}")
    if steps > MAX_STEPS:
        need = trajectory_bytes(steps, system.n, system.n_actuators)
        raise ShapeError(f"--steps {steps} is too many: the maximum is {MAX_STEPS:,} "
                         f"(the trajectory alone would need {_human_bytes(need)} of memory)")
    task = SwingUpTask(system)
    sim = Simulator(system, dt=dt, integrator=integrator, coulomb_smoothing=coulomb_smoothing)
    rng = np.random.default_rng(seed)
    q, v = task.initial_state(rng)
    if q0 is not None:
        q = system.wrap(system.check_initial(q0, "--q0", bound=DIVERGED))
    if v0 is not None:
        v = system.check_initial(v0, "--v0", bound=DIVERGED).copy()
    actions = policy_actions(policy, steps, system.n_actuators, sim.dt, rng)
    torques = system.torques(actions) if system.n_actuators else np.zeros((steps, system.n))
    Q = np.empty((steps + 1, system.n))
    V = np.empty_like(Q)
    W = np.empty(steps)
    D = np.empty(steps)
    R = np.empty(steps)
    Q[0], V[0] = q, v
    with np.errstate(all="ignore"):  # non-finite results are reported below, not as numpy warnings
        for k in range(steps):
            try:
                res = sim.step(q, v, torques[k])
            except SimulationError:
                res = None
            if res is None or beyond(res.q, res.v):
                big = "non-finite" if res is None or not np.isfinite([*res.q, *res.v]).all() else \
                    f"|v| = {np.abs(res.v).max():.3g}"
                raise SimulationError(f"the simulation diverged at step {k + 1} ({big}); "
                                      + divergence_cause(sim, q, v, torques[k], steps * sim.dt))
            q, v = res.q, res.v
            Q[k + 1], V[k + 1], W[k], D[k] = q, v, res.work, res.dissipated
            R[k] = task.reward(q, v)
        E = np.array([system.energy(a, b) for a, b in zip(Q, V)])
    check_finite_accounting(system, E, W, D, R)
    return {"t": np.arange(steps + 1) * sim.dt, "q": Q, "v": V, "action": actions, "tau": torques,
            "work": W, "dissipated": D, "energy": E, "reward": R, "joint_names": np.array(system.joint_names),
            "urdf": str(system.path), "system": system.name, "dt": sim.dt, "format": 1}


def trajectory_bytes(steps: int, n: int, m: int) -> int:
    """Bytes of the arrays of a trajectory of ``steps`` steps (float64): t, q, v, energy over
    steps + 1 states, action, tau, work, dissipated, reward over the steps."""
    return 8 * ((steps + 1) * (2 * n + 2) + steps * (m + n + 3))


def _human_bytes(b: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if b < 1000 or unit == "PB":
            return f"{b:.3g} {unit}"
        b /= 1000
    return f"{b:.3g} EB"  # not reached


def _not_a_trajectory(path: Path, why: str):
    from ..errors import PhysmbrlError
    return PhysmbrlError(f"{path} is not a physmbrl trajectory file ({why}); {ACCEPTS}")


def load_trajectory(path: str | Path, urdf: str | None = None) -> dict:
    """A ``physmbrl simulate`` trajectory as a dict with ``system`` (a System) added.

    Anything else (a URDF, random bytes, a ``.npy``, a ``.npz`` without the arrays or with
    arrays of the wrong shape) is refused as "not a physmbrl trajectory file", naming the file
    and what replay accepts.  The file is never unpickled, and numpy's own message (which
    suggests ``allow_pickle=`` for any file that is not a zip or ``.npy``) is not passed on."""
    import zipfile

    from ..errors import PhysmbrlError
    from .system import load_system

    path = Path(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
    except OSError as err:
        raise PhysmbrlError(f"cannot read trajectory file {path}: {err.strerror or err}") from None
    if head[:2] != b"PK":  # every zip (so every .npz) starts so; np.load would try to unpickle it
        raise _not_a_trajectory(path, "it is not a .npz (zip) file")
    try:
        z = np.load(path, allow_pickle=False)
        files = set(z.files)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as err:
        raise _not_a_trajectory(path, f"a damaged or foreign zip: {err}") from None
    need = {"q", "v", "action", "dt", "urdf"}
    missing = need - files
    if missing:
        raise _not_a_trajectory(path, f"a .npz missing the arrays {sorted(missing)}")
    try:
        q = np.asarray(z["q"], float)
        v = np.asarray(z["v"], float)
        act = np.asarray(z["action"], float)
        dt = float(z["dt"])
        src = urdf or str(z["urdf"][()])
        name = str(z["system"][()]) if "system" in files else ""
    except Exception as err:  # noqa: BLE001 - object arrays, non-numbers, a damaged member
        why = ("it holds pickled object arrays, which replay never loads" if "allow_pickle" in str(err)
               else f"its arrays cannot be read as numbers: {err}")
        raise _not_a_trajectory(path, why) from None
    if q.ndim != 2 or v.shape != q.shape or act.ndim != 2 or len(act) != len(q) - 1:
        raise _not_a_trajectory(path, f"q {q.shape}, v {v.shape} and action {act.shape} do not have "
                                      "the shapes (T+1, n), (T+1, n) and (T, m)")
    if not (np.isfinite(q).all() and np.isfinite(v).all() and np.isfinite(act).all()):
        raise PhysmbrlError(f"{path}: the trajectory contains NaN or inf; it cannot be replayed")
    if not (math.isfinite(dt) and dt > 0):
        raise _not_a_trajectory(path, f"its time step dt = {dt} is not a positive number")
    if urdf is None and not Path(src).is_file():
        src = name or src  # a paper system by name, if the recorded path moved
    system = load_system(src)
    if q.shape[1] != system.n:
        raise PhysmbrlError(f"{path}: q has {q.shape[1]} columns but {system.path} has {system.n} joints")
    return {"system": system, "q": q, "v": v, "action": act, "dt": dt, "label": path.name}
