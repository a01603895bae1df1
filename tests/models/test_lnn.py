"""The Lagrangian network against physics that does not come from this code.

- The fast path's hand-derived derivatives against ``torch.func.jvp`` of the same networks
  (generic path), on random weights, for every paper system and a URDF whose prismatic
  joint is not first.
- With the true L(q) (Cholesky factor of textbook closed-form mass matrices, first checked
  against Pinocchio's CRBA) and the true V(q), the LNN reproduces the true Ralston RK2 step
  of ``Simulator(integrator='rk2')`` (Pinocchio's ABA).
- M(q) is symmetric positive definite for any weights.
- Fitted to pendulum transitions of the true simulator, the LNN recovers M = m l^2 = 1 and
  dV/dq = System.gravity_vector.
"""

import time
from pathlib import Path

import numpy as np
import pytest
import torch

from closed_forms import CLOSED_FORM, G, I, MC, acrobot_M_V, cartpole_M_V, l, m, r
from conftest import load
import copy
import shutil

from accelerated import kernel_handle
from physmbrl.backends import accelerate
from physmbrl.models.lnn import LNN, acceleration_generic
from physmbrl.backends.native.build import build_error, load_extension, native_disabled
from physmbrl.physics.sim import Simulator
from physmbrl.tasks import SwingUpTask

torch.set_num_threads(1)
DT = torch.float64


def random_states(rng, s, B, qscale=np.pi, vscale=3.0):
    q = rng.uniform(-qscale, qscale, (B, s.n))
    v = rng.uniform(-vscale, vscale, (B, s.n))
    return q, v


@pytest.mark.parametrize("name", ["cartpole", "acrobot"])
def test_closed_form_matches_pinocchio(name, rng):
    s = load(name)
    q, _ = random_states(rng, s, 100)
    M, V = CLOSED_FORM[name](torch.as_tensor(q))
    for i in range(len(q)):
        np.testing.assert_allclose(M[i].numpy(), s.mass_matrix(q[i]), atol=1e-12, rtol=0)
        assert abs(V[i].item() - s.potential_energy(q[i])) <= 1e-12


@pytest.mark.parametrize("name", ["cartpole", "acrobot"])
def test_true_L_and_V_reproduce_true_rk2_step(name, rng):
    s = load(name)
    task = SwingUpTask(s)
    sim = Simulator(s, integrator="rk2")
    cf = CLOSED_FORM[name]
    model = LNN(s, l_net=lambda q: torch.linalg.cholesky(cf(q)[0]), v_net=lambda q: cf(q)[1])
    assert model.derivatives == "generic"
    B = 50
    q, v = random_states(rng, s, B, vscale=5.0)
    a = rng.uniform(-1.5, 1.5, (B, s.n_actuators))  # beyond [-1, 1]: clipping is tested too
    obs = task.observation(q, v)
    pred = model(torch.as_tensor(obs), torch.as_tensor(a)).detach().numpy()
    for i in range(B):
        res = sim.step(q[i], v[i], s.torques(a[i]))
        np.testing.assert_allclose(pred[i], task.observation(res.q, res.v), atol=1e-9, rtol=0)
    # and the accelerations themselves against Pinocchio's ABA
    tau = s.torques(a)
    acc = model.acceleration(torch.as_tensor(q), torch.as_tensor(v), torch.as_tensor(tau)).detach().numpy()
    for i in range(B):
        np.testing.assert_allclose(acc[i], s.acceleration(q[i], v[i], tau[i]), atol=1e-9, rtol=0)


def _odd_order_urdf(tmp_path):
    """A revolute joint, then a prismatic joint along the link, then a revolute one."""
    def link(name, mass, z):
        return (f'<link name="{name}"><inertial><origin xyz="0 0 {z}"/><mass value="{mass}"/>'
                f'<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>')
    txt = f"""<?xml version="1.0"?><robot name="odd"><link name="world"/>
    {link('a', 0.3, 0.5)}{link('b', 0.2, 0.2)}{link('c', 0.1, 0.5)}
    <joint name="j1" type="revolute"><parent link="world"/><child link="a"/><axis xyz="0 1 0"/>
      <limit lower="-3.2" upper="3.2" effort="1.0" velocity="100"/></joint>
    <joint name="j2" type="prismatic"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>
      <origin xyz="0 0 1"/><limit lower="-1" upper="1" effort="0" velocity="100"/></joint>
    <joint name="j3" type="revolute"><parent link="b"/><child link="c"/><axis xyz="0 1 0"/>
      <limit lower="-3.2" upper="3.2" effort="2.0" velocity="100"/></joint></robot>"""
    p = tmp_path / "odd.urdf"
    p.write_text(txt)
    return str(p)


def _require_kernel(kernel):
    if kernel == "native" and load_extension() is None:
        pytest.skip(f"no native kernel here: {build_error()}")


def test_native_kernel_builds_where_a_compiler_exists():
    """CI has a C++ compiler, so there the native kernel must build (not silently fall back)."""
    if shutil.which("c++") is None and shutil.which("g++") is None:
        pytest.skip("no C++ compiler on PATH")
    if native_disabled():
        pytest.skip("PHYSMBRL_NATIVE=0")
    assert load_extension() is not None, build_error()
    assert kernel_handle(accelerate(LNN(load("acrobot")))) is not None


NO_COMPILER_SCRIPT = r"""
import json, sys, warnings
import numpy as np, torch
from physmbrl.physics.system import load_system
from physmbrl.errors import CompilationError
from physmbrl.backends import accelerate
from physmbrl.models.lnn import LNN
from physmbrl.tasks import SwingUpTask

torch.set_num_threads(1)
s = load_system("acrobot")
rng = np.random.default_rng(0)
q, v = rng.uniform(-3, 3, (8, 2)), rng.uniform(-3, 3, (8, 2))
obs = torch.as_tensor(SwingUpTask(s).observation(q, v))
act = torch.as_tensor(rng.uniform(-1.5, 1.5, (8, 1)))
out = {}


def native_first():  # required=True before anything else tried to build
    try:
        accelerate(LNN(s), "native", required=True)(obs, act)
        out["native"] = None
    except CompilationError as e:
        out["native"] = str(e)


if sys.argv[1] == "native-first":
    native_first()
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")  # count every warn() call, not warnings' per-place dedup
    torch.manual_seed(0)
    a = accelerate(LNN(s))           # the native backend's forward where it builds
    b = LNN(s)
    b.load_state_dict(a.state_dict())
    ys = [a(obs, act), a(obs, act), b(obs, act)]
    c = accelerate(LNN(s))           # a second accelerated model in the same process
    c.load_state_dict(a.state_dict())
    ys.append(c(obs, act))
    ys[0].sum().backward()
    ys[2].sum().backward()
out["handles"] = [m.accelerator is None for m in (a, b, c)]
out["equal"] = [bool(torch.equal(y, ys[2])) for y in ys]
out["grads_equal"] = all((pa.grad is None and pb.grad is None) or bool(torch.equal(pa.grad, pb.grad))
                         for pa, pb in zip(a.parameters(), b.parameters()))
out["n_grads"] = sum(pa.grad is not None for pa in a.parameters())
out["warnings"] = [f"{w.category.__name__}: {w.message}" for w in caught]
if sys.argv[1] == "auto-first":
    native_first()
print("RESULT " + json.dumps(out))
"""


@pytest.mark.parametrize("order", ["auto-first", "native-first"])
def test_native_kernel_without_compiler_warns_once_and_falls_back(tmp_path, order):
    """No C++ compiler (none on PATH, CXX/CC pointing nowhere) and an empty kernel cache:
    accelerate(model) warns exactly once per process and leaves the models on their pure-torch
    numbers and gradients (bit for bit); accelerate(model, required=True) raises CompilationError ("native
    LNN kernel unavailable (...)"), whether it is the first to try the build or comes after
    the failed one.  (Today the message's cause is ninja's last line, "build stopped:
    subcommand failed.", not the compiler's "not found".)"""
    import json
    import os
    import subprocess
    import sys

    empty_bin = tmp_path / "bin"
    empty_bin.mkdir()
    env = dict(os.environ)
    env.pop("PHYSMBRL_NATIVE", None)
    env.update(PATH=str(empty_bin), CXX=str(tmp_path / "no-such-c++"), CC=str(tmp_path / "no-such-cc"),
               PHYSMBRL_CACHE=str(tmp_path / "cache"), OMP_NUM_THREADS="1", PYTHONWARNINGS="")
    r = subprocess.run([sys.executable, "-c", NO_COMPILER_SCRIPT, order], env=env, cwd=tmp_path,
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads(next(ln for ln in r.stdout.splitlines() if ln.startswith("RESULT "))[7:])
    assert not any((tmp_path / "cache").rglob("*.so")), "nothing was built"
    ours = [w for w in res["warnings"] if "native LNN kernel" in w or "pure-torch" in w]
    if order == "auto-first":
        assert len(ours) == 1, res["warnings"]
        assert ours[0].startswith("RuntimeWarning: physmbrl: native LNN kernel unavailable (")
        assert "pure-torch" in ours[0] and "PHYSMBRL_NATIVE=0" in ours[0]
    else:  # the failed build was reported by the exception (today: no warning after it)
        assert len(ours) <= 1, res["warnings"]
    assert res["handles"] == [True, True, True]
    assert res["equal"] == [True, True, True, True] and res["grads_equal"] and res["n_grads"] > 0
    assert res["native"] is not None, "accelerate(required=True) must raise without a compiler"
    assert res["native"].startswith("native LNN kernel unavailable (")


@pytest.mark.parametrize("kernel", ["native", "torch"])
@pytest.mark.parametrize("name", ["pendulum", "reacher", "cartpole", "acrobot", "cart3pole", "acro3bot", "odd"])
def test_fast_path_matches_generic_jvp(name, kernel, rng, tmp_path):
    _require_kernel(kernel)
    s = load(_odd_order_urdf(tmp_path) if name == "odd" else name)
    torch.manual_seed(0)
    model = accelerate(LNN(s), kernel, required=True)
    assert model.derivatives == "fast"
    assert (kernel_handle(model) is not None) == (kernel == "native")
    B = 16
    q, v = (torch.as_tensor(x) for x in random_states(rng, s, B, vscale=4.0))
    tau = torch.as_tensor(rng.normal(size=(B, s.n)))
    fast = model.acceleration(q, v, tau)
    ref = acceleration_generic(model.cholesky_factor, model.potential, q, v, tau)
    assert torch.allclose(fast, ref, atol=1e-10, rtol=0), (fast - ref).abs().max()
    gV = model.potential_grad(q)
    gV_ref = torch.func.vmap(torch.func.grad(lambda qq: model.potential(qq[None])[0]))(q)
    assert torch.allclose(gV, gV_ref, atol=1e-12, rtol=0)
    # gradients of a loss with respect to the weights (model learning) and to the inputs
    # (backpropagation through imagined rollouts) agree too, for the hand-written backward
    task = SwingUpTask(s)
    obs0 = torch.as_tensor(task.observation(q.numpy(), v.numpy()))
    act0 = torch.as_tensor(rng.uniform(-1, 1, (B, s.n_actuators)))
    target = torch.randn(B, model.obs_dim, dtype=DT)
    grads = {}
    for mode in ("fast", "generic"):
        model.derivatives = mode
        model.zero_grad()
        obs, act = obs0.clone().requires_grad_(), act0.clone().requires_grad_()
        (model(obs, act) - target).abs().mean().backward()
        grads[mode] = [torch.zeros_like(p) if p.grad is None else p.grad.clone() for p in model.parameters()]
        grads[mode] += [obs.grad, act.grad]
    for gf, gg in zip(grads["fast"], grads["generic"]):
        assert torch.allclose(gf, gg, atol=1e-10, rtol=0), (gf - gg).abs().max()
    assert grads["fast"][-2].abs().max() > 0 and grads["fast"][-1].abs().max() > 0


@pytest.mark.parametrize("dtype,hidden,tol", [(torch.float64, (16, 24, 8), 1e-11), (torch.float32, (64, 64), 2e-4)])
def test_native_kernel_matches_torch_kernel(dtype, hidden, tol, rng):
    """Deeper nets (K = 3 hidden layers, unequal widths) and float32 through both kernels:
    next observation and every gradient (weights, observation, action) agree; a deep copy
    (the agent copies models) rebuilds its native handle."""
    _require_kernel("native")
    s = load("cart3pole")
    torch.manual_seed(3)
    nat = accelerate(LNN(s, hidden=hidden, dtype=dtype), "native", required=True)
    ref = LNN(s, hidden=hidden, dtype=dtype)
    ref.load_state_dict(nat.state_dict())
    nat(torch.zeros(1, nat.obs_dim, dtype=dtype), torch.zeros(1, nat.n_actuators, dtype=dtype))
    cp = copy.deepcopy(nat)
    q, v = random_states(rng, s, 32)
    obs0 = torch.as_tensor(SwingUpTask(s).observation(q, v), dtype=dtype)
    act0 = torch.as_tensor(rng.uniform(-1.5, 1.5, (32, s.n_actuators)), dtype=dtype)  # some clipped
    w = torch.as_tensor(rng.normal(size=(32, nat.obs_dim)), dtype=dtype)
    out = {}
    for key, model in (("native", nat), ("torch", ref), ("copy", cp)):
        obs, act = obs0.clone().requires_grad_(), act0.clone().requires_grad_()
        y = model(obs, act)
        (y * w).sum().backward()
        out[key] = [y.detach(), obs.grad, act.grad] + [p.grad for p in model.parameters()]
    assert kernel_handle(cp) is not None
    for key in ("native", "copy"):
        for a, b in zip(out[key], out["torch"]):
            assert (a is None) == (b is None)
            if a is not None:
                scale = max(1.0, float(b.abs().max()))
                assert float((a - b).abs().max()) <= tol * scale, (key, float((a - b).abs().max()))
    assert float(out["native"][2].abs().max()) > 0
    assert bool((out["native"][2][act0.abs() > 1] == 0).all())  # clip: no gradient outside [-1, 1]


@pytest.mark.parametrize("kernel", ["native", "torch"])
def test_leading_dimensions_and_bad_action_shape(kernel, rng):
    """(T, B, obs) inputs are one batch of T*B rows on both kernels; a wrong action width is a
    clear error."""
    _require_kernel(kernel)
    s = load("acrobot")
    torch.manual_seed(1)
    model = accelerate(LNN(s), kernel, required=True)
    q, v = random_states(rng, s, 15)
    obs = torch.as_tensor(SwingUpTask(s).observation(q, v)).reshape(3, 5, -1)
    act = torch.as_tensor(rng.uniform(-1, 1, (3, 5, 1)))
    out = model(obs, act)
    assert out.shape == (3, 5, model.obs_dim)
    flat = model(obs.reshape(15, -1), act.reshape(15, -1))
    assert torch.allclose(out.reshape(15, -1), flat, atol=1e-15, rtol=0)
    with pytest.raises(RuntimeError, match="action|mat1|shape"):
        model(obs[0], torch.zeros(5, 3, dtype=DT))


def test_observation_layout_and_torques(rng):
    s = load("cart3pole")
    task = SwingUpTask(s)
    model = LNN(s)
    q, v = random_states(rng, s, 8)
    obs = torch.as_tensor(task.observation(q, v))
    qq, vv = model.state_from_obs(obs)
    np.testing.assert_allclose(qq.numpy(), q, atol=1e-14)
    np.testing.assert_allclose(model.obs_from_state(qq, vv).numpy(), obs.numpy(), atol=1e-15)
    a = rng.uniform(-2, 2, (8, s.n_actuators))
    np.testing.assert_allclose(model.torques(torch.as_tensor(a)).numpy(), s.torques(a), atol=0)


def test_float32_option_and_interface(rng):
    s = load("acrobot")
    model = LNN(s, hidden=(32, 16), dtype=torch.float32)
    obs = torch.as_tensor(SwingUpTask(s).observation(*random_states(rng, s, 5)), dtype=torch.float32)
    out = model(obs, torch.zeros(5, s.n_actuators))
    assert out.dtype == torch.float32 and out.shape == (5, 6)
    assert all(p.dtype == torch.float32 for p in model.parameters())
    with torch.no_grad():  # the fast path needs no autograd inside
        assert torch.allclose(model(obs, torch.zeros(5, 1)), out)


@pytest.mark.parametrize("scale", [1.0, 10.0, 100.0])
@pytest.mark.parametrize("name", ["acrobot", "cart3pole"])
def test_mass_matrix_spd_for_any_weights(name, scale, rng):
    s = load(name)
    torch.manual_seed(int(scale))
    model = LNN(s)
    with torch.no_grad():  # PyTorch's default initialisation, magnified
        for p in model.parameters():
            p.mul_(scale)
    q = torch.as_tensor(rng.uniform(-np.pi, np.pi, (256, s.n)) * 3)
    with torch.no_grad():
        L = model.cholesky_factor(q)
        M = model.mass_matrix(q)
    assert torch.equal(L, torch.tril(L))
    assert (torch.diagonal(L, dim1=1, dim2=2) >= model.diag_eps).all()
    assert torch.equal(M, M.transpose(1, 2))
    # positive definite: x^T M x = |L^T x|^2 > 0 for random x, and a Cholesky factorisation
    # exists; eigenvalues are checked at the default initialisation only (magnified weights
    # give condition numbers ~1e16, beyond what eigvalsh resolves in float64).
    x = torch.randn(256, s.n, 1, dtype=DT)
    assert ((x.transpose(1, 2) @ M @ x) > 0).all()
    if scale == 1.0:
        assert (torch.linalg.eigvalsh(M) > 0).all()
        assert (torch.linalg.cholesky_ex(M).info == 0).all()


def test_fit_pendulum_recovers_mass_and_gravity():
    """Fitted on random-action transitions, the LNN recovers M = 1 and dV/dq.

    With tau = 0 only M^{-1} dV/dq would be identifiable (M, V up to a common scale); the
    random actions (scale 2) pin the scale of M.  Data: the true RK4 simulator (the LNN
    integrates with RK2; the difference at dt = 0.02 is far below the tolerances).
    Tolerances: |M - 1| <= 0.02 and |dV/dq - G(q)| <= 0.02 * max|G| = 0.196 over q in [-pi, pi]
    (measured when written: 6e-4 and 0.02).
    """
    t0 = time.process_time()
    s = load("pendulum")
    task = SwingUpTask(s)
    sim = Simulator(s)
    gen = np.random.default_rng(0)
    N = 4000
    q = gen.uniform(-np.pi, np.pi, (N, 1))
    v = gen.uniform(-6, 6, (N, 1))
    a = gen.uniform(-1, 1, (N, 1))
    res = sim.step_batch(q, v, s.torques(a))
    obs = torch.as_tensor(task.observation(q, v))
    nxt = torch.as_tensor(task.observation(res.q, res.v))
    act = torch.as_tensor(a)
    torch.manual_seed(0)
    model = LNN(s)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, 600)
    g = torch.Generator().manual_seed(0)
    for _ in range(600):
        idx = torch.randint(0, N, (128,), generator=g)
        # L1 on the next observation, divided by dt^2 (Adam is scale invariant: this only
        # makes the printed loss an acceleration error).
        loss = (model(obs[idx], act[idx]) - nxt[idx]).abs().mean() / s.dt**2
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    grid = np.linspace(-np.pi, np.pi, 101)[:, None]
    qg = torch.as_tensor(grid)
    with torch.no_grad():
        M = model.mass_matrix(qg)[:, 0, 0].numpy()
        dV = model.potential_grad(qg)[:, 0].numpy()
    G_true = np.array([s.gravity_vector(x) for x in grid])[:, 0]
    # sign convention: V = m g l cos q (upright at 0) so dV/dq = -m g l sin q
    np.testing.assert_allclose(G_true, -1.0 * G * 1.0 * np.sin(grid[:, 0]), atol=1e-12)
    assert np.abs(M - 1.0).max() <= 0.02, np.abs(M - 1.0).max()
    assert np.abs(dV - G_true).max() <= 0.02 * np.abs(G_true).max(), np.abs(dV - G_true).max()
    assert time.process_time() - t0 < 60


def test_a_stale_lock_goes_even_where_warnings_are_errors(tmp_path):
    """The stale baton is removed before the warning about it: under ``-W error`` the warning
    raises, and a baton left behind would make torch wait forever on the next load."""
    import warnings

    from physmbrl.backends.native import build as native

    (tmp_path / "lock").write_text("")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(RuntimeWarning, match="left by a killed kernel build"):
            native._remove_stale_baton(tmp_path)
    assert not (tmp_path / "lock").exists()


def test_a_killed_builds_stale_lock_does_not_hang_the_next_process():
    """torch's extension builder waits forever on the ``lock`` file a killed build leaves;
    physmbrl holds its own flock while building or loading, so such a file is stale and removed.

    The stale ``lock`` goes into the built cache itself (written under physmbrl's flock, as a
    killed build would have left it): a copy of the cache elsewhere would be recompiled, since
    torch's build file names the directory.  Another test process loading the kernel for the
    first time (pytest-xdist) may remove the file before the child does; it loads once, so a
    later attempt is the child's own."""
    import os
    import subprocess
    import sys

    from physmbrl.backends.native import build as native

    _require_kernel("native")
    built = native.build_dir()
    if not any(built.glob("*.so")):
        pytest.skip("the native kernel is not built in this cache")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "default"}
    env.pop("PHYSMBRL_NATIVE", None)
    code = "from physmbrl.backends.native.build import load_extension as f; print('LOADED', f(required=True) is not None)"
    removed_by_child = 0
    for _ in range(4):
        with native._exclusive(built / "physmbrl.lock"):
            (built / "lock").write_text("")  # what a SIGKILLed build leaves
        r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0 and "LOADED True" in r.stdout, r.stderr[-2000:]
        with native._exclusive(built / "physmbrl.lock"):  # torch's own baton comes and goes with each load
            assert not (built / "lock").exists()
        removed_by_child += "left by a killed kernel build" in r.stderr
        if removed_by_child:
            break
    assert removed_by_child, r.stderr[-2000:]


def test_environments_with_torch_elsewhere_build_apart(monkeypatch, tmp_path):
    """Two environments (torch installed at two paths) get two build directories: torch's build
    file names its headers' and libraries' paths, so one shared directory would rebuild each time
    the other environment loads the kernel."""
    from physmbrl.backends.native import build as native

    here = native.build_dir()
    assert native.build_dir() == here  # stable
    monkeypatch.setattr(torch, "__file__", str(tmp_path / "other-venv" / "torch" / "__init__.py"))
    assert native.build_dir() != here and native.build_dir().parent == here.parent


def test_checkouts_at_different_paths_share_one_build(tmp_path):
    """The kernel is compiled from a copy of its source inside the build directory, so a second
    checkout (another path, same source) loads the existing build instead of rebuilding it."""
    import os
    import shutil
    import subprocess
    import sys

    from physmbrl.backends.native import build as native

    _require_kernel("native")
    built = native.build_dir()
    so = sorted(built.glob("*.so"))
    if not so:
        pytest.skip("the native kernel is not built in this cache")
    before = so[0].stat().st_mtime_ns
    root = Path(__file__).resolve().parents[2]
    shutil.copytree(root / "physmbrl", tmp_path / "checkout" / "physmbrl", ignore=shutil.ignore_patterns("__pycache__"))
    env = {**os.environ, "PYTHONPATH": str(tmp_path / "checkout"), "OMP_NUM_THREADS": "1"}
    env.pop("PHYSMBRL_NATIVE", None)
    code = ("import physmbrl, sys; assert physmbrl.__file__.startswith(sys.argv[1]);"
            "from physmbrl.backends.native.build import load_extension as f; print('LOADED', f(required=True) is not None)")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], env=env, cwd=tmp_path, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0 and "LOADED True" in r.stdout, r.stderr[-2000:]
    assert "building the native LNN kernel" not in r.stderr
    assert so[0].stat().st_mtime_ns == before, "the kernel was rebuilt"
