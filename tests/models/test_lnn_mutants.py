"""LNN behaviour the mutation run of physmbrl/models/lnn/* found unguarded
(benchmarks/results/mutation/lnn_triage.md): options and their validation, leading
dimensions, dtype conversion, routing to the native / pure-torch / generic paths, the
joint-count limit of the native kernel, prismatic-only systems, user-supplied L or V alone,
and the native kernel's build/load logic (cache directory, PHYSMBRL_NATIVE, the cached
error, the first error line of a failed build), the latter with torch's extension loader
replaced by a stub so that nothing is compiled.

References: the true L(q), V(q) of the cart-pole (textbook closed form, as in test_lnn.py),
Pinocchio's ABA, torch.func.grad and the generic jvp path.
"""

import copy
import hashlib
import os
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.utils.cpp_extension

from conftest import load
from closed_forms import cartpole_M_V
from accelerated import kernel_handle
from physmbrl.backends import accelerate
from physmbrl.errors import CompilationError
from physmbrl.backends.native import build as native
from physmbrl.backends.native import dynamics
from physmbrl.backends.native.build import build_error, cache_root, load_extension, native_disabled
from physmbrl.models.lnn import LNN, acceleration_generic
from physmbrl.tasks import SwingUpTask

torch.set_num_threads(1)
DT = torch.float64
G = 9.8
m, l, r = 0.1, 1.0, 0.5
I = m * l**2 / 12.0
MC = 1.0


def cartpole_L(q):  # the true cart-pole, from test_lnn's textbook closed form
    return torch.linalg.cholesky(cartpole_M_V(q)[0])


def cartpole_V(q):
    return cartpole_M_V(q)[1]


def native_available():
    return load_extension() is not None


def need_native():
    if not native_available():
        pytest.skip(f"no native kernel here: {build_error()}")


def states(s, B, seed=0):
    rng = np.random.default_rng(seed)
    q, v = rng.uniform(-3, 3, (B, s.n)), rng.uniform(-3, 3, (B, s.n))
    a = rng.uniform(-1.5, 1.5, (B, s.n_actuators))
    return q, v, a


def chain_urdf(tmp_path, n, kind="revolute"):
    """n links in a chain, joint k of ``kind`` (axis y for revolute, x/z alternating for prismatic)."""
    links = ['<link name="world"/>']
    joints = []
    for k in range(n):
        links.append(f'<link name="l{k}"><inertial><origin xyz="0 0 0.25"/><mass value="0.1"/>'
                     f'<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>')
        parent = "world" if k == 0 else f"l{k - 1}"
        axis = "0 1 0" if kind == "revolute" else ("1 0 0" if k % 2 == 0 else "0 0 1")
        lim = "-3.2" if kind == "revolute" else "-1"
        joints.append(f'<joint name="j{k}" type="{kind}"><parent link="{parent}"/><child link="l{k}"/>'
                      f'<origin xyz="0 0 {0.0 if k == 0 else 0.5}"/><axis xyz="{axis}"/>'
                      f'<limit lower="{lim}" upper="{lim[1:]}" effort="1.0" velocity="100"/></joint>')
    p = tmp_path / f"chain_{kind}_{n}.urdf"
    p.write_text(f'<?xml version="1.0"?><robot name="chain">{"".join(links)}{"".join(joints)}</robot>')
    return str(p)


# -- constructor options and their messages -----------------------------------------------
def test_constructor_rejects_bad_options_with_clear_messages():
    s = load("cartpole")
    with pytest.raises(TypeError, match=r"LNN got unexpected options: \['bogus', 'hiden'\]"):
        LNN(s, hiden=(8,), bogus=1)
    with pytest.raises(ValueError, match=r"derivatives='autograd' was removed: 'fast' \(default\) is the closed "
                                         r"form with its hand-derived backward, 'generic' the torch.func.jvp path"):
        LNN(s, derivatives="autograd")
    with pytest.raises(ValueError, match=r"derivatives must be one of \('fast', 'generic'\), got 'AUTOGRAD'"):
        LNN(s, derivatives="AUTOGRAD")
    with pytest.raises(TypeError, match=r"LNN got unexpected options: \['kernel'\]"):
        LNN(s, kernel="native")  # the backend gives a model its fast forward: physmbrl.backends.accelerate
    with pytest.raises(ValueError, match=r"backend must be one of native, torch, got 'cuda'"):
        accelerate(LNN(s), "cuda")
    model = LNN(s, hidden=(8,))
    model.derivatives = "jvp"
    q = torch.zeros(2, 2, dtype=DT)
    with pytest.raises(ValueError, match=r"derivatives must be one of \('fast', 'generic'\), got 'jvp'"):
        model.acceleration(q, q, q)


def test_the_removed_compile_flag_is_an_unknown_option():
    """``compile=`` (deprecated and ignored for a release) is gone: an unknown option, named."""
    from physmbrl.models import make_dynamics_model

    s = load("cartpole")
    with pytest.raises(TypeError, match=r"^LNN got unexpected options: \['compile'\]$"):
        LNN(s, hidden=(8,), compile=True)
    with pytest.raises(TypeError, match="compile"):
        make_dynamics_model("lnn", s, hidden=(8,), compile=True)


def test_dt_option_gives_the_ralston_step_of_the_true_dynamics():
    """dt=h with the true cart-pole L, V: the step is Ralston's RK2 over h of Pinocchio's ABA."""
    s = load("cartpole")
    task = SwingUpTask(s)
    h = 0.013
    assert abs(h - s.dt) > 1e-3
    model = LNN(s, dt=h, l_net=cartpole_L, v_net=cartpole_V)
    assert model.dt == h and model.system is s
    assert LNN(s, hidden=(8,)).dt == s.dt
    q, v, a = states(s, 6)
    pred = model(torch.as_tensor(task.observation(q, v)), torch.as_tensor(a)).detach().numpy()
    for i in range(len(q)):
        tau = s.torques(a[i])
        k1 = s.acceleration(q[i], v[i], tau)
        q2, v2 = q[i] + 2 / 3 * h * v[i], v[i] + 2 / 3 * h * k1
        k2 = s.acceleration(q2, v2, tau)
        q1, v1 = q[i] + h * (0.25 * v[i] + 0.75 * v2), v[i] + h * (0.25 * k1 + 0.75 * k2)
        np.testing.assert_allclose(pred[i], task.observation(q1, v1), atol=1e-9, rtol=0)


def test_state_dict_holds_the_parameters_only_and_a_fresh_model_deep_copies():
    """The constant index maps are non-persistent buffers (checkpoints hold weights only); a
    model deep-copies before its first call (no native handle cached yet), accelerated or not."""
    s = load("cart3pole")
    for backend in ("torch", "native"):
        torch.manual_seed(0)
        model = accelerate(LNN(s, hidden=(8, 8)), backend)
        assert set(model.state_dict()) == {k for k, _ in model.named_parameters()}
        cp = copy.deepcopy(model)
        q, v, a = states(s, 4)
        obs = torch.as_tensor(SwingUpTask(s).observation(q, v))
        assert torch.equal(cp(obs, torch.as_tensor(a)), model(obs, torch.as_tensor(a)))


# -- which path runs ------------------------------------------------------------------------
def _node(t):
    return type(t.grad_fn).__name__


def test_each_kernel_choice_runs_its_kernel_and_generic_never_the_fast_path():
    s = load("acrobot")
    q, v, a = states(s, 5)
    obs = torch.as_tensor(SwingUpTask(s).observation(q, v))
    act = torch.as_tensor(a)
    qt, vt, tt = (torch.as_tensor(x) for x in (q, v, np.random.default_rng(1).normal(size=q.shape)))
    torch.manual_seed(0)
    tor = LNN(s, hidden=(8,))
    assert "FastAcceleration" in _node(tor.acceleration(qt, vt, tt))
    gen = LNN(s, hidden=(8,), derivatives="generic")
    assert "Native" not in _node(gen(obs, act)) and "FastAcceleration" not in _node(gen(obs, act))
    assert "Native" not in _node(gen.acceleration(qt, vt, tt))
    if native_available():
        nat = accelerate(LNN(s, hidden=(8,)), "native", required=True)
        assert "NativeAcceleration" in _node(nat.acceleration(qt, vt, tt))
        assert "NativeStep" in _node(nat(obs, act))
        h1, h2 = kernel_handle(nat), kernel_handle(nat)
        assert h1[1] is h2[1]  # the kernel's Config is built once per model
        assert LNN(s, hidden=(8,)).accelerator is None  # a model is plain torch until a backend accelerates it


def test_native_kernel_joint_limit(tmp_path):
    """The native kernel takes up to 16 joints; beyond, the model runs its own pure-torch code."""
    need_native()
    s16, s17 = load(chain_urdf(tmp_path, 16)), load(chain_urdf(tmp_path, 17))
    assert s16.n == 16 and s17.n == 17
    assert kernel_handle(accelerate(LNN(s16, hidden=(4,)), required=True)) is not None
    torch.manual_seed(0)
    big = accelerate(LNN(s17, hidden=(4,)), required=True)
    assert big.accelerator is None
    q, v, _ = states(s17, 2)
    q, v = torch.as_tensor(q), torch.as_tensor(v)
    tau = torch.zeros_like(q)
    fast = big.acceleration(q, v, tau)
    assert "FastAcceleration" in _node(fast)
    ref = acceleration_generic(big.cholesky_factor, big.potential, q, v, tau)
    assert float((fast - ref).abs().max().detach()) <= 1e-9 * float(ref.abs().max().detach())  # M is ill-conditioned here


# -- user-supplied L or V alone -------------------------------------------------------------
@pytest.mark.parametrize("which", ["l_net", "v_net"])
def test_one_custom_network_forces_the_generic_path(which):
    """Only l_net (true L, learned V) or only v_net (true V, learned L): the generic path, whose
    q'' equals the textbook formula with the same two functions; with the true L and true V
    potential_grad is the closed-form gravity force."""
    s = load("cartpole")
    torch.manual_seed(0)
    model = LNN(s, hidden=(8,), **{which: cartpole_L if which == "l_net" else cartpole_V})
    assert model.derivatives == "generic"
    q, v, _ = states(s, 6)
    q, v = torch.as_tensor(q), torch.as_tensor(v)
    tau = torch.as_tensor(np.random.default_rng(2).normal(size=q.shape))
    L_fn = cartpole_L if which == "l_net" else model.cholesky_factor
    V_fn = cartpole_V if which == "v_net" else model.potential
    ref = acceleration_generic(L_fn, V_fn, q, v, tau)
    assert torch.allclose(model.acceleration(q, v, tau), ref, atol=1e-12, rtol=0)
    if which == "v_net":  # dV/dq of V = m g r cos(theta): (0, -m g r sin(theta))
        gV = model.potential_grad(q)
        exp = torch.stack([torch.zeros_like(q[:, 0]), -m * G * r * torch.sin(q[:, 1])], -1)
        assert gV.shape == q.shape and torch.allclose(gV, exp, atol=1e-13, rtol=0)


def test_potential_grad_on_the_generic_path_matches_autograd():
    s = load("cart3pole")
    torch.manual_seed(0)
    model = LNN(s, hidden=(8, 8), derivatives="generic")
    q = torch.as_tensor(states(s, 7)[0])
    ref = torch.func.vmap(torch.func.grad(lambda qq: model.potential(qq[None])[0]))(q)
    gV = model.potential_grad(q)
    assert gV.shape == (7, s.n) and torch.allclose(gV, ref, atol=1e-12, rtol=0)


# -- shapes and dtypes ----------------------------------------------------------------------
@pytest.mark.parametrize("kernel", ["torch", "native"])
def test_acceleration_with_leading_dimensions(kernel):
    if kernel == "native":
        need_native()
    s = load("cart3pole")
    torch.manual_seed(0)
    model = accelerate(LNN(s, hidden=(8,)), kernel, required=True)
    q, v, _ = states(s, 12)
    tau = np.random.default_rng(3).normal(size=q.shape)
    q, v, tau = (torch.as_tensor(x) for x in (q, v, tau))
    out = model.acceleration(q.reshape(3, 4, -1), v.reshape(3, 4, -1), tau.reshape(3, 4, -1))
    assert out.shape == (3, 4, s.n)
    ref = acceleration_generic(model.cholesky_factor, model.potential, q, v, tau)
    assert torch.allclose(out.reshape(12, -1), ref, atol=1e-10, rtol=0)


@pytest.mark.parametrize("custom", [False, True])
def test_generic_path_with_leading_dimensions(custom):
    """(T, B, obs) through the generic path (no flattening there): row by row the 2-D result."""
    s = load("cartpole")
    torch.manual_seed(0)
    if custom:
        model = LNN(s, l_net=cartpole_L, v_net=cartpole_V)
    else:
        model = LNN(s, hidden=(8,), derivatives="generic")
    q, v, a = states(s, 6)
    obs, act = torch.as_tensor(SwingUpTask(s).observation(q, v)), torch.as_tensor(a)
    out = model(obs.reshape(2, 3, -1), act.reshape(2, 3, -1))
    assert out.shape == (2, 3, model.obs_dim)
    assert torch.allclose(out.reshape(6, -1), model(obs, act), atol=1e-13, rtol=0)
    qq = torch.as_tensor(q).reshape(2, 3, -1)
    assert model.potential(qq).shape == (2, 3)
    assert torch.allclose(model.potential(qq).reshape(6), model.potential(torch.as_tensor(q)), atol=0, rtol=0)


@pytest.mark.parametrize("backend", ["torch", "native"])
def test_float32_inputs_are_converted_to_the_model_dtype(backend):
    s = load("acrobot")
    torch.manual_seed(0)
    model = accelerate(LNN(s, hidden=(8,)), backend)
    q, v, a = states(s, 5)
    obs = torch.as_tensor(SwingUpTask(s).observation(q, v)).float()
    act = torch.as_tensor(a).float()
    out = model(obs, act)
    assert out.dtype == DT
    assert torch.equal(out, model(obs.double(), act.double()))


def test_prismatic_only_system(tmp_path):
    """No revolute joint (x(q) = q, a constant input Jacobian): dV/dq against autograd and the
    fast q'' against the generic path."""
    s = load(chain_urdf(tmp_path, 2, kind="prismatic"))
    assert s.n == 2 and len(s.revolute_idx) == 0
    torch.manual_seed(0)
    model = LNN(s, hidden=(8, 8))
    q, v, _ = states(s, 5)
    q, v = torch.as_tensor(q), torch.as_tensor(v)
    gV = model.potential_grad(q)
    ref = torch.func.vmap(torch.func.grad(lambda qq: model.potential(qq[None])[0]))(q)
    assert gV.shape == (5, 2) and torch.allclose(gV, ref, atol=1e-12, rtol=0)
    tau = torch.ones_like(q)
    ref = acceleration_generic(model.cholesky_factor, model.potential, q, v, tau)
    assert torch.allclose(model.acceleration(q, v, tau), ref, atol=1e-10, rtol=0)


# -- the native kernel's build and load (native.py), with the compiler stubbed out ----------
def test_cache_root_honours_physmbrl_cache(monkeypatch, tmp_path):
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    monkeypatch.delenv("PHYSMBRL_CACHE", raising=False)
    assert cache_root() == tmp_path / "home" / ".cache" / "physmbrl" / "torch_ext"
    monkeypatch.setenv("PHYSMBRL_CACHE", "~/elsewhere")
    assert cache_root() == tmp_path / "home" / "elsewhere" / "torch_ext"
    monkeypatch.setenv("PHYSMBRL_CACHE", str(tmp_path / "c"))
    assert cache_root() == tmp_path / "c" / "torch_ext"


@pytest.mark.parametrize("value,disabled", [("0", True), ("false", True), (" No ", True), ("OFF", True),
                                            ("False", True), ("1", False), ("yes", False), (None, False)])
def test_physmbrl_native_switch(monkeypatch, value, disabled):
    if value is None:
        monkeypatch.delenv("PHYSMBRL_NATIVE", raising=False)
    else:
        monkeypatch.setenv("PHYSMBRL_NATIVE", value)
    assert native_disabled() is disabled


def test_physmbrl_native_0_forces_the_torch_kernel(monkeypatch):
    monkeypatch.setattr(native, "_STATE", {})
    monkeypatch.setenv("PHYSMBRL_NATIVE", "0")
    assert load_extension() is None and build_error() is None
    with pytest.raises(CompilationError, match=r"^the native LNN kernel is disabled by PHYSMBRL_NATIVE=0$"):
        load_extension(required=True)
    s = load("acrobot")
    auto = accelerate(LNN(s, hidden=(8,)))
    assert auto.accelerator is None and dynamics.lnn_kernel(auto) is None
    q = torch.zeros(2, 2, dtype=DT)
    assert "FastAcceleration" in _node(auto.acceleration(q, q, q))
    with pytest.raises(CompilationError, match="disabled by PHYSMBRL_NATIVE=0"):
        accelerate(LNN(s, hidden=(8,)), "native", required=True)
    assert native._STATE == {}  # nothing was tried


def test_a_failed_build_is_remembered(monkeypatch):
    monkeypatch.setattr(native, "_STATE", {"error": "native LNN kernel unavailable (X: boom)"})
    monkeypatch.delenv("PHYSMBRL_NATIVE", raising=False)
    monkeypatch.setattr(torch.utils.cpp_extension, "load", lambda **kw: pytest.fail("no second build"))
    assert load_extension() is None
    assert build_error() == "native LNN kernel unavailable (X: boom)"
    with pytest.raises(CompilationError, match=r"^native LNN kernel unavailable \(X: boom\)$"):
        load_extension(required=True)
    s = load("acrobot")
    assert accelerate(LNN(s, hidden=(8,))).accelerator is None
    with pytest.raises(CompilationError, match="boom"):
        accelerate(LNN(s, hidden=(8,)), "native", required=True)
    sentinel = object()
    monkeypatch.setattr(native, "_STATE", {"module": sentinel})
    assert load_extension() is sentinel and build_error() is None  # a loaded module is reused


class FakeLoad:
    def __init__(self, result):
        self.result, self.calls = result, []

    def __call__(self, **kw):
        self.calls.append(kw)
        if isinstance(self.result, Exception):
            raise self.result
        return self.result


def _fresh_build_env(monkeypatch, tmp_path, result, bin_dir="/fake/ninja/bin"):
    monkeypatch.setattr(native, "_STATE", {})
    monkeypatch.delenv("PHYSMBRL_NATIVE", raising=False)
    monkeypatch.setenv("PHYSMBRL_CACHE", str(tmp_path / "deep" / "cache"))
    monkeypatch.setenv("PATH", "/usr/bin" + os.pathsep + "/bin")
    monkeypatch.setitem(sys.modules, "ninja", types.SimpleNamespace(BIN_DIR=bin_dir))
    fake = FakeLoad(result)
    monkeypatch.setattr(torch.utils.cpp_extension, "load", fake)
    return fake


def test_build_goes_to_the_keyed_cache_directory_and_is_loaded_once(monkeypatch, tmp_path, capsys):
    sentinel = object()
    fake = _fresh_build_env(monkeypatch, tmp_path, sentinel)
    assert load_extension() is sentinel
    assert load_extension() is sentinel and len(fake.calls) == 1 and build_error() is None
    kw = fake.calls[0]
    src = native.SOURCE.read_bytes()
    root = native.SOURCE.parent
    headers = sorted((root / "csrc").glob("*/*.h"))
    rel = [h.relative_to(root).as_posix() for h in headers]
    assert len(headers) >= 10 and all(f'#include "{r}"'.encode() in src for r in rel)
    where = str(Path(torch.__file__).resolve().parent).encode()  # torch's location: one build per environment
    digest = b"".join(f"{len(r)}:{r}:{len(d)}:".encode() + d for r, d in
                      [(native.SOURCE.name, src)] + [(r, h.read_bytes()) for r, h in zip(rel, headers)])
    key = hashlib.sha256(digest + torch.__version__.encode() + sys.version.encode() + where
                         + b"src-in-build-dir").hexdigest()[:12]
    assert kw["name"] == f"physmbrl_lnn_{key}"
    build = tmp_path / "deep" / "cache" / "torch_ext" / kw["name"]
    assert kw["build_directory"] == str(build) and build.is_dir()
    # compiled from a copy of the source and of its headers inside the build directory (the same
    # paths for every checkout)
    assert kw["sources"] == [str(build / native.SOURCE.name)] and (build / native.SOURCE.name).read_bytes() == src
    for r, h in zip(rel, headers):
        assert (build / r).read_bytes() == h.read_bytes()
    assert kw["extra_cflags"] == ["-O3"] and not kw["verbose"]
    err = capsys.readouterr().err
    assert f"physmbrl: building the native LNN kernel into {build} (once, ~30 s)" in err
    # ninja's pip wheel: its binary directory is put on PATH, once
    assert os.environ["PATH"] == "/fake/ninja/bin" + os.pathsep + "/usr/bin" + os.pathsep + "/bin"
    # a second process (fresh state) finds the library: no build message, PATH not extended again
    (build / "x.so").write_bytes(b"")
    monkeypatch.setattr(native, "_STATE", {})
    assert load_extension() is sentinel
    assert "building" not in capsys.readouterr().err
    assert os.environ["PATH"].split(os.pathsep).count("/fake/ninja/bin") == 1


def test_key_changes_with_the_source(monkeypatch, tmp_path):
    names = []
    for text in ("int a;", "int b;"):
        src = tmp_path / f"{text[4]}.cpp"
        src.write_text(text)
        fake = _fresh_build_env(monkeypatch, tmp_path, object())
        monkeypatch.setattr(native, "SOURCE", src)
        load_extension()
        names.append(fake.calls[0]["name"])
        compiled = Path(fake.calls[0]["sources"][0])
        assert compiled.name == src.name and compiled.read_text() == text and compiled.parent.name == names[-1]
    assert names[0] != names[1] and all(len(n) == len("physmbrl_lnn_") + 12 for n in names)


def test_key_changes_with_a_header_and_the_headers_are_copied(monkeypatch, tmp_path):
    """A change in one header (not in the .cpp) builds anew, from copies of the new headers."""
    src = tmp_path / "k.cpp"
    src.write_text('#include "csrc/g/a.h"\n')
    (tmp_path / "csrc" / "g").mkdir(parents=True)
    names = []
    for text in ("int a;", "int b;", "int b;"):
        (tmp_path / "csrc" / "g" / "a.h").write_text(text)
        (tmp_path / "csrc" / "g" / "z.h").write_text("int z;")
        fake = _fresh_build_env(monkeypatch, tmp_path, object())
        monkeypatch.setattr(native, "SOURCE", src)
        load_extension()
        names.append(fake.calls[0]["name"])
        build = Path(fake.calls[0]["build_directory"])
        assert (build / "csrc" / "g" / "a.h").read_text() == text
        assert (build / "csrc" / "g" / "z.h").read_text() == "int z;"
    assert names[0] != names[1] and names[1] == names[2]
    # moving bytes from one file into another is another kernel
    assert native._files_digest({"a": b"xy", "b": b""}) != native._files_digest({"a": b"x", "b": b"y"})


LONG = "x" * 400
BUILD_ERRORS = [
    # (exception, the cause the message reports)
    (RuntimeError("Error building extension 'physmbrl_lnn': [1/2] c++ -c lnn.cpp\n"
                  "lnn.cpp:3:1: error: expected ';' before '}'\nninja: build stopped: subcommand failed."),
     "lnn.cpp:3:1: error: expected ';' before '}'"),
    (OSError("no such file\nninja: build stopped: subcommand failed."), "ninja: build stopped: subcommand failed."),
    (RuntimeError(""), ""),
    (RuntimeError(f"  fatal error: {LONG}  "), f"fatal error: {LONG}"[:300]),
]


@pytest.mark.parametrize("exc,cause", BUILD_ERRORS)
def test_failed_build_warns_once_with_its_first_error_line(monkeypatch, tmp_path, exc, cause):
    fake = _fresh_build_env(monkeypatch, tmp_path, exc)
    msg = f"native LNN kernel unavailable ({type(exc).__name__}: {cause})"
    with pytest.warns(RuntimeWarning) as rec:
        assert load_extension() is None
    ours = [w for w in rec if issubclass(w.category, RuntimeWarning)]
    assert len(ours) == 1 and ours[0].filename == __file__  # stacklevel=2: the caller
    assert str(ours[0].message) == (f"physmbrl: {msg}; using the pure-torch fast path (same results, slower). "
                                    "Set PHYSMBRL_NATIVE=0 to silence.")
    assert build_error() == msg
    with pytest.raises(CompilationError) as info:
        load_extension(required=True)
    assert str(info.value) == msg and len(fake.calls) == 1


def test_failed_build_raises_when_required(monkeypatch, tmp_path):
    exc = RuntimeError("a\nb: error: c")
    _fresh_build_env(monkeypatch, tmp_path, exc)
    with pytest.raises(CompilationError) as info:
        load_extension(required=True)
    assert str(info.value) == "native LNN kernel unavailable (RuntimeError: b: error: c)"
    assert info.value.__cause__ is exc
    assert build_error() == str(info.value)


def test_build_directory_reused_when_it_exists(monkeypatch, tmp_path):
    sentinel = object()
    fake = _fresh_build_env(monkeypatch, tmp_path, sentinel)
    load_extension()
    monkeypatch.setattr(native, "_STATE", {})
    assert load_extension() is sentinel and len(fake.calls) == 2  # mkdir(exist_ok=True)


# -- the native backend's direct calls of a dynamics model -----------------------------------
def test_direct_native_calls_are_the_kernel_not_the_autograd_fallback():
    """On the native kernel the L1 gradient (backends.native.dynamics) writes every parameter's gradient but the V-net
    output bias, also of a parameter that does not require one (its documented difference
    from the autograd default), and a frozen model's imagine is one NativeImagination node."""
    need_native()
    from physmbrl.agents.mbrl import Actor

    s = load("cartpole")
    torch.manual_seed(0)
    model = accelerate(LNN(s, hidden=(8,)), "native", required=True)
    q, v, a = states(s, 6)
    obs, act = torch.as_tensor(SwingUpTask(s).observation(q, v)), torch.as_tensor(a)
    target = obs + 0.1
    w = model.l_net.layers[0].weight
    ref = torch.autograd.grad((model(obs, act) - target).abs().mean(), w)[0]
    w.requires_grad_(False)
    w.grad = torch.zeros_like(w)
    dynamics.l1_loss_backward(model, obs, act, target)
    torch.testing.assert_close(w.grad, ref, rtol=0, atol=1e-12)
    model.requires_grad_(False)
    actor = Actor(model.obs_dim, s.n_actuators, (8,), DT)
    S, logp = dynamics.imagine(model, actor, obs, torch.zeros(2, 6, s.n_actuators, dtype=DT))
    assert "NativeImagination" in _node(S) and S.shape == (3, 6, model.obs_dim)
