"""Write notebooks/mass_matrix.ipynb, imagination.ipynb and dissipation.ipynb; with
``--execute``, also run them in place so that they are committed with their outputs.

The notebooks are generated so that they stay reviewable as code: edit this file, then run

    .venv/bin/python scripts/make_notebooks.py --execute

which takes a few minutes on one core (the first use of a pretrained artifact materialises its
run directory in the cache, once).  The mass-matrix and imagination notebooks use the installed
pretrained models (physmbrl/pretrained/*.pt; a missing one is skipped with a line saying so),
the dissipation notebook fits its own small DLNN.  Execution is deterministic (fixed seeds, one
thread), and each notebook ends with one ``HEADLINE {json}`` line that tests/release/test_notebooks.py
compares with a fresh execution: a committed output that no longer matches the code fails CI.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import nbformat
from nbformat.v4 import new_code_cell, new_markdown_cell, new_notebook

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "notebooks"

TRANSITIONS_CODE = '''\
def transitions(system, n, rng, v_scale=2.0, x_range=2.0):
    """n random states over the configuration space, random actions, one true RK4 step each."""
    task = SwingUpTask(system)
    sim = Simulator(system, threads=1)
    q = np.zeros((n, system.n))
    q[:, system.revolute_idx] = rng.uniform(-np.pi, np.pi, (n, len(system.revolute_idx)))
    q[:, system.prismatic_idx] = rng.uniform(-x_range, x_range, (n, len(system.prismatic_idx)))
    v = rng.normal(0.0, v_scale, (n, system.n))
    a = rng.uniform(-1.0, 1.0, (n, system.n_actuators))
    nxt = sim.step_batch(q, v, system.torques(a))
    return [torch.as_tensor(x) for x in (task.observation(q, v), a, task.observation(nxt.q, nxt.v))]
'''

SETUP_CODE = '''\
import hashlib
import json

import matplotlib.pyplot as plt
import numpy as np
import torch

from physmbrl import pretrained
from physmbrl.agents.mbrl import load_run

torch.set_num_threads(1)
plt.rcParams.update({"figure.dpi": 60, "savefig.dpi": 60})  # small PNGs: committed with the outputs


def load(ref):
    """(loaded run, sha256 of its artifact, 16 hex) for ``pretrained:NAME`` or a run directory
    (digest None); None, with one line saying so, where the artifact is not installed."""
    if pretrained.is_reference(ref):
        name = ref[len(pretrained.PREFIX):]
        path = pretrained.artifact_paths().get(name)
        if path is None:
            print(f"{ref}: not installed (no physmbrl/pretrained/{name}.pt), skipped")
            return None
        return load_run(pretrained.resolve_run(ref)), hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    return load_run(ref), None'''

HEADLINE_CODE = '''\
# The headline numbers, one JSON line: tests/release/test_notebooks.py compares them with a fresh run.
print("HEADLINE " + json.dumps(headline, sort_keys=True))'''


def mass_matrix_notebook():
    cells = [
        new_markdown_cell("""\
# Learned vs true mass matrix and potential gradient

A Lagrangian network (LNN) learns the system through its Lagrangian: a mass matrix
M(q) = L(q) L(q)ᵀ and a potential V(q), trained only on next-state prediction inside the
model-based agent. Here we compare what the **pretrained** agents' LNNs learned with the
truth that Pinocchio computes from the URDF: M(q) by the composite rigid body algorithm
(`System.mass_matrix`, CRBA) and ∂V/∂q = G(q) (`System.gravity_vector`), for the acrobot
and, when its artifact is installed, the cart with three poles.

The models come from `physmbrl/pretrained/` (`physmbrl pretrained` lists them); a section
whose artifact is not installed says so and is skipped. Any LNN run of `physmbrl train`
can be put in `MODELS` instead. The outputs were computed by
`python scripts/make_notebooks.py --execute`, and CI checks that they still are what the
code computes."""),
        new_code_cell("""\
# Parameters: the only cell to edit.
MODELS = {"acrobot": "pretrained:acrobot-mbrl-lnn",       # label: pretrained:NAME or an LNN run directory
          "cart3pole": "pretrained:cart3pole-mbrl-lnn"}
N_CONFIGS = 1000   # configurations of the headline errors (uniform over the configuration space)
SWEEP = 121        # points of each joint's sweep
GRID = 61          # points per axis of the error maps
SEED = 0"""),
        new_code_cell(SETUP_CODE + """


from physmbrl.analysis.physics_check import CART_RANGE, physics_errors

loaded, headline = {}, {"artifacts": {}, "physics_errors": {}, "error_maps": {}, "skipped": []}
for label, ref in MODELS.items():
    got = load(ref)
    if got is None:
        headline["skipped"].append(ref)
        continue
    run, digest = got
    if not hasattr(run.dynamics, "mass_matrix"):
        raise ValueError(f"{ref} is a {run.config.model.upper()} run: only Lagrangian models have M(q)")
    loaded[label], headline["artifacts"][label] = run, digest
    print(f"{label}: {ref}, system {run.system.name}, {run.config.model.upper()}, "
          f"{run.counters.get('env_steps')} env steps ({run.counters.get('episode')} episodes)")"""),
        new_markdown_cell("""\
## The headline: M(q) and ∂V/∂q over the configuration space

`physmbrl.analysis.physics_check.physics_errors` draws `N_CONFIGS` configurations uniformly
(revolute joints over [−π, π), the cart over ±2 m) and reports, per configuration,
‖M̂ − M‖_F / ‖M‖_F and ‖ĝ − g‖ / rms‖g‖ (the gradient normalised by its RMS norm over the
sample, since g vanishes at the upright and hanging poses): their median and 90th
percentile. The same numbers are in `physmbrl report`'s robustness table."""),
        new_code_cell("""\
for label, run in loaded.items():
    e = physics_errors(run.dynamics, run.system, N_CONFIGS, SEED)
    headline["physics_errors"][label] = e
    print(f"{label}: M(q) relative error median {100 * e['mass_matrix_median']:.3f} %, "
          f"p90 {100 * e['mass_matrix_p90']:.3f} %; dV/dq median {100 * e['potential_grad_median']:.3f} %, "
          f"p90 {100 * e['potential_grad_p90']:.3f} % ({e['configurations']} configurations)")"""),
        new_markdown_cell("""\
## M(q) and ∂V/∂q along a sweep of each joint

Each panel sweeps one joint over its range with the others at 0; solid lines are Pinocchio,
dashed lines the LNN, one colour per entry. The acrobot's M depends on the elbow angle q2
only (M00 = a + 2b cos q2, M01 = c + b cos q2, M11 constant): along the shoulder's sweep
the truth is flat, and so must the learned M be. For the cart-3-pole, M is independent of
the cart position and depends on the pole angles."""),
        new_code_cell("""\
def sweep(system, j, k):
    \"\"\"k configurations along joint j over its range, the other joints at 0.\"\"\"
    lo, hi = (-CART_RANGE, CART_RANGE) if system.joints[j].kind == "prismatic" else (-np.pi, np.pi)
    Q = np.zeros((k, system.n))
    Q[:, j] = np.linspace(lo, hi, k)
    return Q


def learned_and_true(run, Q):
    \"\"\"The LNN's M(q) and dV/dq at the configurations Q, and Pinocchio's.\"\"\"
    model, system = run.dynamics, run.system
    qt = torch.as_tensor(Q, dtype=next(model.parameters()).dtype)
    with torch.no_grad():
        M_l = model.mass_matrix(qt).double().numpy()
    G_l = model.potential_grad(qt).detach().double().numpy()
    M_t = np.stack([system.mass_matrix(q) for q in Q])
    G_t = np.stack([system.gravity_vector(q) for q in Q])
    return dict(Q=Q, M_l=M_l, M_t=M_t, G_l=G_l, G_t=G_t)


def plot_sweeps(label, what):
    run = loaded[label]
    s, n = run.system, run.system.n
    fig, axes = plt.subplots(1, n, figsize=(3.4 * n, 3.0), squeeze=False, sharey=True)
    entries = [(i, k) for i in range(n) for k in range(i, n)] if what == "M" else [(i, None) for i in range(n)]
    for j, (ax, e) in enumerate(zip(axes[0], sweeps[label])):
        x = e["Q"][:, j]
        for c, (i, k) in enumerate(entries):
            t, l = (e["M_t"][:, i, k], e["M_l"][:, i, k]) if what == "M" else (e["G_t"][:, i], e["G_l"][:, i])
            ax.plot(x, t, "-", color=f"C{c % 10}", lw=1.5, label=f"M{i}{k}" if what == "M" else f"∂V/∂q{i}")
            ax.plot(x, l, "--", color=f"C{c % 10}", lw=1.5)
        ax.set_xlabel(f"{s.joints[j].name} [{'m' if s.joints[j].kind == 'prismatic' else 'rad'}]")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("M(q) [kg m², kg m, kg]" if what == "M" else "∂V/∂q [N m, N]")
    axes[0, -1].legend(fontsize=6, ncol=2 if len(entries) > 4 else 1)
    fig.suptitle(f"{label}: {'M(q)' if what == 'M' else '∂V/∂q'}, Pinocchio (solid) vs LNN (dashed)", fontsize=10)
    fig.tight_layout()
    plt.show()


sweeps = {label: [learned_and_true(run, sweep(run.system, j, SWEEP)) for j in range(run.system.n)]
          for label, run in loaded.items()}
for label in loaded:
    plot_sweeps(label, "M")
    plot_sweeps(label, "G")"""),
        new_markdown_cell("""\
## Relative error maps

Over a grid of the last two joints (the acrobot's shoulder and elbow; the cart-3-pole's
second and third pole, the cart and first pole at 0): ‖M̂ − M‖_F / ‖M‖_F and
‖ĝ − g‖ / rms‖g‖ (rms over the grid), in percent."""),
        new_code_cell("""\
def error_map(run, k):
    s = run.system
    a, b = s.n - 2, s.n - 1
    ax_ = [np.linspace(-CART_RANGE, CART_RANGE, k) if s.joints[j].kind == "prismatic" else np.linspace(-np.pi, np.pi, k)
           for j in (a, b)]
    A, Bm = np.meshgrid(*ax_, indexing="ij")
    Q = np.zeros((k * k, s.n))
    Q[:, a], Q[:, b] = A.ravel(), Bm.ravel()
    e = learned_and_true(run, Q)
    m = np.linalg.norm(e["M_l"] - e["M_t"], axis=(1, 2)) / np.linalg.norm(e["M_t"], axis=(1, 2))
    g = np.linalg.norm(e["G_l"] - e["G_t"], axis=1) / np.sqrt(np.mean(np.sum(e["G_t"] ** 2, axis=1)))
    return ax_, (a, b), m.reshape(k, k), g.reshape(k, k)


for label, run in loaded.items():
    s = run.system
    if s.n < 2:
        print(f"{label}: one joint, no map")
        continue
    (xa, xb), (a, b), m, g = error_map(run, GRID)
    headline["error_maps"][label] = {"M_mean": float(m.mean()), "M_max": float(m.max()),
                                     "G_mean": float(g.mean()), "G_max": float(g.max())}
    print(f"{label}: over the {s.joints[a].name} x {s.joints[b].name} grid ({GRID}x{GRID}), M(q) error mean "
          f"{100 * m.mean():.3f} % (max {100 * m.max():.3f} %), dV/dq error mean {100 * g.mean():.3f} % "
          f"(max {100 * g.max():.3f} %)")
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, img, ttl in zip(axes, (m, g), ("‖M̂ − M‖_F / ‖M‖_F [%]", "‖ĝ − g‖ / rms‖g‖ [%]")):
        im = ax.imshow(100 * img, origin="lower", extent=[xb[0], xb[-1], xa[0], xa[-1]], aspect="auto",
                       cmap="magma")
        fig.colorbar(im, ax=ax)
        ax.set_title(f"{label}: {ttl}", fontsize=9)
        ax.set_xlabel(s.joints[b].name)
        ax.set_ylabel(s.joints[a].name)
    fig.tight_layout()
    plt.show()"""),
        new_markdown_cell("""\
## What the data can identify

The model sees only transitions (q, q̇, a) → (q', q̇'), with the torque τ = B·a entering
through the known actuation matrix B (zero rows for unactuated joints). What the data pin
down is therefore the acceleration q̈ = M⁻¹(Bτ − C q̇ − G), not M and V themselves:

- **Additive constant in V.** Never identifiable; only ∂V/∂q is compared.
- **Passive data only (a = 0, or no actuators).** M and V are identifiable at best **up to
  a common scale**: the Lagrangian c·(T − V) has the same equations of motion for every
  c > 0. Only the torque's known scale breaks this, and only where it excites the system.
- **Actuated directions.** Varying a identifies M⁻¹B at every visited q: the columns of the
  *inverse* mass matrix belonging to actuated joints (the acrobot: the elbow's column).
- **Unactuated joints.** The equation of a passive joint p has a zero right-hand side, so
  the data fix it only up to a factor λ, and μ times it could be added to an actuated row
  without changing any solution. The transformed mass matrix must stay symmetric, which
  (for constant λ, μ) needs (1 − λ)·M_ap(q) = ±μ·M_pp(q) at every q: for the acrobot
  (M01 = c + b cos q2, M00 = a + 2b cos q2, a ≠ 2c) only λ = 1, μ = 0 remain. So the passive
  links' inertia and gravity are identifiable, but only *through the coupling*, and only as
  well as the data excite it. (Multipliers that vary with q are not ruled out by this
  argument: it is a consistency check, not a proof.)
- **Unvisited configurations.** Identifiability is local: where the policy's data never
  go, M and V are extrapolations of the networks; the errors above are over the whole
  configuration space, not only where the agent went."""),
        new_code_cell(HEADLINE_CODE),
    ]
    return finish(cells)


def imagination_notebook():
    cells = [
        new_markdown_cell("""\
# Imagined vs true trajectories

The agent learns its behaviour inside its dynamics model's *imagination*: T-step rollouts
of the learned model under the actor's actions (the paper's T = 16). Here we take the
**pretrained** agents, start from states of their own policy's episodes (the replay buffer
of the run directory that `pretrained:NAME` materialises), imagine with the learned model
and the actor, and step the true system with the same actions: state error and energy
error per step (`physmbrl.analysis.imagination`, as `physmbrl analyze`), then imagined and
true joint trajectories over a longer stretch. The acrobot LNN comes first; the pendulum
LNN and DNN, when installed, compare the two models on one system.

A run whose artifact is not installed says so and is skipped; any run directory of
`physmbrl train` can be put in `RUNS` instead. The outputs were computed by
`python scripts/make_notebooks.py --execute`, and CI checks that they still are what the
code computes."""),
        new_code_cell("""\
# Parameters: the only cell to edit.
RUNS = ["pretrained:acrobot-mbrl-lnn", "pretrained:pendulum-mbrl-lnn", "pretrained:pendulum-mbrl-dnn"]
N_STARTS = 1000    # imagination starts, drawn from each run's replay buffer
HORIZON = 16       # imagination horizon in steps (the paper's T)
LONG = 100         # steps of the imagined-vs-true trajectory plots
N_TRAJ = 3         # trajectories plotted per run
SEED = 0"""),
        new_code_cell(SETUP_CODE + """


import warnings

from physmbrl.analysis.imagination import Predictor, analyze_run
from physmbrl.analysis.trajectory_check import UnreliableReferenceWarning, compare_trajectories

loaded, headline = {}, {"artifacts": {}, "imagination": {}, "trajectories": {}, "skipped": []}
for ref in RUNS:
    got = load(ref)
    if got is None:
        headline["skipped"].append(ref)
        continue
    label = ref[len(pretrained.PREFIX):] if pretrained.is_reference(ref) else str(ref)
    (run, digest), dirs = got, pretrained.resolve_run(ref)
    loaded[label], headline["artifacts"][label] = (run, dirs), digest
    print(f"{label}: system {run.system.name}, {run.config.model.upper()}, {run.counters.get('env_steps')} env "
          f"steps; {len(run.replay['obs'])} replay transitions from the policy's episodes")"""),
        new_markdown_cell("""\
## State and energy error over the imagination horizon

From `N_STARTS` replay states: the mean L1 state error Σₖ|ô − o| (observation coordinates)
after each step, and the energy error |E(sₜ) − E(sₜ₋₁) − Wₜ₋₁| of the imagined step (W the
actuators' work over the step): a model that respects the physics neither creates nor
destroys energy. The grey line is the same quantity on the true (RK2) trajectory, the
integrator's own floor."""),
        new_code_cell("""\
results = {}
for label, (run, run_dir) in loaded.items():
    r = analyze_run(run_dir, N_STARTS, HORIZON, SEED, loaded=run, name=label)
    results[label] = r
    headline["imagination"][label] = {
        "state_error": r.state_error.tolist(), "energy_error": r.energy_error.tolist(),
        "energy_error_true": r.energy_error_true.tolist(), "trajectory_error": r.trajectory_error,
        "dynamics_error": r.dynamics_error, "n_unreliable": r.n_unreliable}
    print(f"{label}: after {HORIZON} steps ({HORIZON * r.dt:.2f} s) mean state error {r.state_error[-1]:.4g}, "
          f"trajectory error {r.trajectory_error:.4g}; mean energy error {np.mean(r.energy_error):.4g} J per step "
          f"(true RK2 {np.mean(r.energy_error_true):.3g} J); held-out one-step error {r.dynamics_error:.3g} "
          f"({N_STARTS} starts, {r.n_unreliable} left out)")

systems = list(dict.fromkeys(r.system for r in results.values()))  # one row per system, LNN beside DNN
if systems:
    fig, axes = plt.subplots(len(systems), 2, figsize=(10, 3.0 * len(systems)), squeeze=False)
    for row, sname in zip(axes, systems):
        mine = [(label, r) for label, r in results.items() if r.system == sname]
        for label, r in mine:
            t = np.arange(1, r.horizon + 1) * r.dt
            row[0].plot(t, r.state_error, "o-", ms=3, label=label)
            row[1].plot(t, r.energy_error, "o-", ms=3, label=label)
        row[1].plot(t, mine[0][1].energy_error_true, "-", color="0.6", label="true (RK2)")
        row[0].set_title(f"{sname}: L1 state error", fontsize=10)
        row[1].set_title(f"{sname}: energy error per step [J]", fontsize=10)
        row[1].set_yscale("log")
        for a in row:
            a.set_xlabel("imagination time [s]")
            a.grid(alpha=0.3)
            a.legend(fontsize=8)
    fig.tight_layout()
    plt.show()"""),
        new_markdown_cell("""\
## Imagined vs true joint trajectories

`N_TRAJ` start states drawn from the replay (seed `SEED + 1`), `LONG` steps: the actor acts
on the imagined state (as in training) and the true system is stepped with the same actions.
Solid: true; dashed: imagined. An animation of the same comparison, with imagined ghosts
beside the true robot, comes from `physmbrl replay pretrained:acrobot-mbrl-lnn --html
replay.html` (not embedded: its viewer would weigh more than this notebook)."""),
        new_code_cell("""\
for label, (run, _) in loaded.items():
    s = run.system
    rng = np.random.default_rng(SEED + 1)
    starts = run.replay["obs"][rng.integers(0, len(run.replay["obs"]), N_TRAJ)]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UnreliableReferenceWarning)
        c = compare_trajectories(s, Predictor(run.dynamics), starts, policy=run.policy, horizon=LONG, task=run.task)
    headline["trajectories"][label] = {"state_error": c.state_error.tolist()}
    print(f"{label}: mean L1 state error after {LONG} steps ({LONG * s.dt:.2f} s) {c.state_error[-1]:.4g}, "
          f"after {HORIZON} {c.state_error[HORIZON - 1]:.4g}")
    t = np.arange(LONG + 1) * s.dt
    fig, axes = plt.subplots(1, s.n, figsize=(4.2 * s.n, 2.8), squeeze=False)
    for j, ax in enumerate(axes[0]):
        unwrap = (lambda x: np.unwrap(x, axis=0)) if s.joints[j].kind == "revolute" else (lambda x: x)
        for b in range(N_TRAJ):
            ax.plot(t, unwrap(c.q_true[:, b, j]), "-", color=f"C{b}", lw=1.5)
            ax.plot(t, unwrap(c.q_model[:, b, j]), "--", color=f"C{b}", lw=1.5)
        ax.axvline(HORIZON * s.dt, color="0.6", lw=0.8)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(f"{s.joints[j].name} [{'m' if s.joints[j].kind == 'prismatic' else 'rad'}]")
        ax.grid(alpha=0.3)
    fig.suptitle(f"{label}: true (solid) vs imagined (dashed); grey: the horizon T = {HORIZON}", fontsize=10)
    fig.tight_layout()
    plt.show()"""),
        new_code_cell(HEADLINE_CODE),
    ]
    return finish(cells)


# the same transitions (the simulator applies the URDF's damping and Coulomb friction), another fit
DISSIPATION_FIT_CODE = TRANSITIONS_CODE + '''

def fit(model, data, steps, batch, lr, dt, seed=0):
    """L1 one-step loss on the next observation, divided by dt^2 (friction changes the next
    state by O(dt^2 d v): unscaled, its gradient is lost beside Adam's epsilon), Adam with a
    cosine schedule."""
    obs, act, nxt = data
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    losses = []
    for k in range(steps):
        i = torch.randint(len(obs), (batch,), generator=gen)
        loss = (model(obs[i], act[i]) - nxt[i]).abs().mean() / dt**2
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(loss.item())
    return losses
'''


def dissipation_notebook():
    cells = [
        new_markdown_cell("""\
# Learned vs true joint friction

The dissipative Lagrangian network (DLNN, `--model dlnn`) adds learned friction to the LNN:
q̈ = M⁻¹(τ − C q̇ − ∂V/∂q − D(q) q̇ − f tanh(q̇/ε)), with D(q) = L_D(q) L_D(q)ᵀ positive
semi-definite from its own network and one Coulomb coefficient fᵢ ≥ 0 per joint. The damped
systems (`urdf/*_damped.urdf`) declare joint damping dᵢ and Coulomb friction fᵢ, so the true
dissipation matrix is the constant D = diag(d). Here we compare what a DLNN learned with
that truth over the configuration space, and we roll the DLNN, the plain LNN (whose
energy-conserving prior is now wrong) and the simulator from one state with no action, to
see which model loses energy as the robot does.

With no trained run given, the notebook fits both models itself on random simulator
transitions. The **small** budget fits the damped pendulum only, in well under a minute on
a CPU; **full** fits the three damped systems (several minutes). Every number printed below
is from the budget that ran."""),
        new_code_cell("""\
# Parameters: the only cell to edit.
BUDGET = "small"   # "small" (the damped pendulum, under a minute) or "full" (three systems, several minutes)
RUNS = {}          # optional trained DLNN runs, e.g. {"acrobot_damped": "runs/acrobot_damped/mbrl-dlnn/seed0"}
SEED = 0
SYSTEMS = None     # None: the budget's systems"""),
        new_code_cell("""\
import json

import matplotlib.pyplot as plt
import numpy as np
import torch

from physmbrl.backends import accelerate
from physmbrl.physics.system import load_system
from physmbrl.models import make_dynamics_model
from physmbrl.physics.sim import Simulator, rollout
from physmbrl.tasks import SwingUpTask

torch.set_num_threads(1)
plt.rcParams.update({"figure.dpi": 60, "savefig.dpi": 60})  # small PNGs: committed with the outputs
B = {"small": dict(systems=["pendulum_damped"], transitions=4000, steps=800, batch=128, lr=1e-2, grid=41),
     "full": dict(systems=["pendulum_damped", "cartpole_damped", "acrobot_damped"], transitions=20000,
                  steps=3000, batch=256, lr=1e-2, grid=41)}[BUDGET]
SYSTEMS = SYSTEMS or B["systems"]
print(BUDGET, B)"""),
        new_code_cell(DISSIPATION_FIT_CODE),
        new_code_cell('''\
def learned_models(name):
    """(system, {"DLNN": model, "LNN": model}, how): a trained DLNN run's model if one is
    given, else both fitted here on the same transitions."""
    system = load_system(name)
    data = transitions(system, B["transitions"], np.random.default_rng(SEED), v_scale=3.0)
    models, how = {}, {}
    for kind in ("dlnn", "lnn"):
        if kind == "dlnn" and name in RUNS:
            from physmbrl.agents.mbrl import load_run
            run = load_run(RUNS[name])
            if not hasattr(run.dynamics, "dissipation_matrix"):
                raise ValueError(f"{RUNS[name]} is not a DLNN run")
            models["DLNN"], how["DLNN"] = run.dynamics, f"run {RUNS[name]}"
            continue
        torch.manual_seed(SEED)
        model = accelerate(make_dynamics_model(kind, system))  # the native backend's forward where it builds
        losses = fit(model, data, B["steps"], B["batch"], B["lr"], system.dt, SEED)
        models[kind.upper()] = model
        how[kind.upper()] = f"fitted here: {B['steps']} steps, final loss {np.mean(losses[-20:]):.3g}"
    return system, models, how


fitted = {name: learned_models(name) for name in SYSTEMS}
for name, (_, _, how) in fitted.items():
    for kind, text in how.items():
        print(f"{name:16s} {kind:5s} {text}")'''),
        new_markdown_cell("""\
## D(q) against the URDF's damping

Along a sweep of each joint over its range (revolute: [−π, π], prismatic: [−2, 2] m, the
other joints at 0), the learned D(q) against the true diag(d). The relative error is the RMS
over the sweeps of ‖D̂(q) − D‖_F, divided by ‖D‖_F. The learned Coulomb coefficients are
printed beside the URDF's."""),
        new_code_cell('''\
def sweep(system, j, k):
    """k configurations along joint j (the others at 0)."""
    lo, hi = (-2.0, 2.0) if system.joints[j].kind == "prismatic" else (-np.pi, np.pi)
    Q = np.zeros((k, system.n))
    Q[:, j] = np.linspace(lo, hi, k)
    return Q


def compare_dissipation(system, model, k):
    """Learned D(q) and Coulomb f against the URDF's, on the sweeps of every joint."""
    d_true = np.diag(system.friction.damping)
    Q = np.concatenate([sweep(system, j, k) for j in range(system.n)])
    with torch.no_grad():
        D = model.dissipation_matrix(torch.as_tensor(Q, dtype=model.dtype)).double().numpy()
        f = model.coulomb_coefficients()
    err = np.sqrt(np.mean(np.sum((D - d_true) ** 2, axis=(1, 2)))) / np.linalg.norm(d_true)
    return {"D": D, "Q": Q, "D_error": float(err),
            "coulomb": None if f is None else f.double().numpy(), "coulomb_true": system.friction.coulomb}


results = {name: compare_dissipation(system, models["DLNN"], B["grid"]) for name, (system, models, _) in fitted.items()}
for name, r in results.items():
    system = fitted[name][0]
    print(f"{name}: damping d = {system.friction.damping}, learned diag D(q) mean "
          f"{np.diagonal(r['D'], axis1=1, axis2=2).mean(0).round(4)}; relative error of D(q) {100 * r['D_error']:.1f} %")
    if r["coulomb"] is not None:
        print(f"{'':{len(name)}}  Coulomb f = {r['coulomb_true']}, learned {r['coulomb'].round(4)}")'''),
        new_code_cell("""\
for name, r in results.items():
    system, k = fitted[name][0], B["grid"]
    fig, axes = plt.subplots(1, system.n, figsize=(4.5 * system.n, 3.2), squeeze=False)
    for j in range(system.n):
        ax, rows = axes[0, j], slice(j * k, (j + 1) * k)
        x = r["Q"][rows, j]
        for i in range(system.n):
            line, = ax.plot(x, r["D"][rows, i, i], label=f"learned D[{i},{i}]")
            ax.axhline(system.friction.damping[i], color=line.get_color(), ls="--", lw=1, label=f"URDF d[{i}]")
        ax.set_xlabel(f"{system.joints[j].name} ({'m' if system.joints[j].kind == 'prismatic' else 'rad'})")
        ax.set_title(f"{name}: sweep of joint {j}")
    axes[0, 0].set_ylabel("damping (SI)")
    axes[0, -1].legend(fontsize=7)
    fig.tight_layout()
plt.show()"""),
        new_markdown_cell("""\
## Energy of a passive rollout

From one state at rest (every revolute joint at 1 rad, every cart at 0), no action, 1000
steps (an episode): the simulator's energy E(t) against the true energy of the states each
model predicts (its own rollout, one step at a time). The LNN conserves its own energy by
construction, so it cannot follow the decay; the DLNN can."""),
        new_code_cell('''\
def passive_energies(system, models, steps=1000):
    """E(t) of the simulator and of each model's own passive rollout (true energy of its states)."""
    task, sim = SwingUpTask(system), Simulator(system)
    q0 = np.zeros(system.n)
    q0[system.revolute_idx] = 1.0
    v0 = np.zeros(system.n)
    out = {"truth": rollout(sim, q0, v0, np.zeros((steps, system.n)))["energy"]}
    for kind, model in models.items():
        obs = torch.as_tensor(task.observation(q0[None], v0[None]), dtype=model.dtype)
        act = torch.zeros(1, system.n_actuators, dtype=model.dtype)
        E = [system.energy(q0, v0)]
        for _ in range(steps):
            obs = model.predict(obs, act)
            q, v = task.state_from_observation(obs.double().numpy())
            E.append(system.energy(q[0], v[0]))
        out[kind] = np.array(E)
    return out


energies = {name: passive_energies(system, models) for name, (system, models, _) in fitted.items()}
for name, e in energies.items():
    print(f"{name}: energy lost in 1000 steps: " + ", ".join(f"{k} {e[k][0] - e[k][-1]:.4f} J" for k in e))
    fig, ax = plt.subplots(figsize=(6, 3.2))
    t = np.arange(len(e["truth"])) * fitted[name][0].dt
    for k, E in e.items():
        ax.plot(t, E, label=k, ls="-" if k == "truth" else "--")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("E (J)")
    ax.set_title(f"{name}: passive rollout, no action")
    ax.legend()
plt.show()'''),
        new_code_cell("""\
headline = {"D_error": {k: r["D_error"] for k, r in results.items()},
            "coulomb": {k: None if r["coulomb"] is None else r["coulomb"].tolist() for k, r in results.items()},
            "energy_lost": {k: {m: float(E[0] - E[-1]) for m, E in e.items()} for k, e in energies.items()}}
""" + HEADLINE_CODE),
    ]
    return finish(cells)



def finish(cells):
    nb = new_notebook(cells=cells)
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    return nb


NOTEBOOKS = {"mass_matrix": mass_matrix_notebook, "imagination": imagination_notebook,
             "dissipation": dissipation_notebook}


def generate(name):
    """The notebook ``name`` without outputs, with stable cell ids (regenerating changes nothing)."""
    nb = NOTEBOOKS[name]()
    for i, cell in enumerate(nb.cells):
        cell.id = f"{name.replace('_', '-')}-{i:02d}"
    nbformat.validate(nb)
    return nb


def kernel_env() -> None:
    """The kernel inherits this environment: one thread, this checkout's physmbrl first on the
    path, the inline backend (so the figures are kept as PNG outputs)."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = "1"
    os.environ["PYTHONHASHSEED"] = "0"
    os.environ.pop("MPLBACKEND", None)
    os.environ["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])


def execute(nb, timeout: int = 900):
    """Run ``nb`` in place (cwd: the repository root) and return it."""
    from nbclient import NotebookClient

    kernel_env()
    NotebookClient(nb, timeout=timeout, kernel_name="python3", record_timing=False,
                   resources={"metadata": {"path": str(ROOT)}}).execute()
    drop_machine_lines(nb)
    return nb


MACHINE_LINES = ("physmbrl: building the native",)  # once per cache, naming its path: not an output


def drop_machine_lines(nb) -> None:
    """Remove the stderr lines that depend on this machine's cache (a cold one prints where it
    builds the native LNN kernel), so that a cold and a warm cache commit the same notebook."""
    for cell in nb.cells:
        outs = []
        for o in cell.get("outputs", []):
            if o.get("output_type") == "stream" and o.get("name") == "stderr":
                o["text"] = "".join(ln for ln in o["text"].splitlines(keepends=True) if not ln.startswith(MACHINE_LINES))
                if not o["text"]:
                    continue
            outs.append(o)
        if cell.cell_type == "code":
            cell.outputs = outs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--execute", action="store_true", help="run each notebook and write it with its outputs")
    ap.add_argument("names", nargs="*", metavar="NAME",
                    help=f"only these notebooks ({', '.join(NOTEBOOKS)}; default: all)")
    args = ap.parse_args(argv)
    unknown = [n for n in args.names if n not in NOTEBOOKS]
    if unknown:
        ap.error(f"unknown notebook {unknown[0]!r} (choose from {', '.join(NOTEBOOKS)})")
    OUT.mkdir(exist_ok=True)
    for name in args.names or NOTEBOOKS:
        nb = generate(name)
        path = OUT / f"{name}.ipynb"
        if args.execute:
            t0 = time.monotonic()
            execute(nb)
            print(f"{path}: executed in {time.monotonic() - t0:.0f} s, "
                  f"{len(nbformat.writes(nb).encode()) / 1e3:.0f} kB", file=sys.stderr)
        tmp = path.with_name(path.name + ".tmp")
        nbformat.write(nb, str(tmp))
        os.replace(tmp, path)
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
