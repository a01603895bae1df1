"""Imagined-trajectory analysis, `physmbrl analyze`, `physmbrl report` and `physmbrl lyapunov`.

Exact references: a "learned" model that *is* the true RK2 step has zero state and trajectory
error and exactly the integrator's energy residual; a model off by a constant c in every
observation component has L1 state error obs_dim * |c| after its first step and dynamics
error |c|.
"""

import csv
import math

import numpy as np
import pytest
import torch

from physmbrl.analysis import imagination as im
from physmbrl.experiments import table1 as rp
from physmbrl.cli import main
from physmbrl.physics.system import System, resolve_urdf
from physmbrl.physics.symbolic import compile_step
from physmbrl.tasks import SwingUpTask

torch.set_num_threads(1)


class ExactModel(torch.nn.Module):
    """obs, action -> next obs by the true compiled RK2 step (plus an optional constant bias)."""

    def __init__(self, system, task, step, bias=0.0):
        super().__init__()
        self.system, self.task, self.step, self.bias = system, task, step, bias

    def forward(self, o, a):
        q, v = self.task.state_from_observation(o.detach().numpy())
        s = self.step.step(np.concatenate([q, v], axis=1), np.clip(a.detach().numpy(), -1, 1))
        n = self.system.n
        return torch.tensor(self.task.observation(s[:, :n], s[:, n:])) + self.bias


def _setup(name="acrobot", dt=None, B=200):
    system = System(resolve_urdf(name), dt=dt)
    task = SwingUpTask(system)
    step = compile_step(system, "rk2")
    torch.manual_seed(0)
    pol = torch.nn.Sequential(torch.nn.Linear(task.obs_dim, system.n_actuators), torch.nn.Tanh()).double()
    rng = np.random.default_rng(0)
    q = rng.uniform(-np.pi, np.pi, (B, system.n))
    v = rng.uniform(-3, 3, (B, system.n))
    return system, task, step, pol, task.observation(q, v)


@pytest.mark.parametrize("name", ["acrobot", "cartpole"])
def test_exact_model_zero_trajectory_error_and_integrator_energy_error(name):
    system, task, step, pol, obs = _setup(name)
    r = im.imagined_vs_true(system, ExactModel(system, task, step), pol, obs, 16, task=task, true_step=step)
    assert r["state_error"].shape == (16, len(obs))
    assert np.abs(r["state_error"]).max() < 1e-12  # zero up to the obs -> angle round trip
    assert np.abs(r["state_error"].sum(axis=0)).max() < 1e-11  # trajectory error
    # energy error of the exact model = the RK2 integrator's own residual
    np.testing.assert_allclose(r["energy_error"], r["energy_error_true"], rtol=1e-9, atol=1e-13)


def test_exact_model_energy_error_is_integrator_order():
    """Halving dt divides RK2's per-step energy residual by >= 2^3 (local error order 3) minus slack."""
    errs = []
    for dt in (0.01, 0.005):
        system, task, step, pol, obs = _setup("acrobot", dt=dt)
        r = im.imagined_vs_true(system, ExactModel(system, task, step), pol, obs, 16, task=task, true_step=step)
        errs.append(r["energy_error"].mean())
    assert errs[0] / errs[1] > 6.0, errs


def test_biased_model_state_error_closed_form():
    system, task, step, pol, obs = _setup("acrobot")
    c = 1e-3
    r = im.imagined_vs_true(system, ExactModel(system, task, step, bias=c), pol, obs, 4, task=task, true_step=step)
    np.testing.assert_allclose(r["state_error"][0], task.obs_dim * c, rtol=1e-6)
    assert (r["state_error"][1:].mean(axis=1) > r["state_error"][0].mean()).all()  # errors accumulate


def test_heldout_errors_closed_form():
    system, task, step, pol, obs = _setup("acrobot", B=50)
    a = np.random.default_rng(1).uniform(-1, 1, (50, system.n_actuators))
    nxt = ExactModel(system, task, step)(torch.tensor(obs), torch.tensor(a)).numpy()
    q, v = task.state_from_observation(nxt)
    r = task.reward(q, v)

    class Reward(torch.nn.Module):
        def __init__(self, off):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(1, dtype=torch.float64))
            self.off = off

        def forward(self, o):
            qq, vv = task.state_from_observation(o.numpy())
            return torch.tensor(task.reward(qq, vv)) + self.off

    class Dyn(ExactModel):
        def __init__(self, *args, **kw):
            super().__init__(*args, **kw)
            self.w = torch.nn.Parameter(torch.zeros(1, dtype=torch.float64))

    tr = {"obs": obs, "action": a, "reward": r, "next_obs": nxt}
    d0, r0 = im.heldout_errors(Dyn(system, task, step), Reward(0.0), tr)
    assert d0 < 1e-12 and r0 < 1e-12
    d1, r1 = im.heldout_errors(Dyn(system, task, step, bias=0.01), Reward(-0.002), tr)
    assert abs(d1 - 0.01) < 1e-9 and abs(r1 - 0.002) < 1e-9


def test_smoothed_and_average_return():
    np.testing.assert_allclose(rp.smoothed([1, 2, 3, 4], window=2), [1, 1.5, 2.5, 3.5])
    # two seeds; best of the mean of the smoothed curves (window 10: plain cumulative means here)
    a, b = np.arange(5.0), np.arange(5.0) * 3
    assert math.isclose(rp.average_return([a, b]), np.mean([np.mean(a), np.mean(b)]))
    assert math.isnan(rp.average_return([[]]))


# ---------------------------------------------------------------------------------------
# end to end on a tiny trained run (a few seconds)
# ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    from physmbrl.agents.mbrl import MBRLConfig, train
    root = tmp_path_factory.mktemp("sweep")
    for model in ("dnn", "lnn"):
        cfg = MBRLConfig(urdf="pendulum", model=model, episodes=1, random_episodes=1, episode_length=60,
                         model_batches=20, behaviour_batches=2, heldout_every=5, eval_episodes=1,
                         actor_hidden=(16, 16), critic_hidden=(16, 16), model_hidden=(16, 16))
        train(cfg, root / "pendulum" / f"mbrl-{model}" / "seed0", progress=False)
    # a run with metrics only (e.g. still starting / foreign): must be tolerated
    other = root / "acrobot" / "sac" / "seed3"
    other.mkdir(parents=True)
    (other / "metrics.csv").write_text("episode,env_steps,eval_return\n1,1000,10\n2,2000,30\n")
    return root


def test_analyze_run_and_cli(tiny_sweep, tmp_path, capsys):
    runs = [tiny_sweep / "pendulum" / m / "seed0" for m in ("mbrl-dnn", "mbrl-lnn")]
    res = im.analyze_run(runs[0], n_starts=300, horizon=5)
    assert res.horizon == 5 and res.n_starts == 300 and res.method == "mbrl-dnn"
    assert res.heldout_source == "heldout" and res.n_heldout > 0
    assert np.isclose(res.trajectory_error, res.state_error.sum(), rtol=1e-9)
    assert np.all(res.energy_error_true < 1e-5) and np.isfinite(res.dynamics_error)
    out = tmp_path / "an"
    assert main(["analyze", *map(str, runs), "--out", str(out), "--starts", "200", "--horizon", "6"]) == 0
    with open(out / "imagination_per_step.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 12 and set(im.PER_STEP_FIELDS) <= set(rows[0])
    with open(out / "imagination_summary.csv") as fh:
        summ = list(csv.DictReader(fh))
    assert [r["method"] for r in summ] == ["mbrl-dnn", "mbrl-lnn"]
    for f in ("energy_error_vs_time.png", "state_error_vs_time.png"):
        assert (out / f).stat().st_size > 1000
    assert main(["analyze", str(tmp_path / "missing")]) == 2


def test_report_cli(tiny_sweep, capsys):
    assert main(["report", str(tiny_sweep), "--episodes", "2", "--starts", "100"]) == 0
    md = (tiny_sweep / "table1.md").read_text()
    assert "Solved: Y when" in md
    with open(tiny_sweep / "table1.csv") as fh:
        rows = list(csv.DictReader(fh))
    keyed = {(r["system"], r["method"]): r for r in rows}
    assert set(keyed) == {("pendulum", "mbrl-dnn"), ("pendulum", "mbrl-lnn"), ("acrobot", "sac")}
    lnn = keyed[("pendulum", "mbrl-lnn")]
    assert lnn["solved"] in ("Y", "N") and math.isfinite(float(lnn["finite_time_mle"]))
    assert math.isfinite(float(lnn["trajectory_error"])) and float(lnn["steps"]) > 0
    # one seed: the row's trajectory and energy errors are analyze's (same starts, seed 0, horizon 16)
    res = im.analyze_run(tiny_sweep / "pendulum" / "mbrl-lnn" / "seed0", n_starts=100)
    assert float(lnn["trajectory_error"]) == pytest.approx(res.trajectory_error, rel=1e-5)
    assert float(lnn["energy_error"]) == pytest.approx(float(np.mean(res.energy_error)), rel=1e-5)
    assert float(lnn["energy_error"]) > 10 * float(np.mean(res.energy_error_true))  # a 1-episode model, not the floor
    assert "| energy error |" in md and "| MLE, whole episode |" in md
    # the MLE columns are finite_time_mle's (same 2 episodes, seed 0): to the goal, and the whole episode
    from physmbrl.analysis.finite_time import finite_time_mle
    from physmbrl.analysis.policies import load_policy
    lp = load_policy(tiny_sweep / "pendulum" / "mbrl-lnn" / "seed0")
    ft = finite_time_mle(lp.system, lp.policy, episodes=2, seed=0)
    assert float(lnn["finite_time_mle"]) == pytest.approx(float(np.mean(ft.mle)), rel=1e-5)
    assert float(lnn["mle_whole_episode"]) == pytest.approx(float(np.mean(ft.whole_episode)), rel=1e-5)
    sac = keyed[("acrobot", "sac")]  # metrics only: returns, no MLE
    assert float(sac["average_return"]) == 20.0 and sac["solved"] == "--"
    assert (tiny_sweep / "pendulum" / "mbrl-lnn" / "seed0" / "analysis" / "report_cache.json").is_file()
    assert main(["report", str(tiny_sweep / "nothing")]) == 2


def test_lyapunov_cli(tiny_sweep, tmp_path, capsys):
    png, cs = tmp_path / "l.png", tmp_path / "l.csv"
    assert main(["lyapunov", "pendulum", "--episodes", "2", "--episode-length", "50", "--plot", str(png),
                 "--csv", str(cs), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "finite-time MLE" in out and "passive" in out
    assert png.stat().st_size > 1000 and len(cs.read_text().splitlines()) == 3
    ck = tiny_sweep / "pendulum" / "mbrl-lnn" / "seed0"
    assert main(["lyapunov", "pendulum", "--checkpoint", str(ck), "--episodes", "2", "--episode-length", "50",
                 "--spectrum", "2", "--no-progress"]) == 0
    assert "mbrl-lnn policy" in capsys.readouterr().out
    assert main(["lyapunov", "acrobot", "--checkpoint", str(ck), "--no-progress"]) == 2  # wrong system
    assert main(["lyapunov", "pendulum", "--q0", "1", "2", "--no-progress"]) == 2  # wrong shape


def test_load_policy_sac_run_is_sb3_deterministic_and_differentiable(tmp_path):
    """A SAC run directory (layout of physmbrl sac) loads as SB3's deterministic actor; da/ds by
    autodiff matches finite differences."""
    import json

    from stable_baselines3 import SAC

    from physmbrl.analysis.finite_time import observation_torch
    from physmbrl.analysis.variational import policy_jacobian
    from physmbrl.analysis.policies import load_policy
    from physmbrl.env import PhysmbrlEnv

    env = PhysmbrlEnv("cartpole")
    model = SAC("MlpPolicy", env, policy_kwargs={"net_arch": [16, 16]}, seed=0, device="cpu")
    (tmp_path / "sac_ckpt_3").mkdir()
    model.save(tmp_path / "sac_ckpt_3" / "model.zip")
    from physmbrl.agents.sac import write_policy
    write_policy(model, tmp_path / "sac_ckpt_3" / "policy.pt", episode=3, env_steps=3000)
    torch.save({"episode": 3, "env_steps": 3000, "dir": "sac_ckpt_3"}, tmp_path / "checkpoint.pt")
    (tmp_path / "config.json").write_text(json.dumps({"algorithm": "stable_baselines3.SAC", "urdf": "cartpole",
                                                      "dt": 0.01}))
    lp = load_policy(tmp_path)
    system, policy = lp.system, lp.policy
    assert lp.method == "sac" and system.name == env.system.name
    task = SwingUpTask(system)
    rng = np.random.default_rng(0)
    S = rng.standard_normal((4, 2 * system.n))
    obs = task.observation(S[:, :system.n], S[:, system.n:])
    expect, _ = model.predict(obs.astype(np.float32), deterministic=True)
    A, dA = policy_jacobian(policy, S, lambda St: observation_torch(system, St))
    np.testing.assert_allclose(A, expect, atol=1e-6)
    eps = 1e-3  # float32 network: central differences at a coarse step
    for j in range(2 * system.n):
        e = np.zeros(2 * system.n)
        e[j] = eps
        fd = (policy_jacobian(policy, S + e, lambda St: observation_torch(system, St), need_jacobian=False)[0]
              - policy_jacobian(policy, S - e, lambda St: observation_torch(system, St), need_jacobian=False)[0]) / (2 * eps)
        np.testing.assert_allclose(dA[:, :, j], fd, atol=2e-3)


def _rk2_reference(system, q0, v0, actions):
    """(T+1, B, n) positions and velocities of the compiled RK2 step under actions (T, B, m)."""
    from physmbrl.physics.symbolic import compile_step

    step = compile_step(system, "rk2", compile=False)
    n = system.n
    s = np.concatenate([q0, v0], axis=-1)
    Q, V = [q0], [v0]
    with np.errstate(all="ignore"):
        for a in actions:
            s = step(s, np.clip(a, -1, 1))
            Q.append(s[:, :n]), V.append(s[:, n:])
    return np.stack(Q), np.stack(V)


def test_the_rk2_reference_is_trusted_at_the_papers_speeds_and_not_at_a_spin():
    """A policy that spins the acrobot's second link at 150 rad/s (as the damped acrobot's
    diverged MBRL-DNN run did) takes dt = 0.01 s outside RK2's stable range: the reference
    grows without bound while the environment's RK4 step stays near the start speed.  Such a
    start must be marked, the ordinary ones not."""
    from physmbrl.analysis.imagination import reference_agrees
    from physmbrl.physics.sim import Simulator

    from physmbrl.physics.system import load_system

    system = load_system("acrobot_damped")
    rng = np.random.default_rng(0)
    B, T = 64, 16
    q0 = rng.uniform(-np.pi, np.pi, (B, 2))
    v0 = rng.uniform(-5, 5, (B, 2))
    v0[0] = (42.36, -149.64)  # the worst replay start of that run
    q0[0] = (2.817, -0.489)
    actions = rng.uniform(-1, 1, (T, B, 1))
    Q, V = _rk2_reference(system, q0, v0, actions)
    ok = reference_agrees(system, Q, V, actions)
    assert ok[1:].all() and not ok[0]
    assert not np.isfinite(V[-1, 0]).all() or np.abs(V[-1, 0]).max() > 1e3  # the reference blew up
    sim, q, v = Simulator(system), q0[:1].copy(), v0[:1].copy()
    for a in actions[:, :1]:
        r = sim.step_batch(q, v, system.torques(a))
        q, v = r.q, r.v
    assert np.abs(v).max() < 300  # the environment's RK4 step did not
    # a wrong reference at ordinary speeds is caught too: one velocity off by 10 % at one step
    V2 = V.copy()
    V2[5, 3, 1] = V2[5, 3, 1] * 1.1 + 1.0
    assert not reference_agrees(system, Q, V2, actions)[3]


def test_the_analysis_leaves_out_and_counts_the_starts_whose_reference_failed():
    """analyze_run on an acrobot "run" whose replay holds one start spinning at 150 rad/s among
    ordinary ones: exactly the draws of that start are left out (n_unreliable), in their chunk
    order, and no UnreliableReferenceWarning escapes (the analysis counts instead of warning)."""
    import warnings
    from types import SimpleNamespace

    from physmbrl.analysis.trajectory_check import UnreliableReferenceWarning

    system = System(resolve_urdf("acrobot"))
    task = SwingUpTask(system)
    rng = np.random.default_rng(1)
    q = rng.uniform(-1, 1, (5, 2))
    v = rng.uniform(-3, 3, (5, 2))
    q[3], v[3] = (2.817, -0.489), (42.36, -149.64)  # the spinning start
    obs = task.observation(q, v)

    class Still(torch.nn.Module):  # predicts no motion: finite everywhere, so only the reference fails
        def forward(self, o, a):
            return o.clone()

    class ZeroReward(torch.nn.Module):
        def forward(self, o):
            return torch.zeros(len(o), dtype=o.dtype)

    pol = torch.nn.Sequential(torch.nn.Linear(task.obs_dim, 1), torch.nn.Tanh()).double()
    replay = {"obs": obs, "action": np.zeros((5, 1)), "reward": np.zeros(5), "next_obs": obs}
    run = SimpleNamespace(system=system, task=task, replay=replay, heldout=replay, dynamics=Still(),
                          reward_model=ZeroReward(), policy=pol, config=SimpleNamespace(model="dnn"), counters={})
    drawn = np.random.default_rng(0).integers(0, 5, 40)  # analyze_run's draw of the starts (seed 0)
    assert 0 < (drawn == 3).sum() < 40
    with warnings.catch_warnings():
        warnings.simplefilter("error", UnreliableReferenceWarning)
        res = im.analyze_run("spin", n_starts=40, horizon=16, loaded=run)
        r = im.imagined_vs_true(system, Still(), pol, obs[drawn], 16, task=task, batch=7)  # 6 chunks
    assert res.n_unreliable == (drawn == 3).sum()
    np.testing.assert_array_equal(r["reference_ok"], drawn != 3)
    assert np.isfinite(res.trajectory_error) and res.trajectory_error < 1e3  # the spin is left out
