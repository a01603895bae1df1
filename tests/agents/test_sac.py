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
import torch

from physmbrl.agents.sac import SACConfig, SACRun, random_policy_return
from physmbrl import paper
from physmbrl.env import PhysmbrlEnv
from physmbrl.runs.directory import RunDir


@pytest.mark.parametrize("name", paper.SYSTEMS)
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
    d = out / rd.load_checkpoint()["dir"]
    state = torch.load(d / "state.pt", weights_only=True)
    assert state["counters"]["num_timesteps"] == 3000
    with np.load(d / "replay_buffer.npz", allow_pickle=False) as z:
        assert int(z["pos"]) == 3000 and not bool(z["full"])
        assert z["observations"].shape == (3000, 1, 3)  # the transitions from before the kill were restored
    assert not (d / "model.zip").exists() and not (d / "replay_buffer.pkl").exists()  # no SB3 pickles
    assert len(list(out.glob("sac_ckpt_*"))) == 1


# -- README claims: resume restores the optimisation state; evaluation is deterministic and separate --

def _tiny_cfg(**kw):
    base = dict(seed=0, learning_starts=500, net_arch=[16, 16], batch_size=32, buffer_size=5000, eval_episodes=1)
    return SACConfig(**{**base, **kw})


def _training_state(model) -> dict:
    """Deep copies of everything a resume must restore, taken from the live model."""
    import copy

    def sd(x):
        return copy.deepcopy(x.state_dict())
    return {"actor": sd(model.actor), "critic": sd(model.critic), "critic_target": sd(model.critic_target),
            "actor.optimizer": sd(model.actor.optimizer), "critic.optimizer": sd(model.critic.optimizer),
            "log_ent_coef": model.log_ent_coef.detach().clone(), "ent_coef_optimizer": sd(model.ent_coef_optimizer),
            "num_timesteps": model.num_timesteps, "_n_updates": model._n_updates}


def _assert_same(a, b, where=""):
    import torch
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.shape == b.shape and torch.equal(a, b), f"{where} differs"
    elif isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), f"{where}: keys {sorted(a)} != {sorted(b)}"
        for k in a:
            _assert_same(a[k], b[k], f"{where}.{k}")
    elif isinstance(a, (list, tuple)):
        assert isinstance(b, (list, tuple)) and len(a) == len(b), f"{where}: {a} != {b}"
        for i, (x, y) in enumerate(zip(a, b)):
            _assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, f"{where}: {a} != {b}"


class _Stop(Exception):
    pass


def test_sac_resume_restores_networks_optimisers_and_entropy_coefficient(tmp_path, monkeypatch):
    """README: `--resume` restores networks, optimisers, entropy coefficient and counters. The
    reference is the live model's state when the checkpoint was written (not the saved zip)."""
    import torch
    from stable_baselines3 import SAC

    cfg = _tiny_cfg(steps=3000, checkpoint_every=1)
    saved = {}
    real_save = SACRun._save

    def save_then_die(self, model, episode, env_steps, wall):
        saved[episode] = _training_state(model)
        real_save(self, model, episode, env_steps, wall)
        raise _Stop  # "killed" right after the first checkpoint
    monkeypatch.setattr(SACRun, "_save", save_then_die)
    with pytest.raises(_Stop):
        SACRun("pendulum", tmp_path, cfg, progress=False).run()
    monkeypatch.setattr(SACRun, "_save", real_save)
    ref = saved[1]
    # the state is not trivial: 500 updates happened, so a fresh model differs from it
    assert ref["num_timesteps"] == 1000 and ref["_n_updates"] == 500
    assert ref["actor.optimizer"]["state"] and all(int(s["step"]) == 500 for s in ref["actor.optimizer"]["state"].values())
    assert all(int(s["step"]) == 500 for s in ref["ent_coef_optimizer"]["state"].values())
    assert abs(float(ref["log_ent_coef"])) > 1e-3  # "auto" starts at log(1.0) = 0
    assert not torch.equal(ref["critic"]["qf0.0.weight"], ref["critic_target"]["qf0.0.weight"])

    resumed = {}

    def first_learn(model, *args, **kwargs):  # the model the resumed loop is about to train
        resumed["state"] = _training_state(model)
        resumed["model"] = model
        raise _Stop
    monkeypatch.setattr(SAC, "learn", first_learn)
    with pytest.raises(_Stop):
        SACRun("pendulum", tmp_path, cfg, resume=True, progress=False).run()
    got = resumed["state"]
    for k in ref:
        _assert_same(ref[k], got[k], k)
    m = resumed["model"]  # the optimisers act on the restored tensors themselves
    assert m.ent_coef_optimizer.param_groups[0]["params"][0] is m.log_ent_coef
    assert [id(p) for p in m.actor.optimizer.param_groups[0]["params"]] == [id(p) for p in m.actor.parameters()]
    assert [id(p) for p in m.critic.optimizer.param_groups[0]["params"]] == [id(p) for p in m.critic.parameters()]


def test_sac_resumed_run_continues_bit_for_bit(tmp_path, monkeypatch):
    """A run trained 1000 steps, then resumed to 2000 (a larger --steps, as the CLI does), ends
    with exactly the state of a run trained 2000 steps straight: networks, targets, optimisers,
    entropy coefficient, counters, replay buffer and every logged return.  (The previous format
    re-seeded the generators on resume, so the continuation differed.)"""
    finals = {}
    real_save = SACRun._save

    def spy(self, model, episode, env_steps, wall):
        finals[(str(self.rundir.path), episode)] = (
            _training_state(model),
            {k: getattr(model.replay_buffer, k).copy() for k in ("observations", "next_observations", "actions",
                                                                  "rewards", "dones", "timeouts")},
            (model.replay_buffer.pos, model.replay_buffer.full))
        real_save(self, model, episode, env_steps, wall)
    monkeypatch.setattr(SACRun, "_save", spy)
    a, b = tmp_path / "straight", tmp_path / "resumed"
    SACRun("pendulum", a, _tiny_cfg(steps=2000, learning_starts=800, checkpoint_every=10), progress=False).run()
    SACRun("pendulum", b, _tiny_cfg(steps=1000, learning_starts=800, checkpoint_every=10), progress=False).run()
    RunDir(b).clear_done()
    SACRun("pendulum", b, _tiny_cfg(steps=2000, learning_starts=800, checkpoint_every=10), resume=True,
           progress=False).run()
    sa, ba, pa = finals[(str(a), 2)]
    sb, bb, pb = finals[(str(b), 2)]
    assert sa["_n_updates"] == 1200 and sa["num_timesteps"] == 2000 and pa == pb == (2000, False)
    for k in sa:
        _assert_same(sa[k], sb[k], k)
    for k in ba:
        assert np.array_equal(ba[k], bb[k]), f"replay buffer {k} differs"
    ra, rb = RunDir(a).read_metrics(), RunDir(b).read_metrics()
    keys = ("episode", "env_steps", "eval_return", "episode_return", "actor_loss", "critic_loss", "ent_coef")
    assert [[r[k] for k in keys] for r in ra] == [[r[k] for k in keys] for r in rb]
    # and the files the resumed run wrote are the same tensors
    fa = torch.load(a / "sac_ckpt_2" / "state.pt", weights_only=True)
    fb = torch.load(b / "sac_ckpt_2" / "state.pt", weights_only=True)
    for k in ("actor", "critic", "critic_target", "actor_optimizer", "critic_optimizer", "ent_coef_optimizer",
              "log_ent_coef", "counters", "last_obs", "env", "rng"):
        _assert_same(fa[k], fb[k], k)


def test_sac_evaluates_deterministic_policy_on_separate_env(tmp_path, monkeypatch):
    """README: after each episode the deterministic policy is evaluated for --eval-episodes
    episodes on a separate environment. Spies on SAC.predict and PhysmbrlEnv.step/reset, tagging
    each call as inside model.learn (training) or outside it (evaluation)."""
    from stable_baselines3 import SAC

    phase = {"learning": False}
    predicts, steps, resets = [], [], []
    real_learn, real_predict = SAC.learn, SAC.predict
    real_step, real_reset = PhysmbrlEnv.step, PhysmbrlEnv.reset

    def learn(self, *a, **kw):
        phase["learning"] = True
        try:
            return real_learn(self, *a, **kw)
        finally:
            phase["learning"] = False

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        predicts.append((phase["learning"], deterministic))
        return real_predict(self, observation, state, episode_start, deterministic)

    def step(self, action):
        steps.append((phase["learning"], id(self)))
        return real_step(self, action)

    def reset(self, **kw):
        resets.append((phase["learning"], id(self)))
        return real_reset(self, **kw)
    monkeypatch.setattr(SAC, "learn", learn)
    monkeypatch.setattr(SAC, "predict", predict)
    monkeypatch.setattr(PhysmbrlEnv, "step", step)
    monkeypatch.setattr(PhysmbrlEnv, "reset", reset)
    SACRun("pendulum", tmp_path, _tiny_cfg(steps=2000, eval_episodes=2), progress=False).run()

    train_envs = {e for learning, e in steps if learning}
    eval_envs = {e for learning, e in steps if not learning}
    assert len([1 for learning, _ in steps if learning]) == 2000
    assert len([1 for learning, _ in steps if not learning]) == 2 * 2 * 1000  # 2 evaluations x 2 episodes
    assert train_envs and eval_envs and not (train_envs & eval_envs), "evaluation stepped the training env"
    assert not ({e for learning, e in resets if not learning} & train_envs), "evaluation reset the training env"
    eval_predicts = [det for learning, det in predicts if not learning]
    assert len(eval_predicts) == 4000 and all(det is True for det in eval_predicts)
    assert any(not det for learning, det in predicts if learning)  # training explores stochastically
    assert len(RunDir(tmp_path).read_metrics()) == 2


# -- the step budget: 0 or a negative is an error, the default is stated --------------------------

def _capture_sac_runs(monkeypatch) -> list:
    """Replace SACRun.run (nothing is trained): the configurations `physmbrl sac` would run."""
    started = []

    def fake_run(self):
        started.append(self.cfg)
        return {"status": "finished", "episodes": 0, "last": {}}
    monkeypatch.setattr(SACRun, "run", fake_run)
    return started


@pytest.mark.parametrize("opt, value", [("--steps", "0"), ("--steps", "-1000"), ("--steps", "1e6"),
                                        ("--eval-episodes", "0"), ("--checkpoint-every", "-1")])
def test_sac_zero_or_negative_counts_are_one_line_errors(tmp_path, monkeypatch, capsys, opt, value):
    from physmbrl.cli import main

    started = _capture_sac_runs(monkeypatch)
    with pytest.raises(SystemExit) as exc:
        main(["sac", "pendulum", "--out", str(tmp_path / "run"), opt, value, "--no-progress"])
    assert exc.value.code == 2 and started == []  # nothing started (previously: --steps 0 ran 1,000,000 steps)
    err = capsys.readouterr().err
    assert "Traceback" not in err
    (line,) = [ln for ln in err.splitlines() if "error:" in ln]
    assert f"argument {opt}" in line and value in line


def test_sac_default_budget_is_explicit(tmp_path, monkeypatch, capsys):
    from physmbrl.cli import main
    from physmbrl.commands.sac import DEFAULT_STEPS

    assert DEFAULT_STEPS == SACConfig().steps == 1_000_000
    started = _capture_sac_runs(monkeypatch)
    assert main(["sac", "pendulum", "--out", str(tmp_path / "a"), "--no-progress"]) == 0
    assert main(["sac", "pendulum", "--out", str(tmp_path / "b"), "--steps", "3000", "--no-progress"]) == 0
    assert [c.steps for c in started] == [1_000_000, 3000]
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["sac", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "default 1000000" in text and "(default: None)" not in text


# -- `sac --out DIR` into a directory that already holds a run --------------------------------------

def _fake_run(d, method):
    from physmbrl.runs.record import RunRecord

    rd = RunDir(d, tensorboard=False)
    rd.write_record(RunRecord(method, urdf="pendulum", seed=0, dtype="float64", hyperparameters={}))
    rd.save_checkpoint({"episode": 3})
    return d


@pytest.mark.parametrize("method", ["mbrl-lnn", "mbrl-dnn"])
def test_sac_out_into_an_mbrl_run_does_not_suggest_resume(tmp_path, monkeypatch, capsys, method):
    """It used to suggest `--resume DIR`, which `sac --resume` then refuses (not a sac run)."""
    from physmbrl.cli import main

    started = _capture_sac_runs(monkeypatch)
    run = _fake_run(tmp_path / "mbrl", method)
    before = sorted(p.name for p in run.iterdir())
    assert main(["sac", "pendulum", "--out", str(run), "--steps", "1000", "--no-progress"]) == 2
    assert started == []
    err = capsys.readouterr().err
    (line,) = err.strip().splitlines()
    assert line == (f"physmbrl sac: error: {run} already holds an MBRL run ({method}, made by physmbrl train), "
                    f"not a sac run: choose another --out (continue that run with physmbrl train --resume {run})")
    assert sorted(p.name for p in run.iterdir()) == before
