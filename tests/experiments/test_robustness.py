"""The derail metrics against hand-counted cases and the acrobot run's own metrics."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from physmbrl.experiments.robustness import dips, robustness

ROOT = Path(__file__).resolve().parents[2]


def test_dips_hand_counted():
    # best 100; reaches 80 at index 2; after it, 40 (< 0.5 * 90) and 30 (< 0.5 * 100) dip, 60 does not
    assert dips([10, 50, 90, 40, 100, 60, 30, 95]) == 2
    assert dips([10, 20, 5, 30]) == 0  # never dips after first reaching 24 (0.8 * 30)
    assert dips([]) == 0 and dips([float("nan")]) == 0
    assert dips([0, 0, 0]) == 0


def test_early_low_evaluations_are_not_dips():
    assert dips([1, 0, 2, 1, 0, 100, 90, 95]) == 0


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0, 1000), min_size=1, max_size=60))
def test_dips_match_a_direct_count(r):
    best = max(r)
    if best <= 0:
        assert dips(r) == 0
        return
    first = next(i for i, x in enumerate(r) if x >= 0.8 * best)
    expect = sum(1 for i in range(first + 1, len(r)) if r[i] < 0.5 * max(r[: i + 1]))
    assert dips(r) == expect


def test_robustness_of_the_acrobot_campaign_run():
    """The phase-2 acrobot MBRL-LNN run: 111 skipped behaviour batches, best average 907.7,
    last-10 average 673.7 (as the campaign's report gives them)."""
    f = ROOT / "benchmarks/results/campaign/acrobot/mbrl-lnn/seed0/metrics.csv"
    rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(open(f))]
    m = robustness(rows)
    assert m["skipped_behaviour_batches"] == 111
    assert round(m["best_average"], 1) == 907.7
    assert round(m["last_average"], 1) == 673.7
    ev = np.array([r["eval_return"] for r in rows])
    assert m["evaluations"] == len(ev) and m["dips"] == dips(ev) > 0
    assert math.isclose(m["wall_time_h"], rows[-1]["wall_time"] / 3600)


def test_report_writes_the_robustness_table(tmp_path, capsys):
    """`report` lists each run's derail metrics beside Table 1 (CSV and Markdown)."""
    import shutil
    from physmbrl.cli import main

    src = ROOT / "benchmarks/results/campaign/acrobot/mbrl-lnn/seed0"
    dst = tmp_path / "sw" / "acrobot" / "mbrl-lnn" / "seed0"
    dst.mkdir(parents=True)
    for f in ("metrics.csv", "config.json", "DONE"):
        shutil.copy(src / f, dst / f)
    assert main(["report", str(tmp_path / "sw"), "--no-compute"]) == 0
    rows = list(csv.DictReader(open(tmp_path / "sw" / "robustness.csv")))
    assert len(rows) == 1
    r = rows[0]
    assert (r["system"], r["method"], r["seed"], r["options"]) == ("acrobot", "mbrl-lnn", "0", "paper")
    assert int(r["skipped_behaviour_batches"]) == 111 and int(r["evaluations"]) == 490
    assert round(float(r["best_average"]), 1) == 907.7 and round(float(r["last_average"]), 1) == 673.7
    assert "| acrobot | mbrl-lnn | 0 | paper | 490 | 111 |" in capsys.readouterr().out


def test_robustness_rows_measure_a_lagrangian_runs_physics(tmp_path):
    """A Lagrangian run with a checkpoint gets its M(q) and dV/dq errors; --no-compute leaves them."""
    import torch
    from physmbrl.agents.mbrl import MBRLConfig, load_run
    from physmbrl.agents.mbrl.loop import train
    from physmbrl.analysis.physics_check import physics_errors
    from physmbrl.experiments.table1 import build_report

    torch.set_num_threads(1)
    d = tmp_path / "sw" / "acrobot" / "mbrl-lnn" / "seed0"
    train(MBRLConfig(urdf="acrobot", model="lnn", episodes=1, random_episodes=1, model_batches=5,
                     behaviour_batches=1, episode_length=20, model_hidden=(8, 8), actor_hidden=(8, 8),
                     critic_hidden=(8, 8), reward_hidden=(8, 8), dtype="float64"), d, progress=False)
    (r,) = build_report(tmp_path / "sw", compute=False).robustness  # physics without the MLE
    want = physics_errors(load_run(d).dynamics, load_run(d).system)
    assert r["mass_matrix_median"] == want["mass_matrix_median"] > 0
    assert r["potential_grad_p90"] == want["potential_grad_p90"]
    (r,) = build_report(tmp_path / "sw", compute=False, physics=False).robustness  # report --no-compute
    assert math.isnan(r["mass_matrix_median"])


def test_a_dlnn_run_on_a_damped_system_gets_its_damping_error(tmp_path):
    """The damping column: a DLNN run on the damped acrobot gets dissipation_errors' number; an LNN
    run there and a DLNN run on the undamped acrobot leave it empty."""
    import torch
    from physmbrl.agents.mbrl import MBRLConfig, load_run
    from physmbrl.agents.mbrl.loop import train
    from physmbrl.analysis.physics_check import dissipation_errors
    from physmbrl.experiments.table1 import build_report

    torch.set_num_threads(1)
    small = dict(episodes=1, random_episodes=1, model_batches=5, behaviour_batches=1, episode_length=20,
                 model_hidden=(8, 8), actor_hidden=(8, 8), critic_hidden=(8, 8), reward_hidden=(8, 8), dtype="float64")
    for system, model in (("acrobot_damped", "dlnn"), ("acrobot_damped", "lnn"), ("acrobot", "dlnn")):
        train(MBRLConfig(urdf=system, model=model, **small), tmp_path / "sw" / system / f"mbrl-{model}" / "seed0",
              progress=False)
    rows = {(r["system"], r["method"]): r for r in build_report(tmp_path / "sw", compute=False).robustness}
    run = load_run(tmp_path / "sw" / "acrobot_damped" / "mbrl-dlnn" / "seed0")
    assert rows["acrobot_damped", "mbrl-dlnn"]["damping_error"] == dissipation_errors(run.dynamics, run.system)["damping_error"] > 0
    assert math.isnan(rows["acrobot_damped", "mbrl-lnn"]["damping_error"])
    assert math.isnan(rows["acrobot", "mbrl-dlnn"]["damping_error"])
