"""The MBRL agent against the world, not against itself: the replay holds the environment's
real transitions (checked by re-simulating each one with the exact dynamics), model learning
on them beats the identity map on held-out data, and the defaults are the paper's Tables 2
and 3 written out as literals."""

import numpy as np
import pytest
import torch

from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig, seed_for
from physmbrl.env import PhysmbrlEnv
from physmbrl.physics.sim import Simulator

torch.set_num_threads(1)


def _agent(system="pendulum", model="dnn", **kw):
    base = dict(urdf=system, model=model, random_episodes=2, episode_length=60, heldout_every=7, heldout_size=100,
                model_batches=0, behaviour_batches=0, eval_episodes=0, actor_hidden=(32, 32),
                critic_hidden=(32, 32), dtype="float64")  # exact comparisons with the float64 simulator
    return MBRLAgent(MBRLConfig(**{**base, **kw}))


def _resimulate(agent, obs, action):
    """Next observation and reward of each transition, from the exact dynamics (a fresh
    Simulator; the state decoded from the stored observation; tau = B clip(a))."""
    task, sim = agent.task, Simulator(agent.system)
    q, v = task.state_from_observation(obs)
    tau = np.clip(action, -1.0, 1.0) @ agent.system.actuation_matrix.T
    nxt = sim.step_batch(q, v, tau)
    return task.observation(nxt.q, nxt.v), task.reward(nxt.q, nxt.v)


def _buffers(agent):
    return [{k: v.numpy() for k, v in rb.in_order().items()} for rb in (agent.replay, agent.heldout)]


@pytest.mark.parametrize("system", ["pendulum", "cartpole", "acrobot"])
def test_replay_holds_the_environments_transitions(system):
    """Every stored transition (replay and held-out, random and exploration episodes) is
    (o, a, r(s'), o') of the true dynamics, and the episodes chain o'_t = o_{t+1}."""
    ag = _agent(system)
    ag.collect_random()
    ag.run_episode("explore", seed_for(0, 1, 0))  # stochastic actor
    replay, held = _buffers(ag)
    L, n_ep = ag.cfg.episode_length, ag.cfg.random_episodes + 1
    assert len(replay["obs"]) + len(held["obs"]) == L * n_ep and len(held["obs"]) == (L * n_ep) // 7
    for buf in (replay, held):
        nxt, rew = _resimulate(ag, buf["obs"], buf["action"])
        np.testing.assert_allclose(buf["next_obs"], nxt, rtol=0, atol=1e-10)
        np.testing.assert_allclose(buf["reward"], rew, rtol=0, atol=1e-12)
        assert np.abs(buf["next_obs"] - buf["obs"]).mean() > 1e-3  # not the identity
    # Put the two buffers back in environment order (every 7th transition is held out) and
    # check the chain and the episode starts (the environment's reset with the episode seed).
    pos = np.arange(L * n_ep)
    hold = pos % 7 == 6
    seq = {k: np.empty((L * n_ep,) + replay[k].shape[1:]) for k in replay}
    for k in seq:
        seq[k][~hold], seq[k][hold] = replay[k], held[k]
    starts = pos % L == 0
    np.testing.assert_array_equal(seq["next_obs"][:-1][~starts[1:]], seq["obs"][1:][~starts[1:]])
    env = PhysmbrlEnv(ag.system)
    seeds = [seed_for(0, 0, k) for k in range(ag.cfg.random_episodes)] + [seed_for(0, 1, 0)]
    for e, seed in enumerate(seeds):
        o0, _ = env.reset(seed=seed)
        np.testing.assert_array_equal(seq["obs"][e * L], o0)
        a = seq["action"][e * L:(e + 1) * L]
        if e < ag.cfg.random_episodes:  # uniform random actions in [-1, 1]
            assert a.min() >= -1 and a.max() <= 1 and a.std() > 0.4
        for t in range(3):  # the environment itself, stepped with the stored actions
            o1, r, *_ = env.step(a[t])
            np.testing.assert_array_equal(seq["next_obs"][e * L + t], o1)
            assert seq["reward"][e * L + t] == r


def _identity_error(ag):
    h = ag.heldout
    return float((h.obs[:h.size] - h.next_obs[:h.size]).abs().mean())


# Measured (seed 0): identity 9.7e-3; DNN 1.4e-3 after 3000 batches, LNN 1.1e-4 after 400;
# reward 3.5e-4 after 3000 batches against 1.1e-3 for the best constant.
@pytest.mark.parametrize("model, batches, ratio, check_reward", [("dnn", 3000, 0.25, True), ("lnn", 400, 0.1, False)])
def test_model_learning_beats_the_identity_map(model, batches, ratio, check_reward):
    """Model learning on real pendulum transitions: the held-out one-step error falls far below
    that of predicting o' = o (what a model trained on a replay that stores o as o' learns),
    and the reward model's below that of the best constant (checked where the budget allows)."""
    ag = _agent("pendulum", model, random_episodes=3, episode_length=300, heldout_every=10)
    ag.collect_random()
    ident = _identity_error(ag)
    before = ag.heldout_errors()
    out = ag.learn_model(batches)
    after = ag.heldout_errors()
    assert out["skipped_model_batches"] == 0
    assert after["heldout_dynamics_error"] < ratio * ident < before["heldout_dynamics_error"], (after, ident)
    if not check_reward:
        return
    r = ag.heldout.reward[:ag.heldout.size]
    best_constant = float((r - r.median()).abs().mean())
    assert after["heldout_reward_error"] < 0.5 * best_constant, (after, best_constant)


def test_defaults_are_the_papers_tables_2_and_3():
    """Table 2 (hyperparameters) and Table 3 (architectures) of the paper, as literals."""
    c = MBRLConfig()
    table2 = dict(random_episodes=10, replay_size=100_000, model_batch_size=64, model_batches=10_000,
                  behaviour_batch_size=64, behaviour_batches=1_000, horizon=16, gamma=0.99, lam=0.95,
                  entropy_weight=1e-4, grad_clip=100.0, lr=3e-4)
    assert {k: getattr(c, k) for k in table2} == table2
    assert (c.episode_length, c.target_update_every, c.weight_decay) == (1000, 100, 0.01)
    # the paper computes in float64; physmbrl's default is float32, which learns as well
    # (docs/results.md, "float32 against float64"); --dtype float64 is the paper's arithmetic
    assert c.dtype == "float32"
    ag = MBRLAgent(MBRLConfig(urdf="cart3pole", model="lnn", random_episodes=1))
    m, n, obs = 2, 4, 11  # cart3pole: 2 actuators, 4 joints, 11 observations

    def widths(net):
        return [(layer.in_features, layer.out_features) for layer in net.modules()
                if isinstance(layer, torch.nn.Linear)]

    assert widths(ag.critic.net) == [(obs, 256), (256, 256), (256, 1)]
    assert widths(ag.actor.net) == [(obs, 256), (256, 256), (256, 2 * m)]
    assert widths(ag.reward_model.net) == [(obs, 64), (64, 64), (64, 1)]
    lnn = ag.dynamics
    trig_q = 1 + 2 * 3  # cart x, (cos, sin) of the three poles
    assert widths(lnn.l_net) == [(trig_q, 64), (64, 64), (64, n * (n + 1) // 2)]
    assert widths(lnn.v_net) == [(trig_q, 64), (64, 64), (64, 1)]
    dnn = _agent("cart3pole").dynamics
    assert widths(dnn.net) == [(obs + m, 64), (64, 64), (64, obs)]
    for opt in (ag.model_opt, ag.behaviour_opt):
        assert isinstance(opt, torch.optim.AdamW)
        assert all(g["lr"] == 3e-4 and g["weight_decay"] == 0.01 for g in opt.param_groups)
