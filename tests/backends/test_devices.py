"""--device: cpu by default, auto follows torch, cuda without a GPU refused in one line."""

from __future__ import annotations

import pytest
import torch

from physmbrl.cli import main
from physmbrl.devices import resolve_device
from physmbrl.errors import PhysmbrlError
from tiny import tiny, tiny_cli


def test_resolve(monkeypatch):
    assert resolve_device("cpu") == "cpu"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == "cpu"
    with pytest.raises(PhysmbrlError, match="no CUDA GPU"):
        resolve_device("cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == "cuda" and resolve_device("cuda") == "cuda"
    with pytest.raises(PhysmbrlError, match="--device must be one of"):
        resolve_device("tpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without a GPU")
def test_sac_cuda_without_gpu_is_one_line_and_makes_no_run(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["sac", "pendulum", "--device", "cuda", "--out", str(out), "--steps", "1000", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--device cuda" in err[0]
    assert not out.exists()


def test_sac_config_records_the_resolved_device(monkeypatch):
    import argparse
    from physmbrl.commands import sac as cmd

    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers()
    cmd.register(sub)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for given, want in ((None, "cpu"), ("auto", "cpu"), ("cpu", "cpu")):
        argv = ["sac", "pendulum"] + (["--device", given] if given else [])
        args = parser.parse_args(argv)
        assert cmd.sac_config_from_args(args, 1000, 0).device == want


# -- MBRL: physmbrl train --device ------------------------------------------------------

TINY = tiny(model_batches=3, behaviour_batches=2)
TINY_CLI = tiny_cli(tiny(), model="dnn", episodes=1)
NETWORKS = ("dynamics", "reward_model", "actor", "critic", "critic_target")


def _error_line(capsys) -> str:
    lines = [ln for ln in capsys.readouterr().err.strip().splitlines() if not ln.startswith("physmbrl: warning:")]
    assert len(lines) == 1 and "Traceback" not in lines[0], lines
    return lines[0]


def agent_tensors(ag):
    """(name, tensor) of every parameter, buffer, flat buffer, gradient and optimiser state of an agent."""
    for name in NETWORKS:
        net = getattr(ag, name)
        yield from ((f"{name}.{k}", t) for k, t in [*net.named_parameters(), *net.named_buffers()])
    for name, f in ag.flat.items():
        yield f"flat.{name}", f.param
        yield f"flat.{name}.grad", f.param.grad
    for opt_name in ("model_opt", "behaviour_opt"):
        opt = getattr(ag, opt_name)
        for g in opt.param_groups:
            yield from ((f"{opt_name}.param", p) for p in g["params"])
        for st in opt.state.values():
            yield from ((f"{opt_name}.state.{k}", v) for k, v in st.items() if isinstance(v, torch.Tensor))


def test_mbrl_device_cpu_is_the_default_path_bitwise():
    """--device cpu (explicit) and the default run the same ops: every weight, optimiser state and
    metric equal, bit for bit, on the torch backend (the device-agnostic path)."""
    from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig

    runs = []
    for extra in ({}, {"device": "cpu"}):
        ag = MBRLAgent(MBRLConfig(urdf="acrobot", model="lnn", backend="torch", seed=4, **TINY, **extra))
        ag.collect_random()
        rows = [ag.train_episode() for _ in range(2)]
        runs.append((ag, rows))
        assert ag.cfg.device == "cpu" and ag.device == torch.device("cpu")
        wrong = [n for n, t in agent_tensors(ag) if t.device != torch.device("cpu")]
        assert not wrong and ag.model_opt.state and ag.behaviour_opt.state
    (a, ra), (b, rb) = runs
    for (n, x), (_, y) in zip(agent_tensors(a), agent_tensors(b), strict=True):
        assert torch.equal(x, y), n
    drop = lambda r: {k: v for k, v in r.items() if not k.endswith("_time")}  # noqa: E731
    assert str([drop(r) for r in ra]) == str([drop(r) for r in rb])


@pytest.fixture
def meta_device(monkeypatch):
    """Let the config take torch's ``meta`` device (tensors with shapes and no data): an agent built
    there proves that no tensor of the learning path is pinned to the CPU by a hard-coded device."""
    import physmbrl.agents.mbrl.config as config_module
    import physmbrl.devices as devices

    monkeypatch.setattr(config_module, "DEVICES", devices.DEVICES + ("meta",))
    real = devices.resolve_device
    monkeypatch.setattr(devices, "resolve_device", lambda name: name if name == "meta" else real(name))


@pytest.mark.parametrize("model", ["lnn", "dnn", "dlnn"])
def test_mbrl_agent_on_another_device_keeps_every_tensor_there(meta_device, model):
    """Built for a device other than the CPU, every parameter, buffer, flat buffer, gradient and
    optimiser tensor is there; imagination, both losses and the backward stay there; and the
    batches that learn_model and learn_behaviour hand their backend are moved there (the replay,
    its sampling generator and the environment stay on the CPU)."""
    import numpy as np

    from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig

    ag = MBRLAgent(MBRLConfig(urdf="acrobot_damped" if model == "dlnn" else "acrobot", model=model,
                              device="meta", backend="torch", **TINY))
    assert ag.cfg.backend == ag.backend.name == "torch" and ag.device.type == "meta"
    meta = torch.device("meta")
    assert {n: t.device for n, t in agent_tensors(ag) if t.device != meta} == {}
    assert ag.replay.obs.device.type == "cpu" and ag.gen.device.type == "cpu"

    B, T, dt = 5, TINY["horizon"], ag.dtype
    s0 = torch.zeros(B, ag.obs_dim, dtype=dt, device=meta)
    eps = torch.zeros(T, B, ag.action_dim, dtype=dt, device=meta)
    critic_loss, actor_loss = ag.behaviour_losses(*ag.imagine(s0, eps))
    (critic_loss + actor_loss).backward()
    assert critic_loss.device == actor_loss.device == meta
    model_loss = (ag.dynamics(s0, eps[0]) - s0).abs().mean() + (ag.reward_model(s0) - s0[:, 0]).abs().mean()
    model_loss.backward()
    assert model_loss.device == meta

    seen = []

    class Recording:
        def _run(self, *xs):
            seen.append({x.device.type for x in xs})
            return torch.zeros(len(xs[0]), 2, dtype=dt), torch.ones(len(xs[0]), dtype=torch.bool)

        def model_learning(self):
            return self._run

        behaviour_learning = model_learning

    rng = np.random.default_rng(0)
    n = 40
    ag.replay.add(rng.normal(size=(n, ag.obs_dim)), rng.uniform(-1, 1, (n, ag.action_dim)), rng.normal(size=n),
                  rng.normal(size=(n, ag.obs_dim)))
    ag.backend = Recording()
    ag.learn_model(3, chunk=2)
    ag.learn_behaviour(3, chunk=2)
    assert seen == [{"meta"}] * 4


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without a GPU")
def test_train_cuda_without_gpu_is_one_line_and_makes_no_run(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["train", "acrobot", "--device", "cuda", "--out", str(out), *TINY_CLI]) == 2
    line = _error_line(capsys)
    assert line.startswith("physmbrl train: error: --device cuda: torch sees no CUDA GPU here") and "--device cpu" in line
    assert not out.exists()


def test_train_native_backend_on_cuda_is_one_line_and_makes_no_run(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # as if there were a GPU
    out = tmp_path / "r"
    for device in ("cuda", "auto"):
        assert main(["train", "acrobot", "--backend", "native", "--device", device, "--out", str(out), *TINY_CLI]) == 2
        assert _error_line(capsys) == ("physmbrl train: error: --backend native runs on the CPU only (the C++ kernel); "
                                       "with --device cuda use --backend torch or auto, or train with --device cpu")
        assert not out.exists()


def test_train_unknown_device_is_refused_by_name(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["train", "acrobot", "--device", "tpu", "--out", str(out), *TINY_CLI]) == 2
    assert _error_line(capsys) == "physmbrl train: error: --device must be one of auto, cpu, cuda, got 'tpu'"
    assert not out.exists()


def test_mbrl_placement_resolves_and_is_recorded(monkeypatch):
    """auto finds no GPU here: cpu, and the backend auto is native (or torch where no kernel builds);
    with a GPU, auto and cuda take the torch backend."""
    from physmbrl.agents.mbrl import MBRLConfig
    from physmbrl.backends import resolve

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for given in ({}, {"device": "auto"}, {"device": "cpu"}):
        cfg = MBRLConfig(urdf="acrobot", **given)
        cfg.resolve_placement()
        assert (cfg.device, cfg.backend) == ("cpu", resolve("native"))
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    for given in ({"device": "auto"}, {"device": "cuda"}, {"device": "cuda", "backend": "torch"}):
        cfg = MBRLConfig(urdf="acrobot", **given)
        cfg.resolve_placement()
        assert (cfg.device, cfg.backend) == ("cuda", "torch")


def test_train_device_auto_on_a_cpu_machine_records_cpu(tmp_path, capsys, monkeypatch):
    import json

    from physmbrl.backends import resolve

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    out = tmp_path / "r"
    assert main(["train", "acrobot", "--device", "auto", "--out", str(out), *TINY_CLI]) == 0
    hp = json.loads((out / "config.json").read_text())["hyperparameters"]
    assert (hp["device"], hp["backend"]) == ("cpu", resolve("native"))
    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    assert (ck["config"]["device"], ck["config"]["backend"]) == ("cpu", resolve("native"))


def _as_if_trained_on_cuda(run_dir):
    """Rewrite a run's checkpoint as a GPU run writes it: config device cuda, backend torch, and
    every tensor's storage tagged ``cuda:0`` (what ``torch.load`` without ``map_location`` cannot
    read on a machine without a GPU)."""
    import torch.serialization as ser

    path = run_dir / "checkpoint.pt"
    ck = torch.load(path, weights_only=True)
    ck["config"]["device"], ck["config"]["backend"] = "cuda", "torch"
    real = ser.location_tag
    try:
        ser.location_tag = lambda storage: "cuda:0"
        torch.save(ck, path)
    finally:
        ser.location_tag = real
    return path


@pytest.fixture
def cuda_run(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "acrobot", "--out", str(out), *TINY_CLI]) == 0
    capsys.readouterr()
    _as_if_trained_on_cuda(out)
    return out


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a GPU")
def test_a_cuda_trained_checkpoint_loads_evaluates_and_analyses_on_the_cpu(cuda_run, capsys):
    from physmbrl.agents.mbrl import evaluate, load_run

    with pytest.raises(RuntimeError, match="CUDA"):  # the file really is tagged for a GPU
        torch.load(cuda_run / "checkpoint.pt", weights_only=True)
    run = load_run(cuda_run)
    assert run.config.device == "cpu" and run.agent.device == torch.device("cpu")
    assert all(t.device.type == "cpu" for _, t in agent_tensors(run.agent))
    assert len(evaluate(run, episodes=1)) == 1
    assert main(["eval", str(cuda_run), "--episodes", "1"]) == 0
    assert "average return" in capsys.readouterr().out
    assert main(["analyze", str(cuda_run), "--starts", "2", "--horizon", "3", "--out", str(cuda_run.parent / "an")]) == 0
    assert (cuda_run.parent / "an" / "imagination_summary.csv").is_file()
    # a pretrained artifact of it: exported here, then rebuilt into a run directory and loaded here
    from physmbrl import pretrained

    art = pretrained.export(cuda_run, cuda_run.parent / "art.pt", episodes=1)
    assert art["config"]["device"] == "cuda"  # what trained it, as recorded
    rebuilt = pretrained.materialise(cuda_run.parent / "art.pt", root=cuda_run.parent / "cache")
    assert load_run(rebuilt).agent.device == torch.device("cpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the refusal on a machine without a GPU")
def test_resume_keeps_the_recorded_device_unless_given(cuda_run, capsys):
    """A GPU run resumed on a machine without one: refused in one line pointing to --device cpu,
    nothing changed; with --device cpu it continues there and records cpu (the backend chosen
    again as auto does)."""
    from physmbrl.backends import resolve
    from physmbrl.runs.directory import LOCK

    before = {p.name: p.read_bytes() for p in cuda_run.iterdir() if p.is_file()}
    assert main(["train", "--resume", str(cuda_run), "--episodes", "2", "--no-progress"]) == 2
    line = _error_line(capsys)
    assert "--device cuda: torch sees no CUDA GPU here" in line and "use --device cpu" in line
    assert {p.name: p.read_bytes() for p in cuda_run.iterdir() if p.is_file()} == before
    assert not (cuda_run / LOCK).exists()
    assert main(["train", "--resume", str(cuda_run), "--episodes", "2", "--device", "cpu", "--no-progress"]) == 0
    ck = torch.load(cuda_run / "checkpoint.pt", weights_only=True)
    assert (ck["config"]["device"], ck["config"]["backend"]) == ("cpu", resolve("native"))
    assert ck["counters"]["episode"] == 2
