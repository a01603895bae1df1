"""The agent's backend (physmbrl.backends): chosen by name, recorded in the config, the same
numbers either way (the native backend against the torch backend, whole learning calls)."""

import subprocess
import sys

import pytest
import torch

from native_chunks import assert_states_close
from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig
from physmbrl.backends import make_backend, resolve
from physmbrl.backends.native.build import build_error, load_extension
from physmbrl.errors import CompilationError

torch.set_num_threads(1)
SMALL = dict(random_episodes=1, episode_length=200, heldout_every=0, model_hidden=(32, 32), reward_hidden=(32, 32),
             actor_hidden=(32, 32), critic_hidden=(32, 32), horizon=6, behaviour_batch_size=32, dtype="float64",
             target_update_every=3)
URDF = {"lnn": "acrobot", "dnn": "acrobot", "dlnn": "acrobot_damped"}


def need_native():
    if load_extension() is None:
        pytest.skip(f"no native kernel here: {build_error()}")


def state(ag):
    """Every network's parameters and both optimisers' state."""
    out = [f.param.detach().clone() for f in ag.flat.values()]
    out += [p.detach().clone() for p in ag.critic_target.parameters()]
    for opt in (ag.model_opt, ag.behaviour_opt):
        out += [v.clone() for s in opt.state.values() for v in s.values()]
    return out


@pytest.mark.parametrize("model", ["lnn", "dlnn", "dnn"])
def test_native_backend_equals_torch_backend_float64(model):
    """learn_model and learn_behaviour, twice each (the second calls run whole chunks in the
    kernel from their first batch), on both backends from the same seed: losses, parameters and
    optimiser state to 1e-12 of their scale, the same update count."""
    need_native()
    agents = [MBRLAgent(MBRLConfig(urdf=URDF[model], model=model, seed=2, backend=b, **SMALL))
              for b in ("native", "torch")]
    logs = []
    for ag in agents:
        ag.collect_random()
        logs.append([ag.learn_model(4), ag.learn_behaviour(4), ag.learn_model(3), ag.learn_behaviour(4)])
    nat, ref = agents
    assert nat.backend.name == "native" and ref.backend.name == "torch"
    for a, b in zip(*logs):
        for k in a:
            assert a[k] == pytest.approx(b[k], rel=1e-12, abs=1e-13), k
    assert nat.critic_updates == ref.critic_updates == 8
    assert_states_close(state(nat), state(ref), 1e-12)
    assert float((nat.flat["actor"].param - MBRLAgent(nat.cfg).flat["actor"].param).detach().abs().max()) > 1e-6


def test_the_config_records_the_backend_it_resolved_to():
    """``auto`` (the default) is ``native`` on the CPU where the kernel builds; the checkpoint's
    config says so, and where it ran (``device``)."""
    cfg = MBRLConfig(urdf="pendulum", model="lnn", **SMALL)
    assert cfg.backend == "auto" and cfg.device == "cpu"
    ag = MBRLAgent(cfg)
    expected = "native" if load_extension() is not None else "torch"
    assert ag.cfg.backend == ag.backend.name == expected
    assert ag.state_dict()["config"]["backend"] == expected and ag.state_dict()["config"]["device"] == "cpu"
    torch_ag = MBRLAgent(MBRLConfig(urdf="pendulum", model="lnn", backend="torch", **SMALL))
    assert torch_ag.backend.name == "torch" and torch_ag.dynamics.accelerator is None  # no compiled code
    assert type(make_backend("torch", torch_ag)).__name__ == "TorchBackend"


def test_an_unknown_backend_is_refused_by_name():
    with pytest.raises(ValueError, match=r"^--backend must be one of auto, native, torch, got 'cuda'$"):
        MBRLConfig(urdf="pendulum", backend="cuda").validate()
    with pytest.raises(ValueError, match=r"^backend must be one of auto, native, torch, got 'cuda'$"):
        resolve("cuda")


def test_without_the_kernel_native_runs_and_records_torch(monkeypatch):
    """Where the kernel cannot be built (here: disabled) the default takes the torch backend and
    the config records it, so a run trained on the kernel loads and resumes anywhere."""
    from physmbrl.backends.native import build

    monkeypatch.setattr(build, "_STATE", {})
    monkeypatch.setenv("PHYSMBRL_NATIVE", "0")
    assert resolve("native") == resolve("auto") == resolve("torch") == "torch"
    ag = MBRLAgent(MBRLConfig(urdf="pendulum", model="lnn", backend="native", **SMALL))
    assert ag.backend.name == ag.cfg.backend == "torch"
    with pytest.raises(CompilationError, match="disabled by PHYSMBRL_NATIVE=0"):
        build.load_extension(required=True)


def test_train_cli_refuses_an_unknown_backend_in_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "physmbrl.cli", "train", "pendulum", "--backend", "cuda",
                        "--out", str(tmp_path / "run")], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines()[-1] == (
        "physmbrl train: error: --backend must be one of auto, native, torch, got 'cuda'")
    assert not (tmp_path / "run").exists()


def test_auto_is_native_on_the_cpu_torch_on_a_gpu_and_native_on_a_gpu_is_refused():
    """The kernel is CPU-only: ``auto`` takes the torch backend on a GPU; ``native`` there is one line."""
    from physmbrl.errors import PhysmbrlError

    assert resolve("auto", "cpu") == resolve("native", "cpu")
    assert resolve("auto", "cuda") == resolve("torch", "cuda") == "torch"
    with pytest.raises(PhysmbrlError, match=r"^--backend native runs on the CPU only .* with --device cuda use "
                                            r"--backend torch or auto"):
        resolve("native", "cuda")


# -- the model's fast forward, installed by the backend -------------------------------------------
def test_accelerate_installs_and_removes_the_native_forward_and_leaves_other_models_alone():
    """An LNN is plain torch until ``accelerate``; then its step is one native node with the same
    numbers; ``"torch"`` removes it; a DNN has no hook and is returned as it is."""
    import copy
    import pickle

    from physmbrl.backends import accelerate
    from physmbrl.models import DNN
    from physmbrl.models.lnn import LNN
    from physmbrl.physics.system import load_system
    need_native()
    s = load_system("acrobot")
    torch.manual_seed(0)
    plain = LNN(s, hidden=(8,))
    obs, act = torch.randn(5, 6, dtype=torch.float64), torch.rand(5, 1, dtype=torch.float64)
    assert plain.accelerator is None and type(plain(obs, act).grad_fn).__name__ == "CatBackward0"
    fast = accelerate(copy.deepcopy(plain))
    assert type(fast(obs, act).grad_fn).__name__ == "NativeStepBackward"
    torch.testing.assert_close(fast(obs, act), plain(obs, act), rtol=0, atol=1e-12)
    again = pickle.loads(pickle.dumps(fast))  # the handle is rebuilt after a copy, not pickled
    assert type(again(obs, act).grad_fn).__name__ == "NativeStepBackward"
    assert torch.equal(again(obs, act), fast(obs, act))
    assert accelerate(fast, "torch") is fast and fast.accelerator is None
    dnn = DNN(s, hidden=(8,))
    assert accelerate(dnn) is dnn and not hasattr(dnn, "accelerator")
    with pytest.raises(ValueError, match="backend must be one of native, torch, got 'cuda'"):
        accelerate(plain, "cuda")


@pytest.mark.parametrize("backend", ["native", "torch"])
def test_a_loaded_run_predicts_on_the_backend_it_trained_on(tmp_path, backend):
    """load_run (analysis, eval, imagination over many starts) builds the agent, whose backend
    gives the loaded dynamics model its forward: the kernel's for a native run, plain torch
    for a torch one; the same predictions as the agent that trained it, bit for bit."""
    from physmbrl.agents.mbrl import load_run, train
    if backend == "native":
        need_native()
    cfg = MBRLConfig(urdf="pendulum", model="lnn", backend=backend, episodes=1, model_batches=5,
                     behaviour_batches=2, eval_episodes=1, **{**SMALL, "episode_length": 30, "horizon": 4})
    agent = train(cfg, tmp_path / "run", progress=False)
    run = load_run(tmp_path / "run")
    obs, act = torch.randn(7, 3, dtype=torch.float64), torch.rand(7, 1, dtype=torch.float64)
    node = type(run.dynamics(obs, act).grad_fn).__name__
    assert node == ("NativeStepBackward" if backend == "native" else "CatBackward0")
    assert torch.equal(run.dynamics(obs, act), agent.dynamics(obs, act))
