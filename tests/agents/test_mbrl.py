"""The MBRL agent: lambda-returns, gradient routing, identity with the paper-style reference,
replay wrap-around, skipped non-finite batches, resume-after-kill, CLI errors."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from physmbrl.agents.mbrl import (MBRLAgent, MBRLConfig, ReplayBuffer, lambda_returns, lambda_returns_recursive,
                                  load_run, train)
from physmbrl.analysis.policies import load_policy
from physmbrl.backends.native.adamw import lean_adamw_applies, lean_adamw_step
from physmbrl.agents.mbrl.reference import ReferenceMBRL
from physmbrl.models.base import DynamicsModel
from physmbrl.runs.directory import RunDir
from tiny import PAPER_SHAPED, tiny

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
TINY = tiny(model_batches=20, behaviour_batches=3, **PAPER_SHAPED, target_update_every=2,
            dtype="float64")  # these tests compare with float64 references (the default is float32)
TIME_COLUMNS = {"wall_time", "model_time", "behaviour_time", "env_time"}


def need_native():
    from physmbrl.backends.native.build import build_error, load_extension

    if load_extension() is None:
        pytest.skip(f"no native kernel here: {build_error()}")


def tiny(model="dnn", urdf="pendulum", **kw):
    return MBRLConfig(urdf=urdf, model=model, **{**TINY, **kw})


# -- lambda-returns ----------------------------------------------------------------------
def test_lambda_return_hand_computed():
    # T = 3, gamma = lam = 0.5; r_t = reward of s_t -> s_{t+1}; V'(s_1..s_3) = 10, 20, 30
    #   V_l(s_3) = 30
    #   V_l(s_2) = 3 + 0.5 (0.5 * 30 + 0.5 * 30)   = 18
    #   V_l(s_1) = 2 + 0.5 (0.5 * 20 + 0.5 * 18)   = 11.5
    #   V_l(s_0) = 1 + 0.5 (0.5 * 10 + 0.5 * 11.5) = 6.375
    r = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    v = torch.tensor([10.0, 20.0, 30.0], dtype=torch.float64)
    expected = torch.tensor([6.375, 11.5, 18.0], dtype=torch.float64)
    assert torch.equal(lambda_returns_recursive(r, v, 0.5, 0.5), expected)
    torch.testing.assert_close(lambda_returns(r, v, 0.5, 0.5), expected, rtol=0, atol=1e-14)
    # lam = 0: one-step TD targets; lam = 1: discounted return bootstrapped at s_T
    torch.testing.assert_close(lambda_returns(r, v, 0.5, 0.0), r + 0.5 * v)
    torch.testing.assert_close(lambda_returns(r, v, 0.5, 1.0)[0], torch.tensor(1 + 0.5 * 2 + 0.25 * 3 + 0.125 * 30, dtype=torch.float64))


def test_lambda_return_matrix_equals_recursion_batched():
    g = torch.Generator().manual_seed(0)
    r, v = torch.randn(16, 64, generator=g, dtype=torch.float64), torch.randn(16, 64, generator=g, dtype=torch.float64)
    torch.testing.assert_close(lambda_returns(r, v, 0.99, 0.95), lambda_returns_recursive(r, v, 0.99, 0.95),
                               rtol=0, atol=1e-12)


# -- gradients ---------------------------------------------------------------------------
class _Detached(DynamicsModel):
    def __init__(self, m):
        super().__init__()
        self.m = m

    def forward(self, o, a):
        return self.m(o, a).detach()


@pytest.mark.parametrize("model", ["dnn", "lnn"])
def test_actor_gradient_flows_through_imagined_trajectory(model):
    ag = MBRLAgent(tiny(model, entropy_weight=0.0))
    ag.collect_random()
    ag.dynamics.requires_grad_(False)
    ag.reward_model.requires_grad_(False)
    s0 = ag.replay.obs[:8]
    eps = torch.randn(4, 8, 1, dtype=torch.float64)

    def actor_grad():
        for p in ag.actor.parameters():
            p.grad.zero_()
        critic_loss, actor_loss = ag.behaviour_losses(*ag.imagine(s0, eps))
        actor_loss.backward()
        return torch.cat([p.grad.reshape(-1) for p in ag.actor.parameters()]).norm()

    assert actor_grad() > 1e-8
    ag.dynamics = _Detached(ag.dynamics)  # no path from the actions to rewards and values
    assert actor_grad() == 0.0


def test_gradient_routing():
    """The critic loss reaches only the critic, the actor loss only the actor."""
    ag = MBRLAgent(tiny())
    ag.collect_random()
    ag.dynamics.requires_grad_(False)
    ag.reward_model.requires_grad_(False)
    s0, eps = ag.replay.obs[:8], torch.randn(4, 8, 1, dtype=torch.float64)
    critic_loss, actor_loss = ag.behaviour_losses(*ag.imagine(s0, eps))
    actor_p, critic_p = list(ag.actor.parameters()), list(ag.critic.parameters())
    g = torch.autograd.grad(critic_loss, actor_p + critic_p, allow_unused=True, retain_graph=True)
    assert all(x is None for x in g[:len(actor_p)]) and all(x is not None for x in g[len(actor_p):])
    g = torch.autograd.grad(actor_loss, actor_p + critic_p, allow_unused=True)
    assert all(x is not None for x in g[:len(actor_p)]) and all(x is None for x in g[len(actor_p):])
    assert not any(p.requires_grad for p in ag.critic_target.parameters())


@pytest.mark.parametrize("backend", ["torch", "native"])
@pytest.mark.parametrize("model", ["dnn", "lnn"])
def test_updates_equal_paper_style_reference(model, backend):
    """Model and behaviour updates (incl. target copies) equal the straightforward implementation:
    the agent's own steps (plain torch: the torch backend) and the native backend's per-batch steps."""
    if backend == "native":
        need_native()
    ag = MBRLAgent(tiny(model, urdf="acrobot", horizon=16, actor_hidden=(256, 256), critic_hidden=(256, 256),
                        model_hidden=(64, 64), reward_hidden=(64, 64), backend=backend))
    ag.collect_random()
    steps = ag.backend if backend == "native" else ag
    ref = ReferenceMBRL(ag)
    g = torch.Generator().manual_seed(1)
    for _ in range(3):
        idx = torch.randint(len(ag.replay), (64,), generator=g)
        batch = [ag.replay.obs[idx], ag.replay.action[idx], ag.replay.reward[idx], ag.replay.next_obs[idx]]
        x, y = steps.model_step(*batch), ref.model_step(*batch)
        assert float(x[0]) == pytest.approx(y[0], abs=1e-13) and float(x[1]) == pytest.approx(y[1], abs=1e-13)
    ag.dynamics.requires_grad_(False)
    ag.reward_model.requires_grad_(False)
    for _ in range(5):  # target_update_every = 2: two target copies
        idx = torch.randint(len(ag.replay), (64,), generator=g)
        eps = torch.randn(16, 64, 1, generator=g, dtype=torch.float64)
        x, y = steps.behaviour_step(ag.replay.obs[idx], eps), ref.behaviour_step(ag.replay.obs[idx], eps)
        assert x[2] and y[2]
        assert float(x[0]) == pytest.approx(y[0], rel=1e-11) and float(x[1]) == pytest.approx(y[1], rel=1e-11)
    for mine, theirs in [(ag.dynamics, ref.dynamics), (ag.reward_model, ref.reward_model), (ag.actor, ref.actor),
                         (ag.critic, ref.critic), (ag.critic_target, ref.critic_target)]:
        for p, q in zip(mine.parameters(), theirs.parameters()):
            torch.testing.assert_close(p.detach(), q.detach(), rtol=0, atol=1e-12)


# -- replay and skipped batches ------------------------------------------------------------
@pytest.mark.parametrize("system", ["acrobot", "cart3pole"])
def test_native_imagination_matches_step_by_step(system):
    """An imagined LNN rollout as one native node against the step-by-step autograd loop:
    states, log pi and the actor's gradients, with some log stds clamped at both bounds."""
    need_native()
    ag = MBRLAgent(MBRLConfig(urdf=system, model="lnn", random_episodes=1, seed=3, dtype="float64", backend="native"))
    ag.collect_random()
    m = ag.action_dim
    with torch.no_grad():  # spread log std over rows: some below -20, some above 2, most inside
        ag.actor.net[-1].weight[m:] *= 40.0
        ag.actor.net[-1].bias[m:] -= 8.0
    g = torch.Generator().manual_seed(0)
    s0 = ag.replay.obs[torch.randint(len(ag.replay), (64,), generator=g)]
    raw = ag.actor.net(s0)[:, m:]
    inside = ((raw > -20) & (raw < 2)).double().mean()
    assert bool((raw < -20).any()) and bool((raw > 2).any()) and 0.3 < float(inside) < 0.95
    eps = torch.randn(16, 64, ag.action_dim, generator=g, dtype=ag.dtype)
    ag.dynamics.requires_grad_(False)
    assert ag.backend._lnn() is not None
    out = {}
    for native in (True, False):
        ag.flat["actor"].zero_grad()
        S, logp = ag.backend.imagine(s0, eps) if native else ag.imagine(s0, eps)
        w = torch.randn(S.shape, dtype=S.dtype, generator=torch.Generator().manual_seed(2))
        wl = torch.randn(logp.shape, dtype=S.dtype, generator=torch.Generator().manual_seed(3))
        ((S[1:] * w[1:]).sum() + (logp * wl).sum()).backward()
        out[native] = [S.detach(), logp.detach(), ag.flat["actor"].param.grad.clone()]
    for a, b in zip(out[True], out[False]):
        assert float((a - b).abs().max()) <= 1e-10 * max(1.0, float(b.abs().max()))
    assert float(out[True][2].abs().max()) > 0
    assert S.grad_fn.name() != "NativeImaginationBackward"  # the agent's own loop: step by step
    ag.dynamics.requires_grad_(True)  # model learning: the step-by-step path (LNN gradients)
    S, _ = ag.backend.imagine(s0, eps)
    assert "NativeImagination" not in S.grad_fn.name()


def test_direct_native_lnn_model_batch_equals_autograd():
    """Model batches calling the LNN kernel directly (no autograd graph) give the same losses
    and parameters as ``(dynamics(o, a) - o1).abs().mean().backward()`` batches."""
    need_native()
    agents = []
    for direct in (True, False):
        ag = MBRLAgent(MBRLConfig(urdf="cartpole", model="lnn", random_episodes=1, seed=5, dtype="float64",
                                  backend="native"))
        ag.collect_random()
        ag.backend.direct = direct
        agents.append(ag)
    assert agents[0].backend._lnn() is not None and agents[1].backend._lnn() is None
    g = torch.Generator().manual_seed(0)
    for _ in range(5):
        idx = torch.randint(len(agents[0].replay), (64,), generator=g)
        res = [ag.backend.model_step(ag.replay.obs[idx], ag.replay.action[idx], ag.replay.reward[idx],
                             ag.replay.next_obs[idx]) for ag in agents]
        assert float(res[0][0]) == pytest.approx(float(res[1][0]), rel=1e-13, abs=0)
    p0, p1 = agents[0].flat["dynamics"].param.detach(), agents[1].flat["dynamics"].param.detach()
    assert float((p0 - p1).abs().max()) <= 1e-13
    fresh = MBRLAgent(MBRLConfig(urdf="cartpole", model="lnn", seed=5, dtype="float64")).flat["dynamics"].param.detach()
    assert float((p0 - fresh).abs().max()) > 1e-6


def test_lean_adamw_step_is_exactly_optimizer_step():
    """The agent's lean AdamW call applies the same fused update as ``opt.step()``: bitwise
    equal parameters and state after several steps (weight decay, bias correction)."""
    torch.manual_seed(0)
    make = lambda: [torch.nn.Parameter(torch.randn(50, dtype=torch.float64)) for _ in range(2)]
    pa, pb = make(), None
    pb = [torch.nn.Parameter(p.detach().clone()) for p in pa]
    kw = dict(lr=3e-4, weight_decay=0.01, fused=True)
    oa = torch.optim.AdamW([{"params": [p]} for p in pa], **kw)
    ob = torch.optim.AdamW([{"params": [p]} for p in pb], **kw)
    assert lean_adamw_applies(ob)
    assert not lean_adamw_applies(torch.optim.AdamW(make(), lr=1e-3))  # not fused
    for k in range(5):
        g = [torch.randn(50, dtype=torch.float64) for _ in range(2)]
        for p, gg in zip(pa, g):
            p.grad = gg.clone()
        for p, gg in zip(pb, g):
            p.grad = gg.clone()
        oa.step()
        lean_adamw_step(ob)
    for p, q in zip(pa, pb):
        assert torch.equal(p, q)
        assert torch.equal(oa.state[p]["exp_avg_sq"], ob.state[q]["exp_avg_sq"])
        assert float(oa.state[p]["step"]) == float(ob.state[q]["step"]) == 5.0
    assert not torch.equal(pa[0], make()[0])


def test_replay_wraps_around():
    rb = ReplayBuffer(5, obs_dim=2, action_dim=1)
    for start, n in [(0, 3), (3, 4)]:
        k = np.arange(start, start + n, dtype=float)
        rb.add(np.stack([k, -k], 1), k[:, None], k, np.stack([k + 1, -k], 1))
    assert len(rb) == 5 and rb.ptr == 2
    assert rb.reward.tolist() == [5, 6, 2, 3, 4]  # slots 0, 1 overwritten by transitions 5, 6
    d = rb.in_order()
    assert d["reward"].tolist() == [2, 3, 4, 5, 6] and d["obs"][:, 1].tolist() == [-2, -3, -4, -5, -6]
    rb.add(np.zeros((12, 2)), np.zeros((12, 1)), np.arange(12.0), np.zeros((12, 2)))  # more than capacity
    assert rb.in_order()["reward"].tolist() == [7, 8, 9, 10, 11] and len(rb) == 5
    idx = rb.sample_indices(100, 64, torch.Generator().manual_seed(0))
    assert idx.shape == (100, 64) and int(idx.min()) >= 0 and int(idx.max()) < 5


def test_non_finite_batches_are_skipped_and_counted():
    ag = MBRLAgent(tiny())
    ag.collect_random()
    before = {k: v.param.detach().clone() for k, v in ag.flat.items()}
    obs = ag.replay.obs.clone()
    ag.replay.obs[:] = float("nan")  # every model batch: non-finite dynamics gradient
    m = ag.learn_model(7)
    assert m["skipped_model_batches"] == 7 and ag.skipped_model_total == 7
    ag.replay.obs[:] = obs
    ag.replay.reward[:] = float("nan")  # finite gradients (sign(nan) = 0) but a non-finite loss
    assert ag.learn_model(3)["skipped_model_batches"] == 3 and ag.skipped_model_total == 10
    assert torch.equal(ag.flat["dynamics"].param, before["dynamics"])
    assert torch.equal(ag.flat["reward_model"].param, before["reward_model"])
    ag.replay.obs[:] = float("nan")  # every imagined rollout is NaN
    b = ag.learn_behaviour(5)
    assert b["skipped_behaviour_batches"] == 5 and ag.skipped_behaviour_total == 5 and ag.critic_updates == 0
    assert torch.equal(ag.flat["actor"].param, before["actor"]) and torch.equal(ag.flat["critic"].param, before["critic"])
    assert np.isnan(b["actor_loss"])


@pytest.mark.parametrize("backend", ["native", "torch"])
def test_a_skipped_model_batch_stays_out_of_the_logged_losses(backend):
    """One non-finite transition spoils the few batches that draw it: they are skipped, and the
    episode's logged losses are the mean of the applied batches (finite), as in behaviour learning."""
    if backend == "native":
        need_native()
    ag = MBRLAgent(tiny(model_batch_size=4, backend=backend))
    native = backend == "native"
    ag.collect_random()
    ag.replay.reward[0] = float("nan")
    step, seen = ag.model_step, []

    def spy(*batch):  # the per-batch path: each batch's losses and whether it was applied
        out = step(*batch)
        seen.append(out)
        return out
    ag.model_step = spy
    m = ag.learn_model(20)
    assert 0 < m["skipped_model_batches"] < 20
    assert np.isfinite(m["dynamics_loss"]) and np.isfinite(m["reward_loss"])
    if not native:
        good = [(float(d), float(r)) for d, r, ok in seen if ok]
        assert len(good) == 20 - m["skipped_model_batches"]
        assert m["reward_loss"] == pytest.approx(np.mean([r for _, r in good]), rel=1e-12)
        assert m["dynamics_loss"] == pytest.approx(np.mean([d for d, _ in good]), rel=1e-12)


# -- checkpoints, resume ---------------------------------------------------------------
def _rows(path):
    return [{k: v for k, v in row.items() if k not in TIME_COLUMNS} for row in RunDir(path).read_metrics()]


def test_resume_is_identical_to_uninterrupted_run(tmp_path):
    cfg = tiny(episodes=3)
    train(cfg, tmp_path / "straight", progress=False)
    train(cfg, tmp_path / "killed", progress=False, stop_after=2)
    assert len(RunDir(tmp_path / "killed").read_metrics()) == 2
    train(None, tmp_path / "killed", resume=True, progress=False)
    a, b = _rows(tmp_path / "straight"), _rows(tmp_path / "killed")
    assert len(a) == 3 and a == b
    assert RunDir(tmp_path / "killed").done
    ck = torch.load(tmp_path / "killed" / "checkpoint.pt", weights_only=True)
    assert ck["counters"]["episode"] == 3 and ck["replay"]["size"] == len(load_run(tmp_path / "killed").replay["reward"])


def test_a_finished_run_extended_to_a_larger_budget_is_not_done_until_it_reaches_it(tmp_path):
    """train --resume --episodes N on a finished run (phase 2 of a campaign): its DONE marker goes
    while it trains, so a report or sweep does not take it for finished, and returns at N."""
    train(tiny(episodes=1), tmp_path / "run", progress=False)
    assert RunDir(tmp_path / "run").done
    train(None, tmp_path / "run", resume=True, progress=False, episodes=3, stop_after=1)
    assert len(RunDir(tmp_path / "run").read_metrics()) == 2 and not RunDir(tmp_path / "run").done
    train(None, tmp_path / "run", resume=True, progress=False, episodes=3)
    assert len(RunDir(tmp_path / "run").read_metrics()) == 3 and RunDir(tmp_path / "run").done


@pytest.mark.parametrize("model", ["dnn", "lnn"])
def test_resume_after_sigkill_via_cli(tmp_path, model):
    """Kill the real CLI process for certain in the middle of a run (alive, at least two of eight
    episodes written, not done), resume it, and compare every metric with an uninterrupted run.
    (Eight episodes of 100 model batches: on a loaded machine the poll below may wake late, and a
    run of six 30-batch episodes once finished before it did.)"""
    opts = ["--model", model, "--episodes", "8", "--no-progress", "--random-episodes", "1", "--model-batches", "100",
            "--behaviour-batches", "4", "--episode-length", "40", "--horizon", "4", "--actor-hidden", "32", "32",
            "--critic-hidden", "32", "32", "--model-hidden", "16", "16", "--heldout-every", "5"]
    cli = [sys.executable, "-m", "physmbrl.cli", "train", "pendulum"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run(cli + opts + ["--out", str(tmp_path / "straight")], check=True, env=env, cwd=ROOT,
                   capture_output=True)
    proc = subprocess.Popen(cli + opts + ["--out", str(tmp_path / "killed")], env=env, cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    metrics = tmp_path / "killed" / "metrics.csv"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if metrics.exists() and len(metrics.read_text().splitlines()) >= 3:  # header + 2 episodes
            break
        time.sleep(0.005)
    assert proc.poll() is None, "the run ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    killed = RunDir(tmp_path / "killed")
    assert 2 <= len(killed.read_metrics()) < 8 and not killed.done
    r = subprocess.run(cli[:-1] + ["--resume", str(tmp_path / "killed"), "--no-progress"], env=env, cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert _rows(tmp_path / "straight") == _rows(tmp_path / "killed")
    assert len(_rows(tmp_path / "straight")) == 8 and RunDir(tmp_path / "killed").done


def test_load_policy_is_differentiable_and_eval_runs(tmp_path):
    train(tiny(episodes=1), tmp_path / "run", progress=False)
    lp = load_policy(tmp_path / "run")
    system, policy = lp.system, lp.policy
    assert lp.method == "mbrl-dnn"
    obs = torch.tensor([[1.0, 0.0, 0.5], [-1.0, 0.1, 0.0]], dtype=torch.float64, requires_grad=True)
    a = policy(obs)
    assert a.shape == (2, 1) and system.name == "pendulum"
    (da,) = torch.autograd.grad(a.sum(), obs)
    assert da.shape == (2, 3) and float(da.abs().sum()) > 0
    run = load_run(tmp_path / "run")
    assert set(run.replay) == {"obs", "action", "reward", "next_obs"} and run.replay["obs"].shape[1] == 3
    out = run.dynamics(torch.as_tensor(run.replay["obs"][:4]), torch.as_tensor(run.replay["action"][:4]))
    assert out.shape == (4, 3) and run.reward_model(out).shape == (4,)


# -- command line ----------------------------------------------------------------------
def _cli(*args):
    return subprocess.run([sys.executable, "-m", "physmbrl.cli", *args], capture_output=True, text=True, cwd=ROOT,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})


@pytest.mark.parametrize("args, message", [
    (["train", "pendulum", "--model", "foo"], "--model must be one of dnn, lnn"),
    (["train", "no/such.urdf"], "not found"),
    (["train", "--resume", "no/such/run"], "no such run directory"),
    (["eval", "no/such/checkpoint.pt"], "checkpoint not found"),
])
def test_cli_errors_are_one_line(args, message):
    r = _cli(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], r.stderr


def test_cli_refuses_to_overwrite_a_run(tmp_path):
    train(tiny(episodes=1), tmp_path / "run", progress=False)
    r = _cli("train", "pendulum", "--model", "dnn", "--out", str(tmp_path / "run"))
    assert r.returncode == 2 and "--resume" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = _cli("eval", str(tmp_path / "run"), "--episodes", "2")
    assert r.returncode == 0 and "average return" in r.stdout


@pytest.mark.parametrize("model", ["dnn", "lnn"])
def test_float32_option(tmp_path, model):
    ag = train(tiny(model, dtype="float32", episodes=1), tmp_path / "run", progress=False)
    run = load_run(tmp_path / "run")
    assert run.actor.net[0].weight.dtype == torch.float32 and run.replay["obs"].dtype == np.float32
    row = RunDir(tmp_path / "run").read_metrics()[0]
    assert np.isfinite(row["eval_return"]) and ag.skipped_behaviour_total == 0


def test_heldout_transitions_are_not_trained_on():
    ag = MBRLAgent(tiny(heldout_every=5, random_episodes=2))  # 2 x 30 transitions
    ag.collect_random()
    assert len(ag.heldout) == 12 and len(ag.replay) == 48
    held = {tuple(x) for x in ag.heldout.obs[:12].tolist()}
    assert not held & {tuple(x) for x in ag.replay.obs[:48].tolist()}
    errs = ag.heldout_errors()
    assert np.isfinite(errs["heldout_dynamics_error"]) and np.isfinite(errs["heldout_reward_error"])
    ag0 = MBRLAgent(tiny(heldout_every=0))
    ag0.collect_random()
    assert len(ag0.heldout) == 0 and len(ag0.replay) == 30


def test_imagined_returns_above_any_true_return_are_warned_about():
    """-actor_loss / T estimates the mean imagined return; above 2 x REWARD_MAX / (1 - gamma) the
    policy is exploiting model error.  Rows from real runs: an undamped acrobot MBRL-DNN episode
    (actor loss -1.24e3 over T = 16: 78, below 100) and the damped acrobot's diverging one
    (-1.98e4: 1.24e3)."""
    from physmbrl.agents.mbrl.loop import imagined_value_warning
    from physmbrl.tasks import REWARD_MAX

    assert REWARD_MAX == 1.0
    cfg = MBRLConfig(urdf="acrobot")  # gamma 0.99, T 16: bound 100
    assert imagined_value_warning({"actor_loss": -1.24e3, "critic_loss": 3.6}, cfg, 140) is None
    assert imagined_value_warning({"actor_loss": -16 * 199.0}, cfg, 5) is None  # within 2 x the bound
    msg = imagined_value_warning({"actor_loss": -1.98e4, "critic_loss": 1.2e8, "heldout_dynamics_error": 0.25},
                                 cfg, 9)
    assert msg is not None and msg.startswith("physmbrl: episode 9: the imagined returns average 1.24e+03")
    assert "above any true return (100" in msg and "critic loss 1.2e+08" in msg and "error 0.25" in msg
    # the bound follows gamma and the average follows T
    cfg2 = MBRLConfig(urdf="acrobot", gamma=0.9, horizon=8)
    assert imagined_value_warning({"actor_loss": -8 * 19.0}, cfg2, 1) is None
    assert "average 21" in imagined_value_warning({"actor_loss": -8 * 21.0}, cfg2, 1)
    for bad in (float("nan"), None, "x"):
        assert imagined_value_warning({"actor_loss": bad}, cfg, 1) is None
    assert imagined_value_warning({"actor_loss": -1e9}, MBRLConfig(urdf="acrobot", gamma=1.0), 1) is None


def test_each_episode_logs_its_top_speed_and_the_share_rk2_cannot_follow():
    """max_speed and rk2_miss_share of the exploration episode: on a hand-made acrobot episode
    (one of 8 transitions a 150 rad/s spin, the next states from the environment's RK4 step)
    and in a training row, against the transitions the episode stored."""
    from physmbrl.physics.sim import Simulator

    ag = MBRLAgent(tiny(urdf="acrobot"))
    rng = np.random.default_rng(3)
    q = rng.uniform(-np.pi, np.pi, (8, 2))
    v = rng.uniform(-5, 5, (8, 2))
    q[6], v[6] = (2.817, -0.489), (42.36, -149.64)
    act = rng.uniform(-1, 1, (8, 1))
    r = Simulator(ag.system).step_batch(q, v, ag.system.torques(act))
    ep = {"obs": ag.task.observation(q, v), "action": act, "next_obs": ag.task.observation(r.q, r.v)}
    got = ag.exploration_speeds(ep)
    assert got["rk2_miss_share"] == 1 / 8
    assert got["max_speed"] == pytest.approx(max(np.abs(v).max(), np.abs(r.v).max()), rel=1e-12)
    assert got["max_speed"] > 140
    # one transition from rest: its top speed is the next state's
    q1, v1 = np.zeros((1, 2)), np.zeros((1, 2))
    r1 = Simulator(ag.system).step_batch(q1, v1, ag.system.torques(np.ones((1, 1))))
    one = ag.exploration_speeds({"obs": ag.task.observation(q1, v1), "action": np.ones((1, 1)),
                                 "next_obs": ag.task.observation(r1.q, r1.v)})
    assert one["max_speed"] == pytest.approx(np.abs(r1.v).max(), rel=1e-12) and one["max_speed"] > 0
    # in training: the speeds of the transitions the exploration episode stored (replay and held-out)
    ag = MBRLAgent(tiny())
    ag.collect_random()
    n0, h0 = len(ag.replay), len(ag.heldout)
    row = ag.train_episode()
    stored = np.concatenate([ag.replay.next_obs[n0:len(ag.replay)], ag.heldout.next_obs[h0:len(ag.heldout)],
                             ag.replay.obs[n0:len(ag.replay)], ag.heldout.obs[h0:len(ag.heldout)]])
    assert len(stored) == 2 * TINY["episode_length"]
    assert row["max_speed"] == pytest.approx(float(np.abs(stored[:, -1]).max()), rel=1e-6)
    assert row["rk2_miss_share"] == 0.0  # a pendulum at its ordinary speeds


def test_a_spinning_exploration_episode_is_warned_about():
    from physmbrl.agents.mbrl.loop import rk2_miss_warning

    assert rk2_miss_warning({"rk2_miss_share": 0.0, "max_speed": 12.0}, 0.01, 3) is None
    assert rk2_miss_warning({"rk2_miss_share": 0.01, "max_speed": 55.0}, 0.01, 3) is None  # 10 of 1000: at the bound
    msg = rk2_miss_warning({"rk2_miss_share": 0.2, "max_speed": 161.6}, 0.01, 55)
    assert msg.startswith("physmbrl: episode 55: 20 % of the exploration episode's transitions (speeds up to 162)")
    assert "dt = 0.01 s" in msg and "held-out" in msg
    for bad in (float("nan"), None, "x"):
        assert rk2_miss_warning({"rk2_miss_share": bad}, 0.01, 1) is None


def test_skipped_behaviour_batches_are_warned_about_with_the_remedy():
    from physmbrl.agents.mbrl.loop import skipped_batches_warning

    cfg = MBRLConfig(urdf="acrobot")
    assert skipped_batches_warning({"skipped_behaviour_batches": 0, "critic_loss": 0.8}, cfg, 3) is None
    for bad in (float("nan"), None, "x"):
        assert skipped_batches_warning({"skipped_behaviour_batches": bad}, cfg, 3) is None
    msg = skipped_batches_warning({"skipped_behaviour_batches": 12, "critic_loss": 3.3e35}, cfg, 171)
    assert msg.startswith("physmbrl: episode 171: 12 of 1000 behaviour batches were skipped")
    assert "3.3e+35" in msg and "--bounded-speeds" in msg
    on = MBRLConfig(urdf="acrobot", bounded_speeds=True)  # already on: no advice to turn it on
    msg = skipped_batches_warning({"skipped_behaviour_batches": 1, "critic_loss": 9.0}, on, 5)
    assert msg.startswith("physmbrl: episode 5: 1 of 1000") and "--bounded-speeds" not in msg


def test_training_says_the_imagined_value_warning_once(tmp_path, monkeypatch, capsys):
    from physmbrl.agents.mbrl import loop

    seen = []

    def fake(row, config, episode):
        seen.append(episode)
        return f"WARNED at {episode}"

    monkeypatch.setattr(loop, "imagined_value_warning", fake)
    loop.train(tiny(episodes=2), tmp_path / "run", progress=False)
    err = capsys.readouterr().err
    assert seen == [1] and err.count("WARNED at") == 1 and "WARNED at 1" in err


def test_training_says_the_rk2_warning_once_with_the_rows_numbers(tmp_path, monkeypatch, capsys):
    from physmbrl.agents.mbrl import loop

    seen = []

    def fake(row, dt, episode):
        seen.append((episode, dt, row["rk2_miss_share"], row["max_speed"]))
        return f"SPUN at {episode}"

    monkeypatch.setattr(loop, "rk2_miss_warning", fake)
    loop.train(tiny(episodes=2), tmp_path / "run", progress=False)
    err = capsys.readouterr().err
    from physmbrl.physics.system import load_system

    assert [s[:2] for s in seen] == [(1, load_system("pendulum").dt)] and err.count("SPUN at") == 1
    logged = RunDir(tmp_path / "run").read_metrics()[0]
    assert (logged["rk2_miss_share"], logged["max_speed"]) == seen[0][2:]


def test_training_says_the_skipped_batches_warning_once(tmp_path, monkeypatch, capsys):
    from physmbrl.agents.mbrl import loop

    seen = []

    def fake(row, config, episode):
        seen.append((episode, config.behaviour_batches))
        return f"SKIPPED at {episode}"

    monkeypatch.setattr(loop, "skipped_batches_warning", fake)
    cfg = tiny(episodes=2)
    loop.train(cfg, tmp_path / "run", progress=False)
    err = capsys.readouterr().err
    assert seen == [(1, cfg.behaviour_batches)] and err.count("SKIPPED at") == 1


def test_two_agents_loaded_from_one_checkpoint_dict_train_alike():
    """load_state_dict copies what it loads: training the first agent must not change the dict,
    so a second agent loaded from it afterwards trains to the same numbers (torch's optimiser
    loading alone would share the moment tensors)."""
    from tiny import tiny

    cfg = dict(urdf="pendulum", model="dnn", dtype="float64", **tiny())
    src = MBRLAgent(MBRLConfig(**cfg))
    src.collect_random()
    src.train_episode()
    ck = src.state_dict()
    before = [t.clone() for t in ck["model_opt"]["state"][0].values()]
    runs = []
    for _ in range(2):
        ag = MBRLAgent(MBRLConfig(**cfg))
        ag.load_state_dict(ck)
        row = ag.train_episode()
        runs.append((row["dynamics_loss"], row["critic_loss"], ag.flat["dynamics"].param.detach().clone()))
    assert all(torch.equal(a, b) for a, b in zip(ck["model_opt"]["state"][0].values(), before))
    assert runs[0][:2] == runs[1][:2] and torch.equal(runs[0][2], runs[1][2])
