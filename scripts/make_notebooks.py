"""Write notebooks/mass_matrix.ipynb, imagination.ipynb and dissipation.ipynb (without outputs).

The notebooks are generated so that they stay reviewable as code; edit this file, then run
``.venv/bin/python scripts/make_notebooks.py``.  tests/test_notebooks.py executes both with
their small budget.
"""

from __future__ import annotations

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

FIT_CODE = TRANSITIONS_CODE + '''

def fit(model, data, steps, batch, lr, seed=0):
    """L1 one-step loss on the next observation (the paper's model loss), AdamW."""
    obs, act, nxt = data
    gen = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(model.parameters(), lr=lr)
    losses = []
    for k in range(steps):
        i = torch.randint(len(obs), (batch,), generator=gen)
        loss = (model(obs[i], act[i]) - nxt[i]).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses
'''


def mass_matrix_notebook():
    cells = [
        new_markdown_cell("""\
# Learned vs true mass matrix and potential

A Lagrangian network (LNN) learns the system through its Lagrangian: a mass matrix
M(q) = L(q) L(q)ᵀ and a potential V(q), trained only on next-state prediction. Here we
compare what it learned with the truth that Pinocchio computes from the URDF: M(q) by the
composite rigid body algorithm (`System.mass_matrix`, CRBA), V(q) (`System.potential_energy`)
and ∂V/∂q = G(q) (`System.gravity_vector`), over the configuration space of the pendulum,
the cartpole and the acrobot.

With no trained run given, the notebook fits a small LNN itself on random simulator
transitions. The **small** budget runs in about a minute on a CPU and only shows the
pipeline (the fit is rough); **full** takes a few minutes per system and gives the
numbers worth reading. Every number printed below is from the budget that ran."""),
        new_code_cell("""\
# Parameters: the only cell to edit.
BUDGET = "small"   # "small" (under a minute on a CPU) or "full" (about 10 minutes for the three systems)
RUNS = {}          # optional trained runs, e.g. {"acrobot": "runs/acrobot-lnn"} (LNN runs of `physmbrl train`)
SEED = 0
SYSTEMS = ["pendulum", "cartpole", "acrobot"]"""),
        new_code_cell("""\
import math

import matplotlib.pyplot as plt
import numpy as np
import torch

from physmbrl.env import load_system
from physmbrl.models import make_dynamics_model
from physmbrl.sim import Simulator
from physmbrl.tasks import SwingUpTask

torch.set_num_threads(1)
B = {"small": dict(transitions=3000, steps=150, batch=128, lr=3e-3, grid=21),
     "full": dict(transitions=50000, steps=6000, batch=256, lr=1e-3, grid=41)}[BUDGET]
print(BUDGET, B)"""),
        new_code_cell(FIT_CODE),
        new_code_cell("""\
def learned_model(name):
    \"\"\"The LNN of a trained run if one is given, else a small one fitted here.\"\"\"
    system = load_system(name)
    if name in RUNS:
        from physmbrl.agents.mbrl import load_run
        run = load_run(RUNS[name])
        if not hasattr(run.dynamics, "mass_matrix"):
            raise ValueError(f"{RUNS[name]} is not an LNN run")
        return system, run.dynamics, f"run {RUNS[name]}"
    torch.manual_seed(SEED)
    model = make_dynamics_model("lnn", system)
    data = transitions(system, B["transitions"], np.random.default_rng(SEED))
    losses = fit(model, data, B["steps"], B["batch"], B["lr"], SEED)
    return system, model, f"fitted here: {B['steps']} steps, final L1 loss {np.mean(losses[-10:]):.2e}"


models = {name: learned_model(name) for name in SYSTEMS}
for name, (_, _, how) in models.items():
    print(f"{name:9s} {how}")"""),
        new_markdown_cell("""\
## Evaluation on a grid

V is compared after removing its mean over the grid: an additive constant in V changes
nothing in the dynamics, so it is never identifiable. Relative errors are RMS over the grid,
normalised by the RMS of the true quantity (per entry of M, so that entries that cross zero
are not divided by zero; the components of ∂V/∂q by the RMS of the whole true G(q), since
gravity does no work on a cart and ∂V/∂x is identically zero). Because M and V can trade a common scale where the data do not fix it
(see the last section), we also report the errors after the best common scale c* fitted to
M and ∂V/∂q together (least squares in physical units, so the larger of the two dominates
it: a scaled error can be worse than the raw one)."""),
        new_code_cell("""\
def grid_for(system, k):
    axes = []
    for j in system.joints:
        axes.append(np.linspace(-2.0, 2.0, k) if j.kind == "prismatic" else np.linspace(-np.pi, np.pi, k))
    mesh = np.meshgrid(*axes, indexing="ij")
    return axes, np.stack([m.ravel() for m in mesh], axis=1)


def evaluate(system, model, k):
    axes, Q = grid_for(system, k)
    qt = torch.as_tensor(Q, dtype=model.dtype)
    with torch.no_grad():
        M_l = model.mass_matrix(qt).numpy()
        V_l = model.potential(qt).numpy()
    G_l = model.potential_grad(qt).detach().numpy()
    M_t = np.array([system.mass_matrix(q) for q in Q])
    V_t = np.array([system.potential_energy(q) for q in Q])
    G_t = np.array([system.gravity_vector(q) for q in Q])
    V_l, V_t = V_l - V_l.mean(), V_t - V_t.mean()
    return dict(axes=axes, Q=Q, M_l=M_l, M_t=M_t, V_l=V_l, V_t=V_t, G_l=G_l, G_t=G_t)


def rel(a, b, ref=None):  # RMS(a - b) / RMS(ref), ref defaulting to b
    ref = b if ref is None else ref
    return float(np.sqrt(np.mean((a - b) ** 2)) / max(np.sqrt(np.mean(ref ** 2)), 1e-12))


def errors(e):
    n = e["M_t"].shape[1]
    num = np.sum(e["M_l"] * e["M_t"]) + np.sum(e["G_l"] * e["G_t"])
    den = np.sum(e["M_l"] ** 2) + np.sum(e["G_l"] ** 2)
    c = num / den
    out = {"c*": c}
    for scale, tag in ((1.0, ""), (c, " (x c*)")):
        out["M frob" + tag] = float(np.mean(np.linalg.norm(scale * e["M_l"] - e["M_t"], axis=(1, 2))
                                            / np.linalg.norm(e["M_t"], axis=(1, 2))))
        for i in range(n):
            for j in range(i, n):
                out[f"M{i}{j}" + tag] = rel(scale * e["M_l"][:, i, j], e["M_t"][:, i, j])
        out["V" + tag] = rel(scale * e["V_l"], e["V_t"])
        for i in range(n):  # normalised by the RMS of the whole G(q): dV/dx is 0 for a cart
            out[f"dV/dq{i}" + tag] = rel(scale * e["G_l"][:, i], e["G_t"][:, i], e["G_t"])
    return out


results = {name: evaluate(s, m, B["grid"]) for name, (s, m, _) in models.items()}
table = {name: errors(e) for name, e in results.items()}
keys = sorted({k for t in table.values() for k in t}, key=lambda k: (k.endswith("c*)"), k))
print(f"{'relative error':22s}" + "".join(f"{n:>11s}" for n in table))
for k in keys:
    print(f"{k:22s}" + "".join(f"{t[k]:11.3g}" if k in t else f"{'-':>11s}" for t in table.values()))"""),
        new_markdown_cell("## Pendulum: slices over the angle"),
        new_code_cell("""\
def plot_1dof(name):
    e, (s, _, how) = results[name], models[name]
    q = e["Q"][:, 0]
    fig, ax = plt.subplots(1, 3, figsize=(12, 3.2))
    for a, (lab, l, t) in zip(ax, [("M(q) [kg m²]", e["M_l"][:, 0, 0], e["M_t"][:, 0, 0]),
                                   ("V(q) - mean [J]", e["V_l"], e["V_t"]),
                                   ("∂V/∂q [N m]", e["G_l"][:, 0], e["G_t"][:, 0])]):
        a.plot(q, t, "k-", label="Pinocchio")
        a.plot(q, l, "C1--", label="LNN")
        a.set_xlabel(s.joints[0].name + " [rad]")
        a.set_title(lab)
        a.legend(fontsize=8)
    fig.suptitle(f"{name} ({how})")
    fig.tight_layout()
    plt.show()


for name in SYSTEMS:
    if models[name][0].n == 1:
        plot_1dof(name)"""),
        new_markdown_cell("""\
## Cartpole and acrobot: heatmaps over the configuration space

Rows: each entry of M, then V and ∂V/∂q. Columns: Pinocchio and the LNN on one common
colour scale (the colour bar beside the LNN), and the error (learned − true) on its own
symmetric scale."""),
        new_code_cell("""\
def plot_2dof(name):
    e, (s, _, how) = results[name], models[name]
    (x0, x1), k = e["axes"], len(e["axes"][0])
    rows = [(f"M{i}{j}", e["M_t"][:, i, j], e["M_l"][:, i, j]) for i in range(2) for j in range(i, 2)]
    rows += [("V - mean", e["V_t"], e["V_l"])]
    rows += [(f"∂V/∂q{i}", e["G_t"][:, i], e["G_l"][:, i]) for i in range(2)]
    fig, ax = plt.subplots(len(rows), 3, figsize=(10, 2.4 * len(rows)), squeeze=False, layout="constrained")
    ext = [x1[0], x1[-1], x0[0], x0[-1]]
    for r, (lab, t, l) in enumerate(rows):
        lo, hi = min(t.min(), l.min()), max(t.max(), l.max())
        hi = max(hi, lo + 1e-9)
        elim = max(np.abs(l - t).max(), 1e-9)
        for c, (img, ttl) in enumerate([(t, "Pinocchio"), (l, "LNN"), (l - t, "LNN - true")]):
            kw = dict(cmap="viridis", vmin=lo, vmax=hi) if c < 2 else dict(cmap="RdBu_r", vmin=-elim, vmax=elim)
            im = ax[r, c].imshow(img.reshape(k, k), origin="lower", extent=ext, aspect="auto", **kw)
            ax[r, c].set_title(f"{lab}: {ttl}", fontsize=9)
            ax[r, c].set_xlabel(s.joints[1].name, fontsize=8)
            ax[r, c].set_ylabel(s.joints[0].name, fontsize=8)
            if c > 0:
                fig.colorbar(im, ax=ax[r, c], shrink=0.9)
    fig.suptitle(f"{name} ({how})")
    plt.show()


def plot_slices(name):
    \"\"\"M entries along the second coordinate, with the first at the middle of its range.\"\"\"
    e, (s, _, _) = results[name], models[name]
    k = len(e["axes"][0])
    mid = slice((k // 2) * k, (k // 2 + 1) * k)
    x = e["axes"][1]
    fig, ax = plt.subplots(1, 3, figsize=(12, 3))
    for a, (i, j) in zip(ax, [(0, 0), (0, 1), (1, 1)]):
        a.plot(x, e["M_t"][mid, i, j], "k-", label="Pinocchio (CRBA)")
        a.plot(x, e["M_l"][mid, i, j], "C1--", label="LNN")
        a.set_title(f"M{i}{j} at {s.joints[0].name} = {e['axes'][0][k // 2]:.2f}", fontsize=9)
        a.set_xlabel(s.joints[1].name)
    ax[0].legend(fontsize=8)
    fig.tight_layout()
    plt.show()


for name in SYSTEMS:
    if models[name][0].n == 2:
        plot_2dof(name)
        plot_slices(name)"""),
        new_markdown_cell("""\
## What the data can identify

The model sees only transitions (q, q̇, a) → (q', q̇'), with the torque τ = B·a entering
through the known actuation matrix B (zero rows for unactuated joints). What the data pin
down is therefore the acceleration q̈ = M⁻¹(Bτ − C q̇ − G), not M and V themselves:

- **Additive constant in V.** Never identifiable; we compare V − mean(V).
- **Passive data only (a = 0, or no actuators).** M and V are identifiable at best **up to
  a common scale**: the Lagrangian c·(T − V) has the same equations of motion for every
  c > 0, so cM and cV fit the data exactly as well. Only the torque's known scale breaks
  this, and only where it excites the system.
- **Actuated directions.** Varying a identifies M⁻¹B at every visited q: the columns of the
  *inverse* mass matrix belonging to actuated joints (pendulum: all of M; cartpole: the
  cart's column of M⁻¹; acrobot: the elbow's column of M⁻¹).
- **Unactuated joints.** The equation of a passive joint p (row p of
  M q̈ + C q̇ + G = Bτ) has a zero right-hand side, so the data fix it only up to a factor
  λ, and μ times it could be added to an actuated row a without changing any solution. The
  transformed mass matrix must stay symmetric, which (for constant λ, μ) needs
  (1 − λ)·M_ap(q) = ±μ·M_pp(q) at every q: unless λ = 1 and μ = 0, the coupling entry would
  have to be a constant multiple of the passive diagonal entry. It is not, for the cartpole
  (M01 ∝ cos θ, M11 constant) nor for the acrobot (M01 = c + b cos q2, M00 = a + 2b cos q2,
  a ≠ 2c). So the passive links' inertia and gravity are identifiable, but only *through the
  coupling*, and only as well as the data excite it: expect those entries (cartpole: M11 and
  ∂V/∂θ; acrobot: M00 and ∂V/∂q0) to be learned last and worst. (Multipliers that vary with
  q are not ruled out by this argument: it is a consistency check, not a proof.)
  One full-budget run (seed 0, 50 000 transitions, 6000 steps) showed exactly this pattern:
  pendulum and acrobot entries within about 4 %, the cart's M00 within 1 %, but the pole's
  M01, M11, V and ∂V/∂θ 43–61 % off, M01 and M11 both about 1.5 times too large, close
  to the scaled-passive-row direction that the weak coupling of a 0.1 kg pole to a 1 kg cart
  only faintly penalises.
- **Unvisited configurations.** Identifiability is local: outside the states the data
  cover (here, cart positions beyond ±2 m), M and V are extrapolations of the networks."""),
    ]
    nb = new_notebook(cells=cells)
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    return nb


def imagination_notebook():
    cells = [
        new_markdown_cell("""\
# Imagined vs true rollouts

The agent learns its behaviour inside its dynamics model's *imagination*: T-step rollouts
of the learned model under the actor's actions (the paper's T = 16). Here we roll a learned
model and the true simulator from the same states under the same actions, and look at
how they part: state and energy error over the horizon, the joint trajectories, and a
meshcat replay with the imagined robots as translucent violet ghosts beside the true one.

With no trained run given, the notebook fits a small LNN and a small DNN itself on random
simulator transitions. The **small** budget runs in about a minute on a CPU (the fit is
rough); **full** takes a few minutes."""),
        new_code_cell("""\
# Parameters: the only cell to edit.
BUDGET = "small"   # "small" (about a minute on a CPU) or "full" (several minutes)
RUN_DIR = None     # optional trained run of `physmbrl train` (its dynamics model is used)
SYSTEM = "acrobot"
HORIZON = 16       # imagination horizon in steps (the paper's T)
N_GHOSTS = 2       # imagined robots in the replay
SEED = 0"""),
        new_code_cell("""\
import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import display

from physmbrl.commands.simulate import simulate
from physmbrl.env import load_system
from physmbrl.models import make_dynamics_model
from physmbrl.sim import Simulator
from physmbrl.tasks import SwingUpTask
from physmbrl.viz import ghost_starts, imagine_segments, replay_scene, rollout_errors, torch_step_fn
from physmbrl.viz.plots import plot_rollout_errors

torch.set_num_threads(1)
B = {"small": dict(transitions=3000, steps=150, batch=128, lr=3e-3, rollout=300),
     "full": dict(transitions=50000, steps=6000, batch=256, lr=1e-3, rollout=1000)}[BUDGET]
print(BUDGET, B)"""),
        new_code_cell(FIT_CODE),
        new_code_cell("""\
system = load_system(SYSTEM)
task = SwingUpTask(system)
models = {}
if RUN_DIR is not None:
    from physmbrl.agents.mbrl import load_run
    run = load_run(RUN_DIR)
    system, task = run.system, run.task
    models[f"run {RUN_DIR}"] = run.dynamics
else:
    data = transitions(system, B["transitions"], np.random.default_rng(SEED))
    for kind in ("lnn", "dnn"):
        torch.manual_seed(SEED)
        m = make_dynamics_model(kind, system)
        losses = fit(m, data, B["steps"], B["batch"], B["lr"], SEED)
        models[kind.upper()] = m
        print(f"{kind}: {B['steps']} steps, final L1 loss {np.mean(losses[-10:]):.2e}")"""),
        new_markdown_cell("""\
## The true rollout and the imagined segments

A true trajectory from the task's hanging start under a sinusoidal excitation
(`physmbrl simulate --policy sine`). Every ghost is re-anchored on the true state every
HORIZON steps (ghosts staggered), and between anchors it follows the model under the true
actions."""),
        new_code_cell("""\
traj = simulate(system, B["rollout"], "sine", SEED)
q, v, act, dt = traj["q"], traj["v"], traj["action"], traj["dt"]
segments = ghost_starts(len(act), N_GHOSTS, HORIZON)
imagined = {name: imagine_segments(torch_step_fn(m), task, q, v, act, segments) for name, m in models.items()}
errs = {name: rollout_errors(system, q, v, g) for name, g in imagined.items()}
for name, e in errs.items():
    print(f"{name}: after {HORIZON} steps ({HORIZON * dt:.2f} s) mean state error {e['state_error'][-1]:.3g} "
          f"(positions {e['position_error'][-1]:.3g} rad or m, velocities {e['velocity_error'][-1]:.3g}), "
          f"mean |E_imagined - E_true| {e['energy_error'][-1]:.3g} J  ({int(e['count'][-1])} segments)")"""),
        new_code_cell("""\
fig, ax = plt.subplots(1, 2, figsize=(11, 3.4))
for name, e in errs.items():
    ax[0].plot(e["steps"] * dt, e["state_error"], "o-", ms=3, label=name)
    ax[1].plot(e["steps"] * dt, e["energy_error"], "o-", ms=3, label=name)
ax[0].set_title("state error ||(Δq, Δq̇)||")
ax[1].set_title("energy error |E(imagined) − E(true)| [J]")
for a in ax:
    a.set_xlabel("imagination time [s]")
    a.grid(alpha=0.3)
    a.legend()
fig.tight_layout()
plt.show()"""),
        new_code_cell("""\
name0 = next(iter(imagined))
t = np.arange(len(q)) * dt
fig, ax = plt.subplots(system.n, 1, figsize=(11, 2.2 * system.n), sharex=True, squeeze=False)
for i, j in enumerate(system.joints):
    ax[i, 0].plot(t, q[:, i], "k-", lw=1.5, label="true")
    for k, g in enumerate(imagined[name0]):
        if g.ghost == 0:
            tt = (g.start + np.arange(len(g.q))) * dt
            ax[i, 0].plot(tt, g.q[:, i], "-", color="C4", lw=1, label=f"{name0}, imagined" if k == 0 else None)
    ax[i, 0].set_ylabel(j.name)
ax[0, 0].legend(loc="upper right", fontsize=8)
ax[-1, 0].set_xlabel("time [s]")
fig.tight_layout()
plt.show()"""),
        new_markdown_cell("""\
## Replay in meshcat

The true robot in its URDF colours; the ghosts (translucent violet) are the first model's
imagination. Drag to orbit, scroll to zoom; the animation controls are under
*Open Controls → Animations*. The same view comes from the command line with
`physmbrl replay RUN_DIR --html replay.html`."""),
        new_code_cell("""\
scene, info = replay_scene(system, q, dt, imagined[name0], N_GHOSTS,
                           caption=f"{system.name}: true vs {name0} imagination (violet), horizon {HORIZON}")
print(info)
display(scene.ipython_html(height=420))"""),
        new_code_cell("""\
plot_rollout_errors(errs[name0], title=f"{system.name}: {name0} imagined vs true", dt=dt)
plt.show()"""),
    ]
    nb = new_notebook(cells=cells)
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    return nb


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
import matplotlib.pyplot as plt
import numpy as np
import torch

from physmbrl.env import load_system
from physmbrl.models import make_dynamics_model
from physmbrl.sim import Simulator, rollout
from physmbrl.tasks import SwingUpTask

torch.set_num_threads(1)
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
        model = make_dynamics_model(kind, system)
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
    ]
    nb = new_notebook(cells=cells)
    nb.metadata["kernelspec"] = {"name": "python3", "display_name": "Python 3", "language": "python"}
    return nb


def main() -> None:
    OUT.mkdir(exist_ok=True)
    for name, nb in (("mass_matrix", mass_matrix_notebook()), ("imagination", imagination_notebook()),
                     ("dissipation", dissipation_notebook())):
        for i, cell in enumerate(nb.cells):  # stable ids: regenerating changes nothing
            cell.id = f"{name.replace('_', '-')}-{i:02d}"
        nbformat.validate(nb)
        path = OUT / f"{name}.ipynb"
        nbformat.write(nb, str(path))
        print(path)


if __name__ == "__main__":
    main()
