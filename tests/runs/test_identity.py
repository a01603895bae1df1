"""One rule for what run a directory holds (physmbrl.runs.identity.identify), shared by the
sweep (which writes the layout), ``physmbrl curves`` (learning_curves.find_runs) and
``physmbrl report`` (table1.discover_runs): the three agree on the same directories.

They used to infer (system, method, seed) by three rules: curves took the parent's name as
the method whenever it was a known method name, and a directory's own name as its seed;
report took the seed from any ``seed<k>`` inside a name and a system from the directory's own
name next to the sweep root.
"""

import json

import pytest

from physmbrl.experiments import learning_curves as cv
from physmbrl.experiments import table1 as report
from physmbrl.experiments.grid import plan
from physmbrl.runs import RunId, identify, sweep_path
from physmbrl.runs.directory import RunDir


def _run(d, config=None, rows=3, done=False):
    rd = RunDir(d, tensorboard=False)
    if config is not None:
        rd.write_config(config)
    for i in range(1, rows + 1):
        rd.log({"episode": i, "env_steps": 1000 * i, "eval_return": float(i), "episode_return": 1.0,
                "wall_time": float(i)})
    rd.close()
    if done:
        (d / "DONE").write_text("x\n")
    return d


@pytest.fixture
def sweep(tmp_path):
    """A sweep directory with: a run with a record at its place; one without config.json at a
    SYSTEM/METHOD/seedK place; a copy of a run elsewhere (its record says what it is); a copy a
    sweep set aside (seed<k>.done-<N>ep-<time>); a record that names another seed than its place."""
    root = tmp_path / "sw"
    d = {
        "recorded": _run(sweep_path(root, "pendulum", "sac", 0),
                         {"method": "sac", "urdf": "urdf/pendulum.urdf", "seed": 0}, done=True),
        "no_config": _run(sweep_path(root, "acrobot", "mbrl-lnn", 2)),
        "copied": _run(root / "backup" / "old_copy",
                       {"method": "mbrl-dnn", "urdf": "urdf/cartpole.urdf", "seed": 5}),
        "set_aside": _run(root / "reacher" / "mbrl-dnn" / "seed1.done-40ep-20260101T000000", done=True),
        "record_wins": _run(sweep_path(root, "pendulum", "mbrl-dnn", 7),
                            {"algorithm": "mbrl", "model": "dnn", "urdf": "urdf/pendulum.urdf", "seed": 3}),
    }
    return root, d


WANT = {"recorded": RunId("pendulum", "sac", 0), "no_config": RunId("acrobot", "mbrl-lnn", 2),
        "copied": RunId("cartpole", "mbrl-dnn", 5), "set_aside": RunId("reacher", "mbrl-dnn", 1, set_aside=True),
        "record_wins": RunId("pendulum", "mbrl-dnn", 3)}


def test_identify_record_first_then_the_layout(sweep):
    root, d = sweep
    assert {k: identify(p, root) for k, p in d.items()} == WANT
    assert {k: identify(p) for k, p in d.items()} == WANT  # no root: the same where the place is deep enough


def test_a_directory_with_neither_record_nor_place_is_unknown(tmp_path):
    d = _run(tmp_path / "sw" / "stray")
    rid = identify(d, tmp_path / "sw")
    assert rid == RunId("unknown", "unknown", None) and not rid.known
    # a seed<k> directory right below the sweep root: its "method" and "system" would lie outside it
    shallow = _run(tmp_path / "sw" / "sac" / "seed0")
    assert not identify(shallow, tmp_path / "sw").known
    assert identify(shallow).known  # given on its own (curves RUN_DIR), the names are all there is


def test_curves_report_and_sweep_agree(sweep, tmp_path):
    root, d = sweep
    by_curves = {r.path: (r.system, r.method, r.seed) for r in cv.find_runs([root, d["set_aside"]])}
    runs, warnings = report.discover_runs(root)
    by_report = {r.path: (r.system, r.method, r.seed) for r in runs}
    want = {d[k]: (w.system, w.method, w.seed) for k, w in WANT.items()}
    for path, ident in by_report.items():
        assert ident == want[path]
    for path, ident in by_curves.items():
        assert ident == want[path]
    # curves leaves set-aside copies out of a sweep directory but reads one given by itself
    assert set(by_curves) == set(want)
    # report: each run once; the set-aside copy is the same run as nothing else here, so it stays
    assert set(by_report) == set(want) and warnings == []
    # the sweep writes each spec where identify reads that spec back, config.json or not
    specs = plan(tmp_path / "grid", ["pendulum", "acrobot"], ["mbrl-lnn", "sac"], [0, 3], episodes=2)
    for s in specs:
        assert identify(s.path, tmp_path / "grid") == RunId(s.system, s.method, s.seed)


def test_report_dedups_copies_of_one_run_by_that_identity(sweep):
    """A copy without config.json at another seed<k> place of the same run is the same run: the
    one that got furthest is kept and the other named (report's rule, kept)."""
    root, d = sweep
    cfg = json.loads((d["recorded"] / "config.json").read_text())
    copy = _run(root / "pendulum" / "sac" / "extra" / "seed0", cfg, rows=1)
    runs, warnings = report.discover_runs(root)
    assert [r.path for r in runs if (r.system, r.method, r.seed) == ("pendulum", "sac", 0)] == [d["recorded"]]
    assert any(str(copy) in w and "2 directories hold this run" in w for w in warnings)


def test_options_are_part_of_a_runs_identity_and_split_the_curves(tmp_path):
    """Two sweeps of one method, the paper's algorithm and an option, read together, are two
    curves (they were averaged into one, as if the option were more seeds of the paper's)."""
    def record(seed, **hp):
        return {"algorithm": "mbrl", "model": "lnn", "urdf": "urdf/acrobot.urdf", "seed": seed, **hp}
    paper = [_run(sweep_path(tmp_path / "paper", "acrobot", "mbrl-lnn", s), record(s)) for s in (0, 1)]
    speeds = _run(sweep_path(tmp_path / "speeds", "acrobot", "mbrl-lnn", 0), record(0, bounded_speeds=True), rows=5)
    both = _run(sweep_path(tmp_path / "both", "acrobot", "mbrl-lnn", 0),
                record(0, bounded_speeds=True, critic_huber=1.0))
    sac = _run(sweep_path(tmp_path / "sac", "acrobot", "sac", 0), {"method": "sac", "urdf": "urdf/acrobot.urdf",
                                                                    "seed": 0, "bounded_speeds": True})
    assert identify(paper[0]).options == "" and identify(sac).options == ""
    assert identify(speeds).options == "--bounded-speeds"
    assert identify(both).options == "--critic-huber 1 --bounded-speeds"
    curves = cv.aggregate(cv.find_runs([tmp_path / "paper", tmp_path / "speeds", tmp_path / "both"]))
    got = {c.options: (c.seeds, len(c.steps)) for c in curves}
    assert got == {"": ([0, 1], 3), "--bounded-speeds": ([0], 5), "--critic-huber 1 --bounded-speeds": ([0], 3)}
    labels = [cv.legend_label(c) for c in curves]
    assert labels == ["MBRL-LNN (2 seeds, 2 unfinished)", "MBRL-LNN --bounded-speeds (1 seed, 1 unfinished)",
                      "MBRL-LNN --critic-huber 1 --bounded-speeds (1 seed, 1 unfinished)"]
    fig = cv.figure(curves)
    colors = [line.get_color() for line in fig.axes[0].get_lines() if not line.get_label().startswith("_")]
    assert len(set(colors)) == 3  # each curve its own colour


def test_report_names_other_options_when_it_drops_a_copy(tmp_path):
    """report keeps one run per (system, method, seed): given two arms at once it says that the
    one it leaves out is another option, not a copy of the same run."""
    rec = {"algorithm": "mbrl", "model": "lnn", "urdf": "urdf/acrobot.urdf", "seed": 0}
    _run(sweep_path(tmp_path / "paper", "acrobot", "mbrl-lnn", 0), rec)
    _run(sweep_path(tmp_path / "speeds", "acrobot", "mbrl-lnn", 0), {**rec, "bounded_speeds": True})
    runs, warnings = report.discover_runs(tmp_path)
    assert len(runs) == 1
    assert any("other options (paper, --bounded-speeds" in w or "other options (--bounded-speeds, paper" in w
               for w in warnings), warnings
