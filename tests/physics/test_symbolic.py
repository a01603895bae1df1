"""The CasADi dynamics and compiled step against Pinocchio, an independent implementation.

References: ``pin.aba`` (Pinocchio's C++ articulated-body algorithm) for the dynamics and
:class:`physmbrl.physics.sim.Simulator` (a Python RK loop over ``pin.aba``) for the steps; the
compiled library is compared with CasADi's own virtual machine evaluating the same graph.
"""

import warnings

import casadi as ca
import numpy as np
import pinocchio as pin
import pytest

from physmbrl import paper
from physmbrl.errors import CompilerNotFoundError, ShapeError, UnsupportedJointError
from physmbrl.physics.sim import Simulator
from physmbrl.physics.symbolic import (CompilerWarning, aba, compile_step, dynamics_function,
                               model_fingerprint, step_functions)
from urdf_tree import EXTRA_SYSTEMS, load_test_system

EXTRA = EXTRA_SYSTEMS


load = load_test_system


def random_states(system, nb, rng, vscale=3.0):
    n = system.n
    q = rng.uniform(-np.pi, np.pi, (nb, n))
    q[:, system.prismatic_idx] = rng.uniform(-2, 2, (nb, len(system.prismatic_idx)))
    v = vscale * rng.standard_normal((nb, n))
    a = rng.uniform(-1, 1, (nb, system.n_actuators))
    return np.concatenate([q, v], axis=1), a


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("casadi_cache")


@pytest.fixture(scope="module")
def compiled_acrobot(cache):
    s = load("acrobot")
    return s, {i: compile_step(s, i, compile=True, cache=cache) for i in ("rk2", "rk4")}


@pytest.mark.parametrize("name", list(paper.SYSTEMS) + EXTRA)
def test_casadi_dynamics_equal_pin_aba_at_1000_states(name):
    s = load(name)
    rng = np.random.default_rng(0)
    S, A = random_states(s, 1000, rng)
    f = dynamics_function(s).map(1000)
    out = np.asarray(f(S.T, A.T)).T
    n = s.n
    assert np.array_equal(out[:, :n], S[:, n:])
    # ABA at the total torque: actuators plus the URDF's joint friction (erd's damping 0.05)
    ref = np.array([pin.aba(s.model, s.data, s.to_pinocchio(S[k, :n]), S[k, n:],
                            s.actuation_matrix @ A[k] + s.friction_torque(S[k, n:])) for k in range(1000)])
    assert np.abs(ref).max() > 10  # the states exercise large accelerations
    assert np.abs(out[:, n:] - ref).max() <= 1e-10


@pytest.mark.parametrize("integrator", ["rk2", "rk4"])
@pytest.mark.parametrize("name", list(paper.SYSTEMS) + EXTRA)
def test_step_expression_equals_simulator(name, integrator):
    """The CasADi RK step is the simulator's step (unwrapped) on pin.aba."""
    s = load(name)
    rng = np.random.default_rng(1)
    S, A = random_states(s, 20, rng)
    step, _ = step_functions(s, integrator)
    sim = Simulator(s, integrator=integrator)
    n = s.n
    for k in range(20):
        got = np.asarray(step(S[k], A[k])).ravel()
        ref = sim.step(S[k, :n].copy(), S[k, n:].copy(), s.actuation_matrix @ A[k])
        assert np.abs(s.wrap(got[:n]) - ref.q).max() <= 1e-12
        assert np.abs(got[n:] - ref.v).max() <= 1e-12


def test_compiled_equals_uncompiled(compiled_acrobot):
    s, steps = compiled_acrobot
    rng = np.random.default_rng(2)
    S, A = random_states(s, 500, rng)
    for integ, cs in steps.items():
        assert cs.compiled and cs.library.is_file()
        vm = compile_step(s, integ, compile=False)
        assert not vm.compiled
        np.testing.assert_allclose(cs.step(S, A), vm.step(S, A), rtol=1e-13, atol=1e-13)
        for got, ref in zip(cs.jacobians(S, A), vm.jacobians(S, A)):
            np.testing.assert_allclose(got, ref, rtol=1e-13, atol=1e-13)


def test_compiled_jacobians_with_structural_zeros(cache):
    """A cart system's step does not depend on x: those Jacobian entries are structural zeros."""
    s = load("cartpole")
    cs = compile_step(s, "rk2", compile=True, cache=cache)
    vm = compile_step(s, "rk2", compile=False)
    S, A = random_states(s, 50, np.random.default_rng(3))
    sn, js, ja = cs.jacobians(S, A)
    assert js.shape == (50, 4, 4) and ja.shape == (50, 4, 1)
    for got, ref in zip((sn, js, ja), vm.jacobians(S, A)):
        np.testing.assert_allclose(got, ref, rtol=1e-13, atol=1e-13)
    np.testing.assert_array_equal(js[:, :, 0], np.eye(4)[None, :, 0].repeat(50, 0))


def test_batch_of_10000_in_one_call(compiled_acrobot):
    s, steps = compiled_acrobot
    S, A = random_states(s, 10_000, np.random.default_rng(4))
    out = steps["rk2"].step(S, A)
    assert out.shape == (10_000, 4)
    sim = Simulator(s, integrator="rk2")
    ref = sim.step_batch(S[:, :2], S[:, 2:], A @ s.actuation_matrix.T)
    assert np.abs(s.wrap(out[:, :2]) - ref.q).max() <= 1e-12
    assert np.abs(out[:, 2:] - ref.v).max() <= 1e-12
    # unbatched call
    one = steps["rk2"].step(S[0], A[0])
    assert one.shape == (4,) and np.allclose(one, out[0], rtol=0, atol=1e-15)


def test_thread_map_equals_serial(cache):
    s = load("acrobot")
    ser = compile_step(s, "rk2", cache=cache)
    thr = compile_step(s, "rk2", cache=cache, parallelization="thread", threads=2)
    S, A = random_states(s, 1000, np.random.default_rng(5))
    np.testing.assert_array_equal(ser.step(S, A), thr.step(S, A))


def test_cache_reuses_library_and_is_keyed_by_the_model(cache, compiled_acrobot, monkeypatch):
    s, steps = compiled_acrobot
    # A cached library loads without any compiler on PATH.
    monkeypatch.setenv("PATH", str(cache / "nowhere"))
    monkeypatch.delenv("CC", raising=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = compile_step(s, "rk2", compile=True, cache=cache)
    assert again.library == steps["rk2"].library
    # The key changes with anything the dynamics depend on.
    s2 = load("acrobot")
    s2.model.gravity.linear = np.array([0.0, 0.0, -9.81])
    assert model_fingerprint(s2) != model_fingerprint(s)
    with pytest.raises(CompilerNotFoundError):  # not cached: a compile is needed
        compile_step(s2, "rk2", compile=True, cache=cache)
    with pytest.raises(CompilerNotFoundError):
        compile_step(s, "rk2", dt=0.005, compile=True, cache=cache)


def test_env_var_sets_cache_dir(tmp_path, monkeypatch):
    from physmbrl.physics.symbolic import cache_dir
    monkeypatch.setenv("PHYSMBRL_CACHE", str(tmp_path / "c"))
    assert cache_dir() == tmp_path / "c"
    cs = compile_step(load("pendulum"), "rk2")
    assert cs.compiled and cs.library.parent == tmp_path / "c"


def test_missing_compiler_warns_and_falls_back(tmp_path, monkeypatch):
    s = load("pendulum")
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    monkeypatch.delenv("CC", raising=False)
    with pytest.raises(CompilerNotFoundError, match="no C compiler found"):
        compile_step(s, "rk2", compile=True, cache=tmp_path / "c")
    with pytest.warns(CompilerWarning, match="virtual machine"):
        vm = compile_step(s, "rk2", cache=tmp_path / "c")
    assert not vm.compiled
    S, A = random_states(s, 10, np.random.default_rng(6))
    ref = compile_step(s, "rk2", compile=False).step(S, A)
    np.testing.assert_array_equal(vm.step(S, A), ref)


def test_unsupported_joint_is_refused():
    s = load("pendulum")
    model = pin.Model()
    model.addJoint(0, pin.JointModelSpherical(), pin.SE3.Identity(), "ball")
    s.model = model
    with pytest.raises(UnsupportedJointError, match="'ball'.*JointModelSpherical"):
        aba(s, ca.SX.sym("q", 1), ca.SX.sym("v", 1), ca.SX.sym("t", 1))


def test_shape_errors(compiled_acrobot):
    s, steps = compiled_acrobot
    with pytest.raises(ShapeError, match=r"\(B, 4\)"):
        steps["rk2"].step(np.zeros((3, 3)), np.zeros((3, 1)))
    with pytest.raises(ShapeError):
        steps["rk2"].jacobians(np.zeros((3, 4)), np.zeros((2, 1)))
    with pytest.raises(ValueError, match="integrator"):
        compile_step(s, "euler")


def test_compiled_passive_system_without_actions(cache):
    """erd's double pendulum has no actuator (effort 0): actions have shape (B, 0)."""
    s = load("erd_double_pendulum")
    assert s.n_actuators == 0
    cs = compile_step(s, "rk2", compile=True, cache=cache)
    S, A = random_states(s, 100, np.random.default_rng(7))
    assert A.shape == (100, 0)
    ref = Simulator(s, integrator="rk2").step_batch(S[:, :2], S[:, 2:], np.zeros((100, 2)))
    out = cs.step(S, A)
    assert np.abs(s.wrap(out[:, :2]) - ref.q).max() <= 1e-12
    assert np.abs(out[:, 2:] - ref.v).max() <= 1e-12
    sn, js, ja = cs.jacobians(S, A)
    assert ja.shape == (100, 4, 0)


def test_compiler_failure_is_reported(tmp_path, monkeypatch):
    fake = tmp_path / "badcc"
    fake.write_text("#!/bin/sh\necho 'fatal: this compiler is broken' >&2\nexit 1\n")
    fake.chmod(0o755)
    monkeypatch.setenv("CC", str(fake))
    from physmbrl.errors import CompilationError
    with pytest.raises(CompilationError, match="this compiler is broken"):
        compile_step(load("pendulum"), "rk2", cache=tmp_path / "c")
    assert not list((tmp_path / "c").glob("*.so"))  # nothing half-written is cached


@pytest.mark.parametrize("nb", [1, 63, 64, 128, 130])
def test_chunked_batches_equal_per_sample(compiled_acrobot, nb):
    """Whole chunks of CompiledStep.CHUNK samples (mapped in C) and the remainder agree with
    per-sample calls of the CasADi virtual machine."""
    s, steps = compiled_acrobot
    S, A = random_states(s, nb, np.random.default_rng(8))
    vm = compile_step(s, "rk2", compile=False).step_function
    ref = np.array([np.asarray(vm(S[k], A[k])).ravel() for k in range(nb)])
    np.testing.assert_allclose(steps["rk2"].step(S, A), ref, rtol=1e-13, atol=1e-13)
    sn, js, ja = steps["rk2"].jacobians(S, A)
    vj = compile_step(s, "rk2", compile=False).jac_function
    for k in (0, nb // 2, nb - 1):
        np.testing.assert_allclose(js[k], np.asarray(vj(S[k], A[k])[1]), rtol=1e-13, atol=1e-13)
