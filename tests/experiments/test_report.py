"""physmbrl report's Table 1: the solved (Y/N) rule at its boundary, on crafted run directories.

Each crafted run has a metrics.csv, a config.json, a placeholder checkpoint.pt and an
``analysis/report_cache.json`` whose key matches, so ``build_table`` takes the per-episode
goal flags (``reached``) from the cache instead of computing them from a policy.
"""

import json

import pytest

from physmbrl.experiments import table1 as report
from physmbrl.runs.directory import RunDir

EPISODES, N_STARTS = 5, 100


def _run(root, system, seed, reached):
    d = root / system / "sac" / f"seed{seed}"
    rd = RunDir(d, tensorboard=False)
    rd.write_config({"method": "sac", "algorithm": "stable_baselines3.SAC", "system": system, "seed": seed})
    rd.log({"episode": 1, "env_steps": 1000, "eval_return": 1.0, "episode_return": 1.0, "wall_time": 1.0})
    rd.close()
    ck = d / "checkpoint.pt"
    ck.write_bytes(b"placeholder: never loaded, the cache below answers")
    key = {"mtime": ck.stat().st_mtime, "env_steps": 1000.0, "episodes": EPISODES, "n_starts": N_STARTS,
           "seed": 0, "version": report.CACHE_VERSION}
    (d / "analysis").mkdir()
    (d / "analysis" / "report_cache.json").write_text(json.dumps(
        {"key": key, "mle": [0.1] * len(reached), "reached": list(reached), "trajectory_error": float("nan"),
         "energy_error": float("nan"), "error": ""}))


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
    assert "| Y (5/10) (Y) |" in md and "| N (4/9) (Y) |" in md  # ours (goal reached) (the paper's)


# -- which directories are runs, and each run once -------------------------------------------------

def _rows_by_system(rows):
    return {(r["system"], r["method"]): r["seeds"] for r in rows}


def test_a_copied_run_counts_once_and_the_copies_are_named(tmp_path, capsys):
    import shutil

    from physmbrl.cli import main

    _run(tmp_path, "pendulum", 0, [T])
    _run(tmp_path, "pendulum", 1, [F])
    # the same run copied elsewhere under the root, twice (e.g. a backup, a re-organised layout)
    shutil.copytree(tmp_path / "pendulum" / "sac" / "seed0", tmp_path / "backup" / "seed0")
    shutil.copytree(tmp_path / "pendulum" / "sac" / "seed0", tmp_path / "old" / "pendulum" / "sac" / "seed0")
    rows, errors = report.build_table(tmp_path, episodes=EPISODES, n_starts=N_STARTS)
    assert _rows_by_system(rows) == {("pendulum", "sac"): 2}
    assert rows[0]["goal_reached"] == "1/2"  # seed 0 once, seed 1 once
    assert len(errors) == 1 and errors[0].startswith("pendulum/sac/seed0: 3 directories hold this run")
    kept = tmp_path / "pendulum" / "sac" / "seed0"  # the copy at the sweep layout's own place
    assert f"using {kept}," in errors[0]
    assert str(tmp_path / "backup" / "seed0") in errors[0] and str(tmp_path / "old") in errors[0]
    assert main(["report", str(tmp_path), "--no-compute"]) == 0
    err = capsys.readouterr().err
    assert [ln for ln in err.splitlines() if ln.startswith("warning:")] == [f"warning: {errors[0]}"]


def test_the_copy_that_got_furthest_is_kept(tmp_path):
    import shutil

    _run(tmp_path, "pendulum", 0, [T])
    longer = tmp_path / "elsewhere" / "seed0"
    shutil.copytree(tmp_path / "pendulum" / "sac" / "seed0", longer)
    rd = RunDir(longer, tensorboard=False)
    rd.log({"episode": 2, "env_steps": 2000, "eval_return": 5.0, "episode_return": 5.0, "wall_time": 2.0})
    rd.close()
    rows, errors = report.build_table(tmp_path, episodes=EPISODES, n_starts=N_STARTS, compute=False)
    assert rows[0]["seeds"] == 1 and rows[0]["steps"] == 2000
    assert f"using {longer}," in errors[0]


def test_directories_without_a_run_make_no_rows(tmp_path):
    _run(tmp_path, "pendulum", 0, [T])
    lone = tmp_path / "acrobot" / "sac" / "seed0"        # a checkpoint without record or metrics
    lone.mkdir(parents=True)
    (lone / "checkpoint.pt").write_bytes(b"x")
    empty = tmp_path / "reacher" / "sac" / "seed0"       # a record, but not one episode logged
    RunDir(empty, tensorboard=False).write_config({"method": "sac", "system": "reacher", "seed": 0})
    (empty / "metrics.csv").write_text("episode,env_steps,eval_return\n")
    (empty / "checkpoint.pt").write_bytes(b"x")
    foreign = tmp_path / "notes" / "plots"               # somebody's metrics.csv: no record, not the layout
    RunDir(foreign, tensorboard=False).log({"episode": 1, "env_steps": 1000, "eval_return": 1.0})
    tolerated = tmp_path / "cartpole" / "mbrl-lnn" / "seed2"  # no record, but the sweep layout says what it is
    RunDir(tolerated, tensorboard=False).log({"episode": 1, "env_steps": 1000, "eval_return": 1.0})
    rows, errors = report.build_table(tmp_path, episodes=EPISODES, n_starts=N_STARTS)
    assert _rows_by_system(rows) == {("cartpole", "mbrl-lnn"): 1, ("pendulum", "sac"): 1}
    assert sorted(errors) == sorted([f"{lone}: skipped, not a run (no metrics.csv rows)",
                                     f"{empty}: skipped, not a run (no metrics.csv rows)",
                                     f"{foreign}: skipped, not a run (no readable run record config.json, and not "
                                     "at a SYSTEM/METHOD/seed<k> place of the sweep layout)"])
    with pytest.raises(FileNotFoundError, match="no run directories"):
        report.build_table(tmp_path / "acrobot")


def test_a_sweep_below_a_directory_named_analysis_is_read(tmp_path):
    root = tmp_path / "analysis" / "sweep"  # only RUN_DIR/analysis/ below the root is the report's own
    _run(root, "pendulum", 0, [T])
    rows, _ = report.build_table(root, episodes=EPISODES, n_starts=N_STARTS)
    assert _rows_by_system(rows) == {("pendulum", "sac"): 1}


# -- the paper's values beside ours, the row at equal steps, wall time ----------------------------

def _mbrl_run(root, system, method, seed, rows):
    d = root / system / method / f"seed{seed}"
    rd = RunDir(d, tensorboard=False)
    rd.write_config({"method": method, "system": system, "seed": seed})
    for r in rows:
        rd.log(r)
    rd.close()


def _row(ep, steps, ret, dyn, rew, wall):
    return {"episode": ep, "env_steps": steps, "eval_return": ret, "episode_return": ret,
            "heldout_dynamics_error": dyn, "heldout_reward_error": rew, "wall_time": wall}


def test_paper_values_equal_steps_row_and_wall_time(tmp_path):
    # acrobot MBRL-LNN, two seeds run to 200k steps; errors and returns chosen so each cut is checkable
    for seed, offset in ((0, 0.0), (1, 10.0)):
        _mbrl_run(tmp_path, "acrobot", "mbrl-lnn", seed, [
            _row(1, 100_000, 100.0 + offset, 0.04, 0.004, 1800.0),
            _row(2, 150_000, 300.0 + offset, 0.02, 0.002, 3600.0),
            _row(3, 200_000, 900.0 + offset, 0.01, 0.001, 7200.0)])
    _mbrl_run(tmp_path, "acrobot", "mbrl-dnn", 0, [_row(1, 150_000, 50.0, 0.3, 0.01, 3600.0)])
    rows, errors = report.build_table(tmp_path, compute=False)
    assert errors == []
    by = {r["method"]: r for r in rows}
    assert [r["method"] for r in rows] == ["mbrl-dnn", "mbrl-lnn", "mbrl-lnn @ 150k"]  # dnn did not go beyond
    full, cut = by["mbrl-lnn"], by["mbrl-lnn @ 150k"]
    assert full["steps"] == 200_000 and full["dynamics_error"] == pytest.approx(0.01)
    assert full["wall_hours"] == pytest.approx(2.0)
    assert cut["steps"] == 150_000 and cut["dynamics_error"] == pytest.approx(0.02)
    assert cut["reward_error"] == pytest.approx(0.002)
    # seed-mean of the smoothed curves cut at 150k: (100 + 110) / 2, then ((100+300)/2 + (110+310)/2) / 2
    assert cut["average_return"] == pytest.approx(205.0)
    assert full["average_return"] == pytest.approx((100 + 300 + 900 + 110 + 310 + 910) / 6)
    assert cut["solved"] == "--" and cut["paper_average_return"] is None
    assert full["paper_average_return"] == 911.8 and full["paper_dynamics_error"] == 48.046e-5
    assert full["paper_steps"] == 500_000 and full["paper_system_mle"] == 0.4265 and full["paper_solved"] == "Y"
    assert by["mbrl-dnn"]["paper_solved"] == "N" and by["mbrl-dnn"]["paper_trajectory_error"] == 4.8975
    md = report.to_markdown(rows)
    assert "| acrobot | mbrl-lnn | 2 | 0.2 M (0.5 M) | 1.0000e-02 (4.8046e-04) |" in md
    assert "(911.8)" in md and "| mbrl-lnn @ 150k |" in md
    assert "Wall time of all runs per system (one core each): acrobot 5.0 h." in md


def test_finished_seeds_at_different_budgets_row_at_the_largest(tmp_path):
    """Phase 2 takes seed 0 to 300 k steps while seed 1 finished at 150 k: the row is seed 0's
    alone (not a mean of the two budgets, nor seed 0's curve cut to seed 1's length); seed 1 is
    counted in the seeds cell and enters the row at equal steps with seed 0 cut there; the
    system's wall time counts both."""
    seed0 = [_row(k, 50_000 * k, 100.0 * k, 0.1 / k, 0.01 / k, 1800.0 * k) for k in range(1, 7)]
    seed1 = [_row(k, 50_000 * k, 10.0 * k, 0.5 / k, 0.05 / k, 900.0 * k) for k in range(1, 4)]
    _mbrl_run(tmp_path, "cart3pole", "mbrl-lnn", 0, seed0)
    _mbrl_run(tmp_path, "cart3pole", "mbrl-lnn", 1, seed1)
    for seed in (0, 1):
        (tmp_path / "cart3pole" / "mbrl-lnn" / f"seed{seed}" / "DONE").write_text("x\n")
    rows, errors = report.build_table(tmp_path, compute=False)
    assert errors == []
    by = {r["method"]: r for r in rows}
    full, cut = by["mbrl-lnn"], by["mbrl-lnn @ 150k"]
    assert (full["seeds"], full["seeds_shorter"], full["shorter_steps"]) == (1, 1, 150_000)
    assert full["steps"] == 300_000 and full["dynamics_error"] == pytest.approx(0.1 / 6)
    assert full["reward_error"] == pytest.approx(0.01 / 6)
    assert full["average_return"] == pytest.approx(350.0)  # seed 0's 100..600 alone, not cut to 3 points
    assert full["wall_hours"] == pytest.approx(3.0)
    # at 150 k: both seeds; seed 0's third row (0.1 / 3) and seed 1's last (0.5 / 3)
    assert cut["seeds"] == 2 and cut["steps"] == 150_000
    assert cut["dynamics_error"] == pytest.approx((0.1 / 3 + 0.5 / 3) / 2)
    assert cut["average_return"] == pytest.approx((200.0 + 20.0) / 2)
    md = report.to_markdown(rows)
    assert "| cart3pole | mbrl-lnn | 1 (+1 at 0.15 M) | 0.3 M (0.5 M) |" in md
    assert "| cart3pole | mbrl-lnn @ 150k | 2 | 0.15 M |" in md
    assert "Wall time of all runs per system (one core each): cart3pole 3.8 h." in md  # 3 h + 0.75 h


def test_a_row_uses_the_finished_seeds_where_any_has_finished(tmp_path):
    """A seed just started (3 evaluations) beside a finished one must not cut the finished one's
    curve short (the seed-mean curve is truncated to the shortest), nor enter its steps and
    errors; where no seed has finished, the row is all seeds so far."""
    _mbrl_run(tmp_path, "acrobot", "mbrl-dnn", 0, [_row(k, 10_000 * k, 100.0 * k, 0.01, 0.001, 100.0 * k)
                                                   for k in range(1, 15)])
    (tmp_path / "acrobot" / "mbrl-dnn" / "seed0" / "DONE").write_text("x\n")
    _mbrl_run(tmp_path, "acrobot", "mbrl-dnn", 1, [_row(k, 10_000 * k, 1.0, 0.5, 0.05, 100.0 * k) for k in (1, 2, 3)])
    for seed in (0, 1):  # neither finished: both count
        _mbrl_run(tmp_path, "acrobot", "mbrl-lnn", seed, [_row(k, 10_000 * k, 10.0 * seed, 0.02, 0.002, 50.0 * k)
                                                          for k in (1, 2)])
    rows, _ = report.build_table(tmp_path, compute=False)
    by = {r["method"]: r for r in rows}
    dnn, lnn = by["mbrl-dnn"], by["mbrl-lnn"]
    assert (dnn["seeds"], dnn["seeds_left_out"]) == (1, 1)
    assert dnn["steps"] == 140_000 and dnn["dynamics_error"] == pytest.approx(0.01)
    # seed 0 alone: the best 10-evaluation trailing mean of 100, 200, ..., 1400 is that of 500..1400
    assert dnn["average_return"] == pytest.approx(950.0)
    assert dnn["wall_hours"] == pytest.approx(1400.0 / 3600)
    assert set(by) == {"mbrl-dnn", "mbrl-lnn"}  # 140 k steps: no row at equal steps
    assert (lnn["seeds"], lnn["seeds_left_out"]) == (2, 0) and lnn["average_return"] == pytest.approx(5.0)
    md = report.to_markdown(rows)
    assert "| acrobot | mbrl-dnn | 1 (+1 unfinished) | 0.14 M (2 M) |" in md
    assert "| acrobot | mbrl-lnn | 2 | 20000 (0.5 M) |" in md
    # the total counts the finished seed in the row and, apart, the 300 s the left-out seed has run
    assert "acrobot 0.4 h (+0.1 h so far in 1 unfinished run)" in md
    report.write(rows, tmp_path / "out")
    assert (tmp_path / "out" / "table1.csv").read_text().splitlines()[0].startswith("system,method,seeds,seeds_left_out,")


def test_the_whole_episode_mle_is_its_own_column(tmp_path, monkeypatch):
    """The goal-cut MLE and the whole-episode MLE come from their own fields of finite_time_mle's
    result, are cached, and reach their own columns (values chosen apart: a swap shows)."""
    import types

    import numpy as np

    from physmbrl.analysis import finite_time, policies
    _run(tmp_path, "pendulum", 0, [T])
    (tmp_path / "pendulum" / "sac" / "seed0" / "analysis" / "report_cache.json").unlink()  # computed, not cached
    fake = types.SimpleNamespace(mle=np.array([0.25, 0.75]), whole_episode=np.array([-2.0, -1.0]),
                                 reached=np.array([True, False]))
    monkeypatch.setattr(policies, "load_policy", lambda path: types.SimpleNamespace(
        system="pendulum", policy=None, method="sac", loaded=None))
    monkeypatch.setattr(finite_time, "finite_time_mle", lambda system, policy, episodes, seed: fake)
    rows, errors = report.build_table(tmp_path, episodes=2, n_starts=N_STARTS)
    assert errors == []
    r = rows[0]
    assert r["finite_time_mle"] == pytest.approx(0.5) and r["mle_whole_episode"] == pytest.approx(-1.5)
    assert r["goal_reached"] == "1/2"
    md = report.to_markdown(rows)
    # goal-cut, whole episode, system MLE (the goal-cut one's mean over methods; the paper's beside it)
    assert "| Y (1/2) (Y) | +0.5000 | -1.5000 | +0.5000 (-0.0811) |" in md
    cache = json.loads((tmp_path / "pendulum" / "sac" / "seed0" / "analysis" / "report_cache.json").read_text())
    assert cache["mle"] == [0.25, 0.75] and cache["mle_whole_episode"] == [-2.0, -1.0]
    # and from the cache, without computing again
    monkeypatch.setattr(finite_time, "finite_time_mle", None)
    again, _ = report.build_table(tmp_path, episodes=2, n_starts=N_STARTS)
    assert again[0]["mle_whole_episode"] == pytest.approx(-1.5)


def test_a_run_whose_analysis_failed_is_counted_apart(tmp_path, monkeypatch):
    """Two seeds, the analysis of one fails: the row's MLE is the other's alone, and the seeds
    cell says one analysis failed (the error is listed)."""
    import types

    import numpy as np

    from physmbrl.analysis import finite_time, policies
    for seed in (0, 1):
        _run(tmp_path, "pendulum", seed, [T])
        (tmp_path / "pendulum" / "sac" / f"seed{seed}" / "analysis" / "report_cache.json").unlink()
    monkeypatch.setattr(policies, "load_policy", lambda path: types.SimpleNamespace(
        system=str(path), policy=None, method="sac", loaded=None))

    def mle(system, policy, episodes, seed):
        if system.endswith("seed1"):
            raise RuntimeError("policy diverged")
        return types.SimpleNamespace(mle=np.array([0.4]), whole_episode=np.array([-1.0]), reached=np.array([True]))
    monkeypatch.setattr(finite_time, "finite_time_mle", mle)
    rows, errors = report.build_table(tmp_path, episodes=1, n_starts=N_STARTS)
    assert len(errors) == 1 and "seed1" in errors[0] and "policy diverged" in errors[0]
    r = rows[0]
    assert (r["seeds"], r["seeds_failed"]) == (2, 1) and r["finite_time_mle"] == pytest.approx(0.4)
    assert "| pendulum | sac | 2 (analysis of 1 failed) |" in report.to_markdown(rows)



# -- a finished run restored without its checkpoint (another machine) -----------------------------

def test_a_run_without_its_checkpoint_takes_a_matching_cache(tmp_path, monkeypatch):
    """A finished run's small results restored on a new machine: no checkpoint.pt, its committed
    cache.  The cache answers when the steps and parameters match, with or without --no-compute,
    and the checkpoint's modification time no longer matters."""
    from physmbrl.analysis import finite_time
    monkeypatch.setattr(finite_time, "finite_time_mle", None)  # nothing may be computed
    _run(tmp_path, "pendulum", 0, [T, T, F])
    (tmp_path / "pendulum" / "sac" / "seed0" / "checkpoint.pt").unlink()
    for compute in (True, False):
        rows, errors = report.build_table(tmp_path, episodes=EPISODES, n_starts=N_STARTS, compute=compute)
        assert errors == []
        assert (rows[0]["goal_reached"], rows[0]["finite_time_mle"]) == ("2/3", pytest.approx(0.1))


@pytest.mark.parametrize("field, value", [("env_steps", 2000.0), ("episodes", EPISODES + 1),
                                          ("n_starts", N_STARTS + 1), ("version", report.CACHE_VERSION - 1)])
def test_a_cache_of_other_steps_or_parameters_is_not_used(tmp_path, field, value):
    """The cache of another moment of the run (fewer steps) or of other report parameters is not
    the run's: without a checkpoint those columns stay empty instead of taking it."""
    _run(tmp_path, "pendulum", 0, [T, T])
    d = tmp_path / "pendulum" / "sac" / "seed0"
    (d / "checkpoint.pt").unlink()
    cache_file = d / "analysis" / "report_cache.json"
    cache = json.loads(cache_file.read_text())
    cache["key"][field] = value
    cache_file.write_text(json.dumps(cache))
    rows, _ = report.build_table(tmp_path, episodes=EPISODES, n_starts=N_STARTS)
    assert rows[0]["goal_reached"] == "--" and rows[0]["solved"] == "--"


def test_a_cache_of_an_older_checkpoint_is_recomputed(tmp_path, monkeypatch):
    """With the checkpoint at hand, a cache written for another file (mtime) is stale."""
    import os
    import types

    import numpy as np

    from physmbrl.analysis import finite_time, policies
    _run(tmp_path, "pendulum", 0, [F])
    ck = tmp_path / "pendulum" / "sac" / "seed0" / "checkpoint.pt"
    os.utime(ck, (ck.stat().st_atime, ck.stat().st_mtime + 10))  # the run went on: a newer checkpoint
    monkeypatch.setattr(policies, "load_policy", lambda path: types.SimpleNamespace(
        system="pendulum", policy=None, method="sac", loaded=None))
    monkeypatch.setattr(finite_time, "finite_time_mle", lambda system, policy, episodes, seed: types.SimpleNamespace(
        mle=np.array([0.3]), whole_episode=np.array([0.2]), reached=np.array([True])))
    rows, _ = report.build_table(tmp_path, episodes=EPISODES, n_starts=N_STARTS)
    assert rows[0]["goal_reached"] == "1/1"  # computed; the cache said 0/1


def test_finished_only_analyses_the_finished_runs_alone(tmp_path, monkeypatch):
    """--finished-only: a finished run (DONE) is analysed; a run still training is not (its
    columns stay empty), though both have checkpoints and no cache."""
    import types

    import numpy as np

    from physmbrl.analysis import finite_time, policies
    from physmbrl.cli import main
    for seed in (0, 1):
        _run(tmp_path, "pendulum", seed, [T])
        (tmp_path / "pendulum" / "sac" / f"seed{seed}" / "analysis" / "report_cache.json").unlink()
    (tmp_path / "pendulum" / "sac" / "seed0" / "DONE").write_text("done\n")
    analysed = []
    monkeypatch.setattr(policies, "load_policy", lambda path: analysed.append(path.name) or types.SimpleNamespace(
        system="pendulum", policy=None, method="sac", loaded=None))
    monkeypatch.setattr(finite_time, "finite_time_mle", lambda system, policy, episodes, seed: types.SimpleNamespace(
        mle=np.array([0.3]), whole_episode=np.array([0.2]), reached=np.array([True])))
    assert main(["report", str(tmp_path), "--finished-only", "--episodes", "1", "--starts", "10"]) == 0
    assert analysed == ["seed0"]
    assert (tmp_path / "pendulum" / "sac" / "seed0" / "analysis" / "report_cache.json").is_file()
    assert not (tmp_path / "pendulum" / "sac" / "seed1" / "analysis" / "report_cache.json").exists()
    with pytest.raises(ValueError, match="compute must be"):
        report.build_table(tmp_path, compute="some")


def test_starts_with_a_failed_reference_are_counted_beside_the_table(tmp_path):
    """A run whose imagination analysis left starts out (the RK2 reference failed there) says
    how many under the table; old caches without the count read as none left out."""
    _run(tmp_path, "acrobot", 0, [T])
    _run(tmp_path, "acrobot", 1, [T])
    _run(tmp_path, "pendulum", 0, [T])
    for seed, n in ((0, 826), (1, 4)):
        f = tmp_path / "acrobot" / "sac" / f"seed{seed}" / "analysis" / "report_cache.json"
        c = json.loads(f.read_text())
        f.write_text(json.dumps({**c, "unreliable_starts": n}))
    rows, _ = report.build_table(tmp_path, episodes=EPISODES, n_starts=N_STARTS)
    by = {r["system"]: r for r in rows}
    assert by["acrobot"]["unreliable_starts"] == 830 and by["pendulum"]["unreliable_starts"] == 0
    md = report.to_markdown(rows, EPISODES, N_STARTS)
    assert "acrobot sac: the trajectory error leaves out 830 of the seeds' 200 starts" in md
    assert "by more than 0.05 (1 + |v|)" in md  # the rule, from trajectory_check.REFERENCE_RTOL
    assert "pendulum sac: the trajectory error" not in md


def test_unfinished_lists_runs_still_training_from_their_metrics(tmp_path):
    """`physmbrl report --unfinished`: each run without DONE, with its last held-out error and
    hours so far; finished runs and copies a sweep set aside are left out."""
    from physmbrl.cli import main
    _mbrl_run(tmp_path, "cart3pole", "mbrl-lnn", 0, [_row(k, 1000 * (10 + k), 100.0 * k, 0.1 / k, 0.01, 360.0 * k)
                                                     for k in range(1, 4)])
    _mbrl_run(tmp_path, "cart3pole", "mbrl-lnn", 1, [_row(1, 11_000, 5.0, 0.5, 0.05, 10.0)])
    (tmp_path / "cart3pole" / "mbrl-lnn" / "seed1" / "DONE").write_text("x\n")
    aside = tmp_path / "acrobot" / "mbrl-lnn" / "seed0.done-140ep-20261224T050000"
    _mbrl_run(tmp_path, "acrobot", "mbrl-lnn", 0, [_row(1, 11_000, 5.0, 0.5, 0.05, 10.0)])
    (tmp_path / "acrobot" / "mbrl-lnn" / "seed0").rename(aside)
    rows = report.unfinished_rows(tmp_path)
    assert [r["run"] for r in rows] == ["cart3pole/mbrl-lnn/seed0"]
    r = rows[0]
    assert (r["episodes"], r["steps"], r["last_eval"]) == (3, 13_000, 300.0)
    assert r["best_average"] == pytest.approx(200.0) and r["dynamics_error"] == pytest.approx(0.1 / 3)
    assert r["wall_hours"] == pytest.approx(0.3)
    assert main(["report", str(tmp_path), "--unfinished", "--out", str(tmp_path / "o")]) == 0
    assert "| cart3pole/mbrl-lnn/seed0 | 3 | 13000 | 300.0 | 200.0 | 3.333e-02 | 0.30 |" in \
        (tmp_path / "o" / "unfinished.md").read_text()
    assert "| (none) |" in report.unfinished_markdown([])


def test_a_system_mle_over_some_methods_only_says_which(tmp_path):
    """The system MLE averages the methods that have an MLE; where some of the system's methods
    have none (an MBRL run restored without its checkpoint), a line under the table names both
    sides, and the CSV's system_mle_over lists the methods averaged. A system whose methods all
    have one gets no such line."""
    _run(tmp_path, "acrobot", 0, [T])             # SAC, MLE 0.1 from its cache
    _mbrl_run(tmp_path, "acrobot", "mbrl-lnn", 0, [_row(1, 150_000, 800.0, 0.01, 0.001, 3600.0)])
    (tmp_path / "acrobot" / "mbrl-lnn" / "seed0" / "DONE").write_text("x\n")
    _run(tmp_path, "pendulum", 0, [T])
    rows, errors = report.build_table(tmp_path, episodes=EPISODES, n_starts=N_STARTS, compute=False)
    by = {(r["system"], r["method"]): r for r in rows}
    assert by[("acrobot", "mbrl-lnn")]["system_mle"] == pytest.approx(0.1)
    assert by[("acrobot", "mbrl-lnn")]["system_mle_over"] == by[("acrobot", "sac")]["system_mle_over"] == "sac"
    md = report.to_markdown(rows, episodes=EPISODES, n_starts=N_STARTS)
    assert "acrobot: the system MLE is the mean over sac only; mbrl-lnn has no MLE here" in md
    assert "pendulum: the system MLE" not in md
