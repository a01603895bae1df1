"""The native kernel (physmbrl/backends/native/kernel.cpp) beyond the numbers its callers check elsewhere
(test_lnn.py: against the pure-torch kernel and the generic jvp path; test_dynamics_interface.py
and test_mbrl.py: its direct calls against the step-by-step autograd versions):

- a call dispatches no ATen op but the allocations of the tensors it returns (torch.profiler),
  so that a regression to per-op tensors inside the kernel fails;
- its matrix products give the same numbers through BLAS directly and through the ATen
  fallback (the path of torch builds that do not export BLAS);
- the imagined rollouts' actor gradients (LNN and DNN) against central differences (float64);
- the DNN's native rollout against the generic autograd loop, with log stds clamped at both
  bounds and saturated actions (tanh(.) = +-1 exactly, the clip's boundary, where its gradient
  passes; an imagined action is a tanh, so it never lies beyond the clip range): float64 to
  1e-10; float32 as close to a float64 reference as the generic float32 loop is;
- the native L1 loss gradient of a ReLU MLP (model learning of the DNN and the reward model)
  against the torch ops it replaces;
- with two torch threads, the step and the rollouts split their batch into two row chunks run in
  parallel: the same numbers as one thread up to summation order, and reproducible bit for bit.
"""

import copy
import os
import sys
import threading
from collections import Counter

import numpy as np
import pytest
import torch
from torch.profiler import ProfilerActivity, profile

from accelerated import kernel_handle
from conftest import load
from physmbrl.agents.mbrl import Actor
from physmbrl.models import DNN, mlp
from physmbrl.models.lnn import LNN
from physmbrl.backends import accelerate
from physmbrl.backends.native import dynamics
from physmbrl.backends.native.build import build_error, load_extension
from physmbrl.backends.native.nodes import NativeImagination, NativeMLPImagination, mlp_l1_backward
from physmbrl.models.mlp import relu_mlp_l1_backward
from physmbrl.tasks import SwingUpTask

torch.set_num_threads(1)
DT = torch.float64


def need_native():
    ext = load_extension()
    if ext is None:
        pytest.skip(f"no native kernel here: {build_error()}")
    return ext


def observations(s, B, dtype=DT, seed=0):
    rng = np.random.default_rng(seed)
    q, v = rng.uniform(-3, 3, (B, s.n)), rng.uniform(-3, 3, (B, s.n))
    return torch.as_tensor(SwingUpTask(s).observation(q, v), dtype=dtype)


def aten_ops(fn) -> Counter:
    fn()  # once before: lazy initialisation is not the call's
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    return Counter(e.name for e in prof.events() if e.name.startswith("aten::"))


class Calls:
    """Each kernel function pair (forward + backward) on one acrobot LNN / DNN and an actor at the
    agent's sizes (batch 64, horizon 16, actor 256 x 256), with the number of tensors it returns."""

    def __init__(self, ext, dtype, B=64, T=16):
        s = load("acrobot")
        torch.manual_seed(0)
        self.ext, self.lnn, self.dnn = ext, accelerate(LNN(s, dtype=dtype), required=True), DNN(s, dtype=dtype)
        _, self.cfg = kernel_handle(self.lnn)
        self.prm, self.dprm = self.lnn.step_params(), list(self.dnn.net.parameters())
        self.aprm = list(Actor(self.lnn.obs_dim, s.n_actuators, (256, 256), dtype).net.parameters())
        g = torch.Generator().manual_seed(1)
        od, m = self.lnn.obs_dim, s.n_actuators
        self.obs = observations(s, B, dtype)
        self.q, self.v = torch.randn(B, s.n, generator=g, dtype=dtype), torch.randn(B, s.n, generator=g, dtype=dtype)
        self.act = torch.rand(B, m, generator=g, dtype=dtype) * 3 - 1.5
        self.eps = torch.randn(T, B, m, generator=g, dtype=dtype)
        self.g_obs = torch.randn(B, od, generator=g, dtype=dtype)
        self.g_q = torch.randn(B, s.n, generator=g, dtype=dtype)
        self.gS = torch.randn(T + 1, B, od, generator=g, dtype=dtype)
        self.glogp = torch.randn(T, B, generator=g, dtype=dtype)
        n_grads = len(self.prm) - 1  # the V-net's output bias gets none
        self.outputs = {"acceleration": 1 + 3 + n_grads, "step": 1 + 2 + n_grads,
                        "imagine": 2 + len(self.aprm), "mlp_imagine": 2 + len(self.aprm)}

    def acceleration(self):
        e = self.ext
        qdd, sv = e.forward(self.cfg, self.q, self.v, self.q, self.prm)
        return [qdd, *e.backward(self.cfg, self.g_q, sv, self.prm, True)]

    def step(self):
        e, a2t, dt = self.ext, self.lnn.action_to_torque, self.lnn.dt
        y, sv = e.step_forward(self.cfg, self.obs, self.act, a2t, dt, self.prm)
        return [y, *e.step_backward(self.cfg, self.g_obs, sv, a2t, dt, self.prm, True)]

    def imagine(self):
        e, a2t, dt = self.ext, self.lnn.action_to_torque, self.lnn.dt
        S, logp, sv = e.imagine_forward(self.cfg, self.obs, self.eps, a2t, dt, self.aprm, self.prm, -20.0, 2.0)
        return [S, logp, *e.imagine_backward(self.cfg, self.gS, self.glogp, sv, self.eps, a2t, dt, self.aprm,
                                             self.prm, -20.0, 2.0)]

    def mlp_imagine(self):
        e, scale = self.ext, self.dnn.action_scale
        S, logp, sv = e.mlp_imagine_forward(self.obs, self.eps, scale, self.aprm, self.dprm, -20.0, 2.0)
        return [S, logp, *e.mlp_imagine_backward(self.gS, self.glogp, sv, self.eps, scale, self.aprm, self.dprm,
                                                 -20.0, 2.0)]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_kernel_calls_dispatch_only_the_allocations_of_their_outputs(dtype):
    ext = need_native()
    if not ext.direct_blas():
        pytest.skip("this torch build exports no BLAS: the products go through ATen")
    calls = Calls(ext, dtype)
    for name, n_out in calls.outputs.items():
        fn = getattr(calls, name)
        assert sum(r is not None for r in fn()) == n_out
        ops = aten_ops(fn)
        assert set(ops) <= {"aten::empty"} and sum(ops.values()) <= n_out, (name, ops)


def test_the_kernel_records_its_products_for_the_floor_benchmark():
    """benchmarks/batch_floor.py replays every matrix product of a batch; the kernel's own are
    BLAS calls the profiler does not see, so the kernel records their shapes on request."""
    ext = need_native()
    if not ext.direct_blas():
        pytest.skip("this torch build exports no BLAS: the products go through ATen")
    calls = Calls(ext, DT, B=16, T=4)
    ext.record_products(True)
    calls.step()
    first = ext.record_products(True)  # returns what was recorded, starts afresh
    calls.step()
    assert ext.record_products(False) == first and ext.record_products(False) == []
    K = len(calls.lnn.hidden)  # per acceleration 4K + 2 products forward, 8K + 4 backward with weight gradients
    assert len(first) == 2 * (4 * K + 2) + 2 * (8 * K + 4)
    assert all(len(p) == 3 and min(p) > 0 for p in first) and [16, 64, 4] in first  # x W_0^T of the L-net


def test_aten_fallback_of_the_products_gives_the_same_numbers():
    ext = need_native()
    calls = Calls(ext, DT, B=16, T=4)
    out = {}
    try:
        for direct in (True, False):
            ext.use_direct_blas(direct)
            out[direct] = {name: getattr(calls, name)() for name in calls.outputs}
        assert aten_ops(calls.step)["aten::mm"] > 10  # the switch switches
    finally:
        ext.use_direct_blas(True)
    for name in calls.outputs:
        for a, b in zip(out[True][name], out[False][name]):
            assert (a is None) == (b is None)
            if a is not None:
                assert float((a - b).abs().max()) <= 1e-13 * max(1.0, float(b.abs().max())), name


def test_backward_rejects_intermediates_of_other_shapes():
    """A backward re-derives its buffer layout from the parameters: other shapes than the
    forward's raise instead of reading the buffer wrongly."""
    ext = need_native()
    calls = Calls(ext, DT, B=8, T=2)
    other = LNN(load("acrobot"), hidden=(32, 32)).step_params()
    a2t, dt = calls.lnn.action_to_torque, calls.lnn.dt
    y, sv = ext.step_forward(calls.cfg, calls.obs, calls.act, a2t, dt, calls.prm)
    with pytest.raises(RuntimeError, match="other parameter shapes"):
        ext.step_backward(calls.cfg, calls.g_obs, sv, a2t, dt, other, True)
    with pytest.raises(RuntimeError, match="another kernel function"):
        ext.backward(calls.cfg, calls.g_q, sv, calls.prm, True)
    ext.step_backward(calls.cfg, calls.g_obs, sv, a2t, dt, calls.prm, True)  # the right ones still work


def gentle_actor(obs_dim, m):
    """Log stds inside their clamp range, actions far from saturation: a smooth rollout for
    finite differences (ReLU kinks aside, which the small steps do not cross here)."""
    torch.manual_seed(2)
    actor = Actor(obs_dim, m, (8, 8), DT)
    with torch.no_grad():
        actor.net[-1].weight.mul_(0.5)
        actor.net[-1].bias[m:] = -1.0
    return actor


@pytest.mark.parametrize("model_kind", ["lnn", "dnn"])
def test_imagination_actor_gradient_matches_finite_differences(model_kind):
    """Every actor-parameter gradient entry of a random projection of (states, log pi) against
    its central difference (the nodes free their intermediates in their one backward, so not
    torch.autograd.gradcheck, which differentiates one graph many times)."""
    ext = need_native()
    s = load("acrobot")
    torch.manual_seed(0)
    if model_kind == "lnn":
        model = accelerate(LNN(s, hidden=(8, 8)), required=True)
        _, cfg = kernel_handle(model)
        head = (ext, cfg, model.action_to_torque, model.dt, model.step_params())
        node = NativeImagination
    else:
        model = DNN(s, hidden=(8, 8))
        head = (ext, model.action_scale, list(model.net.parameters()))
        node = NativeMLPImagination
    model.requires_grad_(False)
    actor = gentle_actor(model.obs_dim, s.n_actuators)
    s0 = observations(s, 4, seed=3)
    g = torch.Generator().manual_seed(4)
    eps = torch.randn(3, 4, s.n_actuators, generator=g, dtype=DT)
    w, wl = torch.randn(4, 4, model.obs_dim, generator=g, dtype=DT), torch.randn(3, 4, generator=g, dtype=DT)

    def loss(params):
        S, logp = node.apply(*head, actor.log_std_min, actor.log_std_max, s0, eps, *params)
        return (S * w).sum() + (logp * wl).sum(), S

    params = [p.detach().clone().requires_grad_() for p in actor.net.parameters()]
    value, S = loss(params)
    assert torch.equal(S[0], s0) and float((S[1:] - S[:-1]).detach().abs().max()) > 1e-3  # the rollout moves
    grads = torch.autograd.grad(value, params)
    h = 1e-6
    with torch.no_grad():
        for p, gp in zip(params, grads):
            fd = torch.empty_like(p)
            for i in range(p.numel()):
                x = p.view(-1)[i].item()
                p.view(-1)[i] = x + h
                up = loss(params)[0]
                p.view(-1)[i] = x - h
                down = loss(params)[0]
                p.view(-1)[i] = x
                fd.view(-1)[i] = (up - down) / (2 * h)
            assert torch.allclose(gp, fd, rtol=1e-6, atol=1e-7), float((gp - fd).abs().max())
    assert all(float(gp.abs().max()) > 1e-3 for gp in grads)


def spread_actor(obs_dim, m, dtype):
    """Log stds below -20 and above 2 for some rows, means large enough that some actions are
    exactly +-1 in float32 and float64 (|mean + std eps| > 20)."""
    torch.manual_seed(1)
    actor = Actor(obs_dim, m, (32, 32), dtype)
    with torch.no_grad():
        actor.net[-1].weight[m:] *= 100.0
        actor.net[-1].bias[m:] -= 9.0
        actor.net[-1].weight[:m] *= 100.0
    return actor


def rollout_and_grads(model, actor, s0, eps, w, wl, direct):
    actor.zero_grad(set_to_none=True)
    S, logp = dynamics.imagine(model, actor, s0, eps, direct)
    assert ("NativeMLPImagination" in type(S.grad_fn).__name__) == direct
    ((S * w).sum() + (logp * wl).sum()).backward()
    return [S.detach(), logp.detach()] + [p.grad.clone() for p in actor.parameters()]


def dnn_case(dtype):
    s = load("cart3pole")
    torch.manual_seed(0)
    model = DNN(s, dtype=dtype).requires_grad_(False)
    s0 = observations(s, 32, dtype, seed=4)
    actor = spread_actor(s0.shape[1], s.n_actuators, dtype)
    g = torch.Generator().manual_seed(5)
    eps = torch.randn(6, 32, s.n_actuators, generator=g, dtype=dtype)
    w = torch.randn(7, 32, s0.shape[1], generator=g, dtype=dtype)
    wl = torch.randn(6, 32, generator=g, dtype=dtype)
    with torch.no_grad():  # the setup reaches both clamp bounds and saturation
        raw = actor.net(s0)[:, s.n_actuators:]
        a = actor.sample(s0, eps[0])[0]
    assert bool((raw < -20).any()) and bool((raw > 2).any()) and bool(((raw > -20) & (raw < 2)).any())
    assert bool((a.abs() == 1).any()) and bool((a.abs() < 0.9).any())
    return model, actor, s0, eps, w, wl


def test_dnn_native_imagination_equals_the_autograd_loop_float64():
    need_native()
    model, actor, s0, eps, w, wl = dnn_case(DT)
    mine = rollout_and_grads(model, actor, s0, eps, w, wl, True)
    ref = rollout_and_grads(model, actor, s0, eps, w, wl, False)
    for a, b in zip(mine, ref):
        assert float((a - b).abs().max()) <= 1e-10 * max(1.0, float(b.abs().max()))
    assert all(float(g.abs().max()) > 0 for g in mine[2:])


def test_dnn_native_imagination_float32_is_as_accurate_as_the_autograd_loop():
    """float32 rounding differs between the two (summation order of the products and of the
    gradient over the steps), so neither is the reference: the float64 rollout of the same
    weights is.  The native float32 result is at most twice as far from it as the autograd float32
    loop's, plus 8 float32 ulps of the quantity's scale."""
    need_native()
    model, actor, s0, eps, w, wl = dnn_case(DT)
    ref = rollout_and_grads(model, actor, s0, eps, w, wl, False)
    m32, a32 = copy.deepcopy(model).float(), copy.deepcopy(actor).float()
    args = (s0.float(), eps.float(), w.float(), wl.float())
    mine = rollout_and_grads(m32, a32, *args, True)
    theirs = rollout_and_grads(m32, a32, *args, False)
    ulp = torch.finfo(torch.float32).eps
    for x, y, r in zip(mine, theirs, ref):
        scale = max(1.0, float(r.abs().max()))
        err_native, err_autograd = float((x.double() - r).abs().max()), float((y.double() - r).abs().max())
        assert err_native <= 2 * err_autograd + 8 * ulp * scale, (err_native, err_autograd, scale)


def test_dnn_imagination_uses_the_kernel_only_where_it_applies():
    need_native()
    s = load("acrobot")
    model = DNN(s)
    s0 = observations(s, 8)
    actor = Actor(s0.shape[1], s.n_actuators, (16, 16), DT)
    eps = torch.zeros(2, 8, s.n_actuators, dtype=DT)

    def native(actor, s0, direct=True):
        S, _ = dynamics.imagine(model, actor, s0, eps, direct)
        assert S.shape == (3, 8, s0.shape[1])
        return "NativeMLPImagination" in type(S.grad_fn).__name__
    assert not native(actor, s0)  # the model trains (model learning)
    model.requires_grad_(False)
    assert native(actor, s0)
    assert not native(actor, s0.clone().requires_grad_())
    assert not native(actor, s0, direct=False)
    tanh_actor = copy.deepcopy(actor)
    tanh_actor.net[1] = torch.nn.Tanh()
    assert not native(tanh_actor, s0)


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-14), (torch.float32, 1e-6)])
def test_relu_mlp_l1_backward_native_equals_the_torch_ops(dtype, tol):
    """Loss and gradients of both paths, written in place into .grad views of one flat buffer
    (as the agent holds them), overwriting; the native call dispatches one ATen op (its loss).
    float32: the same float32 products; the sums (loss, bias gradients) in another order."""
    ext = need_native()
    torch.manual_seed(1)
    net = mlp(9, (64, 32), 5, dtype=dtype)
    x, y = torch.randn(64, 9, dtype=dtype), torch.randn(64, 5, dtype=dtype)
    params = list(net.parameters())
    flat = torch.full((sum(p.numel() for p in params),), 7.0, dtype=dtype)
    views, o = [], 0
    for p in params:
        p.grad = flat[o:o + p.numel()].view_as(p)
        views.append(p.grad)
        o += p.numel()
    out = {}
    for native in (False, True):
        loss = (mlp_l1_backward if native else relu_mlp_l1_backward)(net, x, y)
        assert all(p.grad is v for p, v in zip(params, views))
        out[native] = [loss] + [p.grad.clone() for p in params]
        flat.fill_(7.0)
    for a, b in zip(out[True], out[False]):
        assert float((a - b).abs().max()) <= tol * max(1.0, float(b.abs().max()))
    assert all(float(g.abs().max()) > 0 for g in out[True][1:])
    if ext.direct_blas():
        ops = aten_ops(lambda: mlp_l1_backward(net, x, y))
        assert ops == Counter({"aten::empty": 1}), ops
    net.zero_grad(set_to_none=True)  # missing .grad tensors are created
    mlp_l1_backward(net, x, y)
    for p, g in zip(params, out[False][1:]):
        assert float((p.grad - g).abs().max()) <= tol * max(1.0, float(g.abs().max()))


def parallel_build():
    """Skip where the kernel cannot run its row chunks in parallel (an OpenMP runtime without
    GOMP_parallel); on Linux with an OpenMP torch (libgomp) it must."""
    ext = need_native()
    if sys.platform.startswith("linux") and torch.backends.openmp.is_available():
        assert ext.parallel_chunks()
    if not ext.parallel_chunks():
        pytest.skip("this build runs row chunks serially")


def worker_cpu_seconds() -> float:
    """CPU time of this process's threads but the calling one (Linux)."""
    me, total = threading.get_native_id(), 0
    for tid in os.listdir("/proc/self/task"):
        if int(tid) != me:
            with open(f"/proc/self/task/{tid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            total += int(fields[11]) + int(fields[12])
    return total / os.sysconf("SC_CLK_TCK")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_two_threads_run_the_chunks_on_torchs_pool_without_extra_threads():
    """The second chunk runs on another thread (it spends CPU time), one of torch's OpenMP pool:
    no thread is created by the calls (MKL starts no nested team inside a chunk)."""
    ext = need_native()
    parallel_build()
    calls = Calls(ext, DT)
    try:
        torch.set_num_threads(2)
        if torch.get_num_threads() != 2:
            pytest.skip("torch cannot use 2 threads here")
        a = torch.randn(512, 512, dtype=DT)
        (a @ a).sum()  # torch's pool is up
        n_threads, cpu = len(os.listdir("/proc/self/task")), worker_cpu_seconds()
        for _ in range(20):
            calls.imagine()
        assert len(os.listdir("/proc/self/task")) == n_threads
        assert worker_cpu_seconds() - cpu > 0.02  # of ~0.1 s per call
    finally:
        torch.set_num_threads(1)


@pytest.mark.parametrize("B", [64, 47])
@pytest.mark.parametrize("name", ["step", "imagine", "mlp_imagine"])
def test_two_threads_split_the_batch_and_agree_with_one(name, B):
    """With 2 torch threads the LNN step and the rollouts (LNN, DNN) run their batch as 2 row
    chunks in parallel (47 rows: 24 + 23), each chunk's parameter gradients summed after:
    outputs and gradients equal the single-threaded ones up to rounding (float64, 1e-12 of
    each quantity's scale), and a second 2-thread call gives the same bits (fixed chunks, fixed
    summation order).  One thread: one chunk (the single-threaded code)."""
    ext = need_native()
    parallel_build()
    calls = Calls(ext, DT, B=B)
    assert torch.get_num_threads() == 1 and ext.row_chunks(B) == 1
    one = getattr(calls, name)()
    try:
        torch.set_num_threads(2)
        if torch.get_num_threads() != 2:
            pytest.skip("torch cannot use 2 threads here")
        assert ext.row_chunks(B) == 2 and ext.row_chunks(31) == 1  # at least 16 rows a chunk
        two = getattr(calls, name)()
        again = getattr(calls, name)()
    finally:
        torch.set_num_threads(1)
    assert len(one) == len(two) == len(again) == calls.outputs[name] + (name == "step")  # the V-net's output bias: None
    for a, b, c in zip(one, two, again):
        assert (a is None) == (b is None) == (c is None)
        if a is None:
            continue
        assert torch.equal(b, c)
        assert float((a - b).abs().max()) <= 1e-12 * max(1.0, float(a.abs().max())), name
    assert all(float(g.abs().max()) > 0 for g in one[2:] if g is not None)


@pytest.mark.parametrize("name", ["step", "imagine", "mlp_imagine"])
def test_two_thread_float32_calls_are_reproducible(name):
    """float32 with 2 threads: the same bits call after call, and finite."""
    ext = need_native()
    parallel_build()
    calls = Calls(ext, torch.float32)
    try:
        torch.set_num_threads(2)
        if torch.get_num_threads() != 2:
            pytest.skip("torch cannot use 2 threads here")
        assert ext.row_chunks(64) == 2
        first, second = getattr(calls, name)(), getattr(calls, name)()
    finally:
        torch.set_num_threads(1)
    for a, b in zip(first, second):
        assert (a is None) == (b is None)
        if a is not None:
            assert torch.equal(a, b) and bool(torch.isfinite(a).all())


def test_a_backward_uses_its_forwards_chunks():
    """The intermediates record the forward's chunking: a backward after the thread count changed
    reads them right (the same gradients as a backward on the forward's thread count)."""
    ext = need_native()
    parallel_build()
    calls = Calls(ext, DT)
    e, a2t, dt = ext, calls.lnn.action_to_torque, calls.lnn.dt
    try:
        torch.set_num_threads(2)
        if torch.get_num_threads() != 2:
            pytest.skip("torch cannot use 2 threads here")
        y, sv = e.step_forward(calls.cfg, calls.obs, calls.act, a2t, dt, calls.prm)
        ref = e.step_backward(calls.cfg, calls.g_obs, sv, a2t, dt, calls.prm, True)
        y, sv = e.step_forward(calls.cfg, calls.obs, calls.act, a2t, dt, calls.prm)
        S, logp, isv = e.imagine_forward(calls.cfg, calls.obs, calls.eps, a2t, dt, calls.aprm, calls.prm, -20.0, 2.0)
        iref = e.imagine_backward(calls.cfg, calls.gS, calls.glogp, isv, calls.eps, a2t, dt, calls.aprm, calls.prm,
                                  -20.0, 2.0)
        S, logp, isv = e.imagine_forward(calls.cfg, calls.obs, calls.eps, a2t, dt, calls.aprm, calls.prm, -20.0, 2.0)
    finally:
        torch.set_num_threads(1)
    got = e.step_backward(calls.cfg, calls.g_obs, sv, a2t, dt, calls.prm, True)
    igot = e.imagine_backward(calls.cfg, calls.gS, calls.glogp, isv, calls.eps, a2t, dt, calls.aprm, calls.prm,
                              -20.0, 2.0)
    for a, b in zip(list(ref) + list(iref), list(got) + list(igot)):
        assert (a is None) == (b is None)
        if a is not None:
            assert torch.equal(a, b)
