"""The notebooks: committed with their outputs, and those outputs are what the code computes.

Each notebook ends by printing its headline numbers as one JSON line (``HEADLINE {...}``).
Every test here re-executes a notebook and checks

(a) its headline numbers against independent computations in this process: the pretrained
    models' ``physics_errors`` and imagination analysis recomputed from the installed
    artifacts, Pinocchio's M(q) and dV/dq on the notebook's sweeps against the textbook
    acrobot, the learned curves against the model evaluated here, and, through an appended
    *probe* cell (here, never committed) that reruns the notebook's own code with oracle
    models, that the comparison scores the truth 0 and the truth x 1.1 exactly 10 %;
(b) that the committed notebook's HEADLINE line equals the fresh one: a committed output
    that no longer matches what the code computes (or the installed artifacts) fails, and
    ``python scripts/make_notebooks.py --execute`` is the fix.

Sections whose pretrained artifact is not installed are skipped by the notebook, and their
checks here with them; what is installed is always checked.
"""

from __future__ import annotations

import importlib.util
import json
import re
from pathlib import Path

import nbformat
import numpy as np
import pytest
from nbclient import NotebookClient
from nbformat.v4 import new_code_cell

from physmbrl import pretrained

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOKS = ["mass_matrix", "imagination", "dissipation"]
PROBE = "PHYSMBRL_PROBE "
HEADLINE = "HEADLINE "
MAX_TOTAL_BYTES = 1_500_000
PRETRAINED_REL = 1e-6  # committed vs fresh: no training in between, only rounding
FIT_REL = 1e-4         # the dissipation notebook's own fit

_spec = importlib.util.spec_from_file_location("make_notebooks", ROOT / "scripts" / "make_notebooks.py")
make_notebooks = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_notebooks)


def run_notebook(path: Path, tmp_path: Path, monkeypatch, probe=None, edits=()):
    """Execute the notebook as ``make_notebooks.py --execute`` does and return it with outputs.
    ``probe(nb) -> source`` of a cell to append; ``edits``: ``(old, new)`` source replacements
    in its code cells."""
    nb = nbformat.read(str(path), as_version=4)
    assert nb.cells[1].source.startswith("# Parameters"), "the first code cell is the parameter cell"
    for old, new in edits:
        hits = [c for c in nb.cells if c.cell_type == "code" and old in c.source]
        assert hits, f"edit target not found: {old!r}"
        for c in hits:
            c.source = c.source.replace(old, new)
    if probe is not None:
        nb.cells.append(new_code_cell(probe(nb)))
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        monkeypatch.setenv(var, "1")
    monkeypatch.setenv("PYTHONHASHSEED", "0")
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's inline backend keeps the figures
    monkeypatch.setenv("PYTHONPATH", str(ROOT))
    client = NotebookClient(nb, timeout=600, kernel_name="python3", record_timing=False,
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


def tagged_line(nb, tag: str) -> dict:
    lines = [ln for ln in outputs_text(nb).splitlines() if ln.startswith(tag)]
    assert len(lines) == 1, f"expected one {tag.strip()} line, got {len(lines)}"
    return json.loads(lines[0][len(tag):])


def probe_result(nb) -> dict:
    return tagged_line(nb, PROBE)


def headline(nb) -> dict:
    return tagged_line(nb, HEADLINE)


def committed(name):
    return nbformat.read(str(ROOT / "notebooks" / f"{name}.ipynb"), as_version=4)


def committed_headline(name) -> dict:
    return headline(committed(name))


def text_without_probe(nb) -> str:
    return "\n".join(ln for ln in outputs_text(nb).splitlines() if not ln.startswith(PROBE))


def assert_same_headline(old, new, rel, path="HEADLINE"):
    """The committed headline ``old`` equals the fresh ``new``: same keys, same strings, and
    numbers within ``rel``; the message names the first difference and the fix."""
    fix = "; the committed outputs are stale: run `python scripts/make_notebooks.py --execute`"
    if isinstance(new, dict):
        assert isinstance(old, dict) and set(old) == set(new), \
            f"{path}: committed keys {sorted(old) if isinstance(old, dict) else old!r}, fresh {sorted(new)}{fix}"
        for k in new:
            assert_same_headline(old[k], new[k], rel, f"{path}.{k}")
    elif isinstance(new, list):
        assert isinstance(old, list) and len(old) == len(new), f"{path}: committed {old!r}, fresh {new!r}{fix}"
        for i, (a, b) in enumerate(zip(old, new)):
            assert_same_headline(a, b, rel, f"{path}[{i}]")
    elif isinstance(new, float) and isinstance(old, (int, float)):
        assert old == pytest.approx(new, rel=rel, abs=1e-12), f"{path}: committed {old!r}, fresh {new!r}{fix}"
    else:
        assert old == new, f"{path}: committed {old!r}, fresh {new!r}{fix}"


def installed(ref: str) -> bool:
    return ref[len(pretrained.PREFIX):] in pretrained.artifact_paths()


def parameters(name) -> dict:
    """The committed notebook's parameters (its first code cell, executed here)."""
    ns: dict = {}
    exec(committed(name).cells[1].source, ns)
    return ns


# -- what is committed -------------------------------------------------------------------
@pytest.mark.parametrize("name", NOTEBOOKS)
def test_committed_with_outputs_from_the_generator(name):
    nb = committed(name)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert all(c.get("execution_count") is not None for c in code), "committed unexecuted"
    assert not [o for c in code for o in c.outputs if o.output_type == "error"]
    # The sources are the generator's: editing one and not the other is caught.
    assert [(c.cell_type, c.source) for c in nb.cells] == \
        [(c.cell_type, c.source) for c in make_notebooks.generate(name).cells]
    assert [c.id for c in nb.cells] == [c.id for c in make_notebooks.generate(name).cells]
    h = headline(nb)
    assert isinstance(h, dict) and h
    assert images(nb) >= (2 if name == "dissipation" else 0)


def test_committed_notebooks_stay_small():
    sizes = {n: (ROOT / "notebooks" / f"{n}.ipynb").stat().st_size for n in NOTEBOOKS}
    assert sum(sizes.values()) < MAX_TOTAL_BYTES, sizes


def test_make_notebooks_refuses_an_unknown_name(capsys):
    with pytest.raises(SystemExit) as exc:
        make_notebooks.main(["--execute", "mass-matrix"])
    assert exc.value.code == 2
    assert "unknown notebook 'mass-matrix' (choose from mass_matrix, imagination, dissipation)" in capsys.readouterr().err


@pytest.mark.parametrize("name, param, value", [
    ("mass_matrix", "MODELS", '{"acrobot": "pretrained:no-such-model"}'),
    ("imagination", "RUNS", '["pretrained:no-such-model"]'),
])
def test_a_missing_artifact_is_skipped_in_one_line(name, param, value, tmp_path, monkeypatch):
    nb = committed(name)
    line = next(ln for ln in nb.cells[1].source.splitlines() if ln.startswith(f"{param} ="))
    start = nb.cells[1].source.index(line)
    end = nb.cells[1].source.index("\nN_", start)  # the value may span lines; N_* follows it
    old = nb.cells[1].source[start:end]
    nb = run_notebook(ROOT / "notebooks" / f"{name}.ipynb", tmp_path, monkeypatch,
                      edits=[(old, f"{param} = {value}")])
    text = outputs_text(nb)
    lines = [ln for ln in text.splitlines() if "no-such-model" in ln and not ln.startswith(HEADLINE)]
    assert lines == ["pretrained:no-such-model: not installed (no physmbrl/pretrained/no-such-model.pt), skipped"]
    h = headline(nb)
    assert h["skipped"] == ["pretrained:no-such-model"] and h["artifacts"] == {}
    assert all(v == {} for k, v in h.items() if k not in ("skipped", "artifacts")), h
    assert images(nb) == 0


# -- mass_matrix.ipynb ------------------------------------------------------------------
MASS_PROBE = '''\
import json


class _Truth(torch.nn.Module):
    """An "LNN" that returns c times Pinocchio's M(q) and dV/dq: the oracle of the comparison."""

    def __init__(self, system, c=1.0):
        super().__init__()
        self.s, self.c = system, c
        self.p = torch.nn.Parameter(torch.zeros(1, dtype=torch.float64))

    def mass_matrix(self, q):
        return self.c * torch.as_tensor(np.array([self.s.mass_matrix(x) for x in q.numpy()]))

    def potential_grad(self, q):
        return self.c * torch.as_tensor(np.array([self.s.gravity_vector(x) for x in q.numpy()]))


class _Run:
    def __init__(self, system, dynamics):
        self.system, self.dynamics = system, dynamics


_maps = {}
for _label, _run in loaded.items():
    _maps[_label] = {}
    for _c in (1.0, 1.1):
        _, _, _m, _g = error_map(_Run(_run.system, _Truth(_run.system, _c)), 11)
        _maps[_label][str(_c)] = {"M": _m.tolist(), "G": _g.tolist()}
print("PHYSMBRL_PROBE " + json.dumps({
    "sweeps": {label: [{k: np.asarray(e[k]).tolist() for k in ("Q", "M_l", "M_t", "G_l", "G_t")} for e in sw]
               for label, sw in sweeps.items()},
    "maps": _maps, "grid": GRID, "sweep": SWEEP,
}))
'''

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


# The pretrained LNNs must have learned their physics: bounds well below an untrained LNN's
# (seeds 0 and 1, the initialised network: M median 4.4-10.7 (acrobot), 1.4-2.1 (cart-3-pole);
# dV/dq median 0.82-0.89, p90 1.5) and loose enough for a harder system than the trained
# acrobot's (the interim artifact, 29 k env steps: M median 0.8 %, p90 1.0 %; dV/dq 0.4 %, 0.9 %).
PHYSICS_BOUNDS = {"mass_matrix_median": 0.25, "mass_matrix_p90": 0.5,
                  "potential_grad_median": 0.25, "potential_grad_p90": 0.5}


def test_mass_matrix_notebook(tmp_path, monkeypatch):
    from physmbrl.agents.mbrl import load_run
    from physmbrl.analysis.physics_check import physics_errors

    nb = run_notebook(ROOT / "notebooks" / "mass_matrix.ipynb", tmp_path, monkeypatch, probe=lambda nb: MASS_PROBE)
    nbformat.write(nb, str(tmp_path / "mass_matrix.out.ipynb"))
    fresh, res, text = headline(nb), probe_result(nb), text_without_probe(nb)
    # (b) What is committed is what the code computes.
    assert_same_headline(committed_headline("mass_matrix"), fresh, rel=PRETRAINED_REL)

    params = parameters("mass_matrix")
    models = params["MODELS"]
    present = {label: ref for label, ref in models.items() if installed(ref)}
    assert fresh["skipped"] == [ref for ref in models.values() if not installed(ref)]
    assert set(fresh["physics_errors"]) == set(fresh["artifacts"]) == set(res["sweeps"]) == set(present)
    assert images(nb) == 3 * len(present)  # M sweeps, dV/dq sweeps, error maps
    for label, ref in present.items():
        # (a) The headline numbers, recomputed here from the installed artifact.
        run = load_run(pretrained.resolve_run(ref))
        expect = physics_errors(run.dynamics, run.system, params["N_CONFIGS"], params["SEED"])
        got = fresh["physics_errors"][label]
        assert got == pytest.approx(expect, rel=1e-9, abs=1e-15), label
        for key, bound in PHYSICS_BOUNDS.items():
            assert got[key] <= bound, (label, key, got[key], bound)
        m = re.search(rf"^{label}: M\(q\) relative error median (\S+) %, p90 (\S+) %; dV/dq median (\S+) %, "
                      rf"p90 (\S+) % \((\d+) configurations\)$", text, re.M)
        assert m, label
        for v, key in zip(m.groups(), ("mass_matrix_median", "mass_matrix_p90", "potential_grad_median",
                                       "potential_grad_p90")):
            assert float(v) == pytest.approx(100 * got[key], abs=6e-4), (label, key)
        assert int(m.group(5)) == params["N_CONFIGS"]
        # The curves plotted are the model's and Pinocchio's at the swept configurations.
        import torch
        for j, e in enumerate(res["sweeps"][label]):
            Q = np.array(e["Q"])
            assert Q.shape == (params["SWEEP"], run.system.n)
            assert np.all(np.delete(Q, j, axis=1) == 0) and np.ptp(Q[:, j]) > 3.9
            qt = torch.as_tensor(Q, dtype=next(run.dynamics.parameters()).dtype)
            with torch.no_grad():
                M_l = run.dynamics.mass_matrix(qt).double().numpy()
            G_l = run.dynamics.potential_grad(qt).detach().double().numpy()
            np.testing.assert_allclose(np.array(e["M_l"]), M_l, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(np.array(e["G_l"]), G_l, rtol=1e-12, atol=1e-14)
            if run.system.name == "acrobot":  # the truth is the textbook acrobot
                M, _, dV = textbook("acrobot", Q)
                np.testing.assert_allclose(np.array(e["M_t"]), M, atol=1e-10, rtol=0)
                np.testing.assert_allclose(np.array(e["G_t"]), dV, atol=1e-10, rtol=0)
        # The error maps score the truth 0 and the truth x 1.1 exactly 10 % (M) and
        # 0.1 ||g|| / rms ||g|| (dV/dq); the headline's map numbers are what was printed.
        o, o11 = res["maps"][label]["1.0"], res["maps"][label]["1.1"]
        assert np.max(o["M"]) < 1e-12 and np.max(o["G"]) < 1e-12
        np.testing.assert_allclose(o11["M"], 0.1, atol=1e-12)
        g11 = np.array(o11["G"])
        assert g11.max() > 0.1 > g11.min() and np.sqrt(np.mean((g11 / 0.1) ** 2)) == pytest.approx(1.0, abs=1e-9)
        em = fresh["error_maps"][label]
        m = re.search(rf"^{label}: over the .* grid \((\d+)x\d+\), M\(q\) error mean (\S+) % \(max (\S+) %\), "
                      rf"dV/dq error mean (\S+) % \(max (\S+) %\)$", text, re.M)
        assert m and int(m.group(1)) == params["GRID"], label
        for v, key in zip(m.groups()[1:], ("M_mean", "M_max", "G_mean", "G_max")):
            assert float(v) == pytest.approx(100 * em[key], abs=6e-4), (label, key)
        # A map over the whole grid cannot average below the sampled median by much.
        assert em["M_mean"] <= 3 * got["mass_matrix_p90"] and em["M_max"] >= em["M_mean"]


# -- imagination.ipynb ------------------------------------------------------------------
def frozen_model(dtype):
    """The state never changes: the bar any learned model must clear (a module of ``dtype``)."""
    import torch

    class Frozen(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.p = torch.nn.Parameter(torch.zeros(1, dtype=dtype))

        def forward(self, obs, action):
            return obs.clone()

    return Frozen()


def test_imagination_notebook(tmp_path, monkeypatch):
    from physmbrl.agents.mbrl import load_run
    from physmbrl.analysis.imagination import analyze_run, imagined_vs_true

    nb = run_notebook(ROOT / "notebooks" / "imagination.ipynb", tmp_path, monkeypatch)
    nbformat.write(nb, str(tmp_path / "imagination.out.ipynb"))
    fresh, text = headline(nb), outputs_text(nb)
    # (b) What is committed is what the code computes.
    assert_same_headline(committed_headline("imagination"), fresh, rel=PRETRAINED_REL)

    params = parameters("imagination")
    H, n_starts, seed = params["HORIZON"], params["N_STARTS"], params["SEED"]
    present = [ref for ref in params["RUNS"] if installed(ref)]
    assert fresh["skipped"] == [ref for ref in params["RUNS"] if not installed(ref)]
    labels = [ref[len(pretrained.PREFIX):] for ref in present]
    assert list(fresh["imagination"]) == sorted(labels) and set(fresh["trajectories"]) == set(labels)
    assert images(nb) == (1 + len(present) if present else 0)  # the error curves, one trajectory figure per run
    for ref, label in zip(present, labels):
        # (a) The per-step errors, recomputed here from the installed artifact.
        run_dir = pretrained.resolve_run(ref)
        run = load_run(run_dir)
        r = analyze_run(run_dir, n_starts, H, seed, loaded=run)
        got = fresh["imagination"][label]
        assert len(got["state_error"]) == len(got["energy_error"]) == H
        np.testing.assert_allclose(got["state_error"], r.state_error, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(got["energy_error"], r.energy_error, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(got["energy_error_true"], r.energy_error_true, rtol=1e-9, atol=1e-15)
        assert got["trajectory_error"] == pytest.approx(r.trajectory_error, rel=1e-9)
        assert got["trajectory_error"] == pytest.approx(sum(got["state_error"]), rel=1e-9) or got["n_unreliable"]
        # The imagination is the learned model's: from the same starts, the frozen state is
        # far worse over the horizon than a trained model (the interim acrobot LNN: 0.071
        # against 7.18 frozen, a ratio of 0.01; a pendulum LNN and DNN after 400 env steps,
        # barely trained: 0.27 and 1.17 against 0.20, both fail).
        rng = np.random.default_rng(seed)
        starts = run.replay["obs"][rng.integers(0, len(run.replay["obs"]), n_starts)]
        frozen = imagined_vs_true(run.system, frozen_model(next(run.dynamics.parameters()).dtype), run.policy, starts, H, task=run.task)
        ok = frozen["reference_ok"]
        frozen_error = frozen["state_error"][:, ok].mean(axis=1)
        assert got["state_error"][-1] < 0.5 * frozen_error[-1], (label, got["state_error"][-1], frozen_error[-1])
        m = re.search(rf"^{re.escape(label)}: after {H} steps \(([\d.]+) s\) mean state error (\S+), trajectory "
                      rf"error (\S+); mean energy error (\S+) J per step", text, re.M)
        assert m, label
        assert float(m.group(1)) == pytest.approx(H * run.system.dt, abs=5e-3)
        for v, want in zip(m.groups()[1:], (got["state_error"][-1], got["trajectory_error"],
                                            np.mean(got["energy_error"]))):
            assert float(v) == pytest.approx(want, rel=6e-4)
        # The trajectory plots' rollout: LONG steps, its first HORIZON steps near the analysis's.
        tr = fresh["trajectories"][label]["state_error"]
        assert len(tr) == params["LONG"] and tr[0] < tr[-1]


# -- dissipation.ipynb ------------------------------------------------------------------
DISSIPATION_PROBE = '''\
import contextlib
import io
import json
from physmbrl.viz.ghosts import simulator_step_fn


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
    # What is committed is what the code computes (a fit, not a pretrained model: a looser
    # tolerance, for another machine's rounding through 800 Adam steps).
    fresh = headline(nb)
    assert_same_headline(committed_headline("dissipation"), fresh, rel=FIT_REL)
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
    assert fresh["D_error"][name] == res["D_error"][name] and fresh["energy_lost"][name] == pytest.approx(lost)



def test_machine_dependent_lines_are_not_committed():
    """A cold cache's kernel-build line names this machine's cache: it is dropped, the rest kept."""
    from nbformat.v4 import new_notebook, new_output

    cell = new_code_cell("x")
    cell.outputs = [new_output("stream", name="stderr", text="physmbrl: building the native LNN kernel into /c (once)\n"),
                    new_output("stream", name="stderr", text="physmbrl: building the native LNN kernel into /c\nwarn\n"),
                    new_output("stream", name="stdout", text="physmbrl: building the native (stdout is kept)\n")]
    nb = new_notebook(cells=[cell])
    make_notebooks.drop_machine_lines(nb)
    assert [(o.name, o.text) for o in nb.cells[0].outputs] == \
        [("stderr", "warn\n"), ("stdout", "physmbrl: building the native (stdout is kept)\n")]
    for name in NOTEBOOKS:
        assert "building the native" not in outputs_text(committed(name))
