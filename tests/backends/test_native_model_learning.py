"""Model learning end to end in the native kernel (``NativeBackend.model_kernel``).

A chunk of model batches runs as one call: per batch the dynamics and reward L1 losses and
gradients, the per-network gradient clipping, the skip of a non-finite batch and the AdamW step.
Checked against the paper-style reference (``agents.mbrl.reference``, stock autograd,
``clip_grad_norm_`` and ``torch.optim.AdamW``) and against the torch backend (the agent's
plain-torch steps; in float32 the native backend's per-batch steps), with clipping active, a
skipped batch, float32, two threads, and bad input.
"""

import pytest
import torch

from native_chunks import assert_states_close, count_chunks
from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig
from physmbrl.agents.mbrl.reference import ReferenceMBRL
from physmbrl.backends.native import dynamics

torch.set_num_threads(1)
SMALL = dict(random_episodes=1, episode_length=200, heldout_every=0, model_hidden=(64, 64), reward_hidden=(64, 64),
             actor_hidden=(32, 32), critic_hidden=(32, 32))


def agent(model, dtype="float64", urdf="acrobot", **kw):
    ag = MBRLAgent(MBRLConfig(urdf=urdf, model=model, dtype=dtype, seed=0, **{**SMALL, **kw}))
    ag.collect_random()
    return ag


def need_native(ag):
    if ag.backend.name != "native":
        pytest.skip("no native kernel here")


def step(ag):
    """The agent's per-batch model step on its backend (native: the fast parts; torch: plain autograd)."""
    return ag.backend.model_step if ag.backend.name == "native" else ag.model_step


def batches(ag, k, seed=1):
    g = torch.Generator().manual_seed(seed)
    idx = torch.randint(len(ag.replay), (k, 64), generator=g)
    rb = ag.replay
    return rb.obs[idx], rb.action[idx], rb.reward[idx], rb.next_obs[idx]


def state_of(ag):
    """Parameters, gradients and AdamW state of the two model networks, as one list."""
    out = []
    for name in ("dynamics", "reward_model"):
        f = ag.flat[name]
        st = ag.model_opt.state[f.param]
        out += [f.param.detach().clone(), f.param.grad.clone(), st["exp_avg"].clone(), st["exp_avg_sq"].clone(),
                st["step"].clone()]
    return out


def first_step(*agents):
    """One per-batch step on each agent (it creates the optimiser's state, which the kernel needs)."""
    b = batches(agents[0], 1, seed=99)
    for ag in agents:
        assert ag.backend.name == "torch" or ag.backend.model_kernel() is None  # no optimiser state yet
        step(ag)(*(t[0] for t in b))


@pytest.mark.parametrize("model", ["lnn", "dnn", "dlnn"])
def test_native_model_batches_equal_the_paper_style_reference(model):
    """Four batches in one native call against four steps of the straightforward implementation
    (autograd, clip_grad_norm_, stock AdamW per network): losses and parameters to 1e-12.  The
    DLNN's reference composes each RK2 step under autograd with the torch dissipation torque."""
    ag = agent(model, urdf="acrobot_damped" if model == "dlnn" else "acrobot")
    need_native(ag)
    ref = ReferenceMBRL(ag)
    if model == "dlnn":
        ref.dynamics.accelerator.whole_step = False
        assert dynamics.lnn_kernel(ref.dynamics) is None
    b = batches(ag, 1, seed=99)
    step(ag)(*(t[0] for t in b))
    ref.model_step(*(t[0] for t in b))
    O, A, R, O1 = batches(ag, 4)
    native = ag.backend.model_kernel()
    assert native is not None
    losses, ok = native(O, A, R, O1)
    assert losses.shape == (4, 2) and ok.dtype == torch.bool and bool(ok.all())
    for i in range(4):
        dl, rl = ref.model_step(O[i], A[i], R[i], O1[i])
        assert float(losses[i, 0]) == pytest.approx(dl, abs=1e-13)
        assert float(losses[i, 1]) == pytest.approx(rl, abs=1e-13)
    for mine, theirs in [(ag.dynamics, ref.dynamics), (ag.reward_model, ref.reward_model)]:
        for p, q in zip(mine.parameters(), theirs.parameters()):
            torch.testing.assert_close(p.detach(), q.detach(), rtol=0, atol=1e-12)
    assert float(ag.model_opt.state[ag.flat["dynamics"].param]["step"]) == 5


@pytest.mark.parametrize("model", ["lnn", "dnn", "dlnn"])
def test_clipping_and_a_skipped_batch_as_the_per_batch_path(model):
    """Clipping active on every batch (max norm 1e-3), and a batch with a NaN observation in the
    middle: the kernel reports it not ok, leaves the parameters and the step count as they were,
    and goes on; everything equals the torch backend's plain steps to 1e-12."""
    a, b = agent(model, grad_clip=1e-3), agent(model, grad_clip=1e-3, backend="torch")
    need_native(a)
    first_step(a, b)
    O, A, R, O1 = batches(a, 5)
    O = O.clone()
    O[2, 7, 0] = float("nan")
    losses, ok = a.backend.model_kernel()(O, A, R, O1)
    assert ok.tolist() == [True, True, False, True, True]
    for i in range(5):
        dl, rl, good = step(b)(O[i], A[i], R[i], O1[i])
        assert bool(good) == bool(ok[i])
        if good:
            assert float(losses[i, 0]) == pytest.approx(float(dl), abs=1e-13)
            assert float(losses[i, 1]) == pytest.approx(float(rl), abs=1e-13)
    assert not torch.isfinite(losses[2, 0])
    # clipped: the gradients' norms are at most 1e-3 (unclipped they are far larger)
    assert float(a.flat["dynamics"].param.grad.norm()) <= 1e-3 * (1 + 1e-9)
    assert float(a.flat["reward_model"].param.grad.norm()) <= 1e-3 * (1 + 1e-9)
    assert float(a.model_opt.state[a.flat["dynamics"].param]["step"]) == 1 + 4
    assert_states_close(state_of(a), state_of(b), 1e-12)


@pytest.mark.parametrize("model", ["lnn", "dnn"])
def test_float32_native_model_batches_agree_with_the_per_batch_path(model):
    """float32: three batches, against the per-batch path in float32 (same arithmetic but for
    the order of the norm's and loss's sums: within a few ulp of each quantity's scale)."""
    a, b = agent(model, dtype="float32"), agent(model, dtype="float32")
    need_native(a)
    first_step(a, b)
    O, A, R, O1 = batches(a, 3)
    losses, ok = a.backend.model_kernel()(O, A, R, O1)
    assert bool(ok.all())
    for i in range(3):
        dl, rl, _ = step(b)(O[i], A[i], R[i], O1[i])
        assert float(losses[i, 0]) == pytest.approx(float(dl), rel=1e-5)
        assert float(losses[i, 1]) == pytest.approx(float(rl), rel=1e-5)
    assert_states_close(state_of(a), state_of(b), 2e-5)


def test_two_threads_split_the_lnn_batch_and_agree_with_one():
    """With 2 torch threads the LNN's rows run as two chunks in parallel: the same numbers as one
    thread, to rounding (float64, 1e-12)."""
    a, b = agent("lnn"), agent("lnn")
    need_native(a)
    from physmbrl.backends.native.build import load_extension

    first_step(a, b)
    O, A, R, O1 = batches(a, 3)
    a.backend.model_kernel()(O, A, R, O1)
    try:
        torch.set_num_threads(2)
        if torch.get_num_threads() != 2 or load_extension().row_chunks(64) != 2:
            pytest.skip("no two-thread chunks here")
        b.backend.model_kernel()(O, A, R, O1)
    finally:
        torch.set_num_threads(1)
    assert_states_close(state_of(a), state_of(b), 1e-12)


@pytest.mark.parametrize("model", ["lnn", "dnn"])
def test_learn_model_runs_the_kernel_and_gives_the_per_batch_numbers(model):
    """learn_model takes the native kernel after its first batch and gives the torch backend's
    losses, parameters and optimiser state (float64, over 6 batches: the L1 loss's sign makes
    longer runs drift apart from rounding alone)."""
    a, b = agent(model), agent(model, backend="torch")
    need_native(a)
    calls = count_chunks(a.backend, "model_kernel")
    ma, mb = a.learn_model(6, chunk=4), b.learn_model(6, chunk=4)
    assert calls == [3, 2]  # chunk 1: one per-batch step (creates the state), then 3; chunk 2: 2
    assert ma["skipped_model_batches"] == mb["skipped_model_batches"] == 0
    assert ma["dynamics_loss"] == pytest.approx(mb["dynamics_loss"], rel=1e-12)
    assert ma["reward_loss"] == pytest.approx(mb["reward_loss"], rel=1e-12)
    assert_states_close(state_of(a), state_of(b), 1e-12)


def test_models_without_a_learning_kernel_take_the_per_batch_path():
    ag = agent("dlnn", urdf="pendulum_damped")
    ag.dynamics.accelerator.whole_step = False  # the DLNN's composed autograd path
    first_step(ag)
    assert ag.backend.dynamics_learning_kernel() is None and ag.backend.model_kernel() is None
    m = ag.learn_model(2)
    assert m["skipped_model_batches"] == 0 and float(ag.model_opt.state[ag.flat["dynamics"].param]["step"]) == 3
    lnn = agent("lnn")
    first_step(lnn)
    lnn.backend.model_chunks = False
    assert lnn.backend.model_kernel() is None


def test_the_kernel_rejects_bad_input_with_a_clear_message():
    ag = agent("lnn")
    need_native(ag)
    first_step(ag)
    O, A, R, O1 = batches(ag, 2)
    native = ag.backend.model_kernel()
    with pytest.raises(RuntimeError, match=r"action must be \[2, 64, 1\], got \[2, 64, 0\]"):
        native(O, A[:, :, :0], R, O1)
    with pytest.raises(RuntimeError, match="obs must be"):
        native(O[..., :3], A, R, O1)
    with pytest.raises(RuntimeError, match="dtype"):
        native(O, A, R.float(), O1)
    # a gradient that is not a view of the network's flat buffer would be skipped by the clipping
    kernel = ag.backend.dynamics_learning_kernel()
    rparams = list(ag.reward_model.net.parameters())
    fd, fr = ag.flat["dynamics"], ag.flat["reward_model"]
    sd, sr = (ag.model_opt.state[f.param] for f in (fd, fr))
    opt = [[f.param.detach(), f.param.grad, s["exp_avg"], s["exp_avg_sq"]] for f, s in ((fd, sd), (fr, sr))]
    stray = [torch.zeros_like(p) for p in rparams]
    with pytest.raises(RuntimeError, match="not a view of the network's flat gradient buffer"):
        kernel(rparams, stray, O, A, R, O1, *opt, sd["step"], sr["step"], [3e-4, 0.9, 0.999, 1e-8, 0.01, 100.0])
    with pytest.raises(RuntimeError, match="hyperparameters out of range"):
        kernel(rparams, [p.grad for p in rparams], O, A, R, O1, *opt, sd["step"], sr["step"],
               [3e-4, 1.5, 0.999, 1e-8, 0.01, 100.0])


def test_learn_model_counts_the_batches_the_kernel_skipped():
    """The agent's bookkeeping of the native chunks: skipped batches counted (per call and in
    total) and the reported means are those of the kernel's losses over the applied batches."""
    ag = agent("dnn")
    need_native(ag)
    first_step(ag)
    real = ag.backend.model_kernel
    seen = []

    def flaky():
        f = real()

        def g(*t):
            L, ok = f(*t)
            ok[0] = False
            seen.append(L.clone())
            return L, ok
        return g
    ag.backend.model_kernel = flaky
    before = ag.skipped_model_total
    m = ag.learn_model(7, chunk=3)  # chunks of 3, 3, 1: three kernel calls
    assert m["skipped_model_batches"] == 3 and ag.skipped_model_total == before + 3
    L = torch.cat(seen)
    assert len(L) == 7
    applied = L[[1, 2, 4, 5]]  # the first batch of each chunk was marked skipped
    assert m["dynamics_loss"] == pytest.approx(float(applied[:, 0].mean()), rel=1e-12)
    assert m["reward_loss"] == pytest.approx(float(applied[:, 1].mean()), rel=1e-12)
