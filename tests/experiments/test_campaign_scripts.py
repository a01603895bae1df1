"""The campaign's bookkeeping scripts on crafted run directories: ``scripts/restore_runs.sh`` (a
new machine gets the committed finished runs back) and ``scripts/collect_campaign.sh`` (a
session's results go into the repository without losing what earlier machines committed).

Runs are crafted as a sweep lays them out (config.json, metrics.csv, DONE, a report cache);
nothing is trained.  collect_campaign runs with COMPUTE=0 (no checkpoints to analyse).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from physmbrl.experiments import table1 as report
from physmbrl.runs.directory import RunDir

ROOT = Path(__file__).resolve().parents[2]
EPISODES, N_STARTS = 5, 10_000  # the report's defaults, so that collect's table reads the caches


def _run(root: Path, system: str, method: str, seed: int, episodes: int, done: bool, reached=None,
         config: bool = True) -> Path:
    d = root / system / method / f"seed{seed}"
    rd = RunDir(d, tensorboard=False)
    if config:
        rd.write_config({"method": method, "system": system, "seed": seed})
    for k in range(1, episodes + 1):
        rd.log({"episode": k, "env_steps": 1000 * (10 + k), "eval_return": float(k), "episode_return": float(k),
                "wall_time": float(k)})
    rd.close()
    if done:
        rd.mark_done()
    if reached is not None:
        key = {"env_steps": 1000.0 * (10 + episodes), "episodes": EPISODES, "n_starts": N_STARTS, "seed": 0,
               "version": report.CACHE_VERSION}
        (d / "analysis").mkdir(exist_ok=True)
        (d / "analysis" / "report_cache.json").write_text(json.dumps(
            {"key": key, "mle": [0.1] * len(reached), "mle_whole_episode": [0.0] * len(reached),
             "reached": list(reached), "trajectory_error": 1.0, "energy_error": 0.0, "error": ""}))
    return d


def _bash(script: str, *args, env=None):
    import os
    r = subprocess.run(["bash", str(ROOT / "scripts" / script), *map(str, args)], capture_output=True, text=True,
                       env={**os.environ, **(env or {})}, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return r


def _rows(metrics: Path) -> int:
    return len(metrics.read_text().splitlines()) - 1


# -- restore_runs.sh --------------------------------------------------------------------------------

def test_restore_puts_back_finished_runs_only(tmp_path):
    """Each committed finished run (DONE) is copied with its cache into an absent (or empty) run
    directory; unfinished runs are left out, and a directory that holds a run is not touched."""
    dest, out = tmp_path / "com mitted", tmp_path / "runs"  # a space in the path, on purpose
    _run(dest, "pendulum", "sac", 0, 3, done=True, reached=[True])
    _run(dest, "pendulum", "sac", 1, 3, done=False)
    _run(dest, "pendulum", "sac", 2, 3, done=True)
    _run(dest, "acrobot", "sac", 0, 2, done=True, config=False)  # an old commit without config.json
    _run(out, "pendulum", "sac", 2, 1, done=False)  # already here: kept as it is
    (out / "pendulum" / "sac" / "seed3").mkdir(parents=True)  # an empty directory a sweep made
    _run(dest, "pendulum", "sac", 3, 2, done=True)
    r = _bash("restore_runs.sh", f"{dest}/", f"{out}/")  # trailing slashes, as tab completion gives
    s0 = out / "pendulum" / "sac" / "seed0"
    assert sorted(p.name for p in s0.iterdir()) == ["DONE", "analysis", "config.json", "metrics.csv"]
    assert (s0 / "analysis" / "report_cache.json").read_text() == \
        (dest / "pendulum" / "sac" / "seed0" / "analysis" / "report_cache.json").read_text()
    assert not (out / "pendulum" / "sac" / "seed1").exists()
    assert _rows(out / "pendulum" / "sac" / "seed2" / "metrics.csv") == 1
    assert not (out / "pendulum" / "sac" / "seed2" / "DONE").exists()
    assert (out / "pendulum" / "sac" / "seed3" / "DONE").exists()
    assert sorted(p.name for p in (out / "acrobot" / "sac" / "seed0").iterdir()) == ["DONE", "metrics.csv"]
    assert "3 finished runs restored" in r.stdout
    assert not list(out.rglob("com mitted"))  # nothing landed under a path built from DEST
    rows, errors = report.build_table(out / "pendulum", episodes=EPISODES, n_starts=N_STARTS)
    assert rows[0]["goal_reached"] == "1/1"  # seed 0's cache, without its checkpoint


# -- collect_campaign.sh ----------------------------------------------------------------------------

def test_collect_keeps_committed_runs_a_rerun_has_not_caught_up_with(tmp_path):
    """A rerun with fewer episodes, or an unfinished rerun of a committed finished run (phase 2
    training a restored run again), does not replace the committed run; a finished or further
    rerun does, with its own cache or none (never the earlier run's). Set-aside copies stay out."""
    dest, out = tmp_path / "dest", tmp_path / "out"
    # committed by earlier machines
    _run(dest, "acrobot", "mbrl-lnn", 0, 5, done=True, reached=[True, True])   # finished
    _run(dest, "acrobot", "mbrl-dnn", 0, 4, done=False)                        # was at episode 4
    _run(dest, "pendulum", "mbrl-lnn", 0, 5, done=True, reached=[True])        # finished, cached
    # this machine
    _run(out, "acrobot", "mbrl-lnn", 0, 5, done=True).rename(out / "acrobot" / "mbrl-lnn" / "seed0.done-5ep-x")
    _run(out, "acrobot", "mbrl-lnn", 0, 7, done=False)          # trained again to a larger budget
    _run(out, "acrobot", "mbrl-dnn", 0, 2, done=False)          # started over, not caught up
    _run(out, "pendulum", "mbrl-lnn", 0, 5, done=True)          # a rerun, finished, not analysed
    _run(out, "cartpole", "mbrl-lnn", 0, 3, done=True, reached=[False])  # new
    r = _bash("collect_campaign.sh", out, dest, env={"COMPUTE": "0", "TITLE": "test"})
    lnn = dest / "acrobot" / "mbrl-lnn" / "seed0"
    assert _rows(lnn / "metrics.csv") == 5 and (lnn / "DONE").exists() and (lnn / "analysis").exists()
    assert "keeping the committed finished run" in r.stdout
    assert _rows(dest / "acrobot" / "mbrl-dnn" / "seed0" / "metrics.csv") == 4
    assert not (dest / "pendulum" / "mbrl-lnn" / "seed0" / "analysis" / "report_cache.json").exists()
    assert (dest / "cartpole" / "mbrl-lnn" / "seed0" / "analysis" / "report_cache.json").exists()
    assert not list(dest.rglob("seed0.done-*"))
    table = (dest / "table1.md").read_text()
    assert "| acrobot | mbrl-lnn | 1 | 15000 " in table and "Y (2/2)" in table  # the kept run's cached goal
    assert (dest / "curves.png").stat().st_size > 10_000
    # where the runs still training stand: this machine's, the set-aside copy and finished runs left out
    unfinished = (dest / "unfinished.md").read_text()
    listed = [line.split(" | ")[0].lstrip("| ") for line in unfinished.splitlines() if line.startswith("| acrobot")]
    assert listed == ["acrobot/mbrl-dnn/seed0", "acrobot/mbrl-lnn/seed0"]
    assert "| acrobot/mbrl-lnn/seed0 | 7 | 17000 | 7.0 | 4.0 |" in unfinished  # best 10-mean of 1..7
    assert "cartpole" not in unfinished and "pendulum" not in unfinished


def test_collect_keeps_the_curves_of_runs_still_training_beside_dest(tmp_path):
    """Runs still training are copied (config, metrics) to DEST-progress, which no report of DEST
    sees; a run that started over (a new machine) leaves the longer earlier curve as
    <seed>.lost-<N>ep; a run that has finished leaves DEST-progress; set-aside copies stay out."""
    dest, out = tmp_path / "dest", tmp_path / "out"
    progress = tmp_path / "dest-progress"
    _run(out, "acrobot", "mbrl-lnn", 0, 6, done=False)
    _run(out, "acrobot", "mbrl-dnn", 0, 3, done=False)
    _run(out, "pendulum", "mbrl-lnn", 0, 5, done=True)
    _run(out, "acrobot", "sac", 0, 2, done=False).rename(out / "acrobot" / "sac" / "seed0.incomplete-x")
    _bash("collect_campaign.sh", out, dest, env={"COMPUTE": "0", "TITLE": "test"})
    lnn = progress / "acrobot" / "mbrl-lnn" / "seed0"
    assert _rows(lnn / "metrics.csv") == 6 and (lnn / "config.json").exists() and not (lnn / "DONE").exists()
    assert _rows(progress / "acrobot" / "mbrl-dnn" / "seed0" / "metrics.csv") == 3
    assert not (progress / "pendulum").exists() and not (progress / "acrobot" / "sac").exists()
    assert "dest-progress" not in (dest / "table1.md").read_text()
    # a new machine: the LNN run starts over (2 episodes); the DNN run advanced and then finished
    for m in ("mbrl-lnn", "mbrl-dnn"):
        shutil.rmtree(out / "acrobot" / m)
    _run(out, "acrobot", "mbrl-lnn", 0, 2, done=False)
    _run(out, "acrobot", "mbrl-dnn", 0, 8, done=True)
    r = _bash("collect_campaign.sh", out, dest, env={"COMPUTE": "0", "TITLE": "test"})
    assert "restarted at 2 episodes" in r.stdout
    assert _rows(lnn / "metrics.csv") == 2
    assert _rows(progress / "acrobot" / "mbrl-lnn" / "seed0.lost-6ep" / "metrics.csv") == 6
    assert not (progress / "acrobot" / "mbrl-dnn" / "seed0").exists()  # finished: DEST holds it
    assert _rows(dest / "acrobot" / "mbrl-dnn" / "seed0" / "metrics.csv") == 8


@pytest.mark.parametrize("aside", ["seed0.incomplete-20261223T140000", "seed0.done-5ep-20261223T140000"])
def test_curves_leave_set_aside_copies_out(tmp_path, aside):
    from physmbrl.experiments import learning_curves as curves
    _run(tmp_path, "acrobot", "mbrl-lnn", 0, 5, done=True).rename(tmp_path / "acrobot" / "mbrl-lnn" / aside)
    _run(tmp_path, "acrobot", "mbrl-lnn", 0, 7, done=False)
    assert [r.path.name for r in curves.find_runs([tmp_path])] == ["seed0"]


# -- campaign.sh phase 2 -----------------------------------------------------------------------------

_FAKE_PHYSMBRL = r"""#!/usr/bin/env bash
# logs each sweep's start (its --methods, --num-cpus, pid and --systems) and end, and fails where told;
# under BARRIER it waits (at most 10 s) until two sweeps have started, so that sweeps run side by
# side overlap however loaded the machine is, while sweeps in turn do not. Each sweep takes SLEEP
# seconds; phase 2's DNN sweep DNN_SLEEP and phase 3's (seed 2, or acro-3-bot) P3_SLEEP where given.
args="$*"; m=${args#*--methods }; m=${m%% *}; c=${args#*--num-cpus }; c=${c%% *}; s=${args#*--systems }; s=${s%% *}
sd=${args#*--seeds }; sd=${sd%% *}
echo "start $m $c $$ $s" >> "$LOG"
if [ -n "${BARRIER:-}" ]; then
  for _ in $(seq 200); do [ "$(grep -c '^start' "$LOG")" -ge 2 ] && break; sleep 0.05; done
fi
pause=${SLEEP:-0.2}
[ "$m" = mbrl-dnn ] && pause=${DNN_SLEEP:-$pause}
if [ "$sd" = 2 ] || [ "$s" = acro3bot ]; then pause=${P3_SLEEP:-$pause}; fi
# SIGTERM ends it with TERM_RC (default 143; a sweep may well end 0 when stopped cleanly)
trap 'kill "$nap" 2>/dev/null; exit "${TERM_RC:-143}"' TERM
sleep "$pause" & nap=$!; wait "$nap"; echo "end $m $s" >> "$LOG"
[ "$m" = "${FAIL:-none}" ] && exit 3; exit 0
"""


def _fake_physmbrl(tmp_path) -> dict:
    """The environment that points campaign.sh at the fake ``physmbrl`` and its log."""
    import os
    fake = tmp_path / "physmbrl"
    fake.write_text(_FAKE_PHYSMBRL)
    fake.chmod(0o755)
    return {**os.environ, "PHYSMBRL": str(fake), "LOG": str(tmp_path / "log")}


def _phase2_argv(tmp_path, phase: str = "phase2") -> list[str]:
    return ["bash", str(ROOT / "scripts" / "campaign.sh"), phase, str(tmp_path / "out")]


def _phase2(tmp_path, cpus: int, phase: str = "phase2", **env):
    r = subprocess.run(_phase2_argv(tmp_path, phase), capture_output=True, text=True, timeout=120,
                       env={**_fake_physmbrl(tmp_path), "CPUS": str(cpus), **env})
    return r.returncode, [" ".join(x.split()[:3]) for x in (tmp_path / "log").read_text().splitlines()]


def _sweeps(tmp_path) -> list[tuple[str, str, str]]:
    """(start|end, methods, systems) per line of the fake's log, and the cores of each start."""
    out = []
    for x in (tmp_path / "log").read_text().splitlines():
        f = x.split()
        out.append((f[0], f[1], f[4], f[2]) if f[0] == "start" else (f[0], f[1], f[2], ""))
    return out


def test_phase2_runs_the_dnn_sweep_beside_the_lnn_sweep(tmp_path):
    """With two cores the long DNN sweep does not wait for the LNN sweep (both start before either
    ends), each on one core; a failed sweep's exit status comes back."""
    rc, log = _phase2(tmp_path, 2, BARRIER="1")
    assert rc == 0
    assert sorted(log[:2]) == ["start mbrl-dnn 1", "start mbrl-lnn 1"], log
    assert len(log) == 4, log  # `phase2` alone starts no phase-3 sweep beside the DNN run
    (tmp_path / "failing").mkdir()
    rc, _ = _phase2(tmp_path / "failing", 2, BARRIER="1", FAIL="mbrl-dnn")
    assert rc == 3
    (tmp_path / "three").mkdir()
    rc, log = _phase2(tmp_path / "three", 3, BARRIER="1")  # the LNN sweep gets the cores the DNN run leaves
    assert sorted(log[:2]) == ["start mbrl-dnn 1", "start mbrl-lnn 2"], log


def test_all_starts_phase3_on_the_lnn_cores_while_the_dnn_run_goes_on(tmp_path):
    """In `all`, phase 3's two sweeps start once phase 2's LNN sweep ends and before its DNN sweep
    does, on the LNN sweep's core; after phase 2, phase 3 is planned again on every core (each
    sweep skips what finished), and the script ends only after the DNN sweep."""
    rc, _ = _phase2(tmp_path, 2, phase="all", DNN_SLEEP="4")
    assert rc == 0
    log = _sweeps(tmp_path)
    at = {line: i for i, line in enumerate(log)}
    lnn_end = at[("end", "mbrl-lnn", "cart3pole,acrobot", "")]
    dnn_end = at[("end", "mbrl-dnn", "acrobot", "")]
    p3 = [i for i, x in enumerate(log) if x[0] == "start" and (x[2] == "acro3bot" or x[1] == "mbrl-lnn,mbrl-dnn")]
    assert len(p3) == 4, log  # beside the DNN run, then again after phase 2
    beside, after = p3[:2], p3[2:]
    assert all(lnn_end < i < dnn_end for i in beside), log
    assert [log[i][3] for i in beside] == ["1", "1"], log
    assert all(i > dnn_end for i in after) and [log[i][3] for i in after] == ["2", "2"], log
    assert [log[i][2] for i in beside] == [log[i][2] for i in after] == [
        "acrobot,cart2pole,pendulum,cartpole,cart3pole,reacher", "acro3bot"], log
    # a DNN sweep that ends first leaves phase 3 to its turn after phase 2, on every core
    (tmp_path / "short").mkdir()
    rc, _ = _phase2(tmp_path / "short", 2, phase="all", SLEEP="2", DNN_SLEEP="0.1", P3_SLEEP="0.1")
    p3 = [x for x in _sweeps(tmp_path / "short") if x[0] == "start" and x[1] == "mbrl-lnn,mbrl-dnn"]
    assert rc == 0 and [x[3] for x in p3] == ["2", "2"], p3


def test_phase2_on_one_core_runs_the_sweeps_in_turn(tmp_path):
    rc, log = _phase2(tmp_path, 1)
    assert rc == 0
    assert log == ["start mbrl-lnn 1", "end mbrl-lnn cart3pole,acrobot", "start mbrl-dnn 1", "end mbrl-dnn acrobot"]
    # the cart-3-pole first: it extends phase 1's run from a checkpoint only this machine has,
    # while the acrobot's is trained again from the start anyway
    systems = {x.split()[1]: x.split()[4] for x in (tmp_path / "log").read_text().splitlines() if x.startswith("start")}
    assert systems == {"mbrl-lnn": "cart3pole,acrobot", "mbrl-dnn": "acrobot"}


def _ctrl_c_when(tmp_path, phase: str, env: dict, ready) -> list[str]:
    """Start campaign.sh as from a terminal, send SIGINT once ``ready(log lines)``, and check that it
    exits with 130 and that no sweep it started runs on; returns the log."""
    import os
    import signal
    import time

    import psutil
    log = tmp_path / "log"

    def as_from_a_terminal():
        # SIGINT and SIGTERM neither ignored nor blocked, whatever this process inherited: a shell
        # cannot trap a signal that was ignored when it started (a background job's SIGINT is)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_DFL)
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})

    def lines():
        return log.read_text().splitlines() if log.exists() else []

    p = subprocess.Popen(_phase2_argv(tmp_path, phase), env={**_fake_physmbrl(tmp_path), "CPUS": "2", **env},
                         start_new_session=True, preexec_fn=as_from_a_terminal)
    deadline = time.time() + 60
    while not ready(lines()) and time.time() < deadline:
        time.sleep(0.05)
    assert ready(lines()), lines()
    time.sleep(0.2)  # the sweeps that are to run now have started
    running = [int(x.split()[3]) for x in lines() if x.startswith("start")]
    running = [pid for pid in running if psutil.pid_exists(pid)]
    assert len(running) == 2, lines()
    masks = [ln for pid in (p.pid, *running) for ln in Path(f"/proc/{pid}/status").read_text().splitlines()
             if ln.startswith(("SigBlk", "SigIgn", "SigCgt"))]  # to read if this fails
    p.send_signal(signal.SIGINT)
    try:
        assert p.wait(timeout=30) == 130, masks
    except subprocess.TimeoutExpired:
        raise AssertionError(f"campaign.sh still running 30 s after SIGINT; script, sweeps: {masks}")
    finally:
        p.kill()

    deadline = time.time() + 10
    while any(map(psutil.pid_exists, running)) and time.time() < deadline:
        time.sleep(0.05)
    left = [pid for pid in running if psutil.pid_exists(pid)]
    for pid in left:  # a mutant's leftovers
        os.kill(pid, signal.SIGKILL)
    assert not left, "sweeps still running after Ctrl-C"
    return lines()


def test_phase2_stops_both_sweeps_on_ctrl_c(tmp_path):
    """Background jobs of a script ignore SIGINT; the script passes it on, so no sweep runs on."""
    _ctrl_c_when(tmp_path, "phase2", {"SLEEP": "60"}, lambda log: len(log) == 2)


def test_all_stops_phase3_beside_the_dnn_run_on_ctrl_c(tmp_path):
    """Ctrl-C while phase 3 runs beside phase 2's DNN run stops both sweeps, and phase 3 starts no
    further sweep (its acro-3-bot sweep), even where a stopped sweep ends with status 0."""
    log = _ctrl_c_when(tmp_path, "all", {"DNN_SLEEP": "60", "P3_SLEEP": "60", "TERM_RC": "0"},
                       lambda log: any(x.startswith("start mbrl-lnn,mbrl-dnn") for x in log))
    time.sleep(0.5)
    assert not any("acro3bot" in x for x in log + (tmp_path / "log").read_text().splitlines()), log
