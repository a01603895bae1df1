"""The notebooks run top to bottom with their small budget, and their headline numbers hold.

Each executed notebook gets one extra *probe* cell appended (here, never committed) that
prints the notebook's variables as one JSON line (``PHYSMBRL_PROBE {...}``), after rerunning
the notebook's own comparison cell with reference models in place of the learned ones:

- an *oracle* that returns the truth (Pinocchio's CRBA, V and G; the true simulator step),
  which must score 0, and for the mass matrix the truth scaled by 1.1, which must score
  exactly 10 %: so a comparison against the wrong truth (wrong q, wrong actions, shifted
  trajectory, wrong system) or a wrong error formula cannot pass;
- for the rollouts, the *identity* model (the state never changes), a bar the fitted LNN
  must clear by a wide margin.

The "truth" of the mass-matrix notebook is also checked against textbook formulas, the
learned models' errors are bounded where an untrained model cannot reach (calibration
below: the small budget, seed 0, against the same notebook with the fit cut to 30 and to
0 steps), and the numbers the notebook *prints* are checked to be these same numbers.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient
from nbformat.v4 import new_code_cell

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = ["mass_matrix.ipynb", "imagination.ipynb", "dissipation.ipynb"]
PROBE = "PHYSMBRL_PROBE "


def run_notebook(path: Path, tmp_path: Path, monkeypatch, probe=None, edits=()):
    """Execute the notebook and return it with outputs.  ``probe(nb) -> source`` of a cell
    to append; ``edits``: ``(old, new)`` source replacements in its code cells (calibration)."""
    nb = nbformat.read(str(path), as_version=4)
    params = nb.cells[1].source
    assert 'BUDGET = "small"' in params, "the first code cell is the parameter cell, small budget by default"
    for old, new in edits:
        hits = [c for c in nb.cells if c.cell_type == "code" and old in c.source]
        assert hits, f"edit target not found: {old!r}"
        for c in hits:
            c.source = c.source.replace(old, new)
    if probe is not None:
        nb.cells.append(new_code_cell(probe(nb)))
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.setenv("MKL_NUM_THREADS", "1")
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's inline backend keeps the figures
    client = NotebookClient(nb, timeout=300, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError if any cell raises
    return nb


def outputs_text(nb) -> str:
    text = []
    for c in nb.cells:
        for o in c.get("outputs", []):
            text.append(o.get("text", ""))
            text.extend(str(v) for k, v in o.get("data", {}).items() if k.startswith("text/"))
    return "\n".join(text)


def images(nb) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells for o in c.get("outputs", []))


def cell_source(nb, marker: str) -> str:
    """The source of the one code cell that contains ``marker``."""
    hits = [c.source for c in nb.cells if c.cell_type == "code" and marker in c.source]
    assert len(hits) == 1, f"{len(hits)} cells contain {marker!r}"
    return hits[0]


def probe_result(nb) -> dict:
    lines = [ln for ln in outputs_text(nb).splitlines() if ln.startswith(PROBE)]
    assert len(lines) == 1, f"expected one probe line, got {len(lines)}"
    return json.loads(lines[0][len(PROBE):])


def text_without_probe(nb) -> str:
    return "\n".join(ln for ln in outputs_text(nb).splitlines() if not ln.startswith(PROBE))


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_committed_without_outputs(name):
    nb = nbformat.read(str(ROOT / "notebooks" / name), as_version=4)
    nbformat.validate(nb)
    assert all(not c.get("outputs") and c.get("execution_count") is None
               for c in nb.cells if c.cell_type == "code")
    assert sum(c.cell_type == "code" and "BUDGET =" in c.source for c in nb.cells) == 1


# -- mass_matrix.ipynb ------------------------------------------------------------------
MASS_PROBE = '''\
import contextlib
import io
import json


class _Truth(torch.nn.Module):
    """An "LNN" that returns c times Pinocchio's M(q), V(q) and dV/dq: the oracle of the comparison."""

    def __init__(self, system, c=1.0):
        super().__init__()
        self.s, self.c = system, c
        self.dtype = torch.float64

    def mass_matrix(self, q):
        return self.c * torch.as_tensor(np.array([self.s.mass_matrix(x) for x in q.numpy()]))

    def potential(self, q):
        return self.c * torch.as_tensor(np.array([self.s.potential_energy(x) for x in q.numpy()]))

    def potential_grad(self, q):
        return self.c * torch.as_tensor(np.array([self.s.gravity_vector(x) for x in q.numpy()]))


# Rerun the notebook's own evaluation cell with the oracles as the learned models.
_saved = {k: globals()[k] for k in ("models", "results", "table", "keys")}
_ref = {}
for _tag, _c in (("oracle", 1.0), ("oracle_x1.1", 1.1)):
    models = {name: (s, _Truth(s, _c), _tag) for name, (s, _, _) in _saved["models"].items()}
    with contextlib.redirect_stdout(io.StringIO()):
        exec(_CELL, globals())
    _ref[_tag] = table
globals().update(_saved)
print("PHYSMBRL_PROBE " + json.dumps({
    "table": table, **_ref,
    "truth": {name: {k: np.asarray(e[k]).tolist() for k in ("Q", "M_t", "V_t", "G_t")}
              for name, e in results.items()},
}))
'''


def mass_probe(nb) -> str:
    return f"_CELL = {cell_source(nb, 'table = {name: errors(e)')!r}\n" + MASS_PROBE


# Textbook rigid-body models of the URDFs (README.md, Systems: g = 9.8, pendulum a
# point mass 1 kg at 1 m; cartpole cart 1 kg, pole and acrobot links uniform rods 0.1 kg,
# 1 m), theta = 0 upright: an independent check that the notebook's "truth" is the physics.
G, MP, LP, RP, IP, MC = 9.8, 0.1, 1.0, 0.5, 0.1 / 12.0, 1.0


def textbook(name, Q):
    """M (N, n, n), V (N,) and dV/dq (N, n) at the configurations Q (N, n)."""
    if name == "pendulum":
        q = Q[:, 0]
        return np.ones((len(q), 1, 1)), G * np.cos(q), -G * np.sin(q)[:, None]
    if name == "cartpole":
        th = Q[:, 1]
        c = np.cos(th)
        M = np.stack([np.stack([np.full_like(c, MC + MP), MP * RP * c], -1),
                      np.stack([MP * RP * c, np.full_like(c, IP + MP * RP**2)], -1)], -2)
        return M, MP * G * RP * c, np.stack([np.zeros_like(th), -MP * G * RP * np.sin(th)], -1)
    if name == "acrobot":
        q1, q2 = Q[:, 0], Q[:, 1]
        c2 = np.cos(q2)
        M11 = 2 * IP + MP * RP**2 + MP * (LP**2 + RP**2 + 2 * LP * RP * c2)
        M12 = IP + MP * (RP**2 + LP * RP * c2)
        M22 = np.full_like(c2, IP + MP * RP**2)
        M = np.stack([np.stack([M11, M12], -1), np.stack([M12, M22], -1)], -2)
        V = MP * G * RP * np.cos(q1) + MP * G * (LP * np.cos(q1) + RP * np.cos(q1 + q2))
        dV = np.stack([-MP * G * (RP + LP) * np.sin(q1) - MP * G * RP * np.sin(q1 + q2),
                       -MP * G * RP * np.sin(q1 + q2)], -1)
        return M, V, dV
    raise KeyError(name)


# Bounds on the small budget's learned-vs-true relative errors (RMS over the grid / RMS of
# the truth; see the notebook).  Measured when written (seed 0, small budget = 150 fit
# steps), with the fit cut to 30 steps, and sabotaged (0 steps: the initialised LNN):
#                   150 steps   30 steps   untrained   bound
#   pendulum M frob   0.020       0.36       0.81       0.1
#            V        0.009       0.42       1.00       0.1
#            dV/dq0   0.013       0.42       1.00       0.1
#   cartpole M frob   0.19        0.24       1.48       0.4
#   acrobot  M frob   0.38        4.4        5.6        1.0
#            M00      0.25        3.4        3.9        0.6
#            M01      0.32        1.9        3.8        0.6
#            M11      0.32        0.59       3.9        0.6
#            V        0.29        0.57       1.00       0.6
#            dV/dq0   0.40        0.77       1.34       0.8
# Only what the small budget identifies, and what separates from the untrained model, is
# bounded: the cartpole's passive pole (M01, M11, V, dV/dtheta: 3.0, 3.2, 2.6, 3.7 after 150
# steps) is learned last and worst (the notebook's last section says why), its constant
# M00 = 1.1 is met about as well by the initial network (0.11 vs 0.06), the acrobot's
# dV/dq1 separates too little (0.21 vs 0.45), and the errors after the best common scale c*
# do not separate at all (acrobot M frob x c*: 0.83 fitted, 0.59 untrained).
MASS_BOUNDS = {
    "pendulum": {"M frob": 0.1, "M00": 0.1, "V": 0.1, "dV/dq0": 0.1},
    "cartpole": {"M frob": 0.4},
    "acrobot": {"M frob": 1.0, "M00": 0.6, "M01": 0.6, "M11": 0.6, "V": 0.6, "dV/dq0": 0.8},
}


def printed_table(text: str, systems) -> dict:
    """The notebook's printed error table as {system: {row: value}}."""
    lines = text.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("relative error"))
    assert lines[head].split()[2:] == list(systems), lines[head]
    out = {s: {} for s in systems}
    for ln in lines[head + 1:]:
        m = re.match(r"^(.{22})((?:\s+\S+){%d})\s*$" % len(systems), ln)
        if not m:
            break
        for s, v in zip(systems, m.group(2).split()):
            if v != "-":
                out[s][m.group(1).strip()] = float(v)
    return out


def test_mass_matrix_notebook(tmp_path, monkeypatch):
    nb = run_notebook(ROOT / "notebooks" / "mass_matrix.ipynb", tmp_path, monkeypatch, probe=mass_probe)
    nbformat.write(nb, str(tmp_path / "mass_matrix.out.ipynb"))
    res = probe_result(nb)
    table, systems = res["table"], ["pendulum", "cartpole", "acrobot"]
    assert list(table) == systems
    text = text_without_probe(nb)
    assert "M frob" in text and "dV/dq0" in text and "c*" in text
    assert images(nb) >= 5  # pendulum slices, 2 heatmap figures, 2 slice figures

    # The "truth" the notebook compares with is the textbook physics at the grid points.
    for name in systems:
        t = res["truth"][name]
        Q = np.array(t["Q"])
        M, V, dV = textbook(name, Q)
        assert len(Q) == (21 if name == "pendulum" else 21 ** 2)  # the small budget's grid
        np.testing.assert_allclose(np.array(t["M_t"]), M, atol=1e-10, rtol=0)
        np.testing.assert_allclose(np.array(t["V_t"]), V - V.mean(), atol=1e-10, rtol=0)
        np.testing.assert_allclose(np.array(t["G_t"]), dV, atol=1e-10, rtol=0)
    # The comparison is right: the truth scored as the "learned" model has zero error and
    # c* = 1; the truth scaled by 1.1 has exactly 10 % error in every entry of M, in V and in
    # dV/dq (each component relative to the RMS of all of G), c* = 1/1.1 and, after c*, none.
    for name in systems:
        o, o11 = res["oracle"][name], res["oracle_x1.1"][name]
        G_t = np.array(res["truth"][name]["G_t"])
        assert o["c*"] == pytest.approx(1.0, abs=1e-12) and o11["c*"] == pytest.approx(1 / 1.1, abs=1e-12)
        assert set(o) == set(o11) == set(table[name])
        for key in o:
            if key == "c*":
                continue
            expect = 0.1
            if key.startswith("dV/dq"):
                i = int(key[5])
                expect = 0.1 * np.sqrt(np.mean(G_t[:, i] ** 2) / np.mean(G_t ** 2))
            if key.endswith("(x c*)"):
                expect = 0.0
            assert o[key] == pytest.approx(0.0, abs=1e-9), (name, key, o[key])
            assert o11[key] == pytest.approx(expect, abs=1e-9), (name, key, o11[key], expect)
    # The fitted LNN's headline errors, below what an untrained one reaches.
    for name, bounds in MASS_BOUNDS.items():
        for key, bound in bounds.items():
            assert table[name][key] <= bound, (name, key, table[name][key], bound)
    # What is printed is these numbers (to the 3 digits printed).
    printed = printed_table(text, systems)
    for name in systems:
        assert set(printed[name]) == set(table[name])
        for key, value in table[name].items():
            assert printed[name][key] == pytest.approx(value, rel=6e-3, abs=1e-12), (name, key)


# -- imagination.ipynb ------------------------------------------------------------------
IMAGINATION_PROBE = '''\
import contextlib
import io
import json
from physmbrl.viz.replay import simulator_step_fn


class _TrueStep(torch.nn.Module):
    """The true simulator (RK4, as `simulate`) as a dynamics model: the oracle."""

    def __init__(self):
        super().__init__()
        self.step = simulator_step_fn(system, task)

    def forward(self, obs, action):
        return torch.as_tensor(self.step(obs.numpy(), action.numpy()))


class _Frozen(torch.nn.Module):
    """The state never changes: the bar any fitted model must clear."""

    def forward(self, obs, action):
        return obs.clone()


# Rerun the notebook's own rollout-comparison cell with the references as the models.
_saved = {k: globals()[k] for k in ("models", "traj", "q", "v", "act", "dt", "segments", "imagined", "errs")}
models = {"oracle": _TrueStep(), "identity": _Frozen()}
with contextlib.redirect_stdout(io.StringIO()):
    exec(_CELL, globals())
_ref_errs = errs
globals().update(_saved)
_keys = ("state_error", "position_error", "velocity_error", "energy_error", "count")
print("PHYSMBRL_PROBE " + json.dumps({
    "horizon": HORIZON, "dt": float(dt), "T": len(act),
    "errs": {k: {kk: np.asarray(e[kk]).tolist() for kk in _keys} for k, e in errs.items()},
    "refs": {k: {kk: np.asarray(e[kk]).tolist() for kk in _keys} for k, e in _ref_errs.items()},
}))
'''


def imagination_probe(nb) -> str:
    return f"_CELL = {cell_source(nb, 'errs = {name: rollout_errors')!r}\n" + IMAGINATION_PROBE


# Imagined-vs-true errors (mean over segments; the acrobot under the sine excitation, 300
# steps, whose |v| reaches 75 rad/s, far outside the fit's v ~ N(0, 2): the small budget's
# errors are large).  Measured when written (seed 0) for the small budget (150 fit steps),
# 30 fit steps, 0 fit steps (untrained) and the identity model (state frozen):
#                        150 steps   30 steps   untrained   identity   bound
#   LNN state, step 1      1.30        1.66       3.06        3.12      2.0
#       state, step 16     4.72        5.27      10.45       11.71      7.5
#       position, step 16  0.35        0.49       1.24        1.61      0.8
#       velocity, step 16  4.70        5.24      10.32       11.47      7.5
#       energy, step 16    2.15        2.83       6.62        3.31      4.0   [J]
#   DNN state, step 1      3.28        4.27      22.0         3.12      6.0
#       state, step 16    14.6        18.7       22.5        11.71     18.5
#       position, step 16  2.45        2.03       2.09        1.61      -
#       velocity, step 16 14.3        18.5       22.3        11.47     18.5
#       energy, step 16    5.03        5.81       9.43        3.31      7.5   [J]
# (the small budget's DNN imagines worse than the identity model over 16 steps; the LNN
# must beat it by a wide margin: 0.40 of it fitted, 0.89 untrained).
IMAGINATION_BOUNDS = {  # model: {(quantity, step): bound}
    "LNN": {("state_error", 1): 2.0, ("state_error", 16): 7.5, ("position_error", 16): 0.8,
            ("velocity_error", 16): 7.5, ("energy_error", 16): 4.0},
    "DNN": {("state_error", 1): 6.0, ("state_error", 16): 18.5, ("velocity_error", 16): 18.5,
            ("energy_error", 16): 7.5},
}


def test_imagination_notebook(tmp_path, monkeypatch):
    nb = run_notebook(ROOT / "notebooks" / "imagination.ipynb", tmp_path, monkeypatch, probe=imagination_probe)
    nbformat.write(nb, str(tmp_path / "imagination.out.ipynb"))
    res = probe_result(nb)
    text = text_without_probe(nb)
    assert "LNN: after 16 steps" in text and "DNN: after 16 steps" in text
    assert "MeshCat.Viewer" in text and "srcdoc" in text  # the embedded replay
    assert images(nb) >= 3
    H = res["horizon"]
    assert H == 16 and res["T"] == 300 and set(res["errs"]) == {"LNN", "DNN"}

    # The comparison is right: the true simulator, imagined the notebook's way (same starts,
    # same actions), has no error at any step, while the identity model's grows at once.
    oracle, ident = res["refs"]["oracle"], res["refs"]["identity"]
    assert len(oracle["state_error"]) == H + 1
    assert max(oracle["state_error"]) < 1e-9 and max(oracle["energy_error"]) < 1e-9, oracle
    assert ident["state_error"][0] == 0.0 and min(ident["state_error"][1:]) > 1.0, ident
    for name, e in res["errs"].items():
        assert e["count"] == oracle["count"] and min(e["count"]) >= res["T"] // H
        assert e["state_error"][0] == 0.0 and e["energy_error"][0] == 0.0  # anchored on the truth
        for (key, step), bound in IMAGINATION_BOUNDS[name].items():
            assert e[key][step] <= bound, (name, key, step, e[key][step], bound)
    lnn, dnn = res["errs"]["LNN"], res["errs"]["DNN"]
    assert lnn["state_error"][H] <= 0.6 * ident["state_error"][H], (lnn["state_error"][H], ident["state_error"][H])
    assert lnn["state_error"][H] < dnn["state_error"][H]
    # What is printed is these numbers.
    for name, e in res["errs"].items():
        m = re.search(rf"^{name}: after {H} steps \(([\d.]+) s\) mean state error (\S+) \(positions (\S+) "
                      rf"rad or m, velocities (\S+)\), mean \|E_imagined - E_true\| (\S+) J", text, re.M)
        assert m, name
        assert float(m.group(1)) == pytest.approx(H * res["dt"])
        for got, key in zip(m.groups()[1:], ("state_error", "position_error", "velocity_error", "energy_error")):
            assert float(got) == pytest.approx(e[key][H], rel=6e-3), (name, key)


# -- dissipation.ipynb ------------------------------------------------------------------
DISSIPATION_PROBE = '''\
import contextlib
import io
import json
from physmbrl.viz.replay import simulator_step_fn


class _TrueFriction:
    """A "DLNN" whose D(q) is c times the URDF's diag(d) and whose Coulomb f is the URDF's."""

    def __init__(self, system, c=1.0):
        self.s, self.c, self.dtype = system, c, torch.float64

    def dissipation_matrix(self, q):
        return self.c * torch.diag(torch.as_tensor(self.s.friction.damping)).expand(len(q), -1, -1)

    def coulomb_coefficients(self):
        return torch.as_tensor(self.s.friction.coulomb)


class _TrueStep:
    """The true simulator as a dynamics model (RK4, as `simulate`): the oracle of the rollout."""

    def __init__(self, system):
        self.step, self.dtype = simulator_step_fn(system, SwingUpTask(system)), torch.float64

    def predict(self, obs, action):
        return torch.as_tensor(self.step(obs.numpy(), action.numpy()))


_ref = {}
with contextlib.redirect_stdout(io.StringIO()):
    for _tag, _c in (("oracle", 1.0), ("oracle_x1.1", 1.1)):
        _ref[_tag] = {name: compare_dissipation(system, _TrueFriction(system, _c), B["grid"])["D_error"]
                      for name, (system, _, _) in fitted.items()}
    _ref["true_step"] = {name: passive_energies(system, {"oracle": _TrueStep(system)}) for name, (system, _, _)
                         in fitted.items()}
print("PHYSMBRL_PROBE " + json.dumps({
    "systems": list(fitted), "steps": B["steps"],
    "D_error": {k: r["D_error"] for k, r in results.items()},
    "coulomb": {k: r["coulomb"].tolist() for k, r in results.items()},
    "damping": {k: fitted[k][0].friction.damping.tolist() for k in fitted},
    "energies": {k: {m: np.asarray(E).tolist() for m, E in e.items()} for k, e in energies.items()},
    "oracle": _ref["oracle"], "oracle_x1.1": _ref["oracle_x1.1"],
    "true_step": {k: {m: np.asarray(E).tolist() for m, E in e.items()} for k, e in _ref["true_step"].items()},
}))
'''

# The small budget (seed 0, the damped pendulum, d = 0.1, f = 0.05), measured when written
# with the fit at 800 steps (the budget), cut to 40, and 0 (the initialised DLNN):
#                                   800 steps   40 steps   untrained   bound
#   relative error of D(q)            0.048       1.00       0.51       0.15
#   energy lost in 1000 steps [J]:
#     truth 13.58; DLNN               13.66       1.75       1.12       within 10 % of the truth
#                  LNN                -0.005      0.04       6.57       within 5 % of the truth's, in size
# (the learned Coulomb coefficient, 0.067 after 800 steps, is not bounded: the untrained
# 0.049 is nearer 0.05 by chance).
DISSIPATION_BOUND = 0.15


def test_dissipation_notebook(tmp_path, monkeypatch):
    nb = run_notebook(ROOT / "notebooks" / "dissipation.ipynb", tmp_path, monkeypatch,
                      probe=lambda nb: DISSIPATION_PROBE)
    nbformat.write(nb, str(tmp_path / "dissipation.out.ipynb"))
    res = probe_result(nb)
    text = text_without_probe(nb)
    assert res["systems"] == ["pendulum_damped"] and res["steps"] == 800
    assert images(nb) >= 2  # the D(q) sweeps and the passive energies
    name = "pendulum_damped"
    assert res["damping"][name] == [0.1]  # the URDF's (scripts/make_urdfs.py)
    # The comparison is right: the truth scores 0, the truth scaled by 1.1 exactly 10 %.
    assert res["oracle"][name] == pytest.approx(0.0, abs=1e-12)
    assert res["oracle_x1.1"][name] == pytest.approx(0.1, abs=1e-12)
    # The rollout is right: the true simulator run the notebook's way gives the truth's energies.
    e, o = res["energies"][name], res["true_step"][name]
    assert len(e["truth"]) == len(e["DLNN"]) == len(e["LNN"]) == 1001
    np.testing.assert_allclose(o["oracle"], o["truth"], atol=1e-9, rtol=0)
    np.testing.assert_allclose(e["truth"], o["truth"], atol=0, rtol=0)
    # The fitted DLNN learned the damping and the decay; the LNN cannot lose energy.
    assert res["D_error"][name] <= DISSIPATION_BOUND, res["D_error"][name]
    lost = {k: E[0] - E[-1] for k, E in e.items()}
    assert lost["truth"] > 10.0
    assert abs(lost["DLNN"] - lost["truth"]) <= 0.1 * lost["truth"], lost
    assert abs(lost["LNN"]) <= 0.05 * lost["truth"], lost
    # What is printed is these numbers.
    m = re.search(r"relative error of D\(q\) ([\d.]+) %", text)
    assert m and float(m.group(1)) == pytest.approx(100 * res["D_error"][name], abs=0.051)
    m = re.search(r"energy lost in 1000 steps: truth (\S+) J, DLNN (\S+) J, LNN (\S+) J", text)
    assert m, text
    for got, key in zip(m.groups(), ("truth", "DLNN", "LNN")):
        assert float(got) == pytest.approx(lost[key], abs=6e-5)

