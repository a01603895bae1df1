"""physmbrl report's Table 1: the solved (Y/N) rule at its boundary, on crafted run directories.

Each crafted run has a metrics.csv, a config.json, a placeholder checkpoint.pt and an
``analysis/report_cache.json`` whose key matches, so ``build_table`` takes the per-episode
goal flags (``reached``) from the cache instead of computing them from a policy.
"""

import json

import pytest

from physmbrl.analysis import report
from physmbrl.runlog import RunDir

EPISODES, N_STARTS = 5, 100


def _run(root, system, seed, reached):
    d = root / system / "sac" / f"seed{seed}"
    rd = RunDir(d, tensorboard=False)
    rd.write_config({"method": "sac", "algorithm": "stable_baselines3.SAC", "system": system, "seed": seed})
    rd.log({"episode": 1, "env_steps": 1000, "eval_return": 1.0, "episode_return": 1.0, "wall_time": 1.0})
    rd.close()
    ck = d / "checkpoint.pt"
    ck.write_bytes(b"placeholder: never loaded, the cache below answers")
    key = {"mtime": ck.stat().st_mtime, "episodes": EPISODES, "n_starts": N_STARTS, "seed": 0}
    (d / "analysis").mkdir()
    (d / "analysis" / "report_cache.json").write_text(json.dumps(
        {"key": key, "mle": [0.1] * len(reached), "reached": list(reached), "trajectory_error": float("nan"),
         "error": ""}))


T, F = True, False
CASES = {  # system: per-seed goal flags, and the expected (solved, goal_reached)
    "pendulum": ([[T, T, F, F, F], [T, T, T, F, F]], ("Y", "5/10")),    # exactly half, pooled over seeds
    "cartpole": ([[T, T, F, F, F], [T, T, F, F]], ("N", "4/9")),        # just under half
    "acrobot": ([[T, F]], ("Y", "1/2")),                                 # exactly half, one seed
    "reacher": ([[T] * 10, [F] * 11], ("N", "10/21")),                  # 10/21 = 0.476: just under
    # pooled, not the mean of the seeds' fractions: 2/6 < 1/2 although (1/1 + 1/5) / 2 > 1/2
    "cart2pole": ([[T], [T, F, F, F, F]], ("N", "2/6")),
}


def test_solved_is_y_from_exactly_half_of_pooled_episodes(tmp_path):
    for system, (seeds, _) in CASES.items():
        for k, reached in enumerate(seeds):
            _run(tmp_path, system, k, reached)
    rows, errors = report.build_table(tmp_path, episodes=EPISODES, n_starts=N_STARTS)
    assert errors == []
    got = {r["system"]: (r["solved"], r["goal_reached"]) for r in rows}
    assert got == {s: exp for s, (_, exp) in CASES.items()}
    assert report.SOLVED_FRACTION == 0.5
    md = report.to_markdown(rows, EPISODES, N_STARTS)
    assert "| Y (5/10) |" in md and "| N (4/9) |" in md
