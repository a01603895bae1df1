"""Does an option meet the derail targets?  The paper's arm against an option's arm, at equal steps.

    .venv/bin/python benchmarks/derail_targets.py --paper runs/derail/paper [benchmarks/results/campaign] \\
        --option runs/derail/bounded-speeds [--episodes 140] [--plateau 500] [--out DIR]

Each arm is one or more sweep directories (`scripts/derail_experiment.sh` writes one per arm); a
(system, method, seed) found in several is taken from the first that has it.  Every run is cut
to its first ``--episodes`` evaluations (150 k environment steps at 140), so that a longer run,
such as the campaign's 0.5 M seed 0, is compared at the same budget.  Only the seeds both arms
have are compared; while one of a seed's two runs is short of the budget, both are cut to its
length (the table's evaluations column says so). A pair with fewer than 10 evaluations, the
window of the best average, is left out until it has them (the table says which).

Per (system, method), printed as a table (and written as ``derail_targets.md`` and ``.csv`` in
``--out``):

- skipped behaviour batches and dips, summed over the seeds, per arm, and the share the option
  removes (target: >= 90 % on the acrobot);
- the best 10-evaluation average, mean over seeds per arm, the option's loss (paper - option)
  and the seed-to-seed noise it is held to: the larger of the two arms' sample standard
  deviations over seeds (target: loss <= noise);
- for MBRL-DLNN: the seeds whose best average leaves the plateau (exceeds ``--plateau`` by more
  than ``--margin``, 20 % by default; target: >= 2 of 3 on the damped acrobot), and the seeds
  whose learned damping is within 20 % of the URDF's;
- for Lagrangian runs whose checkpoint is at exactly ``--episodes`` learning episodes: the
  learned M(q) and dV/dq against Pinocchio (median over 1,000 uniform configurations, mean over
  seeds).  A longer run's checkpoint is past the budget and is left out of these columns.
"""

from __future__ import annotations

import argparse
import csv
import math
from pathlib import Path

import numpy as np

from physmbrl.experiments.robustness import robustness
from physmbrl.experiments.table1 import discover_runs

DAMPING_TOLERANCE = 0.2
MIN_EVALUATIONS = 10  # the best average's window: a shorter pair has no best average yet


def arm_runs(dirs: list[str]) -> dict[tuple, object]:
    """{(system, method, seed): RunInfo}, the first directory's run where several hold one."""
    out: dict[tuple, object] = {}
    for d in dirs:
        runs, _ = discover_runs(d)
        for r in runs:
            out.setdefault((r.system, r.method, r.seed), r)
    return out


def physics(info, episodes: int) -> dict:
    """M(q), dV/dq (median) and damping errors of a Lagrangian run whose checkpoint is at
    exactly ``episodes`` learning episodes; NaN otherwise."""
    nan = {"mass_matrix_median": math.nan, "potential_grad_median": math.nan, "damping_error": math.nan}
    if info.method not in ("mbrl-lnn", "mbrl-dlnn") or not (info.path / "checkpoint.pt").is_file():
        return nan
    from physmbrl.agents.mbrl import load_run
    from physmbrl.analysis.physics_check import dissipation_errors, physics_errors
    run = load_run(info.path)
    if run.counters.get("episode") != episodes:
        return nan
    e = physics_errors(run.dynamics, run.system)
    out = {"mass_matrix_median": e["mass_matrix_median"], "potential_grad_median": e["potential_grad_median"],
           "damping_error": math.nan}
    if info.method == "mbrl-dlnn" and any(d > 0 for d in run.system.friction.damping):
        out["damping_error"] = dissipation_errors(run.dynamics, run.system)["damping_error"]
    return out


def per_run(info, episodes: int) -> dict:
    return {**robustness(info.rows[:episodes]), **physics(info, episodes)}


def _mean(xs) -> float:
    xs = [x for x in xs if math.isfinite(x)]
    return float(np.mean(xs)) if xs else math.nan


def _std(xs) -> float:
    xs = [x for x in xs if math.isfinite(x)]
    return float(np.std(xs, ddof=1)) if len(xs) > 1 else math.nan


def removed(paper: float, option: float) -> float:
    """The share of the paper arm's count the option removes (NaN where the paper has none)."""
    return 1.0 - option / paper if paper > 0 else math.nan


def compare(paper: dict, option: dict, episodes: int, plateau: float, margin: float) -> list[dict]:
    groups = sorted({k[:2] for k in paper} & {k[:2] for k in option})
    rows = []
    for system, method in groups:
        seeds = sorted({k[2] for k in paper if k[:2] == (system, method)}
                       & {k[2] for k in option if k[:2] == (system, method)})
        if not seeds:
            continue
        # each seed's pair at the budget, or at the shorter run's length while one is unfinished
        n = {s: min(episodes, len(paper[(system, method, s)].rows), len(option[(system, method, s)].rows))
             for s in seeds}
        short = [s for s in seeds if n[s] < min(MIN_EVALUATIONS, episodes)]
        seeds = [s for s in seeds if s not in short]
        if not seeds:
            continue
        p = [per_run(paper[(system, method, s)], n[s]) for s in seeds]
        o = [per_run(option[(system, method, s)], n[s]) for s in seeds]
        row = {"system": system, "method": method, "seeds": " ".join(map(str, seeds)),
               "evaluations": " ".join(str(n[s]) for s in seeds),
               "left_out": ", ".join(f"seed {s} ({n[s]})" for s in short)}
        for key in ("skipped_behaviour_batches", "dips"):
            row[f"{key}_paper"] = sum(r[key] for r in p)
            row[f"{key}_option"] = sum(r[key] for r in o)
            row[f"{key}_removed"] = removed(row[f"{key}_paper"], row[f"{key}_option"])
        bp, bo = [r["best_average"] for r in p], [r["best_average"] for r in o]
        row["best_average_paper"], row["best_average_option"] = _mean(bp), _mean(bo)
        row["best_average_loss"] = row["best_average_paper"] - row["best_average_option"]
        row["seed_noise"] = max((x for x in (_std(bp), _std(bo)) if math.isfinite(x)), default=math.nan)
        if method == "mbrl-dlnn":
            line = plateau * (1 + margin)
            row["off_plateau_paper"] = sum(b > line for b in bp)
            row["off_plateau_option"] = sum(b > line for b in bo)
            row["damping_ok_paper"] = sum(r["damping_error"] <= DAMPING_TOLERANCE for r in p)
            row["damping_ok_option"] = sum(r["damping_error"] <= DAMPING_TOLERANCE for r in o)
        for key in ("mass_matrix_median", "potential_grad_median"):
            row[f"{key}_paper"] = _mean([r[key] for r in p])
            row[f"{key}_option"] = _mean([r[key] for r in o])
        rows.append(row)
    return rows


def _f(x, spec: str) -> str:
    return "--" if isinstance(x, float) and not math.isfinite(x) else format(x, spec)


def markdown(rows: list[dict], episodes: int, plateau: float, margin: float) -> str:
    head = ("| system | method | seeds | evaluations | skipped batches paper / option (removed) | dips paper / option (removed) | "
            "best average paper / option | loss / seed noise | DLNN off plateau paper / option | "
            "DLNN damping within 20 % paper / option | M(q) median paper / option | dV/dq median paper / option |")
    lines = [f"Paper's arm against the option's, each seed's two runs cut to their first {episodes} evaluations (evaluations: fewer where a run has not reached them).", "", head,
             "|" + "---|" * 12]
    for r in rows:
        n = len(r["seeds"].split())
        dl = r["method"] == "mbrl-dlnn"
        lines.append(
            f"| {r['system']} | {r['method']} | {r['seeds']} | {r['evaluations']} | "
            f"{r['skipped_behaviour_batches_paper']} / {r['skipped_behaviour_batches_option']} "
            f"({_f(r['skipped_behaviour_batches_removed'], '.0%')}) | "
            f"{r['dips_paper']} / {r['dips_option']} ({_f(r['dips_removed'], '.0%')}) | "
            f"{_f(r['best_average_paper'], '.1f')} / {_f(r['best_average_option'], '.1f')} | "
            f"{_f(r['best_average_loss'], '+.1f')} / {_f(r['seed_noise'], '.1f')} | "
            + (f"{r['off_plateau_paper']} / {r['off_plateau_option']} of {n} | "
               f"{r['damping_ok_paper']} / {r['damping_ok_option']} of {n} | " if dl else "-- | -- | ")
            + f"{_f(r['mass_matrix_median_paper'], '.2%')} / {_f(r['mass_matrix_median_option'], '.2%')} | "
            f"{_f(r['potential_grad_median_paper'], '.2%')} / {_f(r['potential_grad_median_option'], '.2%')} |")
    short = [f"{r['system']} {r['method']} {r['left_out']}" for r in rows if r["left_out"]]
    if short:
        lines += ["", f"Left out until both runs have {MIN_EVALUATIONS} evaluations (evaluations so far): "
                  + "; ".join(short) + "."]
    lines += ["", f"Removed: 1 - option / paper (-- where the paper's arm has none). Loss: the paper's mean best "
              f"10-evaluation average minus the option's; seed noise: the larger of the two arms' standard "
              f"deviations over seeds. Off plateau: best average above {plateau:g} x {1 + margin:g}. M(q), dV/dq: "
              f"only runs whose checkpoint is at the compared episode (a longer run's is past it)."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--paper", nargs="+", required=True, help="the paper's arm: sweep directories")
    ap.add_argument("--option", nargs="+", required=True, help="the option's arm: sweep directories")
    ap.add_argument("--episodes", type=int, default=140, help="evaluations compared per run (default 140: 150 k steps)")
    ap.add_argument("--plateau", type=float, default=500.0, help="the DLNN's plateau return (default 500)")
    ap.add_argument("--margin", type=float, default=0.2, help="how far above the plateau counts as off it")
    ap.add_argument("--out", type=Path, help="write derail_targets.md and .csv here")
    a = ap.parse_args(argv)
    for d in a.paper + a.option:
        if not Path(d).is_dir():
            ap.error(f"not a directory: {d}")
    rows = compare(arm_runs(a.paper), arm_runs(a.option), a.episodes, a.plateau, a.margin)
    if not rows:
        ap.error(f"the two arms have no (system, method, seed) in common with {MIN_EVALUATIONS} evaluations in both runs")
    md = markdown(rows, a.episodes, a.plateau, a.margin)
    print(md, end="")
    if a.out:
        a.out.mkdir(parents=True, exist_ok=True)
        (a.out / "derail_targets.md").write_text(md)
        with open(a.out / "derail_targets.csv", "w", newline="") as fh:
            keys = list(dict.fromkeys(k for r in rows for k in r))
            w = csv.DictWriter(fh, fieldnames=keys)
            w.writeheader()
            w.writerows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
