"""physmbrl sweep: grid planning, Ray execution, failures, and kill-then-rerun idempotence.

The fake method (tests/helpers/sweep_fake.py) is a TEST DOUBLE standing in for `physmbrl train`; the
other method is the real `physmbrl sac` with a tiny budget.
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from physmbrl.experiments import grid as sw
from physmbrl.errors import PhysmbrlError
from physmbrl.runs.directory import RunDir

HERE = Path(__file__).resolve().parents[1] / "helpers"
import sweep_fake  # noqa: E402

sweep_fake.register_fakes()

SYSTEMS, METHODS, SEEDS = ["pendulum", "acrobot"], ["fake", "sac"], [0, 1]
FAKE_EPISODES, SAC_STEPS = 6, 1000
# SAC with the default learning_starts (10000) only explores within 1000 steps: the sweep test
# exercises the sweep (start, checkpoint, resume, skip), tests/agents/test_sac.py the learning.
SAC_ARGS = "--checkpoint-every 1"


def test_parse_seeds():
    assert sw.parse_seeds("0-4") == [0, 1, 2, 3, 4]
    assert sw.parse_seeds("0,3,7") == [0, 3, 7]
    assert sw.parse_seeds("0-2,5") == [0, 1, 2, 5]
    for bad in ("", "a", "3-1", "1-x"):
        with pytest.raises(PhysmbrlError):
            sw.parse_seeds(bad)


def test_plan_layout_and_budgets(tmp_path):
    specs = sw.plan(tmp_path, ["pendulum", "acrobot"], ["mbrl-lnn", "mbrl-dnn", "sac"], [0, 1])
    assert len(specs) == 12
    s = specs[0]
    assert (s.system, s.method, s.seed) == ("pendulum", "mbrl-lnn", 0)
    assert Path(s.path) == tmp_path.resolve() / "pendulum" / "mbrl-lnn" / "seed0"
    budgets = {(s.system, s.method): s.episodes for s in specs}
    # the paper's Table 1 budgets in 1000-step episodes (MBRL: learning episodes after 10 random ones)
    assert budgets == {("pendulum", "mbrl-lnn"): 115, ("pendulum", "mbrl-dnn"): 240, ("pendulum", "sac"): 1250,
                       ("acrobot", "mbrl-lnn"): 490, ("acrobot", "mbrl-dnn"): 1990, ("acrobot", "sac"): 10000}
    specs = sw.plan(tmp_path, ["pendulum"], ["mbrl-lnn", "sac"], [3], episodes=7, steps=5000)
    assert [(s.method, s.episodes) for s in specs] == [("mbrl-lnn", 7), ("sac", 5)]
    argv = sw.METHODS["mbrl-lnn"](specs[0], False)
    assert argv[:4] == ["-m", "physmbrl.cli", "train", "pendulum"]
    assert ["--model", "lnn"] == argv[4:6] and "--out" in argv
    assert sw.METHODS["mbrl-lnn"](specs[0], True)[3:5] == ["--resume", specs[0].path]
    assert sw.METHODS["sac"](specs[1], True)[3:5] == ["--resume", specs[1].path]
    with pytest.raises(PhysmbrlError, match="unknown"):
        sw.plan(tmp_path, ["pendulum"], ["ppo"], [0])
    with pytest.raises(PhysmbrlError, match="no such URDF"):
        sw.plan(tmp_path, ["nosuchsystem"], ["sac"], [0])


def test_a_finished_mbrl_run_given_a_larger_budget_is_resumed_not_skipped(tmp_path):
    """Phase 2 of a campaign extends phase 1's runs: a DONE MBRL run with fewer learning
    episodes than the budget asked now is resumed (train --resume --episodes N); with its own
    budget it is skipped; a finished SAC run is always skipped."""
    def finished(spec, n_rows):
        rd = RunDir(spec.path, tensorboard=False)
        for k in range(1, n_rows + 1):
            rd.log({"episode": k, "env_steps": 1000 * (10 + k), "eval_return": 1.0})
        rd.save_checkpoint({"placeholder": 1})
        rd.mark_done()
    small, = sw.plan(tmp_path, ["pendulum"], ["mbrl-lnn"], [0], episodes=3)
    finished(small, 3)
    assert sw.run_state(small) == "skip (done)" and sw.run_result(small)["done"]
    big, = sw.plan(tmp_path, ["pendulum"], ["mbrl-lnn"], [0], episodes=8)
    assert sw.run_state(big) == "resume" and not sw.run_result(big)["done"]
    plan = "\n".join(sw.describe_plan([big]))
    assert "resume" in plan and "--resume" in plan and "--episodes 8" in plan
    sac, = sw.plan(tmp_path, ["pendulum"], ["sac"], [0], steps=3000)
    finished(sac, 3)
    sac_big, = sw.plan(tmp_path, ["pendulum"], ["sac"], [0], steps=9000)
    assert sw.run_state(sac_big) == "skip (done)"


@pytest.fixture(scope="module")
def ray_session():
    import ray
    sw.start_ray(num_cpus=2, object_store_memory=100 * 2**20)
    yield ray
    ray.shutdown()


def test_failed_run_is_reported_and_does_not_stop_others(ray_session, tmp_path):
    specs = sw.plan(tmp_path, ["pendulum"], ["fake-fail", "fake"], [0], episodes=2)
    rows = sw.run_sweep(specs, tmp_path, progress=False)
    by = {r["method"]: r for r in rows}
    assert by["fake-fail"]["status"] == "failed"
    assert "fake failure requested" in by["fake-fail"]["error"]
    assert "fake failure requested" in (Path(specs[0].path) / "sweep.log").read_text()
    assert by["fake"]["status"] == "finished" and by["fake"]["episodes"] == 2
    assert (tmp_path / "summary.csv").read_text().count("\n") == 3
    # again: the finished run is skipped, the failed one retried (and fails again)
    rows = sw.run_sweep(specs, tmp_path, progress=False)
    by = {r["method"]: r for r in rows}
    assert by["fake"]["status"] == "skipped (done)"
    assert by["fake-fail"]["status"] == "failed"
    assert (Path(specs[1].path) / "sweep.log").read_text().count("=== exit code") == 1


def test_a_run_begun_after_the_plan_is_resumed_not_started_again(ray_session, tmp_path, monkeypatch):
    """The driver plans each run once, then its task may wait for a CPU for hours.  If the run
    is begun meanwhile (by hand, or by a second sweep of the same directory: it happened in the
    campaign), the task must continue it from the checkpoint it finds, not start it over."""
    spec, = sw.plan(tmp_path, ["pendulum"], ["fake"], [0], episodes=5)
    d = Path(spec.path)
    d.mkdir(parents=True)
    RunDir(d, tensorboard=False).save_checkpoint({"episode": 3})  # begun elsewhere: 3 episodes done
    monkeypatch.setattr(sw, "_state", lambda s: ("start", 0))  # what the plan saw, before that
    row, = sw.run_sweep([spec], tmp_path, progress=False)
    assert row["status"] == "finished"
    assert [r["episode"] for r in RunDir(d, tensorboard=False).read_metrics()] == [4, 5]  # continued at 4
    log = (d / "sweep.log").read_text()
    assert f"--resume {spec.path}" in log and "--out" not in log


def test_execute_runs_the_resume_command_only_where_a_checkpoint_exists(tmp_path):
    fresh, resumed = ["-c", "print('fresh')"], ["-c", "print('resumed')"]
    a, b = tmp_path / "a", tmp_path / "b"
    b.mkdir()
    (b / "checkpoint.pt").write_bytes(b"x")
    assert sw.execute(fresh, str(a), 1, resumed)["rc"] == 0
    assert sw.execute(fresh, str(b), 1, resumed)["rc"] == 0
    assert sw.execute(fresh, str(b / "none"), 1)["rc"] == 0  # no alternative given: as planned
    def printed(d):  # the command's output, without the === lines (they hold the interpreter's path)
        return [ln for ln in (d / "sweep.log").read_text().splitlines() if ln and not ln.startswith("===")]
    assert printed(a) == ["fresh"] and printed(b) == ["resumed"]
    assert printed(b / "none") == ["fresh"]


def test_cli_cpus_per_run_sets_thread_counts_and_exit_code_reports_failures(ray_session, tmp_path):
    """README: `--cpus-per-run N` sets the runs' torch/OMP threads to N, and `physmbrl sweep`
    exits with 1 when a run failed, 0 when all succeeded. Through the CLI's main() in this
    process, on the module's Ray session; the fake-threads run records what its process sees."""
    import json

    from physmbrl.cli import main

    def seen(out):
        return json.loads((out / "pendulum" / "fake-threads" / "seed0" / "env.json").read_text())
    common = ["sweep", "--systems", "pendulum", "--seeds", "0", "--episodes", "1", "--no-progress"]
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(common + ["--methods", "fake-threads,fake-fail", "--cpus-per-run", "2", "--out", str(a)]) == 1
    assert RunDir(a / "pendulum" / "fake-threads" / "seed0").done  # the failure did not stop it
    names = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "PHYSMBRL_THREADS")
    assert seen(a) == {"env": dict.fromkeys(names, "2"), "torch_threads": 2, "threads_arg": 2}
    assert main(common + ["--methods", "fake-threads", "--cpus-per-run", "1", "--out", str(b)]) == 0
    assert seen(b) == {"env": dict.fromkeys(names, "1"), "torch_threads": 1, "threads_arg": 1}
    # the real methods' commands get the same count as --threads (their torch.set_num_threads)
    for spec in sw.plan(tmp_path / "c", ["pendulum"], ["mbrl-lnn", "mbrl-dnn", "sac"], [0], episodes=1, steps=1000,
                        threads=2):
        for resume in (False, True):
            argv = sw.METHODS[spec.method](spec, resume)
            assert argv[argv.index("--threads") + 1] == "2", (spec.method, resume, argv)


def _state(out: Path):
    runs = {}
    for s in SYSTEMS:
        for m in METHODS:
            for k in SEEDS:
                d = out / s / m / f"seed{k}"
                runs[(s, m, k)] = d
    return runs


def _processes_mentioning(text: str) -> list[int]:
    pids = []
    for p in Path("/proc").iterdir():
        if p.name.isdigit() and int(p.name) != os.getpid():
            try:
                if text in (p / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace"):
                    pids.append(int(p.name))
            except OSError:
                pass
    return pids


def test_sweep_killed_midway_then_rerun_completes_without_repeating(tmp_path):
    out = tmp_path / "sweep"
    cmd = [sys.executable, str(HERE / "sweep_fake.py"), "sweep", "--systems", ",".join(SYSTEMS),
           "--methods", ",".join(METHODS), "--seeds", "0-1", "--episodes", str(FAKE_EPISODES),
           "--steps", str(SAC_STEPS), "--out", str(out), "--num-cpus", "2", "--sac-args", SAC_ARGS,
           "--no-progress"]
    runs = _state(out)
    env = {**os.environ, "PHYSMBRL_FAKE_SLEEP": "2.0"}  # 12 s per fake run: killed ones can't finish first
    log1 = open(tmp_path / "first.log", "w")
    proc = subprocess.Popen(cmd, stdout=log1, stderr=subprocess.STDOUT, start_new_session=True, env=env)
    deadline = time.time() + 400
    try:
        while time.time() < deadline:
            done = [k for k, d in runs.items() if (d / "DONE").exists()]
            # a slowed fake run caught half-way (a SAC run is not slowed: it could finish before the kill)
            midway = [k for k, d in runs.items()
                      if k[1] == "fake" and (d / "checkpoint.pt").exists() and not (d / "DONE").exists()]
            if len(done) >= 2 and midway:
                break
            assert proc.poll() is None, (tmp_path / "first.log").read_text()
            time.sleep(0.1)
        else:
            pytest.fail("sweep did not get half-way in time:\n" + (tmp_path / "first.log").read_text())
        os.kill(proc.pid, signal.SIGKILL)  # the driver dies without any clean-up
        proc.wait(30)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
    done_before = {k: (runs[k] / "DONE").read_text() for k in runs if (runs[k] / "DONE").exists()}
    csv_before = {k: (runs[k] / "metrics.csv").read_text() for k in done_before}
    assert 2 <= len(done_before) < len(runs)

    # the runs die with the driver (Ray's fate sharing, the runs' parent-death signal)
    t = time.time()
    while _processes_mentioning(str(out)) and time.time() - t < 60:
        time.sleep(0.5)
    left = _processes_mentioning(str(out))
    for pid in left:  # processes this test started, by id
        os.kill(pid, signal.SIGKILL)
    assert not left, "run processes outlived the killed sweep"

    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert res.returncode == 0, res.stdout + res.stderr
    for key, d in runs.items():
        rd = RunDir(d)
        assert rd.done, key
        rows = rd.read_metrics()
        n = FAKE_EPISODES if key[1] == "fake" else SAC_STEPS // 1000
        assert [r["episode"] for r in rows] == list(range(1, n + 1)), (key, [r["episode"] for r in rows])
        assert [r["env_steps"] for r in rows] == [1000 * e for e in range(1, n + 1)]
        cfg = rd.read_config()
        assert cfg["physmbrl_version"] and cfg["seed" if key[1] == "fake" else "hyperparameters"] is not None
        starts = (d / "sweep.log").read_text().count("\n=== 20")
        if key in done_before:
            assert (d / "DONE").read_text() == done_before[key], f"{key} was run again"
            assert (d / "metrics.csv").read_text() == csv_before[key]
            assert starts == 1, f"{key} started {starts} times"
    assert "skipped (done)" in res.stdout
    # runs that were killed with a checkpoint were resumed, not restarted
    resumed = [k for k, d in runs.items() if "--resume" in (d / "sweep.log").read_text()]
    assert resumed, res.stdout
    summary = (out / "summary.csv").read_text().splitlines()
    assert len(summary) == 1 + len(runs) and "failed" not in "".join(summary)


def _fake_run(d: Path, cfg: dict, returns):
    rd = RunDir(d, tensorboard=False)
    rd.write_config(cfg)
    for i, r in enumerate(returns, 1):
        rd.log({"episode": i, "env_steps": 1000 * i, "eval_return": r, "episode_return": r, "wall_time": i})


def test_curves_aggregate_and_plot(tmp_path):
    from physmbrl.experiments import learning_curves as cv
    from physmbrl.cli import main

    sweep = tmp_path / "sweep"
    _fake_run(sweep / "pendulum" / "sac" / "seed0", {"method": "sac", "urdf": "urdf/pendulum.urdf", "seed": 0},
              [0, 10, 20, 30, 40])
    _fake_run(sweep / "pendulum" / "sac" / "seed1", {"method": "sac", "urdf": "urdf/pendulum.urdf", "seed": 1},
              [0, 30, 60])  # still running: 3 evaluations
    # a `physmbrl train` run directory elsewhere: method from its "model", system from its URDF
    _fake_run(tmp_path / "lnn_run", {"algorithm": "mbrl", "model": "lnn", "urdf": "urdf/pendulum.urdf", "seed": 0},
              [100, 500, 100, 100])
    (sweep / "pendulum" / "sac" / "seed0" / "DONE").write_text("x\n")
    runs = cv.find_runs([sweep, tmp_path / "lnn_run"])
    assert sorted((r.system, r.method, r.seed) for r in runs) == [
        ("pendulum", "mbrl-lnn", 0), ("pendulum", "sac", 0), ("pendulum", "sac", 1)]
    assert sorted((r.seed, r.done) for r in runs if r.method == "sac") == [(0, True), (1, False)]
    curves = {c.method: c for c in cv.aggregate(runs, window=2)}
    sac = curves["sac"]
    np.testing.assert_allclose(sac.steps, [1000, 2000, 3000, 4000, 5000])
    np.testing.assert_allclose(sac.mean, [0, 20, 40, 30, 40])
    np.testing.assert_allclose(sac.lo, [0, 10, 20, 30, 40])
    np.testing.assert_allclose(sac.hi, [0, 30, 60, 30, 40])
    assert list(sac.n) == [2, 2, 2, 1, 1]
    # best average after convergence: max of the 2-evaluation trailing mean of the seed mean
    assert sac.best_avg == pytest.approx(35.0) and sac.best_avg_step == 4000
    lnn = curves["mbrl-lnn"]
    assert lnn.best_avg == pytest.approx(300.0)  # (100+500)/2, not the single 500
    assert cv.first_step_reaching(lnn, 400) == 2000 and cv.first_step_reaching(sac, 400) is None
    assert sac.unfinished == 1 and lnn.unfinished == 1  # seed 1 of SAC; the LNN run has no DONE
    assert {r["method"]: r["unfinished"] for r in cv.summary_rows([sac, lnn])} == {"sac": 1, "mbrl-lnn": 1}
    assert cv.legend_label(sac) == "SAC (2 seeds, 1 unfinished)"
    assert cv.legend_label(lnn) == "MBRL-LNN (1 seed, 1 unfinished)"
    lnn.unfinished = 0
    assert cv.legend_label(lnn) == "MBRL-LNN (1 seed)"
    # finished seeds at different budgets (a campaign's phase 2 takes seed 0 further): how many
    # reached the largest; the same budget (one episode's difference aside) says nothing more
    lnn.seeds, lnn.finished_steps = [0, 1], [150_000.0, 500_000.0]
    assert cv.legend_label(lnn) == "MBRL-LNN (2 seeds, 1 to 0.5 M)"
    lnn.finished_steps = [149_000.0, 150_000.0]
    assert cv.legend_label(lnn) == "MBRL-LNN (2 seeds)"
    assert sac.finished_steps == [5000.0]  # seed 0's last step; seed 1 has not finished
    png = tmp_path / "c.png"
    assert main(["curves", str(sweep), str(tmp_path / "lnn_run"), "--out", str(png), "--window", "2", "--paper"]) == 0
    assert png.stat().st_size > 10_000
    assert main(["curves", str(tmp_path / "nothing")]) == 2


def test_curves_labels_of_equal_returns_do_not_overlap():
    """Two methods with the same best return (the reacher's 943 and 935) get labels side by side."""
    import matplotlib.pyplot as plt

    from physmbrl.experiments import learning_curves as cv

    steps = np.arange(1, 51) * 1000.0
    mk = lambda method, v: cv.Curve(system="reacher", method=method, seeds=[0], steps=steps,  # noqa: E731
                                    mean=np.full(50, v), lo=np.full(50, v), hi=np.full(50, v),
                                    n=np.ones(50, int), best_avg=v, best_avg_step=1000.0)
    fig = cv.figure([mk("mbrl-lnn", 943.0), mk("mbrl-dnn", 942.0)], window=10, paper=True)
    fig.canvas.draw()
    ax = fig.axes[0]
    labels = [t for t in ax.texts if t.get_text() in ("943", "942")]
    assert len(labels) == 2
    a, b = (t.get_window_extent(fig.canvas.get_renderer()) for t in labels)
    assert not a.overlaps(b), (a, b)
    plt.close(fig)


def test_curves_mark_the_equal_steps_budget_where_a_method_ran_beyond_it():
    """A panel whose runs go past 150 k steps (phase 2) gets a grey dotted line there, and the
    note says what it is; a panel that stays within it gets none."""
    import matplotlib.pyplot as plt

    from physmbrl.experiments import learning_curves as cv

    def mk(system, last):
        steps = np.linspace(11_000, last, 20)
        return cv.Curve(system=system, method="mbrl-lnn", seeds=[0], steps=steps, mean=np.ones(20), lo=np.ones(20),
                        hi=np.ones(20), n=np.ones(20, int), best_avg=1.0, best_avg_step=11_000)

    def vlines(ax):
        return [ln for ln in ax.lines if len(set(ln.get_xdata())) == 1]

    fig = cv.figure([mk("acrobot", 500_000.0), mk("pendulum", 150_000.0)])
    acro, pend = (ax for ax in fig.axes if ax.get_title() in ("acrobot", "pendulum"))
    assert [ln.get_xdata()[0] for ln in vlines(acro)] == [150_000] and vlines(pend) == []
    assert any("150 k steps" in t.get_text() for t in fig.texts)
    plt.close(fig)
    fig = cv.figure([mk("pendulum", 150_000.0)])
    assert not any("150 k steps" in t.get_text() for t in fig.texts)
    plt.close(fig)


def test_curves_panels_fill_even_rows_of_at_most_four():
    from physmbrl.experiments.learning_curves import panel_grid

    assert [panel_grid(n) for n in (1, 3, 4, 5, 6, 7, 8, 9)] == [
        (1, 1), (1, 3), (1, 4), (2, 3), (2, 3), (2, 4), (2, 4), (3, 3)]


@pytest.mark.slow
def test_sweep_runs_the_real_train_command(tmp_path):
    """mbrl-lnn / mbrl-dnn through `physmbrl train` (tiny budget), then rerun: all skipped."""
    cmd = [sys.executable, "-m", "physmbrl.cli", "sweep", "--systems", "pendulum", "--methods", "mbrl-lnn,mbrl-dnn",
           "--seeds", "0", "--episodes", "1", "--out", str(tmp_path), "--num-cpus", "2", "--no-progress",
           "--train-args", "--random-episodes 1 --model-batches 5 --behaviour-batches 2"]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stdout + res.stderr
    for m in ("mbrl-lnn", "mbrl-dnn"):
        rd = RunDir(tmp_path / "pendulum" / m / "seed0")
        assert rd.done and rd.read_config()["hyperparameters"]["model"] == m.split("-")[1]
        assert rd.read_metrics()[-1]["env_steps"] == 2000
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0 and res.stdout.count("skipped (done)") == 2, res.stdout


def test_run_killed_before_first_checkpoint_is_restarted(ray_session, tmp_path):
    specs = sw.plan(tmp_path, ["pendulum"], ["fake"], [0], episodes=2)
    d = Path(specs[0].path)
    _fake_run(d, {"method": "fake"}, [1.0])  # a metrics row but no checkpoint
    rows = sw.run_sweep(specs, tmp_path, progress=False)
    assert rows[0]["status"] == "finished" and rows[0]["episodes"] == 2
    stale = list(tmp_path.glob("pendulum/fake/seed0.incomplete-*"))
    assert len(stale) == 1 and (stale[0] / "metrics.csv").exists()


# -- budgets: 0 or negative is an error; the dry run shows what will run ---------------------------

@pytest.mark.parametrize("opt, value", [("--steps", "0"), ("--steps", "-5000"), ("--episodes", "0")])
def test_sweep_zero_or_negative_budget_is_a_one_line_error(tmp_path, capsys, opt, value):
    from physmbrl.cli import main

    with pytest.raises(SystemExit) as exc:  # previously: a dry run of "0 episodes, start", then 1 M steps
        main(["sweep", "--systems", "pendulum", "--methods", "mbrl-lnn,sac", "--seeds", "0", opt, value,
              "--out", str(tmp_path / "s"), "--dry-run"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    (line,) = [ln for ln in err.splitlines() if "error:" in ln]
    assert f"argument {opt}" in line and value in line and "Traceback" not in err
    with pytest.raises(PhysmbrlError, match="positive multiple"):
        sw.plan(tmp_path, ["pendulum"], ["sac"], [0], steps=0)
    with pytest.raises(PhysmbrlError, match="at least 1"):
        sw.plan(tmp_path, ["pendulum"], ["mbrl-lnn"], [0], episodes=0)


def _timed_run(d: Path, walls, done=False, checkpoint=False):
    rd = RunDir(d, tensorboard=False)
    rd.write_config({"method": "x"})
    for i, w in enumerate(walls, 1):
        rd.log({"episode": i, "env_steps": 1000 * i, "eval_return": 1.0, "wall_time": w})
    if done:
        (d / "DONE").write_text("x\n")
    if checkpoint:
        (d / "checkpoint.pt").write_bytes(b"")


def test_dry_run_estimates_the_hours_left_from_the_runs_own_and_like_timings(tmp_path):
    """Hours left = episodes left x the median seconds per episode over the last 20 (a pause
    does not move it); a run not started borrows its system-and-method's timing, else (marked
    *) its method's on other systems; a method nobody timed is '?'."""
    specs = sw.plan(tmp_path, ["pendulum", "acrobot"], ["mbrl-dnn", "mbrl-lnn"], [0, 1], episodes=20)
    by = {s.key: s for s in specs}
    # pendulum DNN seed 0: 12 of 20 rows (one per learning episode), 30 s per episode, one 2000 s pause
    walls = [30.0 * i for i in range(1, 13)]
    walls[6:] = [w + 2000 for w in walls[6:]]
    _timed_run(Path(by["pendulum/mbrl-dnn/seed0"].path), walls, checkpoint=True)
    # pendulum DNN seed 1 finished: 50 s per episode
    _timed_run(Path(by["pendulum/mbrl-dnn/seed1"].path), [50.0 * i for i in range(1, 21)], done=True)
    left = sw.hours_left(specs)
    assert left["pendulum/mbrl-dnn/seed0"] == (pytest.approx(8 * 30 / 3600), "own")
    assert left["pendulum/mbrl-dnn/seed1"] == (0.0, "done")
    # acrobot DNN: no run of its own kind; the DNN's median over the others, 30 and 50 s -> 50 s
    assert left["acrobot/mbrl-dnn/seed0"] == (pytest.approx(20 * 50 / 3600), "other systems")
    assert left["pendulum/mbrl-lnn/seed0"] == (None, "")
    _timed_run(Path(by["pendulum/mbrl-lnn/seed1"].path), [40.0, 80.0], checkpoint=True)
    left = sw.hours_left(specs)
    assert left["pendulum/mbrl-lnn/seed0"] == (pytest.approx(20 * 40 / 3600), "same")
    assert left["pendulum/mbrl-lnn/seed1"] == (pytest.approx(18 * 40 / 3600), "own")
    lines = sw.describe_plan(specs, runs_at_once=2)
    row = next(ln for ln in lines if ln.startswith("acrobot/mbrl-dnn/seed0"))
    assert f"~{20 * 50 / 3600:.2f} h*" in row
    total = 8 * 30 + 2 * 20 * 50 + 2 * 20 * 40 + 18 * 40 + 20 * 40  # seconds: 7 runs left
    assert lines[-2] == (f"left: 7 of 8 runs, ~{total / 3600:.1f} run-hours; at 2 at a time, "
                         f"at least ~{total / 3600 / 2:.1f} h")
    assert lines[-1].startswith("  * timed on other systems")
    # many slots: the bound is the longest run (acrobot DNN, 20 x 50 s), not the work spread thin
    assert sw.describe_plan(specs, runs_at_once=10)[-2].endswith(f"at 10 at a time, at least ~{1000 / 3600:.1f} h")


def test_a_resumed_sac_run_is_estimated_from_its_checkpoint_not_its_last_row(tmp_path):
    """SAC checkpoints every few episodes and its resume drops the rows past the checkpoint:
    those episodes are still to run.  (An MBRL run checkpoints every episode: its rows count.)"""
    specs = sw.plan(tmp_path, ["pendulum"], ["sac", "mbrl-dnn"], [0], episodes=30, steps=30_000)
    by = {s.key: s for s in specs}
    for key in ("pendulum/sac/seed0", "pendulum/mbrl-dnn/seed0"):
        d = Path(by[key].path)
        _timed_run(d, [60.0 * i for i in range(1, 18)])  # 17 rows, 60 s apart
        RunDir(d, tensorboard=False).save_checkpoint({"episode": 10, "env_steps": 10_000, "metrics_rows": 10,
                                                      "dir": "sac_ckpt_10"})
    left = sw.hours_left(specs)
    assert left["pendulum/sac/seed0"] == (pytest.approx((30 - 10) * 60 / 3600), "own")
    assert left["pendulum/mbrl-dnn/seed0"] == (pytest.approx((30 - 17) * 60 / 3600), "own")
    RunDir(Path(by["pendulum/sac/seed0"].path), tensorboard=False).save_checkpoint(
        {"episode": 50, "metrics_rows": 50, "dir": "sac_ckpt_50"})  # ahead of the rows: the rows bound it
    assert sw.hours_left(specs)["pendulum/sac/seed0"] == (pytest.approx(13 * 60 / 3600), "own")
    (Path(by["pendulum/sac/seed0"].path) / "checkpoint.pt").write_bytes(b"garbage")  # unreadable: rows count
    assert sw.hours_left(specs)["pendulum/sac/seed0"] == (pytest.approx(13 * 60 / 3600), "own")


def test_sac_warm_up_episodes_do_not_time_a_run(tmp_path):
    """SAC's first episodes (random actions, no gradient step, actor_loss NaN) take ~2 s against
    a learning episode's minutes; they must not set the seconds per episode."""
    rd = RunDir(tmp_path / "sac", tensorboard=False)
    wall = 0.0
    for i in range(1, 16):
        learning = i > 10
        wall += 100.0 if learning else 2.0
        rd.log({"episode": i, "env_steps": 1000 * i, "eval_return": 1.0, "wall_time": wall,
                "actor_loss": -1.0 if learning else float("nan")})
    assert sw.episode_seconds(tmp_path / "sac") == pytest.approx(100.0)


def test_sweep_dry_run_prints_the_budgets_and_commands_it_will_run(tmp_path, capsys):
    import shlex

    from physmbrl.cli import build_parser, main

    out = tmp_path / "s"
    done = out / "pendulum" / "sac" / "seed1"
    done.mkdir(parents=True)
    (done / "DONE").write_text("")
    assert main(["sweep", "--systems", "pendulum", "--methods", "mbrl-lnn,sac", "--seeds", "0,1", "--steps", "3000",
                 "--episodes", "2", "--out", str(out), "--sac-args", "--eval-episodes 2", "--dry-run"]) == 0
    lines = capsys.readouterr().out.splitlines()
    runs = [ln for ln in lines if not ln.startswith("    $ ")]
    assert runs.pop() == "left: 3 of 4 runs (none timed yet: no estimate)"
    assert len(runs) == 4
    assert runs[0].startswith("pendulum/mbrl-lnn/seed0") and "2 learning episodes" in runs[0] and "start" in runs[0]
    assert runs[2].startswith("pendulum/sac/seed0") and "3 episodes = 3000 env steps" in runs[2]
    assert runs[3].startswith("pendulum/sac/seed1") and "skip (done)" in runs[3]
    cmds = [shlex.split(ln[len("    $ "):]) for ln in lines if ln.startswith("    $ ")]
    assert len(cmds) == 3  # the finished run runs nothing
    sac = build_parser().parse_args(cmds[2][3:])  # after "python -m physmbrl.cli"
    assert (sac.command, sac.urdf, sac.steps, sac.seed, sac.eval_episodes) == ("sac", "pendulum", 3000, 0, 2)
    train = cmds[0][3:]
    assert train[:2] == ["train", "pendulum"] and train[train.index("--episodes") + 1] == "2"


def test_train_args_reach_every_mbrl_method(tmp_path, capsys):
    """--train-args goes to every `physmbrl train` run, the DLNN's too (it was dropped for
    mbrl-dlnn: its runs ran the paper's full budget instead of the options given)."""
    import shlex

    from physmbrl.cli import main

    assert main(["sweep", "--systems", "pendulum_damped", "--methods", "mbrl-lnn,mbrl-dnn,mbrl-dlnn,sac",
                 "--seeds", "0", "--episodes", "2", "--out", str(tmp_path / "s"),
                 "--train-args", "--model-batches 7 --horizon 4", "--sac-args", "--eval-episodes 2",
                 "--dry-run"]) == 0
    cmds = [shlex.split(ln[len("    $ "):]) for ln in capsys.readouterr().out.splitlines() if ln.startswith("    $ ")]
    by_method = {c[c.index("--model") + 1] if "--model" in c else "sac": c for c in cmds}
    assert set(by_method) == {"lnn", "dnn", "dlnn", "sac"}
    for model in ("lnn", "dnn", "dlnn"):
        c = by_method[model]
        assert c[-4:] == ["--model-batches", "7", "--horizon", "4"], c
    assert "--model-batches" not in by_method["sac"] and by_method["sac"][-2:] == ["--eval-episodes", "2"]



@pytest.mark.parametrize("flag, extra, option", [
    ("--train-args", "--random-episodes 1 --model-batches 20 --behaviour-batches 3 --seed 9", "--seed"),
    ("--train-args", "--model-batches 20 --seed=9", "--seed"),
    ("--train-args", "--model-batches 20 --see 9", "--seed"),  # an abbreviation argparse accepts
    ("--train-args", "--out elsewhere --dtype float32", "--out"),
    ("--train-args", "--dtype float32 --ou=elsewhere", "--out"),
    ("--train-args", "--resume somewhere --dtype float32", "--resume"),
    ("--train-args", "--episodes 5 --dtype float32", "--episodes"),
    ("--train-args", "--model dnn --dtype float32", "--model"),
    ("--train-args", "--threads 4 --dtype float32", "--threads"),
    ("--sac-args", "--eval-episodes 2 --seed 9", "--seed"),
    ("--sac-args", "--eval-episodes 2 --steps=5000", "--steps"),
    ("--sac-args", "--eval-episodes 2 --out elsewhere", "--out"),
    ("--sac-args", "--eval-episodes 2 --resume=x", "--resume"),
])
@pytest.mark.parametrize("dry", [True, False])
def test_sweep_refuses_its_own_options_in_the_runs_extra_options(tmp_path, capsys, monkeypatch, flag, extra,
                                                                 option, dry):
    """Given in --train-args/--sac-args, an option the sweep sets per run won (argparse keeps the
    last): every seed trained with --seed 9, or in a directory the sweep never looks in.  Refused
    in one line, exit 2, before Ray starts and before anything is written."""
    from physmbrl.cli import main

    monkeypatch.setattr(sw, "start_ray", lambda *a, **k: pytest.fail("Ray was started"))
    out = tmp_path / "sw"
    argv = ["sweep", "--systems", "pendulum", "--methods", "mbrl-lnn,sac", "--seeds", "0,1", "--episodes", "1",
            "--steps", "1000", "--out", str(out), "--num-cpus", "1", "--no-progress", f"{flag}={extra}"]
    capsys.readouterr()
    assert main(argv + (["--dry-run"] if dry else [])) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err == (f"physmbrl sweep: error: {flag}: {option} is set by the sweep for each run "
                            f"(from {sw_source(option)}); leave it out of {flag}\n")
    assert not out.exists() and not (tmp_path / "elsewhere").exists()


def sw_source(option):
    return {"--seed": "--seeds", "--out": "--out", "--resume": "the run directory's state", "--episodes": "--episodes",
            "--steps": "--steps", "--model": "--methods", "--threads": "--cpus-per-run"}[option]


def test_sweep_refuses_export_policy_in_the_sac_args(tmp_path, capsys):
    from physmbrl.cli import main

    assert main(["sweep", "--systems", "pendulum", "--methods", "sac", "--seeds", "0", "--steps", "1000",
                 "--out", str(tmp_path / "sw"), "--sac-args=--export-policy x", "--dry-run"]) == 2
    assert capsys.readouterr().err == ("physmbrl sweep: error: --sac-args: --export-policy does not train "
                                       "(`physmbrl sac --export-policy` is a command of its own); leave it out "
                                       "of --sac-args\n")


def test_the_sweep_reads_metrics_with_the_checked_reader_and_warns_once(tmp_path, capsys):
    """A row cut short by a kill ("3,3000,35" of "3,3000,35.988,...") was the run's best eval in
    the summary; NaN timings are not timings.  One warning per run, however often it is read."""
    spec, = sw.plan(tmp_path, ["pendulum"], ["fake"], [0], episodes=10)
    rd = RunDir(spec.path, tensorboard=False)
    for k, ret in enumerate([1.0, 2.0, 35.988], 1):
        rd.log({"episode": k, "env_steps": 1000 * k, "eval_return": ret, "episode_return": ret,
                "wall_time": 60.0 * k})
    f = Path(spec.path) / "metrics.csv"
    text = f.read_text()
    f.write_text(text[: text.rindex("35.988") + 2])
    (Path(spec.path) / "checkpoint.pt").write_bytes(b"")
    sw._WARNED.clear()
    capsys.readouterr()
    res = sw.run_result(spec)
    assert (res["episodes"], res["last_eval"], res["best_eval"], res["env_steps"]) == (3, 2.0, 2.0, 2000)
    assert sw.episode_seconds(spec.path) == 60.0
    sw.describe_plan([spec])
    sw.run_result(spec)
    assert capsys.readouterr().err == (f"sweep: warning: {f}: 1 of 3 evaluations unreadable (truncated or "
                                       "non-finite rows), left out\n")


def test_a_finished_run_without_its_checkpoint_starts_over_to_a_larger_budget(tmp_path):
    """A finished MBRL run restored on a new machine (config, metrics and DONE; no checkpoint):
    with its own budget it is skipped; given a larger one (phase 2) it cannot be extended, so the
    driver moves it aside, keeping it, and starts it afresh instead of skipping it as done."""
    small, = sw.plan(tmp_path, ["pendulum"], ["mbrl-lnn"], [0], episodes=3)
    rd = RunDir(small.path, tensorboard=False)
    for k in range(1, 4):
        rd.log({"episode": k, "env_steps": 1000 * (10 + k), "eval_return": 1.0})
    rd.mark_done()
    assert sw.run_state(small) == "skip (done)" and sw.run_result(small)["done"]
    big, = sw.plan(tmp_path, ["pendulum"], ["mbrl-lnn"], [0], episodes=8)
    assert sw.run_state(big) == "start over" and not sw.run_result(big)["done"]
    plan = sw.describe_plan([big])
    assert plan[0].split()[4:6] == ["start", "over"] and plan[0].endswith(big.path)
    plan = "\n".join(plan)
    assert "--resume" not in plan and "--episodes 8" in plan and "finished at 3 learning episodes" in plan
    assert "seed0.done-3ep-<time>" in plan


def test_the_driver_moves_a_finished_run_without_checkpoint_aside(ray_session, tmp_path, capsys):
    """run_sweep on a restored finished MBRL run (no checkpoint) given a larger budget: the
    finished copy is moved aside, unchanged, and the run trains afresh to the new budget."""
    sw.register_method("mbrl-fake", sw.METHODS["fake"])  # an MBRL method by name: its budget can grow
    try:
        spec, = sw.plan(tmp_path, ["pendulum"], ["mbrl-fake"], [0], episodes=1)
        _fake_run(Path(spec.path), {"method": "mbrl-fake"}, [7.0])
        RunDir(spec.path, tensorboard=False).mark_done()
        spec, = sw.plan(tmp_path, ["pendulum"], ["mbrl-fake"], [0], episodes=3)
        rows = sw.run_sweep([spec], tmp_path, progress=False)
    finally:
        sw.METHODS.pop("mbrl-fake", None)
    assert rows[0]["status"] == "finished" and rows[0]["episodes"] == 3
    kept = list(tmp_path.glob("pendulum/mbrl-fake/seed0.done-1ep-*"))
    assert len(kept) == 1 and (kept[0] / "DONE").exists()
    assert [r["eval_return"] for r in RunDir(kept[0], tensorboard=False).read_metrics()] == [7.0]
    assert "no checkpoint to extend: starting over" in capsys.readouterr().err


def test_dry_run_counts_local_slots_only(tmp_path, capsys, monkeypatch):
    """--num-cpus / --cpus-per-run runs at a time on the local Ray instance; a cluster's size
    (--address or RAY_ADDRESS without --local) is not known here, so no wall-clock bound."""
    from physmbrl.cli import main

    out = tmp_path / "s"
    _timed_run(out / "pendulum" / "mbrl-dnn" / "seed0", [1000.0, 2000.0, 3000.0], checkpoint=True)
    argv = ["sweep", "--systems", "pendulum", "--methods", "mbrl-dnn", "--seeds", "0,1", "--episodes", "5",
            "--out", str(out), "--num-cpus", "4", "--cpus-per-run", "2", "--dry-run"]
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    assert main(argv) == 0
    last = capsys.readouterr().out.splitlines()[-1]
    # 2 x 1000 s left for seed 0, 5 x 1000 s for seed 1; at 2 at a time the longer run bounds it
    assert last == "left: 2 of 2 runs, ~1.9 run-hours; at 2 at a time, at least ~1.4 h"
    monkeypatch.setenv("RAY_ADDRESS", "ray://head:10001")
    assert main(argv) == 0
    assert capsys.readouterr().out.splitlines()[-1] == "left: 2 of 2 runs, ~1.9 run-hours"
    assert main(argv + ["--local"]) == 0
    assert capsys.readouterr().out.splitlines()[-1].endswith("at 2 at a time, at least ~1.4 h")


def test_a_smaller_budget_leaves_alone_the_runs_a_larger_budget_is_training(ray_session, tmp_path):
    """A campaign reruns its phase-1 sweep (140 episodes) before phase 2's (490): phase 2's runs
    in progress are left alone, not resumed to 140 and marked done there. A run extended past
    the small budget is 'skip (beyond budget)'; a place started over to the large budget, whose
    finished small-budget run was moved aside (seed0.done-<N>ep-*), is 'skip (done)', summarised
    from that copy. An unfinished run short of the budget, with no such copy, is still resumed,
    and a copy finished at fewer episodes than the budget does not count."""
    sw.register_method("mbrl-fake", sw.METHODS["fake"])  # an MBRL method by name
    try:
        extended, started_over, short, short_aside, at_budget = sw.plan(
            tmp_path, ["pendulum", "acrobot", "cartpole", "reacher", "cart2pole"], ["mbrl-fake"], [0], episodes=3)
        # killed after its last episode's checkpoint, before its DONE: the resume marks it done
        _timed_run(Path(at_budget.path), [10.0, 20.0, 30.0], checkpoint=True)
        assert sw.run_state(at_budget) == "resume"
        _timed_run(Path(extended.path), [10.0 * i for i in range(1, 6)], checkpoint=True)  # 5 > 3, training on
        aside = Path(f"{started_over.path}.done-3ep-20261224T090102")
        _timed_run(aside, [20.0 * i for i in range(1, 4)], done=True)
        _timed_run(Path(started_over.path), [10.0], checkpoint=True)  # started over, at 1 of the large budget
        _timed_run(Path(short.path), [10.0, 20.0], checkpoint=True)   # 2 < 3: a killed run of this budget
        _timed_run(Path(f"{short_aside.path}.done-2ep-20261224T090102"), [10.0, 20.0], done=True)
        _timed_run(Path(short_aside.path), [10.0], checkpoint=True)
        specs = [extended, started_over, short, short_aside]
        assert [sw.run_state(s) for s in specs] == ["skip (beyond budget)", "skip (done)", "resume", "resume"]
        assert sw.finished_aside(started_over) == aside and sw.finished_aside(short_aside) is None
        lines = sw.describe_plan(specs)
        assert lines[-1].startswith("left: 2 of 4 runs")
        assert not any("--resume " + s.path in ln for s in (extended, started_over) for ln in lines)
        rows = {r["system"]: r for r in sw.run_sweep([extended, started_over], tmp_path, progress=False)}
    finally:
        sw.METHODS.pop("mbrl-fake", None)
    assert rows["pendulum"]["status"] == "skipped (beyond budget)" and rows["pendulum"]["episodes"] == 5
    assert rows["acrobot"]["status"] == "skipped (done)" and rows["acrobot"]["path"] == str(aside)
    assert rows["acrobot"]["episodes"] == 3 and rows["acrobot"]["done"]
    # untouched: no DONE written into the runs of the larger budget, their metrics as they were
    for s, n in ((extended, 5), (started_over, 1)):
        assert not (Path(s.path) / "DONE").exists() and len(RunDir(s.path, tensorboard=False).read_metrics()) == n


def test_a_place_started_over_is_timed_by_its_finished_copy(tmp_path):
    """The dry run's hours for a run started over to a larger budget (no metrics of its own yet)
    come from its finished copy set aside, not from other runs."""
    spec, other = sw.plan(tmp_path, ["acrobot", "pendulum"], ["mbrl-lnn"], [0], episodes=10)
    _timed_run(Path(f"{spec.path}.done-4ep-20261224T090102"), [30.0 * i for i in range(1, 5)], done=True)
    _timed_run(Path(other.path), [90.0 * i for i in range(1, 3)], checkpoint=True)
    assert sw.hours_left([spec, other])[spec.key] == (pytest.approx(10 * 30 / 3600), "own")
