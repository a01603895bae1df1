"""The run record (config.json) and the one load_policy: round trip, the previous version's
formats, the same shape for MBRL and SAC runs, the checkpoint opened once, the paper's facts
in one place."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from physmbrl import paper
from physmbrl.analysis.policies import LoadedPolicy, load_policy
from physmbrl.runs.directory import RunDir
from physmbrl.runs.record import RunRecord, read_run_record

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
ARGV = [".venv/bin/physmbrl", "train", "urdf/pendulum.urdf"]
CREATED = "2026-12-13T11:28:18"

# As committed under benchmarks/results/ by the previous version (abridged hyperparameters).
OLD_MBRL = {"actor_hidden": [256, 256], "algorithm": "mbrl", "argv": ARGV, "created": CREATED, "dtype": "float64",
            "episodes": 6, "horizon": 16, "lr": 0.0003, "model": "dnn", "model_hidden": [64, 64],
            "physmbrl_version": "0.1.0", "seed": 0, "threads": 1, "urdf": "urdf/pendulum.urdf"}
SAC_HP = {"batch_size": 256, "buffer_size": 1000000, "checkpoint_every": 10, "device": "cpu", "ent_coef": "auto",
          "eval_episodes": 1, "gamma": 0.99, "gradient_steps": 1, "learning_rate": 0.0003, "learning_starts": 10000,
          "net_arch": [256, 256], "seed": 0, "steps": 300000, "target_entropy": "auto", "tau": 0.005, "threads": 1,
          "train_freq": 1}
SAC_EXTRA = {"dt": 0.02, "episode_length": 1000, "episodes": 300, "stable_baselines3_version": "2.9.2"}
OLD_SAC = {"algorithm": "stable_baselines3.SAC", "argv": ARGV, "created": CREATED, "method": "sac",
           "physmbrl_version": "0.1.0", "sac": SAC_HP, "system": "pendulum", "urdf": "urdf/pendulum.urdf",
           **SAC_EXTRA}


def _write_raw(d: Path, cfg: dict) -> Path:
    d.mkdir(parents=True, exist_ok=True)
    (d / "config.json").write_text(json.dumps(cfg))
    return d


def _new_mbrl_record() -> RunRecord:
    hp = {k: v for k, v in OLD_MBRL.items() if k not in ("algorithm", "argv", "created", "physmbrl_version")}
    return RunRecord("mbrl-dnn", urdf="urdf/pendulum.urdf", seed=0, dtype="float64", physmbrl_version="0.1.0",
                     hyperparameters=hp, argv=ARGV, created=CREATED)


def _new_sac_record() -> RunRecord:
    return RunRecord("sac", urdf="urdf/pendulum.urdf", seed=0, dtype="float32", physmbrl_version="0.1.0",
                     hyperparameters=SAC_HP, argv=ARGV, created=CREATED, extra=SAC_EXTRA)


# -- the record ---------------------------------------------------------------------------------
@pytest.mark.parametrize("make", [_new_mbrl_record, _new_sac_record,
                                  lambda: RunRecord("fake", system="acrobot", seed=3, extra={"episodes": 2})])
def test_record_round_trips(tmp_path, make):
    written = RunDir(tmp_path, tensorboard=False).write_record(make())
    assert read_run_record(tmp_path) == written
    assert written.argv is not None and written.created and written.physmbrl_version


def test_write_record_stamps_command_line_time_and_version(tmp_path):
    written = RunDir(tmp_path, tensorboard=False).write_record(RunRecord("sac", urdf="pendulum", seed=1))
    raw = json.loads((tmp_path / "config.json").read_text())
    assert raw["argv"] == written.argv and raw["created"] == written.created
    assert raw["physmbrl_version"] == written.physmbrl_version and raw["record_format"] == 1
    assert written.system == "pendulum"  # the URDF's stem


@pytest.mark.parametrize("old, new", [(OLD_MBRL, _new_mbrl_record), (OLD_SAC, _new_sac_record)])
def test_previous_formats_read_to_the_same_record(tmp_path, old, new):
    from_old = read_run_record(_write_raw(tmp_path / "old", old))
    RunDir(tmp_path / "new", tensorboard=False).write_record(new())
    assert from_old == read_run_record(tmp_path / "new") == new()


def test_mbrl_record_call_reads_like_the_previous_mbrl_format(tmp_path):
    """The record MBRL's train() writes (this exact call) and its previous write_config dict
    read to the same record."""
    from physmbrl.agents.mbrl import MBRLConfig
    config = MBRLConfig(urdf="urdf/acrobot.urdf", model="lnn", seed=7, dtype="float32")
    rd = RunDir(tmp_path / "new", tensorboard=False)
    rd.write_record(RunRecord(f"mbrl-{config.model}", urdf=config.urdf, seed=config.seed, dtype=config.dtype,
                              hyperparameters=config.to_dict()))
    new = read_run_record(tmp_path / "new")
    RunDir(tmp_path / "old", tensorboard=False).write_config({"algorithm": "mbrl", **config.to_dict()})
    old = read_run_record(tmp_path / "old")
    assert (new.method, new.system, new.seed, new.dtype) == ("mbrl-lnn", "acrobot", 7, "float32")
    assert {**vars(old), "created": None, "argv": None} == {**vars(new), "created": None, "argv": None}
    assert MBRLConfig.from_dict(new.hyperparameters) == config
    assert "model" not in rd.read_config() and rd.read_config()["hyperparameters"]["model"] == "lnn"


def test_previous_formats_fields(tmp_path):
    m = read_run_record(_write_raw(tmp_path / "m", OLD_MBRL))
    assert (m.method, m.system, m.urdf, m.seed, m.dtype) == ("mbrl-dnn", "pendulum", "urdf/pendulum.urdf", 0, "float64")
    assert m.hyperparameters["model"] == "dnn" and "algorithm" not in m.hyperparameters and m.extra == {}
    s = read_run_record(_write_raw(tmp_path / "s", {**OLD_SAC, "resumed_from_episode": 0}))
    assert (s.method, s.system, s.seed, s.dtype, s.hyperparameters) == ("sac", "pendulum", 0, "float32", SAC_HP)
    assert s.extra == {**SAC_EXTRA, "resumed_from_episode": 0}
    # what hand-made run directories in the tests write
    r = read_run_record(_write_raw(tmp_path / "r", {"method": "sac", "algorithm": "stable_baselines3.SAC",
                                                     "system": "acrobot", "seed": 4}))
    assert (r.method, r.system, r.seed) == ("sac", "acrobot", 4)
    c = read_run_record(_write_raw(tmp_path / "c", {"algorithm": "stable_baselines3.SAC", "urdf": "cartpole",
                                                     "dt": 0.01}))
    assert (c.method, c.system, c.urdf, c.extra) == ("sac", "cartpole", "cartpole", {"dt": 0.01})
    f = read_run_record(_write_raw(tmp_path / "f", {"method": "fake", "system": "pendulum", "seed": 2, "episodes": 3}))
    assert (f.method, f.system, f.seed, f.extra) == ("fake", "pendulum", 2, {"episodes": 3})
    lnn = read_run_record(_write_raw(tmp_path / "l", {"model": "lnn", "urdf": "urdf/pendulum.urdf", "seed": 0}))
    assert lnn.method == "mbrl-lnn" and read_run_record(tmp_path / "l").method == "mbrl-lnn"


@pytest.mark.parametrize("d", sorted(p.parent for p in (ROOT / "benchmarks" / "results").glob("*/config.json")))
def test_committed_runs_read(d):
    rec = read_run_record(d)
    expect = {"pendulum_dnn_s0": "mbrl-dnn", "pendulum_lnn_s0": "mbrl-lnn", "sac_acrobot_s0": "sac",
              "sac_pendulum_s0": "sac"}
    assert rec.method == expect.get(d.name, rec.method) and rec.seed == 0
    assert rec.system in paper.SYSTEMS and rec.urdf.endswith(f"{rec.system}.urdf") and rec.hyperparameters


RECORD_KEYS = {"method", "system", "urdf", "seed", "dtype", "physmbrl_version", "hyperparameters", "argv", "created",
               "record_format"}


def test_new_files_write_no_previous_keys(tmp_path):
    """config.json holds the record's fields and extras only (before: also the previous
    version's "algorithm", the flat MBRL hyperparameters and SAC's "sac" copy)."""
    RunDir(tmp_path / "m", tensorboard=False).write_record(_new_mbrl_record())
    RunDir(tmp_path / "s", tensorboard=False).write_record(_new_sac_record())
    m = json.loads((tmp_path / "m" / "config.json").read_text())
    s = json.loads((tmp_path / "s" / "config.json").read_text())
    assert set(m) == RECORD_KEYS and m["hyperparameters"]["model"] == "dnn"
    assert set(s) == RECORD_KEYS | set(SAC_EXTRA) and s["hyperparameters"] == SAC_HP


@pytest.mark.parametrize("new, previous", [(_new_mbrl_record, lambda hp: {"algorithm": "mbrl", **hp}),
                                           (_new_sac_record, lambda hp: {"algorithm": "stable_baselines3.SAC",
                                                                         "sac": dict(hp)})])
def test_record_files_with_the_previous_keys_still_read(tmp_path, new, previous):
    """Run directories written before carry the previous keys beside record_format 1: they read
    to the same record, the copies not in ``extra``."""
    rec = new()
    _write_raw(tmp_path, {**previous(rec.hyperparameters), **rec.to_json()})
    assert read_run_record(tmp_path) == rec and set(read_run_record(tmp_path).extra) == set(rec.extra)


def test_missing_or_broken_record(tmp_path):
    with pytest.raises(FileNotFoundError):
        read_run_record(tmp_path)
    assert read_run_record(tmp_path, missing_ok=True) == RunRecord.unknown()
    (tmp_path / "config.json").write_text("{not json")
    with pytest.raises(ValueError):
        read_run_record(tmp_path)
    assert read_run_record(tmp_path, missing_ok=True).method == "unknown"


# -- one load_policy ----------------------------------------------------------------------------
@pytest.fixture(scope="module")
def mbrl_run(tmp_path_factory):
    from physmbrl.agents.mbrl import MBRLConfig, train
    d = tmp_path_factory.mktemp("mbrl") / "run"
    cfg = MBRLConfig(urdf="pendulum", model="dnn", episodes=1, random_episodes=1, model_batches=20,
                     behaviour_batches=3, episode_length=30, horizon=4, heldout_every=5, heldout_size=20,
                     eval_episodes=1, actor_hidden=(32, 32), critic_hidden=(32, 32), model_hidden=(16, 16),
                     reward_hidden=(16, 16), target_update_every=2, dtype="float64")
    train(cfg, d, progress=False)
    return d, cfg


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    from physmbrl.agents.sac import SACConfig, SACRun
    d = tmp_path_factory.mktemp("sac") / "run"
    cfg = SACConfig(steps=1000, seed=0, learning_starts=500, net_arch=[16, 16], batch_size=32, buffer_size=5000,
                    checkpoint_every=1)
    SACRun("pendulum", d, cfg, progress=False).run()
    return d, cfg


def _count_checkpoint_loads(monkeypatch) -> list:
    opened = []
    real = torch.load

    def counting(f, *a, **kw):
        if Path(str(f)).name == "checkpoint.pt":
            opened.append(str(f))
        return real(f, *a, **kw)
    monkeypatch.setattr(torch, "load", counting)
    return opened


def test_agents_write_one_record_format(mbrl_run, sac_run):
    (md, mcfg), (sd, scfg) = mbrl_run, sac_run
    m, s = read_run_record(md), read_run_record(sd)
    assert (m.method, m.system, m.seed, m.dtype) == ("mbrl-dnn", "pendulum", 0, "float64")
    assert m.hyperparameters == json.loads(json.dumps(mcfg.to_dict()))
    assert (s.method, s.system, s.urdf, s.seed, s.dtype) == ("sac", "pendulum", "pendulum", 0, "float32")
    assert s.hyperparameters == scfg.to_dict() and s.extra["episodes"] == 1 and s.extra["dt"] == 0.02
    assert json.loads((sd / "config.json").read_text())["record_format"] == 1


@pytest.mark.parametrize("which", ["mbrl", "sac"])
@pytest.mark.parametrize("as_file", [False, True])
def test_load_policy_one_shape_checkpoint_opened_once(mbrl_run, sac_run, monkeypatch, which, as_file):
    d = (mbrl_run if which == "mbrl" else sac_run)[0]
    opened = _count_checkpoint_loads(monkeypatch)
    lp = load_policy(d / "checkpoint.pt" if as_file else d)
    assert opened == [str(d / "checkpoint.pt")]
    assert isinstance(lp, LoadedPolicy) and lp.record == read_run_record(d)
    assert lp.method == ("mbrl-dnn" if which == "mbrl" else "sac") and lp.system.name == "pendulum"
    system, policy = lp.system, lp.policy
    obs = torch.tensor([[1.0, 0.0, 0.5], [-1.0, 0.1, 0.0]], dtype=torch.float64, requires_grad=True)
    a = policy(obs)
    assert a.shape == (2, 1) and a.dtype == torch.float64 and float(a.detach().abs().max()) <= 1.0
    (da,) = torch.autograd.grad(a.sum(), obs)
    assert da.shape == (2, 3) and float(da.abs().sum()) > 0
    if which == "mbrl":
        assert lp.loaded.policy is lp.policy and set(lp.loaded.replay) == {"obs", "action", "reward", "next_obs"}
    else:
        np.testing.assert_allclose(a.detach().numpy(), lp.loaded.predict(obs.detach().numpy().astype(np.float32),
                                                                          deterministic=True)[0], atol=1e-6)


def test_load_policy_without_record_reads_the_checkpoint(mbrl_run, tmp_path):
    (tmp_path / "lone").mkdir()
    shutil.copy(mbrl_run[0] / "checkpoint.pt", tmp_path / "lone" / "checkpoint.pt")
    lp = load_policy(tmp_path / "lone")
    assert lp.method == "mbrl-dnn" and lp.record.system == "pendulum" and lp.record.seed == 0
    with pytest.raises(FileNotFoundError):
        load_policy(tmp_path / "nothing")


def test_sac_resume_upgrades_a_previous_format_record(sac_run, tmp_path):
    from physmbrl.agents.sac import SACConfig, SACRun
    d = tmp_path / "run"
    shutil.copytree(sac_run[0], d)
    (d / "DONE").unlink()
    hp = sac_run[1].to_dict()
    _write_raw(d, {**OLD_SAC, "sac": hp, "urdf": "pendulum", "episodes": 1, "resumed_from_episode": 0})
    SACRun("pendulum", d, SACConfig(**{**hp, "steps": 2000}), resume=True, progress=False).run()
    rec = read_run_record(d)
    assert rec.method == "sac" and rec.hyperparameters == {**hp, "steps": 2000} and rec.extra["episodes"] == 2
    assert rec.extra["resumes"][-1]["episode"] == 1 and rec.extra["resumed_from_episode"] == 0
    assert (rec.argv, rec.created) == (ARGV, CREATED)  # the original command line stays
    raw = json.loads((d / "config.json").read_text())
    assert raw["hyperparameters"]["steps"] == 2000 and raw["record_format"] == 1 and "sac" not in raw


# -- the paper's facts ---------------------------------------------------------------------------
def test_paper_facts_have_one_home():
    from physmbrl.env import gym_ids
    from physmbrl.experiments import grid as sweep
    from physmbrl.experiments import table1 as report
    assert tuple(gym_ids().values())[:7] == paper.SYSTEMS == tuple(paper.RETURNS)
    assert tuple(report.METHOD_ORDER) == paper.METHODS
    assert sweep.default_steps("mbrl-lnn", "pendulum") == 125_000 and sweep.default_steps("sac", "acrobot") == 10_000_000
    assert sweep.default_steps("mbrl-dnn", "my_robot") == 2_000_000 and sweep.default_steps("fake", "pendulum") == 1_000_000
    for s in paper.SIMPLE_SYSTEMS:
        assert sweep.default_steps("sac", s) == 1_250_000 and sweep.default_steps("mbrl-dnn", s) == 250_000


def test_the_dlnn_and_the_damped_systems_take_the_budgets_of_what_they_extend():
    """The paper has neither: without a rule the DLNN got 1 M steps everywhere, and the damped
    pendulum the hard systems' budgets."""
    from physmbrl.experiments import grid
    for system in paper.SYSTEMS:
        assert grid.default_steps("mbrl-dlnn", system) == grid.default_steps("mbrl-lnn", system) == paper.steps("mbrl-lnn", system)
    for system in ("pendulum", "cartpole", "acrobot"):
        for method in ("mbrl-lnn", "mbrl-dnn", "mbrl-dlnn", "sac"):
            assert grid.default_steps(method, system + "_damped") == grid.default_steps(method, system)
    assert grid.default_steps("mbrl-dlnn", "pendulum_damped") == 125_000
    assert grid.default_steps("mbrl-dlnn", "acrobot_damped") == 500_000
    assert grid.default_steps("mbrl-lnn", "my_robot_damped") == 500_000  # not a paper system's variant: the hard budget
    specs = grid.plan("/tmp/physmbrl-unused-sweep", ["pendulum_damped", "acrobot_damped"], ["mbrl-dlnn"], [0])
    assert [s.episodes for s in specs] == [115, 490]  # learning episodes after the 10 random ones
