"""Analysis commands never unpickle a run's files; SAC runs carry a weights-only policy.pt.

A crafted SAC run -- its SB3 ``model.zip``, its ``policy.pt`` or its ``checkpoint.pt`` holding
a pickle payload that writes a marker file when unpickled -- is given to every command that
reads runs (report, lyapunov, eval, analyze, replay).  Each test first checks that its payload
is live (unpickling the file does write the marker), so "no marker" means "not unpickled",
not "the payload was broken".  ``physmbrl sac`` writes ``policy.pt`` at every checkpoint; the
plain torch module rebuilt from it computes SB3's ``model.predict(obs, deterministic=True)``
bit for bit.

The report and lyapunov cases fail on the previous version (it called ``SAC.load`` on
model.zip); eval, analyze and replay read MBRL checkpoints only and are here as guards.

``physmbrl sac --resume`` and ``--export-policy`` get the same treatment for every file they
read (checkpoint.pt, state.pt, replay_buffer.npz; of an older run: model.zip, replay_buffer.pkl):
the previous version unpickled model.zip and replay_buffer.pkl (``SAC.load``,
``load_replay_buffer``) in both.
"""

from __future__ import annotations

import base64
import json
import pickle
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from physmbrl.agents.sac import (BUFFER_FILE, CKPT_PREFIX, POLICY_FILE, STATE_FILE, SACConfig, SACRun,
                                 export_policy, load_training_state, policy_payload, read_replay_buffer,
                                 write_policy)
from physmbrl.analysis.policies import LoadedPolicy, SACPolicy, SACPolicyFile, load_policy, read_sac_policy
from physmbrl.cli import main
from physmbrl.runs.directory import RunDir

torch.set_num_threads(1)


class _Payload:
    """Unpickling this runs ``exec``: it writes ``marker``."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (exec, (f"open({self.marker!r}, 'w').write('unpickled')",))


def _crafted_model_zip(path: Path, marker: Path) -> Path:
    """An SB3 model.zip whose "data" entry carries a cloudpickle payload (SB3 unpickles it on load)."""
    blob = base64.b64encode(pickle.dumps(_Payload(marker))).decode()
    data = {"policy_class": {":type:": "<class 'abc.ABCMeta'>", ":serialized:": blob},
            "observation_space": {":type:": "<class 'gymnasium.spaces.box.Box'>", ":serialized:": blob}}
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("data", json.dumps(data))
        z.writestr("_stable_baselines3_version", "2.9.2")
    return path


def _crafted_torch_file(path: Path, marker: Path, like: dict | None = None) -> Path:
    """A torch.save file that looks like ``like`` but holds a pickle payload."""
    torch.save({**(like or {}), "state_dict": _Payload(marker)}, path)
    return path


def _assert_live(load, marker: Path) -> None:
    """The payload works: ``load()`` (a trusting load) writes the marker; then it is removed."""
    try:
        load()
    except Exception:  # noqa: BLE001 - the payload returns None where a real object belongs
        pass
    assert marker.is_file(), "the crafted file's payload did not run when unpickled: the test would prove nothing"
    marker.unlink()


def _one_line_error(err: str, *needles: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    """A real two-episode `physmbrl sac` run (tiny networks, 100 updates), checkpointed every episode."""
    d = tmp_path_factory.mktemp("sac") / "run"
    cfg = SACConfig(steps=2000, seed=0, learning_starts=1900, net_arch=[16, 16], batch_size=32, buffer_size=5000,
                    checkpoint_every=1)
    saved = []
    real_save = SACRun._save

    def spy(self, model, episode, env_steps, wall):
        real_save(self, model, episode, env_steps, wall)
        ck = self.rundir.load_checkpoint()
        pol = self.rundir.path / ck["dir"] / POLICY_FILE
        info = torch.load(pol, weights_only=True)
        saved.append((episode, ck["episode"], info["episode"], info["env_steps"], env_steps))

    mp = pytest.MonkeyPatch()
    mp.setattr(SACRun, "_save", spy)
    try:
        SACRun("pendulum", d, cfg, progress=False).run()
    finally:
        mp.undo()
    # the same run as an older physmbrl sac wrote it: SB3's model.zip and replay_buffer.pkl (made
    # here, from the run's own state, with SB3's savers), no state.pt / replay_buffer.npz
    old = d.parent / "old"
    shutil.copytree(d, old)
    ckd = old / RunDir(old).load_checkpoint()["dir"]
    model = _model_of(old)
    model.save(ckd / "model.zip")
    model.save_replay_buffer(ckd / "replay_buffer.pkl")
    (ckd / STATE_FILE).unlink()
    (ckd / BUFFER_FILE).unlink()
    return d, saved, old


def _model_of(run: Path):
    """The SB3 model of a run's checkpoint, rebuilt from its state.pt (weights only)."""
    from physmbrl.runs.record import read_run_record

    rec = read_run_record(run)
    ckd = run / RunDir(run).load_checkpoint()["dir"]
    runner = SACRun(rec.urdf, run, SACConfig(**rec.hyperparameters), resume=True, progress=False)
    env, _ = runner._make_envs()
    model = runner._new_model(env)
    load_training_state(model, torch.load(ckd / STATE_FILE, weights_only=True), ckd / STATE_FILE)
    read_replay_buffer(model.replay_buffer, ckd / BUFFER_FILE)
    return model


def _old_run(sac_run, dest: Path, model_zip: Path | None = None) -> Path:
    """A copy of the run as an older physmbrl sac left it: model.zip (optionally crafted) and
    replay_buffer.pkl, no policy.pt."""
    shutil.copytree(sac_run[2], dest)
    ckd = dest / RunDir(dest).load_checkpoint()["dir"]
    (ckd / POLICY_FILE).unlink()
    if model_zip is not None:
        shutil.copy(model_zip, ckd / "model.zip")
    return dest


# -- policy.pt -----------------------------------------------------------------------------------

def test_sac_writes_policy_pt_at_every_checkpoint_and_the_end(sac_run):
    d, saved = sac_run[:2]
    # (episode saved, checkpoint.pt's episode, policy.pt's episode, policy.pt's env_steps, env steps)
    assert saved == [(1, 1, 1, 1000, 1000), (2, 2, 2, 2000, 2000)]
    ck = RunDir(d).load_checkpoint()
    assert ck["dir"] == f"{CKPT_PREFIX}2" and (d / ck["dir"] / POLICY_FILE).is_file()
    assert len(list(d.glob(CKPT_PREFIX + "*"))) == 1 and not list(d.rglob("*.tmp"))


def _plain(x) -> bool:
    """Only plain types and tensors (what weights_only=True accepts, without relying on it)."""
    if isinstance(x, dict):
        return all(isinstance(k, str) and _plain(v) for k, v in x.items())
    if isinstance(x, list):
        return all(_plain(v) for v in x)
    return x is None or isinstance(x, (bool, int, float, str, torch.Tensor))


def test_policy_pt_of_a_run_is_plain_and_reproduces_sb3_predict_exactly(sac_run):
    d = sac_run[0]
    ckd = d / RunDir(d).load_checkpoint()["dir"]
    raw = torch.load(ckd / POLICY_FILE, weights_only=True)
    assert _plain(raw) and raw["format"] == "physmbrl-sac-policy" and raw["format_version"] == 1
    assert (raw["obs_dim"], raw["action_dim"], raw["hidden"], raw["activation"]) == (3, 1, [16, 16], "ReLU")
    model = _model_of(d)
    lp = load_policy(d)
    assert isinstance(lp, LoadedPolicy) and lp.method == "sac" and isinstance(lp.loaded, SACPolicyFile)
    assert isinstance(lp.policy, SACPolicy)
    assert not any("stable_baselines3" in type(m).__module__ for m in lp.policy.modules())
    obs = np.random.default_rng(0).standard_normal((2000, 3)) * np.array([1.0, 1.0, 8.0])
    expect, _ = model.predict(obs, deterministic=True)
    got = lp.policy(torch.as_tensor(obs, dtype=torch.float32)).detach().numpy()
    assert got.dtype == expect.dtype and np.array_equal(got, expect)
    assert np.array_equal(lp.loaded.predict(obs, deterministic=True)[0], expect)
    assert np.array_equal(lp.loaded.predict(obs[0], deterministic=True)[0], model.predict(obs[0], deterministic=True)[0])
    with pytest.raises(ValueError, match="deterministic"):
        lp.loaded.predict(obs)
    # float64 in, float64 out, differentiable (the finite-time MLE needs da/ds)
    x = torch.as_tensor(obs[:4], dtype=torch.float64).requires_grad_(True)
    a = lp.policy(x)
    (g,) = torch.autograd.grad(a.sum(), x)
    assert a.dtype == torch.float64 and float(g.abs().sum()) > 0


def test_policy_pt_reproduces_predict_for_other_architectures_and_action_bounds(tmp_path):
    """Non-symmetric action bounds (the rescaling matters), Tanh, three hidden layers, 2-D actions."""
    import gymnasium as gym
    from stable_baselines3 import SAC

    class Box(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (4,), np.float64)
        action_space = gym.spaces.Box(np.array([-2.0, 0.0], np.float32), np.array([3.0, 0.5], np.float32))

        def reset(self, *, seed=None, options=None):
            return np.zeros(4), {}

        def step(self, action):
            return np.zeros(4), 0.0, False, False, {}

    model = SAC("MlpPolicy", Box(), policy_kwargs={"net_arch": [32, 8, 16], "activation_fn": torch.nn.Tanh},
                seed=3, device="cpu")
    with torch.no_grad():  # move the weights off their initialisation, biases included
        for p in model.policy.actor.parameters():
            p.add_(0.3 * torch.randn_like(p))
    path = write_policy(model, tmp_path / POLICY_FILE, episode=7)
    pf = read_sac_policy(path)
    assert pf.info["hidden"] == [32, 8, 16] and pf.info["activation"] == "Tanh" and pf.info["episode"] == 7
    obs = np.random.default_rng(1).standard_normal((1000, 4)) * 4
    expect, _ = model.predict(obs, deterministic=True)
    assert np.array_equal(pf.predict(obs, deterministic=True)[0], expect)
    assert (expect[:, 0] > 1).any() and (expect[:, 1] >= 0).all()  # the bounds are used, not [-1, 1]
    # unsupported actors are refused when writing, not silently mis-described
    sde = SAC("MlpPolicy", Box(), use_sde=True, policy_kwargs={"net_arch": [8]}, device="cpu")
    with pytest.raises(ValueError, match="gSDE"):
        policy_payload(sde)


@pytest.mark.parametrize("tamper, needle", [
    (lambda d: d.update(format="something-else"), "format"),
    (lambda d: d.update(activation="Identity; import os"), "activation"),
    (lambda d: d.update(hidden=[10**9, 16]), "state_dict"),
    (lambda d: d["state_dict"].pop("mu.bias"), "state_dict"),
    (lambda d: d.update(action_low=torch.full((1,), float("nan"))), "action_low"),
])
def test_a_malformed_policy_pt_is_refused_in_one_line(sac_run, tmp_path, tamper, needle):
    d = sac_run[0]
    data = torch.load(d / RunDir(d).load_checkpoint()["dir"] / POLICY_FILE, weights_only=True)
    tamper(data)
    torch.save(data, tmp_path / POLICY_FILE)
    with pytest.raises(ValueError, match=needle) as exc:
        read_sac_policy(tmp_path / POLICY_FILE)
    assert "\n" not in str(exc.value)


# -- crafted runs: nothing is unpickled -------------------------------------------------------------

READERS = ["report", "lyapunov", "eval", "analyze", "replay"]


def _read_with(cmd: str, run: Path, tmp: Path) -> list[str]:
    if cmd == "report":  # the sweep layout: SWEEP/pendulum/sac/seed0
        sweep = tmp / "sweep"
        (sweep / "pendulum" / "sac").mkdir(parents=True)
        shutil.move(str(run), sweep / "pendulum" / "sac" / "seed0")
        return ["report", str(sweep), "--episodes", "1", "--starts", "10", "--out", str(tmp / "table")]
    return {"lyapunov": ["lyapunov", "pendulum", "--checkpoint", str(run), "--episodes", "1",
                         "--episode-length", "20", "--no-progress"],
            "eval": ["eval", str(run), "--episodes", "1"],
            "analyze": ["analyze", str(run), "--starts", "10", "--out", str(tmp / "analysis_out")],
            "replay": ["replay", str(run), "--html", str(tmp / "replay.html")]}[cmd]


def _run_reader(cmd, run, tmp, capsys):
    argv = _read_with(cmd, run, tmp)
    capsys.readouterr()
    rc = main(argv)
    out = capsys.readouterr()
    if cmd == "report":  # one bad run does not stop the table: it is a warning line, exit 0
        assert rc == 0
        warn = [ln for ln in out.err.splitlines() if ln.startswith("warning:")]
        assert len(warn) == 1 and "Traceback" not in out.err, out.err
        return warn[0]
    assert rc == 2
    return _one_line_error(out.err, f"physmbrl {cmd}: error:")


@pytest.mark.parametrize("cmd", READERS)
def test_readers_never_unpickle_a_crafted_model_zip(sac_run, tmp_path, capsys, cmd):
    from stable_baselines3 import SAC

    marker = tmp_path / "UNPICKLED"
    zip_ = _crafted_model_zip(tmp_path / "crafted.zip", marker)
    _assert_live(lambda: SAC.load(zip_, device="cpu"), marker)
    run = _old_run(sac_run, tmp_path / "run", model_zip=zip_)
    line = _run_reader(cmd, run, tmp_path, capsys)
    assert not marker.exists(), f"physmbrl {cmd} unpickled the crafted model.zip"
    if cmd in ("report", "lyapunov"):  # the SAC readers say how to make policy.pt
        assert "policy.pt" in line and "physmbrl sac --export-policy" in line


@pytest.mark.parametrize("cmd", READERS)
def test_readers_never_unpickle_a_crafted_policy_pt(sac_run, tmp_path, capsys, cmd):
    marker = tmp_path / "UNPICKLED"
    pol = _crafted_torch_file(tmp_path / "crafted.pt", marker, {"format": "physmbrl-sac-policy", "format_version": 1})
    _assert_live(lambda: torch.load(pol, weights_only=False), marker)
    run = _old_run(sac_run, tmp_path / "run", model_zip=_crafted_model_zip(tmp_path / "crafted.zip", marker))
    shutil.copy(pol, run / RunDir(run).load_checkpoint()["dir"] / POLICY_FILE)
    line = _run_reader(cmd, run, tmp_path, capsys)
    assert not marker.exists(), f"physmbrl {cmd} unpickled the crafted policy.pt or model.zip"
    if cmd in ("report", "lyapunov"):
        assert "not a usable physmbrl SAC policy file" in line


@pytest.mark.parametrize("cmd", ["report", "lyapunov"])
def test_readers_never_unpickle_a_crafted_checkpoint_pt(sac_run, tmp_path, capsys, cmd):
    marker = tmp_path / "UNPICKLED"
    run = _old_run(sac_run, tmp_path / "run", model_zip=_crafted_model_zip(tmp_path / "crafted.zip", marker))
    ck = _crafted_torch_file(run / "checkpoint.pt", marker, {"episode": 2, "env_steps": 2000, "dir": "sac_ckpt_2"})
    _assert_live(lambda: torch.load(ck, weights_only=False), marker)
    line = _run_reader(cmd, run, tmp_path, capsys)
    assert not marker.exists() and "checkpoint.pt" in line


def test_checkpoint_dir_cannot_point_outside_the_run(sac_run, tmp_path, capsys):
    run = _old_run(sac_run, tmp_path / "run")
    torch.save({"episode": 2, "env_steps": 2000, "dir": "../elsewhere"}, run / "checkpoint.pt")
    assert main(["lyapunov", "pendulum", "--checkpoint", str(run), "--no-progress"]) == 2
    _one_line_error(capsys.readouterr().err, "not a SAC checkpoint", "../elsewhere")


# -- the old run, made readable on the user's word ------------------------------------------------

def test_export_policy_makes_an_old_run_readable(sac_run, tmp_path, capsys):
    run = _old_run(sac_run, tmp_path / "run")
    capsys.readouterr()
    assert main(["lyapunov", "pendulum", "--checkpoint", str(run), "--episodes", "1", "--episode-length", "20",
                 "--no-progress"]) == 2
    _one_line_error(capsys.readouterr().err, f"physmbrl sac --export-policy {run}")
    assert main(["sac", "--export-policy", str(run)]) == 0
    assert "wrote" in capsys.readouterr().out
    ckd = run / RunDir(run).load_checkpoint()["dir"]
    a = torch.load(ckd / POLICY_FILE, weights_only=True)
    b = torch.load(sac_run[0] / ckd.name / POLICY_FILE, weights_only=True)  # what the run itself wrote
    assert {k: v for k, v in a.items() if k != "state_dict"} == {k: v for k, v in b.items() if k != "state_dict"}
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in b["state_dict"])
    assert main(["lyapunov", "pendulum", "--checkpoint", str(run), "--episodes", "1", "--episode-length", "20",
                 "--no-progress"]) == 0
    assert "sac policy" in capsys.readouterr().out
    assert export_policy(run) == (ckd / POLICY_FILE, False)  # already there: nothing unpickled
    assert main(["sac", "--export-policy", str(tmp_path / "nothing")]) == 2
    _one_line_error(capsys.readouterr().err, "no such run directory")


def test_report_computes_the_mle_of_a_new_sac_run(sac_run, tmp_path, capsys):
    sweep = tmp_path / "sweep"
    shutil.copytree(sac_run[0], sweep / "pendulum" / "sac" / "seed0")
    assert main(["report", str(sweep), "--episodes", "1", "--starts", "10"]) == 0
    out = capsys.readouterr()
    assert "warning" not in out.err, out.err
    table1 = out.out.split("Per run: how much training derailed.")[0]  # not the robustness table after it
    row = [ln for ln in table1.splitlines() if ln.startswith("| pendulum | sac |")]
    assert len(row) == 1 and row[0].split("|")[9].strip() != "--"  # the finite-time MLE was computed


def test_sac_help_says_nothing_is_unpickled(capsys):
    with pytest.raises(SystemExit):
        main(["sac", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "No file is unpickled" in text and "are refused, never unpickled: retrain them" in text
    assert "never its pickled data" in text and "TRUST" not in text


# -- physmbrl sac itself: --resume and --export-policy never unpickle ------------------------------

def _craft_pickle(path: Path, marker: Path) -> Path:
    path.write_bytes(pickle.dumps(_Payload(marker)))
    return path


def _craft_resume(place: str, run: Path, marker: Path, tmp: Path) -> str:
    """Put a crafted file at ``place`` of ``run``; checks its payload is live; returns the
    text the refusal must name."""
    ckd = run / RunDir(run).load_checkpoint()["dir"]
    if place == "checkpoint.pt":
        f = _crafted_torch_file(run / "checkpoint.pt", marker, {"episode": 2, "env_steps": 2000, "dir": ckd.name})
        _assert_live(lambda: torch.load(f, weights_only=False), marker)
        return "checkpoint.pt"
    if place == "state.pt":
        f = _crafted_torch_file(ckd / STATE_FILE, marker, {"format": "physmbrl-sac-state", "format_version": 1})
        _assert_live(lambda: torch.load(f, weights_only=False), marker)
        return STATE_FILE
    if place == "replay_buffer.npz (a pickle)":
        f = _craft_pickle(ckd / BUFFER_FILE, marker)
        _assert_live(lambda: np.load(f, allow_pickle=True), marker)
        return BUFFER_FILE
    if place == "replay_buffer.npz (an object array)":
        with np.load(ckd / BUFFER_FILE) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["observations"] = np.array([_Payload(marker)], dtype=object)
        with open(ckd / BUFFER_FILE, "wb") as fh:
            np.savez(fh, **arrays)
        _assert_live(lambda: np.load(ckd / BUFFER_FILE, allow_pickle=True)["observations"], marker)
        return BUFFER_FILE
    if place == "state.pt (tensors that do not fit)":
        st = torch.load(ckd / STATE_FILE, weights_only=True)
        st["actor"]["mu.weight"] = torch.zeros(5, 5)
        torch.save(st, ckd / STATE_FILE)
        return STATE_FILE
    raise AssertionError(place)


RESUME_PLACES = ["checkpoint.pt", "state.pt", "replay_buffer.npz (a pickle)", "replay_buffer.npz (an object array)",
                 "state.pt (tensors that do not fit)"]


@pytest.mark.parametrize("place", RESUME_PLACES)
def test_sac_resume_never_unpickles_a_crafted_file(sac_run, tmp_path, capsys, place):
    """``sac --resume RUN --steps 3000`` (extending the finished run, so everything is read)
    refuses in one line, runs no payload, and changes nothing: DONE and metrics stay."""
    marker = tmp_path / "UNPICKLED"
    run = tmp_path / "run"
    shutil.copytree(sac_run[0], run)
    needle = _craft_resume(place, run, marker, tmp_path)
    metrics = (run / "metrics.csv").read_bytes()
    capsys.readouterr()
    assert main(["sac", "--resume", str(run), "--steps", "3000", "--no-progress"]) == 2
    _one_line_error(capsys.readouterr().err, "physmbrl sac: error:", needle)
    assert not marker.exists(), f"physmbrl sac --resume unpickled the crafted {place}"
    assert RunDir(run).done and (run / "metrics.csv").read_bytes() == metrics


def test_sac_resume_refuses_a_run_of_an_older_physmbrl_without_unpickling(sac_run, tmp_path, capsys):
    from stable_baselines3 import SAC

    marker = tmp_path / "UNPICKLED"
    zip_ = _crafted_model_zip(tmp_path / "crafted.zip", marker)
    _assert_live(lambda: SAC.load(zip_, device="cpu"), marker)
    run = _old_run(sac_run, tmp_path / "run", model_zip=zip_)
    pkl = _craft_pickle(run / RunDir(run).load_checkpoint()["dir"] / "replay_buffer.pkl", marker)
    _assert_live(lambda: pickle.loads(pkl.read_bytes()), marker)  # what SB3's load_replay_buffer does
    for extra in ([], ["--steps", "3000"]):
        capsys.readouterr()
        assert main(["sac", "--resume", str(run), "--no-progress", *extra]) == 2
        line = _one_line_error(capsys.readouterr().err)
        assert line == (f"physmbrl sac: error: {run} was written by an older physmbrl (SB3 pickle files); "
                        f"it cannot be resumed safely; retrain it")
        assert not marker.exists() and RunDir(run).done
    # a fresh `sac --out` into it does not suggest the --resume that would be refused
    assert main(["sac", "pendulum", "--out", str(run), "--steps", "1000", "--no-progress"]) == 2
    line = _one_line_error(capsys.readouterr().err, "choose another --out", "older physmbrl")
    assert f"--resume {run}" not in line and not marker.exists()


EXPORT_PLACES = ["checkpoint.pt", "state.pt", "model.zip (pickled data)", "model.zip (pickled policy.pth)"]


@pytest.mark.parametrize("place", EXPORT_PLACES)
def test_sac_export_policy_never_unpickles_a_crafted_file(sac_run, tmp_path, capsys, place):
    from stable_baselines3 import SAC

    marker = tmp_path / "UNPICKLED"
    if place.startswith("model.zip"):
        zip_ = tmp_path / "crafted.zip"
        if place == "model.zip (pickled data)":
            _crafted_model_zip(zip_, marker)
            _assert_live(lambda: SAC.load(zip_, device="cpu"), marker)
        else:  # SB3's real zip, its policy.pth replaced by a pickle payload
            src = sac_run[2] / RunDir(sac_run[2]).load_checkpoint()["dir"] / "model.zip"
            evil = _crafted_torch_file(tmp_path / "policy.pth", marker)
            _assert_live(lambda: torch.load(evil, weights_only=False), marker)
            with zipfile.ZipFile(src) as zin, zipfile.ZipFile(zip_, "w") as zout:
                for name in zin.namelist():
                    zout.writestr(name, evil.read_bytes() if name == "policy.pth" else zin.read(name))
        run = _old_run(sac_run, tmp_path / "run", model_zip=zip_)
        needle = "model.zip"
    else:
        run = tmp_path / "run"
        shutil.copytree(sac_run[0], run)
        (run / RunDir(run).load_checkpoint()["dir"] / POLICY_FILE).unlink()
        needle = _craft_resume(place, run, marker, tmp_path)
    capsys.readouterr()
    assert main(["sac", "--export-policy", str(run)]) == 2
    _one_line_error(capsys.readouterr().err, "physmbrl sac: error:", needle)
    assert not marker.exists(), f"physmbrl sac --export-policy unpickled the crafted {place}"
    assert not list(run.rglob(POLICY_FILE)) and not list(run.rglob("*.tmp"))


def test_export_policy_of_a_new_run_rebuilds_policy_pt_from_state_pt(sac_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(sac_run[0], run)
    ckd = run / RunDir(run).load_checkpoint()["dir"]
    (ckd / POLICY_FILE).unlink()
    assert main(["sac", "--export-policy", str(run)]) == 0
    a = torch.load(ckd / POLICY_FILE, weights_only=True)
    b = torch.load(sac_run[0] / ckd.name / POLICY_FILE, weights_only=True)
    assert {k: v for k, v in a.items() if k not in ("state_dict", "action_low", "action_high")} == \
        {k: v for k, v in b.items() if k not in ("state_dict", "action_low", "action_high")}
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in b["state_dict"])
