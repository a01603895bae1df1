"""Pretrained artifacts: weights only, exactly the run's policy, and refused when altered."""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from physmbrl import pretrained as P
from physmbrl.agents.mbrl import MBRLConfig, evaluate, load_run
from physmbrl.agents.mbrl.loop import train
from physmbrl.cli import main
from tiny import PAPER_SHAPED, tiny

TINY = tiny(model_batches=20, behaviour_batches=3, **PAPER_SHAPED, target_update_every=2, dtype="float64")


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A tiny acrobot LNN run, its artifact (installed in a scratch artifact folder) and a cache."""
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("pre")
    train(MBRLConfig(urdf="acrobot", model="lnn", episodes=1, seed=4, **TINY), root / "run", progress=False)
    shelf = root / "shelf"
    shelf.mkdir()
    art = P.export(root / "run", shelf / "tiny-acrobot.pt", episodes=3)
    return root, shelf, art


@pytest.fixture
def installed(exported, monkeypatch, tmp_path):
    root, shelf, art = exported
    monkeypatch.setattr(P, "HERE", shelf)
    monkeypatch.setenv("PHYSMBRL_CACHE", str(tmp_path / "cache"))
    return exported


def test_artifact_holds_weights_and_provenance_but_no_training_state(exported):
    root, shelf, art = exported
    raw = torch.load(shelf / "tiny-acrobot.pt", weights_only=True)  # readable without unpickling code
    assert set(raw["networks"]) == {"dynamics", "reward_model", "actor", "critic"}
    for absent in ("replay", "heldout", "model_opt", "behaviour_opt", "rng", "critic_target"):
        assert absent not in raw and absent not in raw["networks"]
    assert raw["urdf_text"] == (root / "run" / "system.urdf").read_text()
    assert raw["metrics_csv"] == (root / "run" / "metrics.csv").read_text()
    assert raw["system"] == "acrobot" and raw["method"] == "mbrl-lnn" and raw["config"]["seed"] == 4


def test_recorded_return_is_the_policys_return(exported):
    root, shelf, art = exported
    assert art["measured"]["returns"] == evaluate(load_run(root / "run"), 3, P.EVAL_SEED)


def test_materialised_run_evaluates_exactly_like_the_original(installed):
    root, shelf, art = installed
    d = Path(P.resolve_run("pretrained:tiny-acrobot"))
    assert (d / "DONE").is_file() and (d / "system.urdf").read_text() == art["urdf_text"]
    run = load_run(d)
    assert evaluate(run, 3, P.EVAL_SEED) == art["measured"]["returns"]
    orig = load_run(root / "run")
    for a, b in zip(orig.actor.state_dict().values(), run.actor.state_dict().values()):
        assert torch.equal(a, b)
    assert run.counters["env_steps"] == art["counters"]["env_steps"]
    assert len(run.replay["obs"]) > 0  # start states for analyze, from the policy's own episodes
    assert P.resolve_run("pretrained:tiny-acrobot") == str(d)  # made once, then reused


def test_cli_eval_list_and_unknown_name(installed, capsys):
    root, shelf, art = installed
    assert main(["pretrained"]) == 0
    out = capsys.readouterr().out
    assert "tiny-acrobot" in out and "mbrl-lnn" in out and f"{art['measured']['mean']:.1f}" in out
    assert main(["eval", "pretrained:tiny-acrobot", "--episodes", "3"]) == 0
    out = capsys.readouterr().out
    mean = sum(art["measured"]["returns"]) / 3
    assert f"average return {mean:.2f}" in out
    assert main(["eval", "pretrained:nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no pretrained model named 'nope'" in err[0] and "tiny-acrobot" in err[0]


def test_altered_urdf_is_refused(exported, tmp_path):
    root, shelf, art = exported
    raw = torch.load(shelf / "tiny-acrobot.pt", weights_only=True)
    raw["urdf_text"] = raw["urdf_text"].replace('value="0.1"', 'value="0.2"', 1)
    torch.save(raw, tmp_path / "x.pt")
    with pytest.raises(P.ArtifactError, match="does not match the sha256"):
        P.read_artifact(tmp_path / "x.pt")


class _Boom:
    def __reduce__(self):
        return (Path.touch, (Path(_Boom.marker),))


def test_crafted_pickle_never_runs(tmp_path):
    _Boom.marker = str(tmp_path / "ran")
    with zipfile.ZipFile(tmp_path / "evil.pt", "w") as z:  # looks like a torch file, holds a pickle
        z.writestr("evil/data.pkl", pickle.dumps({"physmbrl_artifact": 1, "x": _Boom()}))
    with pytest.raises(P.ArtifactError):
        P.read_artifact(tmp_path / "evil.pt")
    torch.save({"physmbrl_artifact": 1, "x": _Boom()}, tmp_path / "evil2.pt", _use_new_zipfile_serialization=True)
    (tmp_path / "ran").unlink(missing_ok=True)  # torch.save itself does not run it; be sure
    with pytest.raises(P.ArtifactError):
        P.read_artifact(tmp_path / "evil2.pt")
    assert not (tmp_path / "ran").exists()


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.floats(0.0, 1.0), flips=st.lists(st.integers(0, 10**9), max_size=4))
def test_truncated_or_garbled_artifacts_give_one_line(exported, tmp_path_factory, cut, flips):
    root, shelf, art = exported
    data = bytearray((shelf / "tiny-acrobot.pt").read_bytes())
    data = data[: int(len(data) * cut)] if cut < 1 else data
    for f in flips:
        if data:
            data[f % len(data)] ^= 0xFF
    p = tmp_path_factory.mktemp("g") / "g.pt"
    p.write_bytes(bytes(data))
    try:
        back = P.read_artifact(p)
    except P.ArtifactError as err:
        assert "\n" not in str(err) and str(p) in str(err)
    else:  # read back: then every weight is the exported one
        assert P.networks_digest(back["networks"]) == art["networks_sha256"]
        for net, sd in art["networks"].items():
            for k, t in sd.items():
                assert torch.equal(back["networks"][net][k], t)


def test_flipped_weight_is_refused(exported, tmp_path):
    root, shelf, art = exported
    raw = torch.load(shelf / "tiny-acrobot.pt", weights_only=True)
    w = raw["networks"]["actor"]
    k = next(iter(w))
    w[k].view(-1)[0] += 1e-9
    torch.save(raw, tmp_path / "x.pt")
    with pytest.raises(P.ArtifactError, match="weights do not match"):
        P.read_artifact(tmp_path / "x.pt")


def test_every_run_command_takes_pretrained_names(installed, tmp_path, capsys, monkeypatch):
    """replay, analyze and lyapunov read pretrained:NAME like a run directory."""
    monkeypatch.chdir(tmp_path)
    assert main(["replay", "pretrained:tiny-acrobot", "--steps", "20", "--html", str(tmp_path / "r.html")]) == 0
    assert (tmp_path / "r.html").stat().st_size > 1000
    assert main(["analyze", "pretrained:tiny-acrobot", "--starts", "50", "--horizon", "4"]) == 0
    assert (tmp_path / "analysis").is_dir()  # beside the user, not in the cache
    assert main(["lyapunov", "acrobot", "--checkpoint", "pretrained:tiny-acrobot", "--episodes", "1",
                 "--episode-length", "50"]) == 0
    out = capsys.readouterr().out
    assert "pretrained:tiny-acrobot" in out


@pytest.mark.parametrize("name", sorted(P.artifact_paths()))
def test_every_shipped_artifact_is_intact_and_gives_its_recorded_return(name, tmp_path):
    """The committed artifacts themselves: their hashes hold, their names are their files', and
    the policy's first evaluation episode returns exactly what the artifact records (a wrong
    file, or a change that alters what a shipped policy does, fails here)."""
    torch.set_num_threads(1)
    art = P.read_artifact(P.artifact_path(name))
    m = art["measured"]
    assert art["name"] == name and len(m["returns"]) == m["episodes"] >= 5
    assert m["mean"] == pytest.approx(sum(m["returns"]) / len(m["returns"]), rel=1e-12)
    run = load_run(P.materialise(P.artifact_path(name), root=tmp_path))  # as pretrained:NAME, in a scratch folder
    assert evaluate(run, 1, m["seed"]) == m["returns"][:1]


def test_export_of_a_pretrained_name_points_at_its_file(capsys):
    """`export pretrained:NAME` said "run directory not found: pretrained:NAME"."""
    from physmbrl.pretrained import artifact_paths
    name = next(iter(artifact_paths()))
    code = main(["export", f"pretrained:{name}", "--out", "unused.pt"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert f"pretrained:{name} is already an artifact" in err and str(artifact_paths()[name]) in err
