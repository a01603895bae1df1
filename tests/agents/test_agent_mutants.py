"""The agent's bookkeeping, pinned where mutation testing found it unguarded: which batches a
learning step runs and what it reports, which generator it draws from, which networks it lets
learn, the episode protocol (modes, seeds, counters, clocks) and what a checkpoint must carry.
Each test names the mutants (benchmarks/results/mutation/agent.md) it kills."""

import time
from pathlib import Path

import numpy as np
import pytest
import torch

from physmbrl.agents.mbrl import CHECKPOINT_FORMAT, MBRLAgent, MBRLConfig, ReplayBuffer, load_run, seed_for, train
from physmbrl.agents.mbrl.checkpoint import _numpy_global_state, _set_numpy_global_state
from physmbrl.agents.mbrl.networks import Actor
from tiny import PAPER_SHAPED, tiny

torch.set_num_threads(1)
TINY = tiny(model_batches=4, behaviour_batches=3, **PAPER_SHAPED, target_update_every=2,
            dtype="float64")  # the exact-mean checks below need float64 arithmetic (the default is float32)


def _agent(model="dnn", **kw):
    ag = MBRLAgent(MBRLConfig(urdf="pendulum", model=model, **{**TINY, **kw}))
    ag.collect_random()
    return ag


def _record(agent, name, fail_on=()):
    """Wrap agent.<name> to record its arguments and results; raise RuntimeError on the calls in fail_on."""
    inner, calls = getattr(agent, name), []

    def wrapped(*args):
        calls.append({"args": args})
        if len(calls) - 1 in fail_on:
            raise RuntimeError("injected failure")
        out = inner(*args)
        calls[-1]["out"] = out
        return out

    setattr(agent, name, wrapped)
    return calls


def _steps(agent):
    """Where the agent's per-batch steps run: its backend's (native) or its own (torch)."""
    return agent.backend if agent.backend.name == "native" else agent


def _progress(agent):
    seen = []
    agent.on_batches = seen.append
    return seen


# -- model learning ------------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["native", "torch"])
@pytest.mark.parametrize("model", ["dnn", "lnn"])
def test_learn_model_runs_the_batches_asked_and_reports_their_mean(model, backend):
    """Kills learn_model mutants: chunk bound N+start, losses in float32 or in the wrong column
    or row, mean over the wrong axis, dynamics loss reported as the reward loss, progress None."""
    ag = _agent(model, backend=backend)
    if ag.backend.name == "native":
        ag.backend.model_chunks = False  # the per-batch path (the native chunks: test_native_model_learning.py)
    calls, seen = _record(_steps(ag), "model_step"), _progress(ag)
    m = ag.learn_model(5, chunk=2)
    assert len(calls) == 5 and seen == [2, 2, 1]
    dl = torch.stack([c["out"][0] for c in calls]).to(torch.float64)
    rl = torch.stack([c["out"][1] for c in calls]).to(torch.float64)
    assert dl.dtype == torch.float64 and not torch.equal(dl, rl)
    assert m["dynamics_loss"] == pytest.approx(float(dl.mean()), rel=1e-13)  # float32 storage: ~1e-8
    assert m["reward_loss"] == pytest.approx(float(rl.mean()), rel=1e-13)
    assert m["skipped_model_batches"] == 0
    # each batch is drawn from the replay: (B, obs) observations that are rows of the replay
    o = calls[0]["args"][0]
    assert o.shape == (ag.cfg.model_batch_size, ag.obs_dim)
    assert all(any(torch.equal(row, r) for r in ag.replay.obs[: ag.replay.size]) for row in o[:5])


def test_learn_model_with_no_batches_reports_nan():
    m = _agent().learn_model(0)
    assert np.isnan(m["dynamics_loss"]) and np.isnan(m["reward_loss"]) and m["skipped_model_batches"] == 0


def test_learn_model_makes_frozen_models_trainable_and_behaviour_leaves_them_so():
    """Kills the requires_grad_ mutants of learn_model and of learn_behaviour's finally."""
    ag = _agent()
    for mod in (ag.dynamics, ag.reward_model):
        mod.requires_grad_(False)
    ag.learn_model(1)
    assert all(p.requires_grad for mod in (ag.dynamics, ag.reward_model) for p in mod.parameters())
    ag.learn_behaviour(1)
    assert all(p.requires_grad for mod in (ag.dynamics, ag.reward_model) for p in mod.parameters())


# -- behaviour learning ----------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["native", "torch"])
def test_learn_behaviour_reports_the_mean_of_its_good_batches_and_counts_the_rest(backend):
    """Kills learn_behaviour mutants: chunk bound, losses in float32 or in the wrong slot,
    ok_mask index, a failed batch counted as good (ok = True) or its NaN losses replaced by
    None, the running total overwritten, critic_updates counted down, EPS in float32."""
    ag = _agent(backend=backend)
    if ag.backend.name == "native":  # the per-batch loop (the native chunks' bookkeeping: test_native_behaviour_learning)
        ag.backend.behaviour_chunks = False
    calls, seen = _record(_steps(ag), "behaviour_step", fail_on=(1,)), _progress(ag)
    b = ag.learn_behaviour(5, chunk=2)
    assert len(calls) == 5 and seen == [2, 2, 1]
    assert b["skipped_behaviour_batches"] == 1 and ag.skipped_behaviour_total == 1
    assert ag.critic_updates == 4  # one per applied (finite) update
    good = [c["out"] for c in calls if "out" in c]
    cl = torch.stack([g[0] for g in good]).to(torch.float64)
    al = torch.stack([g[1] for g in good]).to(torch.float64)
    assert cl.dtype == torch.float64
    assert b["critic_loss"] == pytest.approx(float(cl.mean()), rel=1e-13)
    assert b["actor_loss"] == pytest.approx(float(al.mean()), rel=1e-13)
    s0, eps = calls[0]["args"]
    cfg = ag.cfg
    assert s0.shape == (cfg.behaviour_batch_size, ag.obs_dim) and s0.dtype == ag.dtype
    assert eps.shape == (cfg.horizon, cfg.behaviour_batch_size, ag.action_dim) and eps.dtype == ag.dtype
    calls2 = _record(_steps(ag), "behaviour_step", fail_on=(0, 2))
    b2 = ag.learn_behaviour(3)
    assert len(calls2) == 3 and b2["skipped_behaviour_batches"] == 2
    assert ag.skipped_behaviour_total == 3 and ag.critic_updates == 5  # totals accumulate


def test_learn_behaviour_with_every_batch_failing_reports_nan():
    ag = _agent()
    _record(_steps(ag), "behaviour_step", fail_on=range(4))
    b = ag.learn_behaviour(4)
    assert b["skipped_behaviour_batches"] == 4 and np.isnan(b["critic_loss"]) and np.isnan(b["actor_loss"])


def test_behaviour_learning_computes_no_gradient_for_the_models():
    """Kills learn_behaviour's requires_grad_(True) mutants: the dynamics and reward models'
    gradient buffers stay untouched while the actor and critic learn (no wasted backward)."""
    ag = _agent()
    for k in ("dynamics", "reward_model"):
        ag.flat[k].param.grad.fill_(7.0)
    ag.learn_behaviour(2)
    for k in ("dynamics", "reward_model"):
        assert bool((ag.flat[k].param.grad == 7.0).all()), k


def test_learning_draws_only_from_the_agents_generator():
    """Kills the generator=None mutants (sample_indices, EPS): the global torch RNG, which
    other code may advance, must not change a run."""
    out = []
    for global_seed in (1, 2):
        ag = _agent()
        torch.manual_seed(global_seed)
        m, b = ag.learn_model(3), ag.learn_behaviour(3)
        out.append((m["dynamics_loss"], b["critic_loss"], ag.flat["actor"].param.detach().clone()))
    assert out[0][:2] == out[1][:2] and torch.equal(out[0][2], out[1][2])


# -- held-out errors -------------------------------------------------------------------------
def test_heldout_errors_empty_and_single():
    ag = MBRLAgent(MBRLConfig(urdf="pendulum", **TINY))
    e = ag.heldout_errors()
    assert set(e) == {"heldout_dynamics_error", "heldout_reward_error"} and all(np.isnan(v) for v in e.values())
    rng = np.random.default_rng(0)
    o, a, o1 = rng.normal(size=(1, ag.obs_dim)), rng.uniform(-1, 1, (1, 1)), rng.normal(size=(1, ag.obs_dim))
    ag.heldout.add(o, a, np.array([0.3]), o1)
    e = ag.heldout_errors()
    with torch.no_grad():
        pred = ag.dynamics.predict(torch.as_tensor(o), torch.as_tensor(a)).numpy()
        r = float(ag.reward_model(torch.as_tensor(o1)).reshape(()))
    assert e["heldout_dynamics_error"] == pytest.approx(np.abs(pred - o1).mean(), rel=1e-12)
    assert e["heldout_reward_error"] == pytest.approx(abs(r - 0.3), rel=1e-12)


# -- the episode protocol --------------------------------------------------------------------
def test_unknown_episode_mode_is_refused():
    with pytest.raises(ValueError, match="unknown episode mode 'EXPLORE'"):
        _agent().run_episode("EXPLORE", 0)


def test_train_episode_protocol_seeds_counters_and_clocks():
    """Kills train_episode mutants: episode modes and seeds (kinds 0/1/2 never collide, all are
    ints), the counters' keys, the clocks' signs and the accumulation of wall_time."""
    ag = MBRLAgent(MBRLConfig(urdf="pendulum", **{**TINY, "eval_episodes": 3, "random_episodes": 2}))
    calls = _record(ag, "run_episode")
    ag.collect_random()
    t_start = time.perf_counter()
    rows = [ag.train_episode() for _ in range(2)]
    elapsed = time.perf_counter() - t_start
    modes = [c["args"][0] for c in calls]
    assert modes == ["random"] * 2 + (["explore"] + ["eval"] * 3) * 2
    seeds = [c["args"][1] for c in calls]
    assert all(type(s) is int for s in seeds) and len(set(seeds)) == len(seeds)
    assert seeds[2] == seed_for(ag.cfg.seed, 1, 0) and seeds[3] == seed_for(ag.cfg.seed, 2, 0)
    L = ag.cfg.episode_length
    for k, row in enumerate(rows, start=1):
        assert row["episode"] == k and row["env_steps"] == (2 + k) * L
        assert row["critic_updates"] == ag.critic_updates if k == 2 else row["critic_updates"] > 0
        parts = [row[t] for t in ("model_time", "behaviour_time", "env_time")]
        assert all(0 <= t <= elapsed for t in parts)
    assert rows[1]["critic_updates"] == 2 * ag.cfg.behaviour_batches
    evals = [c["out"][0] for c in calls[-3:]]
    assert rows[1]["eval_return"] == pytest.approx(np.mean(evals), rel=1e-12)
    per_episode = [sum(r[t] for t in ("model_time", "behaviour_time", "env_time")) for r in rows]
    assert per_episode[0] <= rows[0]["wall_time"] <= rows[1]["wall_time"]
    assert sum(per_episode) <= rows[1]["wall_time"] == ag.wall_time <= elapsed


def test_train_episode_without_eval_episodes_reports_nan():
    row = _agent(eval_episodes=0).train_episode()
    assert np.isnan(row["eval_return"])


# -- checkpoints and small pieces ------------------------------------------------------------
def test_replay_capacity_mismatch_names_both_capacities():
    d = ReplayBuffer(5, 2, 1).state_dict()
    with pytest.raises(ValueError, match="capacity in checkpoint 5 != 7"):
        ReplayBuffer(7, 2, 1).load_state_dict(d)


def test_actor_call_is_the_deterministic_policy():
    actor = Actor(3, 2, (8, 8), torch.float64, -5.0, 2.0)
    obs = torch.randn(4, 3, dtype=torch.float64)
    assert torch.equal(actor(obs), actor.deterministic(obs))


def test_numpy_global_state_round_trip():
    state = _numpy_global_state()
    first = np.random.random(5)
    np.random.random(3)
    _set_numpy_global_state(state)
    assert np.array_equal(np.random.random(5), first)


def test_checkpoint_carries_its_format_and_urdf(tmp_path):
    """Kills the state_dict key mutants: a checkpoint of another format is refused by name, and
    the loader finds the system through the checkpoint's own URDF path."""
    train(MBRLConfig(urdf="pendulum", episodes=1, **TINY), tmp_path / "run", progress=False)
    path = tmp_path / "run" / "checkpoint.pt"
    ck = torch.load(path, weights_only=True)
    assert ck["format"] == CHECKPOINT_FORMAT
    ck["config"]["urdf"] = str(tmp_path / "moved_away.urdf")  # the config's path no longer resolves
    torch.save(ck, path)
    assert load_run(tmp_path / "run").system.name == "pendulum"
    ck["format"] = CHECKPOINT_FORMAT + 1
    torch.save(ck, path)
    with pytest.raises(ValueError, match=f"checkpoint format {CHECKPOINT_FORMAT + 1}"):
        load_run(tmp_path / "run")


# -- second half of the agent mutation report: replay, optimiser, networks, construction, episodes --
def test_replay_takes_a_single_transition():
    """Kills ReplayBuffer.add's `if n == 1: return` (a one-transition batch was dropped)."""
    rb = ReplayBuffer(4, 2, 1)
    rb.add(np.array([[1.0, 2.0]]), np.array([[0.5]]), np.array([3.0]), np.array([[4.0, 5.0]]))
    assert len(rb) == 1 and rb.in_order()["reward"].tolist() == [3.0]


def test_lean_adamw_applies_only_to_a_fused_plain_adamw_with_one_parameter_per_group():
    from physmbrl.backends.native.adamw import lean_adamw_applies
    p = [torch.nn.Parameter(torch.zeros(3, dtype=torch.float64)) for _ in range(3)]
    ok = dict(lr=1e-3, weight_decay=0.01, fused=True)
    assert lean_adamw_applies(torch.optim.AdamW([{"params": [p[0]]}, {"params": [p[1]]}], **ok))
    assert not lean_adamw_applies(torch.optim.Adam([p[0]], lr=1e-3, fused=True))
    assert not lean_adamw_applies(torch.optim.AdamW([p[0]], lr=1e-3, fused=False))
    assert not lean_adamw_applies(torch.optim.AdamW([p[0]], **ok, amsgrad=True))
    assert not lean_adamw_applies(torch.optim.AdamW([p[0]], **ok, maximize=True))
    assert not lean_adamw_applies(torch.optim.AdamW([{"params": [p[0], p[1]]}], **ok))
    assert not lean_adamw_applies(torch.optim.AdamW([{"params": [p[0]]}, {"params": [p[1]], "lr": 1e-2}], **ok))


def test_lean_adamw_step_bypasses_optimizer_step_once_the_state_exists():
    """Its point is to skip Optimizer.step's bookkeeping: after the first step (which creates the
    state through opt.step) it must not call opt.step again."""
    from physmbrl.backends.native.adamw import lean_adamw_step
    p = torch.nn.Parameter(torch.ones(3, dtype=torch.float64))
    p.grad = torch.ones(3, dtype=torch.float64)
    opt = torch.optim.AdamW([p], lr=1e-3, fused=True)
    lean_adamw_step(opt)
    opt.step = lambda *a, **k: (_ for _ in ()).throw(AssertionError("opt.step called"))
    before = p.detach().clone()
    lean_adamw_step(opt)
    assert not torch.equal(p.detach(), before)


def test_flat_params_records_what_it_leaves_out():
    from physmbrl.agents.mbrl.optim import FlatParams
    net = torch.nn.Sequential(torch.nn.Linear(2, 3), torch.nn.Linear(3, 1)).double()
    fp = FlatParams(net, {"1.bias"})
    assert fp.excluded == ["1.bias"] and fp.param.numel() == 2 * 3 + 3 + 3


def test_networks_take_any_leading_batch_shape():
    """Kills the dim=+1 mutants of Actor.sample and Critic.forward (equal to -1 only for 2-D
    input): a (T, B, obs) batch gives the (T, B) results of its rows."""
    from physmbrl.agents.mbrl.networks import Critic
    torch.manual_seed(0)
    actor, critic = Actor(3, 2, (8, 8), torch.float64), Critic(3, (8, 8), torch.float64)
    obs, eps = torch.randn(4, 5, 3, dtype=torch.float64), torch.randn(4, 5, 2, dtype=torch.float64)
    a, logp = actor.sample(obs, eps)
    a2, logp2 = actor.sample(obs.reshape(20, 3), eps.reshape(20, 2))
    assert a.shape == (4, 5, 2) and logp.shape == (4, 5)
    torch.testing.assert_close(a.reshape(20, 2), a2, rtol=0, atol=0)
    torch.testing.assert_close(logp.reshape(20), logp2, rtol=0, atol=0)
    v = critic(obs)
    assert v.shape == (4, 5)
    torch.testing.assert_close(v.reshape(20), critic(obs.reshape(20, 3)), rtol=0, atol=0)


def test_actor_defaults_are_the_papers_log_std_clamp():
    actor = Actor(3, 1)
    assert (actor.log_std_min, actor.log_std_max) == (-20.0, 2.0)


def test_agent_is_built_as_configured():
    """Kills the construction mutants: the given System is used, the task and environment carry
    the configured episode length and are shared, every network has its configured widths and
    log-std clamp, the optimisers their weight decay, and the fast paths are on."""
    from physmbrl.physics.system import load_system
    system = load_system("pendulum", dt=0.02)
    cfg = MBRLConfig(urdf="pendulum", **{**TINY, "model_hidden": (12, 12), "reward_hidden": (10, 10),
                                         "actor_hidden": (9, 9), "critic_hidden": (7, 7), "log_std_max": 1.5,
                                         "weight_decay": 0.123})
    ag = MBRLAgent(cfg, system=system)
    assert ag.system is system and ag.env.task is ag.task and ag.task.episode_length == cfg.episode_length
    widths = lambda m: [x.out_features for x in m.modules() if isinstance(x, torch.nn.Linear)]  # noqa: E731
    assert widths(ag.dynamics)[:2] == [12, 12] and widths(ag.reward_model) == [10, 10, 1]
    assert widths(ag.actor) == [9, 9, 2] and widths(ag.critic) == [7, 7, 1]
    assert ag.actor.log_std_max == 1.5
    for opt in (ag.model_opt, ag.behaviour_opt):
        assert all(g["weight_decay"] == 0.123 and g["lr"] == cfg.lr and g["fused"] for g in opt.param_groups)
    assert ag.backend.name == "torch" or (ag.backend.lean is True and ag.backend.fast_reward is True)
    assert ag.env_steps == 0 and ag.wall_time == 0.0 and ag.on_batches is None


def test_a_system_without_actuators_is_refused_by_name(tmp_path):
    text = (Path(__file__).resolve().parents[2] / "urdf" / "pendulum.urdf").read_text()
    f = tmp_path / "passive.urdf"
    f.write_text(text.replace('effort="2.0"', 'effort="0"'))
    with pytest.raises(ValueError, match="no actuated joint"):
        MBRLAgent(MBRLConfig(urdf=str(f), **TINY))


def test_episodes_store_what_they_should_and_explore_with_the_agents_noise():
    """Kills run_episode mutants: exploration noise from the agent's generator in its dtype
    (actions re-derived independently), 'eval' stores nothing, counters add up, the returned
    trajectory's keys line up, a non-finite action names its step, collect_random returns floats."""
    ag = _agent()
    L = ag.cfg.episode_length
    assert ag.env_steps == L and len(ag.replay) + len(ag.heldout) == L
    returns = ag.collect_random()
    assert all(type(r) is float for r in returns) and ag.env_steps == 2 * L
    gen_state = ag.gen.get_state()
    torch.manual_seed(99)  # the global RNG must not matter
    ret, traj = ag.run_episode("explore", 7)
    assert set(traj) == {"obs", "action", "reward", "next_obs"}
    assert np.array_equal(traj["obs"][1:], traj["next_obs"][:-1]) and ret == pytest.approx(traj["reward"].sum())
    noise = torch.randn(L, ag.action_dim, generator=torch.Generator().set_state(gen_state), dtype=ag.dtype)
    with torch.no_grad():
        expect = ag.actor.sample(torch.as_tensor(traj["obs"]), noise)[0].numpy()
    np.testing.assert_allclose(traj["action"], expect, rtol=0, atol=1e-15)
    assert ag.env_steps == 3 * L
    n_stored = len(ag.replay) + len(ag.heldout)
    ag.run_episode("eval", 8)
    assert ag.env_steps == 3 * L and len(ag.replay) + len(ag.heldout) == n_stored
    with torch.no_grad():
        ag.flat["actor"].param.fill_(float("nan"))
    with pytest.raises(FloatingPointError, match="non-finite action at step 0"):
        ag.run_episode("eval", 9)


def test_autograd_reward_path_equals_the_closed_form():
    """The native backend's autograd reward fallback (used when the reward net is not a plain
    ReLU MLP) gives the closed form's loss and gradient; kills its mutants."""
    ag = _agent()
    if ag.backend.name != "native":
        pytest.skip("no native kernel here")
    o, a, r, o1 = (x[:64] for x in (ag.replay.obs, ag.replay.action, ag.replay.reward, ag.replay.next_obs))
    fr = ag.flat["reward_model"]
    out = {}
    for fast in (True, False):
        ag.backend.fast_reward = fast
        with torch.no_grad():
            saved = [f.param.detach().clone() for f in ag.flat.values()]
            opt_state = copy_state(ag.model_opt)
        dl, rl, ok = ag.backend.model_step(o, a, r, o1)
        out[fast] = (float(rl), fr.param.grad.clone())
        with torch.no_grad():
            for f, s in zip(ag.flat.values(), saved):
                f.param.copy_(s)
        ag.model_opt.load_state_dict(opt_state)
    assert out[True][0] == pytest.approx(out[False][0], rel=1e-14)
    torch.testing.assert_close(out[True][1], out[False][1], rtol=1e-12, atol=1e-14)
    assert out[True][1].abs().sum() > 0


def copy_state(opt):
    import copy
    return copy.deepcopy(opt.state_dict())


def test_lambda_returns_keep_the_input_dtype():
    """The cached weight matrices are cast to the rewards' dtype (float32 runs): kills the
    `.to(None)` dtype mutants of the cache, which only float64 tests could not see."""
    from physmbrl.agents.mbrl import lambda_returns
    g = torch.Generator().manual_seed(3)
    r, v = torch.randn(7, 5, generator=g, dtype=torch.float64), torch.randn(7, 5, generator=g, dtype=torch.float64)
    ref = lambda_returns(r, v, 0.9, 0.7)
    out = lambda_returns(r.float(), v.float(), 0.9, 0.7)
    assert out.dtype == torch.float32
    torch.testing.assert_close(out.double(), ref, rtol=1e-5, atol=1e-5)


def test_exploration_noise_is_drawn_per_action_dimension():
    """With two actuators (reacher) each action dimension gets its own noise: kills the
    randn(L) mutant, which single-actuator systems cannot tell apart."""
    ag = MBRLAgent(MBRLConfig(urdf="reacher", model="dnn", **TINY))
    assert ag.action_dim == 2
    gen_state = ag.gen.get_state()
    _, traj = ag.run_episode("explore", 3)
    noise = torch.randn(ag.cfg.episode_length, 2, generator=torch.Generator().set_state(gen_state), dtype=ag.dtype)
    with torch.no_grad():
        expect = ag.actor.sample(torch.as_tensor(traj["obs"]), noise)[0].numpy()
    np.testing.assert_allclose(traj["action"], expect, rtol=0, atol=1e-15)
