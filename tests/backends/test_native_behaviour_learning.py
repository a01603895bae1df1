"""Behaviour learning end to end in the native kernel (``NativeBackend.behaviour_kernel``).

A chunk of behaviour batches runs as one call: per batch the imagined rollout, the heads, the
adjoint, the per-network gradient clipping, the skip of a non-finite batch, the AdamW step and
the target critic's copy.  Checked against the torch backend (the agent's plain-torch steps:
the heads by autograd, the rollout step by step on the LNN's pure-torch kernel; the DLNN's steps
composed under autograd), for the LNN, the DNN and the DLNN, with
clipping and the target copy active, a skipped batch, float32, two threads and bad input.
"""

import numpy as np
import pytest
import torch

from native_chunks import assert_states_close, count_chunks
from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig

torch.set_num_threads(1)
SMALL = dict(random_episodes=1, episode_length=200, heldout_every=0, model_hidden=(32, 32), reward_hidden=(32, 32),
             actor_hidden=(32, 32), critic_hidden=(32, 32), horizon=6, behaviour_batch_size=32)
URDF = {"lnn": "acrobot", "dnn": "acrobot", "dlnn": "acrobot_damped"}


def agent(model, dtype="float64", plain=False, **kw):
    """An agent on the native backend, or with ``plain`` on the torch backend."""
    kw["backend"] = "torch" if plain else "native"
    ag = MBRLAgent(MBRLConfig(urdf=URDF[model], model=model, dtype=dtype, seed=0, **{**SMALL, **kw}))
    ag.collect_random()
    ag.learn_model(3)  # models that are not at their initialisation (the D-net's output layer starts at 0)
    with torch.no_grad():
        for p in ag.dynamics.parameters():
            p.add_(0.05 * torch.randn_like(p, generator=torch.Generator().manual_seed(1)))
    ag.dynamics.requires_grad_(False)
    ag.reward_model.requires_grad_(False)
    return ag


def need_native(ag):
    if ag.backend.name != "native" or ag.backend.heads_kernel() is None:
        pytest.skip("no native kernel here")


def batches(ag, k, seed=2):
    g = torch.Generator().manual_seed(seed)
    cfg = ag.cfg
    S0 = ag.replay.obs[torch.randint(len(ag.replay), (k, cfg.behaviour_batch_size), generator=g)]
    EPS = torch.randn(k, cfg.horizon, cfg.behaviour_batch_size, ag.action_dim, generator=g, dtype=ag.dtype)
    return S0, EPS


def state_of(ag):
    """Parameters, gradients and AdamW state of actor and critic, the target critic, the counter."""
    out = []
    for name in ("actor", "critic"):
        f = ag.flat[name]
        st = ag.behaviour_opt.state[f.param]
        out += [f.param.detach().clone(), f.param.grad.clone(), st["exp_avg"].clone(), st["exp_avg_sq"].clone(),
                st["step"].clone()]
    out += [p.detach().clone() for p in ag.critic_target.parameters()]
    return out + [torch.tensor(float(ag.critic_updates))]


def first_step(*agents):
    s0, eps = (t[0] for t in batches(agents[0], 1, seed=99))
    for ag in agents:
        if ag.backend.name == "native":
            assert ag.backend.behaviour_kernel() is None  # no optimiser state yet
            ag.backend.behaviour_step(s0, eps)
        else:
            ag.behaviour_step(s0, eps)


@pytest.mark.parametrize("model,huber", [("lnn", 0.0), ("dnn", 0.0), ("dlnn", 0.0), ("lnn", 0.05), ("dnn", 0.05)])
def test_native_behaviour_batches_equal_the_plain_per_batch_path(model, huber):
    """Five batches in one call against five plain behaviour steps: losses, both networks'
    parameters, gradients and moments, the target critic (copied every 2 updates) and the update
    count, float64 to 1e-12; with the paper's squared critic loss and with --critic-huber."""
    a = agent(model, target_update_every=2, critic_huber=huber)
    b = agent(model, plain=True, target_update_every=2, critic_huber=huber)
    need_native(a)
    assert b.backend.name == "torch" and getattr(b.dynamics, "accelerator", None) is None
    first_step(a, b)
    S0, EPS = batches(a, 5)
    run = a.backend.behaviour_kernel()
    assert run is not None
    losses, ok = run(S0, EPS)
    assert losses.shape == (5, 2) and bool(ok.all())
    for i in range(5):
        cl, al, good = b.behaviour_step(S0[i], EPS[i])
        assert good
        assert float(losses[i, 0]) == pytest.approx(float(cl), rel=1e-12, abs=1e-12)
        assert float(losses[i, 1]) == pytest.approx(float(al), rel=1e-12, abs=1e-12)
    assert a.critic_updates == b.critic_updates == 6
    # the target was copied at update 6: it is the critic now
    for p, q in zip(a.critic_target.parameters(), a.critic.parameters()):
        assert torch.equal(p, q)
    assert_states_close(state_of(a), state_of(b), 1e-12)


@pytest.mark.parametrize("model", ["lnn", "dnn"])
def test_clipping_and_a_skipped_batch_as_the_per_batch_path(model):
    """Clipping on every batch (max norm 1e-3) and a NaN start state in batch 2: that batch is not
    ok, changes no parameter, step or update count, and the rest equals the per-batch path."""
    a, b = agent(model, grad_clip=1e-3), agent(model, plain=True, grad_clip=1e-3)
    need_native(a)
    first_step(a, b)
    S0, EPS = batches(a, 4)
    S0 = S0.clone()
    S0[2, 5, 0] = float("nan")
    losses, ok = a.backend.behaviour_kernel()(S0, EPS)
    assert ok.tolist() == [True, True, False, True]
    for i in range(4):
        cl, al, good = b.behaviour_step(S0[i], EPS[i])
        assert bool(good) == bool(ok[i])
        if good:
            assert float(losses[i, 0]) == pytest.approx(float(cl), rel=1e-12, abs=1e-12)
    assert float(a.flat["actor"].param.grad.norm()) <= 1e-3 * (1 + 1e-9)
    assert float(a.flat["critic"].param.grad.norm()) <= 1e-3 * (1 + 1e-9)
    assert float(a.behaviour_opt.state[a.flat["actor"].param]["step"]) == 1 + 3 and a.critic_updates == 4
    st_a, st_b = state_of(a), state_of(b)
    del st_a[1], st_b[1]  # the actor's gradient of the NaN batch differs in where the NaNs are; its update was skipped
    assert_states_close(st_a, st_b, 1e-12)


@pytest.mark.parametrize("model", ["lnn", "dnn"])
def test_learn_behaviour_runs_the_kernel_and_gives_the_per_batch_numbers(model):
    a, b = agent(model), agent(model, plain=True)
    need_native(a)
    calls = count_chunks(a.backend, "behaviour_kernel")
    ma, mb = a.learn_behaviour(7, chunk=4), b.learn_behaviour(7, chunk=4)
    assert calls == [3, 3]  # chunk 1: one per-batch step (creates the state), then 3; chunk 2: 3
    assert ma["skipped_behaviour_batches"] == mb["skipped_behaviour_batches"] == 0
    assert ma["critic_loss"] == pytest.approx(mb["critic_loss"], rel=1e-12)
    assert ma["actor_loss"] == pytest.approx(mb["actor_loss"], rel=1e-12)
    assert_states_close(state_of(a), state_of(b), 1e-12)
    assert all(not p.requires_grad is False for p in a.dynamics.parameters())  # unfrozen after


def test_learn_behaviour_counts_the_batches_the_kernel_skipped():
    """A NaN start state in the second batch of each native chunk: learn_behaviour counts both as
    skipped, averages the losses of the good ones only, and counts only applied updates."""
    ag = agent("dnn")
    need_native(ag)
    real = ag.backend.behaviour_kernel

    def poisoned():
        f = real()
        if f is None:
            return None

        def run(S0, EPS):
            S0 = S0.clone()
            S0[1, 0, 0] = float("nan")
            return f(S0, EPS)
        return run
    ag.backend.behaviour_kernel = poisoned
    b = ag.learn_behaviour(7, chunk=4)  # batches 0 (per batch), 1-3 and 4-6 (native: 2 and 5 poisoned)
    assert b["skipped_behaviour_batches"] == 2 and ag.skipped_behaviour_total == 2
    assert ag.critic_updates == 5
    assert np.isfinite(b["critic_loss"]) and np.isfinite(b["actor_loss"])


def test_float32_native_behaviour_batches_agree_with_the_per_batch_path():
    a, b = agent("lnn", dtype="float32"), agent("lnn", dtype="float32", plain=True)
    need_native(a)
    first_step(a, b)
    S0, EPS = batches(a, 3)
    losses, ok = a.backend.behaviour_kernel()(S0, EPS)
    assert bool(ok.all())
    for i in range(3):
        cl, al, _ = b.behaviour_step(S0[i], EPS[i])
        assert float(losses[i, 1]) == pytest.approx(float(al), rel=1e-4)
    assert_states_close(state_of(a), state_of(b), 1e-4)


def test_two_threads_agree_with_one():
    from physmbrl.backends.native.build import load_extension

    a, b = agent("lnn"), agent("lnn")
    need_native(a)
    first_step(a, b)
    S0, EPS = batches(a, 3)
    a.backend.behaviour_kernel()(S0, EPS)
    try:
        torch.set_num_threads(2)
        if torch.get_num_threads() != 2 or load_extension().row_chunks(32) != 2:
            pytest.skip("no two-thread chunks here")
        b.backend.behaviour_kernel()(S0, EPS)
    finally:
        torch.set_num_threads(1)
    assert_states_close(state_of(a), state_of(b), 1e-12)


def test_models_and_agents_without_the_kernel_take_the_per_batch_path():
    ag = agent("lnn")
    need_native(ag)
    first_step(ag)
    assert ag.backend.behaviour_kernel() is not None
    ag.backend.behaviour_chunks = False
    assert ag.backend.behaviour_kernel() is None
    ag.backend.behaviour_chunks, ag.backend.heads, ag.backend._heads = True, False, None
    assert ag.backend.behaviour_kernel() is None
    ag.backend.heads = True
    ag.dynamics.requires_grad_(True)  # a model that trains has no behaviour kernel
    assert ag.backend.dynamics_behaviour_kernel() is None and ag.backend.behaviour_kernel() is None


def test_the_kernel_rejects_bad_input_with_a_clear_message():
    ag = agent("dnn")
    need_native(ag)
    first_step(ag)
    run = ag.backend.behaviour_kernel()
    S0, EPS = batches(ag, 2)
    with pytest.raises(RuntimeError, match="noise must be"):
        run(S0, EPS[:, :, :5])
    with pytest.raises(RuntimeError, match="start states must be"):
        run(S0[..., :3], EPS)
    with pytest.raises(RuntimeError, match="dtype"):
        run(S0.float(), EPS.float())


def chunks_equal_the_plain_path(model, bound, **option):
    """Five batches of the chunk kernel against five plain steps, both agents with ``option``
    and ``bound(agent)`` applied (bounds fixed, as learn_behaviour fixes them); then an agent
    without the option gives other numbers, so the bounds did act.  Returns the native agent,
    the plain one and the batches."""
    a, b = agent(model, **option), agent(model, plain=True, **option)
    need_native(a)
    for ag in (a, b):
        bound(ag)
    first_step(a, b)
    S0, EPS = batches(a, 5)
    losses, ok = a.backend.behaviour_kernel()(S0, EPS)
    assert bool(ok.all())
    for i in range(5):
        cl, al, good = b.behaviour_step(S0[i], EPS[i])
        assert good
        assert float(losses[i, 0]) == pytest.approx(float(cl), rel=1e-12, abs=1e-12)
        assert float(losses[i, 1]) == pytest.approx(float(al), rel=1e-12, abs=1e-12)
    assert_states_close(state_of(a), state_of(b), 1e-12)
    c = agent(model)
    first_step(c)
    assert not torch.allclose(c.backend.behaviour_kernel()(S0, EPS)[0], losses)
    return a, b, (S0, EPS)


@pytest.mark.parametrize("model", ["lnn", "dnn"])
def test_bounded_returns_in_chunks_equal_the_plain_per_batch_path(model):
    """--bounded-returns through the chunk kernel, with bounds narrow enough to clamp rewards and
    values."""
    def bound(ag):
        ag._return_bounds = (0.05, 0.3, 0.5, 2.0)
    chunks_equal_the_plain_path(model, bound, bounded_returns=True)


@pytest.mark.parametrize("model", ["lnn", "dnn", "dlnn"])
def test_bounded_speeds_in_chunks_equal_the_plain_per_batch_path(model):
    """--bounded-speeds through the chunk kernel (the clamp after every imagined step and no
    gradient through a clamped velocity) against plain steps (torch.clamp under autograd), with
    velocity bounds narrow enough to clamp; the replay's bounds are its largest |v| per joint."""
    def bound(ag):
        lo, hi = ag.state_bounds()
        n = ag.system.n
        assert hi[-n:] == [float(x) for x in ag.replay.obs[: ag.replay.size, -n:].abs().amax(0).double()]
        ag._state_bounds = (lo[:-n] + [-0.5] * n, hi[:-n] + [0.5] * n)
    _, b, (S0, EPS) = chunks_equal_the_plain_path(model, bound, bounded_speeds=True)
    n = b.system.n
    with torch.no_grad():
        S, _ = b.imagine(S0[0], EPS[0])
    assert float(S[1:, :, -n:].abs().max()) == 0.5
