"""SAC baseline: SB3's env checker on the seven systems, learning beats the random policy,
and a killed run resumes with its replay buffer."""

import os
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest

from physmbrl.agents.sac import SACConfig, SACRun, random_policy_return
from physmbrl.env import PAPER_SYSTEMS, PhysmbrlEnv
from physmbrl.runlog import RunDir


@pytest.mark.parametrize("name", PAPER_SYSTEMS)
def test_sb3_check_env(name):
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("error")  # SB3 reports problems as warnings: make them failures
        check_env(PhysmbrlEnv(name), warn=True, skip_render_check=True)


def test_defaults_are_the_sac_papers():
    c = SACConfig()
    assert (c.learning_rate, c.buffer_size, c.batch_size, c.tau, c.gamma) == (3e-4, 1_000_000, 256, 0.005, 0.99)
    assert c.net_arch == [256, 256] and c.ent_coef == "auto" and c.target_entropy == "auto"
    assert (c.train_freq, c.gradient_steps) == (1, 1)


def _random_reference(episodes=5):
    return float(np.mean([random_policy_return("pendulum", 1, seed=s) for s in range(episodes)]))


def test_short_sac_run_beats_random_policy(tmp_path):
    """Small budget (6000 steps, 64x64 networks, lr 1e-3, initial entropy coefficient 0.1) so
    that it fits the default suite; the paper's hyperparameters are the slow test below."""
    random_ret = _random_reference()
    cfg = SACConfig(steps=6000, seed=0, learning_starts=1000, net_arch=[64, 64], batch_size=64,
                    learning_rate=1e-3, ent_coef="auto_0.1", checkpoint_every=6, buffer_size=10_000)
    SACRun("pendulum", tmp_path, cfg, progress=False).run()
    rows = RunDir(tmp_path).read_metrics()
    assert [r["env_steps"] for r in rows] == [1000 * k for k in range(1, 7)]
    assert {"episode", "env_steps", "eval_return", "episode_return", "wall_time"} <= set(rows[0])
    first, last = rows[0]["eval_return"], max(r["eval_return"] for r in rows[-2:])
    assert last > random_ret + 50, (random_ret, [r["eval_return"] for r in rows])
    assert last > first + 50
    assert (tmp_path / "tb").is_dir() and RunDir(tmp_path).done


@pytest.mark.slow
def test_sac_paper_hyperparameters_beat_random_policy(tmp_path):
    random_ret = _random_reference()
    cfg = SACConfig(steps=40_000, seed=0)  # all defaults: the SAC paper's, learning_starts 10000
    SACRun("pendulum", tmp_path, cfg, progress=False).run()
    rows = RunDir(tmp_path).read_metrics()
    last = max(r["eval_return"] for r in rows[-5:])
    assert last > random_ret + 50, (random_ret, [r["eval_return"] for r in rows])


def test_sac_killed_then_resumed_keeps_replay_buffer(tmp_path):
    out = tmp_path / "run"
    base = [sys.executable, "-m", "physmbrl.cli", "sac"]
    opts = ["--steps", "3000", "--learning-starts", "500", "--net-arch", "16,16", "--batch-size", "32",
            "--buffer-size", "5000", "--checkpoint-every", "1", "--no-progress"]
    proc = subprocess.Popen(base + ["pendulum", "--out", str(out)] + opts,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        t = time.time()
        while not (out / "checkpoint.pt").exists():
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.time() - t < 300
            time.sleep(0.1)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
    rd = RunDir(out)
    ck = rd.load_checkpoint()
    assert not rd.done and ck["episode"] in (1, 2)
    # a fresh start into a run directory is refused
    res = subprocess.run(base + ["pendulum", "--out", str(out)] + opts, capture_output=True, text=True)
    assert res.returncode == 2 and "--resume" in res.stderr
    res = subprocess.run(base + ["--resume", str(out), "--no-progress"], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    rows = rd.read_metrics()
    assert [r["episode"] for r in rows] == [1, 2, 3] and [r["env_steps"] for r in rows] == [1000, 2000, 3000]
    assert rd.done and rd.read_config()["resumes"][-1]["episode"] == ck["episode"]
    from stable_baselines3 import SAC
    d = out / rd.load_checkpoint()["dir"]
    model = SAC.load(d / "model.zip")
    model.load_replay_buffer(d / "replay_buffer.pkl")
    assert model.num_timesteps == 3000
    assert model.replay_buffer.size() == 3000  # the transitions from before the kill were restored
    assert len(list(out.glob("sac_ckpt_*"))) == 1
