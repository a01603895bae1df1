"""benchmarks/derail_targets.py: the arms compared at equal evaluations, on hand-made runs."""

from __future__ import annotations

import csv
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
SRC = ROOT / "benchmarks/results/campaign/acrobot/mbrl-lnn/seed0/metrics.csv"


@pytest.fixture(scope="module")
def targets():
    spec = importlib.util.spec_from_file_location("derail_targets", ROOT / "benchmarks/derail_targets.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def write_run(root: Path, system: str, method: str, seed: int, rows: list[dict]) -> None:
    d = root / system / method / f"seed{seed}"
    d.mkdir(parents=True)
    with open(d / "metrics.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def campaign_rows(n: int | None = None, skipped_rows: int = 0, shift: float = 0.0, late_skips: bool = False) -> list[dict]:
    """The campaign's acrobot seed-0 metrics, first n rows, with one skipped behaviour batch in
    each of the first ``skipped_rows`` rows (none elsewhere, but 5 at row 300 with
    ``late_skips``: past the budget) and ``shift`` added to every evaluation return."""
    rows = list(csv.DictReader(open(SRC)))[:n]
    for i, r in enumerate(rows):
        r["skipped_behaviour_batches"] = int(i < skipped_rows) + (5 if late_skips and i == 300 else 0)
        r["eval_return"] = float(r["eval_return"]) + shift
    return rows


def flat_rows(value: float, n: int = 140) -> list[dict]:
    rows = campaign_rows(n)
    for r in rows:
        r["eval_return"] = value
    return rows


def test_arms_compared_at_the_budget_and_at_a_short_runs_length(tmp_path, targets):
    paper, option = tmp_path / "paper", tmp_path / "option"
    write_run(paper, "acrobot", "mbrl-lnn", 0, campaign_rows(None, 20, late_skips=True))  # 490 rows
    write_run(paper, "acrobot", "mbrl-lnn", 1, campaign_rows(140, 20))
    write_run(option, "acrobot", "mbrl-lnn", 0, campaign_rows(140, 2, shift=-10))
    write_run(option, "acrobot", "mbrl-lnn", 1, campaign_rows(100, 2, shift=-10))  # unfinished
    write_run(option, "acrobot", "mbrl-lnn", 2, campaign_rows(140, 0))  # no paper seed 2: not compared
    write_run(paper, "acrobot_damped", "mbrl-dlnn", 0, flat_rows(550))
    write_run(option, "acrobot_damped", "mbrl-dlnn", 0, flat_rows(650))
    [dlnn, lnn] = sorted(targets.compare(targets.arm_runs([str(paper)]), targets.arm_runs([str(option)]),
                                         140, 500.0, 0.2), key=lambda r: r["method"])
    assert (lnn["seeds"], lnn["evaluations"]) == ("0 1", "140 100")
    # 20 + 20 skipped batches in the first 140 (seed 1: 100) rows; the 5 at row 300 are past the budget
    assert (lnn["skipped_behaviour_batches_paper"], lnn["skipped_behaviour_batches_option"]) == (40, 4)
    assert math.isclose(lnn["skipped_behaviour_batches_removed"], 0.9)
    assert math.isclose(lnn["best_average_loss"], 10.0)
    ev = np.array([float(r["eval_return"]) for r in campaign_rows(None)])
    best = [max(np.convolve(ev[:k], np.ones(10) / 10, "valid")) for k in (140, 100)]
    assert math.isclose(lnn["best_average_paper"], np.mean(best))
    assert math.isclose(lnn["seed_noise"], np.std(best, ddof=1))
    assert math.isnan(lnn["mass_matrix_median_paper"])  # no checkpoint
    assert (dlnn["off_plateau_paper"], dlnn["off_plateau_option"]) == (0, 1)  # the line is 600
    assert math.isnan(dlnn["dips_removed"])  # neither arm dips: nothing to remove
    md = targets.markdown([lnn, dlnn], 140, 500.0, 0.2)
    assert "| acrobot | mbrl-lnn | 0 1 | 140 100 | 40 / 4 (90%) |" in md
    assert "| 0 / 1 of 1 |" in md and "Left out" not in md


def test_a_pair_without_a_best_average_yet_is_left_out_and_named(tmp_path, targets):
    """A run just started (one evaluation) used to enter the means with a 'best average' of one
    evaluation, pulling the option's mean down by a third on the acrobot."""
    paper, option = tmp_path / "paper", tmp_path / "option"
    for s in (0, 1):
        write_run(paper, "acrobot", "mbrl-lnn", s, campaign_rows(140))
    write_run(option, "acrobot", "mbrl-lnn", 0, campaign_rows(140, shift=-10))
    write_run(option, "acrobot", "mbrl-lnn", 1, campaign_rows(9))  # 9 evaluations: no best average yet
    [row] = targets.compare(targets.arm_runs([str(paper)]), targets.arm_runs([str(option)]), 140, 500.0, 0.2)
    assert (row["seeds"], row["evaluations"], row["left_out"]) == ("0", "140", "seed 1 (9)")
    assert math.isclose(row["best_average_loss"], 10.0)
    assert "Left out until both runs have 10 evaluations (evaluations so far): acrobot mbrl-lnn seed 1 (9)." \
        in targets.markdown([row], 140, 500.0, 0.2)
    write_run(option, "acrobot", "mbrl-lnn", 2, campaign_rows(3))  # no paper seed 2: not even named
    write_run(paper, "cart3pole", "mbrl-lnn", 0, campaign_rows(5))
    write_run(option, "cart3pole", "mbrl-lnn", 0, campaign_rows(5))  # every pair short: no row at all
    rows = targets.compare(targets.arm_runs([str(paper)]), targets.arm_runs([str(option)]), 140, 500.0, 0.2)
    assert [r["system"] for r in rows] == ["acrobot"] and rows[0]["left_out"] == "seed 1 (9)"


def test_no_common_run_is_one_line_and_exit_2(tmp_path, targets, capsys):
    write_run(tmp_path / "paper", "acrobot", "mbrl-lnn", 0, campaign_rows(20))
    write_run(tmp_path / "option", "cart3pole", "mbrl-lnn", 0, campaign_rows(20))
    with pytest.raises(SystemExit) as e:
        targets.main(["--paper", str(tmp_path / "paper"), "--option", str(tmp_path / "option")])
    assert e.value.code == 2
    assert "no (system, method, seed) in common" in capsys.readouterr().err
