"""The heads of behaviour learning in the native kernel (``NativeBackend.heads_kernel``).

After the imagined rollout: reward model, target critic and critic on the imagined states, the
lambda-returns, both losses and their adjoint (critic gradients; the states' and log pi's
gradients for the rollout's backward).  Checked against the agent's ``behaviour_losses`` + autograd (and,
through ``test_mbrl.test_updates_equal_paper_style_reference``, against the paper-style
reference), in float64 and float32, on two threads, with a non-finite state, and bad input.
"""

import pytest
import torch
from torch import nn

from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig

torch.set_num_threads(1)


def agent(model="lnn", dtype="float64", **kw):
    ag = MBRLAgent(MBRLConfig(urdf="acrobot", model=model, dtype=dtype, seed=0, random_episodes=1,
                              episode_length=200, **kw))
    ag.collect_random()
    ag.dynamics.requires_grad_(False)
    ag.reward_model.requires_grad_(False)
    if ag.backend.heads_kernel() is None:
        pytest.skip("no native kernel here")
    return ag


def batch(ag, seed=0):
    g = torch.Generator().manual_seed(seed)
    s0 = ag.replay.obs[torch.randint(len(ag.replay), (64,), generator=g)]
    eps = torch.randn(16, 64, ag.action_dim, generator=g, dtype=ag.dtype)
    return s0, eps


def losses_and_grads(ag, s0, eps, native):
    """Both losses and the actor's and critic's gradients, by the native heads or by autograd."""
    fa, fc = ag.flat["actor"], ag.flat["critic"]
    fa.zero_grad()
    fc.zero_grad()
    if native:
        cl, al = ag.backend.heads_backward(s0, eps)
    else:
        cl, al = ag.behaviour_losses(*ag.backend.imagine(s0, eps))
        (cl + al).backward()
    return [cl.detach().clone(), al.detach().clone(), fa.param.grad.clone(), fc.param.grad.clone()]


def close(a, b, rtol):
    for x, y in zip(a, b):
        assert float((x - y).abs().max()) <= rtol * max(1.0, float(y.abs().max()))


@pytest.mark.parametrize("model", ["lnn", "dnn"])
def test_native_heads_equal_autograd_float64(model):
    ag = agent(model)
    s0, eps = batch(ag)
    native, ref = losses_and_grads(ag, s0, eps, True), losses_and_grads(ag, s0, eps, False)
    close(native, ref, 1e-12)
    assert float(native[2].abs().max()) > 0 and float(native[3].abs().max()) > 0


def test_native_heads_with_a_long_horizon_and_other_discounts():
    """T = 40, gamma = 0.9, lam = 0.5, entropy weight 0.3: the recursion and its adjoint, not
    only the paper's constants."""
    ag = agent("dnn", horizon=40, gamma=0.9, lam=0.5, entropy_weight=0.3)
    s0, _ = batch(ag)
    eps = torch.randn(40, 64, 1, generator=torch.Generator().manual_seed(3), dtype=ag.dtype)
    close(losses_and_grads(ag, s0, eps, True), losses_and_grads(ag, s0, eps, False), 1e-12)


def test_native_heads_float32_agree_with_autograd_to_float32_precision():
    ag = agent("lnn", dtype="float32")
    s0, eps = batch(ag)
    close(losses_and_grads(ag, s0, eps, True), losses_and_grads(ag, s0, eps, False), 2e-5)


def test_two_threads_split_the_heads_and_agree_with_one():
    from physmbrl.backends.native.build import load_extension

    ag = agent("dnn")
    s0, eps = batch(ag)
    one = losses_and_grads(ag, s0, eps, True)
    try:
        torch.set_num_threads(2)
        if torch.get_num_threads() != 2 or load_extension().row_chunks(1024) != 2:
            pytest.skip("no two-thread chunks here")
        two = losses_and_grads(ag, s0, eps, True)
        again = losses_and_grads(ag, s0, eps, True)
    finally:
        torch.set_num_threads(1)
    close(two, one, 1e-12)
    assert all(torch.equal(x, y) for x, y in zip(two, again))  # fixed chunks, fixed summation order


def test_a_non_finite_state_skips_the_batch():
    ag = agent("dnn")
    s0, eps = batch(ag)
    s0 = s0.clone()
    s0[5, 0] = float("nan")
    before = ag.flat["actor"].param.detach().clone(), ag.flat["critic"].param.detach().clone()
    cl, al, ok = ag.backend.behaviour_step(s0, eps)
    assert not ok and not (torch.isfinite(cl) and torch.isfinite(al))
    assert torch.equal(ag.flat["actor"].param.detach(), before[0])
    assert torch.equal(ag.flat["critic"].param.detach(), before[1])


def test_heads_fall_back_to_autograd_where_they_do_not_apply():
    ag = agent("dnn")
    ag.backend.heads = False
    assert ag.backend.heads_kernel() is None
    other = agent("dnn")
    other.critic.net[1] = nn.Tanh()  # not a ReLU MLP: the kernel's critic would be wrong
    other.backend._heads = None
    assert other.backend.heads_kernel() is None
    s0, eps = batch(other)
    cl, al, ok = other.backend.behaviour_step(s0, eps)
    assert ok


def test_heads_reject_bad_input_with_a_clear_message():
    ag = agent("dnn")
    ext = ag.backend.heads_kernel()
    _, r, c, t = ag.backend._heads
    S = torch.randn(17, 64, 6, dtype=torch.float64)
    with pytest.raises(RuntimeError, match=r"log pi must be \[16, 64\]"):
        ext.behaviour_heads(S, torch.zeros(15, 64, dtype=torch.float64), r, c, [p.grad for p in c], t, 0.99, 0.95, 0.1, 0.0, [])
    with pytest.raises(RuntimeError, match="critic: output width 256, expected 1"):
        ext.behaviour_heads(S, torch.zeros(16, 64, dtype=torch.float64), r, c[:4], [p.grad for p in c[:4]], t,
                            0.99, 0.95, 0.1, 0.0, [])
    with pytest.raises(RuntimeError, match="states must be"):
        ext.behaviour_heads(S[:1], torch.zeros(0, 64, dtype=torch.float64), r, c, [p.grad for p in c], t, 0.99,
                            0.95, 0.1, 0.0, [])


def critic_errors(ag, s0, eps):
    """V(s_t) - V_lambda(t) of one imagined batch (T, B), as the agent computes them."""
    from physmbrl.agents.mbrl.networks import lambda_returns

    with torch.no_grad():
        S, _ = ag.backend.imagine(s0, eps)
        T, B = S.shape[0] - 1, S.shape[1]
        nxt = S[1:].reshape(T * B, -1)
        v_lam = lambda_returns(ag.reward_model(nxt).reshape(T, B), ag.critic_target(nxt).reshape(T, B),
                               ag.cfg.gamma, ag.cfg.lam)
        return ag.critic(S[:-1].reshape(T * B, -1)).reshape(T, B) - v_lam


@pytest.mark.parametrize("model", ["lnn", "dnn"])
def test_native_heads_with_the_huber_critic_equal_autograd(model):
    """--critic-huber: the kernel's Huber term and its clamped derivative against autograd of
    torch's huber_loss, on a batch with errors on both sides of delta; the actor's gradient is
    the squared loss's (the critic's loss does not reach the actor), the critic's is not."""
    delta = 0.05
    ag, sq = agent(model, critic_huber=delta), agent(model)
    s0, eps = batch(ag)
    d = critic_errors(ag, s0, eps).abs()
    assert (d > delta).any() and (d < delta).any()
    native, ref = losses_and_grads(ag, s0, eps, True), losses_and_grads(ag, s0, eps, False)
    close(native, ref, 1e-12)
    squared = losses_and_grads(sq, s0, eps, True)
    assert torch.equal(native[1], squared[1]) and torch.equal(native[2], squared[2])
    assert float(native[0]) < float(squared[0]) and not torch.allclose(native[3], squared[3])


@pytest.mark.parametrize("model", ["lnn", "dnn"])
def test_native_heads_with_bounded_returns_equal_autograd(model):
    """--bounded-returns: rewards and target values clamped (no gradient where clamped) in the
    kernel as torch.clamp under autograd, with bounds that clamp some of each and not others."""
    ag, free = agent(model, bounded_returns=True), agent(model)
    s0, eps = batch(ag)
    with torch.no_grad():
        S, _ = ag.backend.imagine(s0, eps)
        nxt = S[1:].reshape(-1, S.shape[-1])
        r, v = ag.reward_model(nxt), ag.critic_target(nxt)
    rq, vq = torch.quantile(r, torch.tensor([0.2, 0.8], dtype=r.dtype)), torch.quantile(v, torch.tensor([0.3, 0.7], dtype=v.dtype))
    ag._return_bounds = (float(rq[0]), float(rq[1]), float(vq[0]), float(vq[1]))  # as learn_behaviour fixes them
    native, ref = losses_and_grads(ag, s0, eps, True), losses_and_grads(ag, s0, eps, False)
    close(native, ref, 1e-12)
    unbounded = losses_and_grads(free, s0, eps, True)
    assert not torch.allclose(native[1], unbounded[1]) and not torch.allclose(native[2], unbounded[2])
    ag._return_bounds = (-1e30, 1e30, -1e30, 1e30)  # bounds that clamp nothing: the unbounded numbers
    assert all(torch.equal(x, y) for x, y in zip(losses_and_grads(ag, s0, eps, True), unbounded))
