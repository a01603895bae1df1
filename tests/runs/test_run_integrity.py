"""Runs you can trust: one writer per run directory (two real processes), the system a run was
trained on kept with it (an edited or moved URDF changes nothing), ``--resume`` refuses options
that would change the run, and unreadable or foreign checkpoints get one line, not a traceback."""

import os
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import torch

from physmbrl.agents.mbrl import MBRLConfig, load_run, train
from physmbrl.cli import main
from physmbrl.runs.directory import RunDir, RunInUseError
from physmbrl.runs.record import RunRecord
from tiny import PAPER_SHAPED, tiny, tiny_cli

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
TINY = tiny(model_batches=4, behaviour_batches=2, **PAPER_SHAPED)
TINY_CLI = tiny_cli(TINY)


def _cli(capsys, *argv):
    code = main(list(map(str, argv)))
    err = capsys.readouterr().err
    return code, err


def _one_line_error(code, err, *needles):
    assert code == 2, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


# -- one writer ------------------------------------------------------------------------------
def test_a_run_directory_has_one_writer_in_process(tmp_path):
    a = RunDir(tmp_path / "run").acquire()
    with pytest.raises(RunInUseError, match=f"PID {os.getpid()}"):
        RunDir(tmp_path / "run").acquire()
    a.release()
    RunDir(tmp_path / "run").acquire().release()  # free again


def test_second_train_process_is_refused_and_a_killed_holder_does_not_block_resume(tmp_path):
    """Two real `physmbrl train` processes on one --out: the second is refused naming the
    first's PID; after the first is SIGKILLed, --resume proceeds."""
    out = tmp_path / "run"
    cli = [sys.executable, "-m", "physmbrl.cli", "train", "pendulum", "--model", "dnn", "--episodes", "200",
           "--out", str(out), *TINY_CLI]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    first = subprocess.Popen(cli, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and not (out / "checkpoint.pt").exists():
            assert first.poll() is None, "the first run ended early"
            time.sleep(0.05)
        second = subprocess.run(cli, env=env, cwd=ROOT, capture_output=True, text=True, timeout=120)
        _one_line_error(second.returncode, second.stderr, f"PID {first.pid}", "in use")
        assert first.poll() is None
    finally:
        first.send_signal(signal.SIGKILL)
        first.wait()
    rows_before = len(RunDir(out).read_metrics())
    r = subprocess.run([sys.executable, "-m", "physmbrl.cli", "train", "--resume", str(out), "--episodes",
                        str(rows_before + 1), "--no-progress"], env=env, cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert len(RunDir(out).read_metrics()) == rows_before + 1 and RunDir(out).done


# -- the system the run is of -----------------------------------------------------------------
def _heavier(text: str) -> str:
    assert '<mass value="1.0"/>' in text
    return text.replace('<mass value="1.0"/>', '<mass value="3.0"/>')


def test_an_edited_or_moved_urdf_changes_nothing(tmp_path):
    urdf = tmp_path / "pendulum.urdf"
    original = (ROOT / "urdf" / "pendulum.urdf").read_text()
    urdf.write_text(original)
    train(MBRLConfig(urdf=str(urdf), model="dnn", episodes=1, **TINY), tmp_path / "run", progress=False)
    assert (tmp_path / "run" / "system.urdf").read_text() == original
    mass = lambda system: sum(i.mass for i in system.model.inertias)  # noqa: E731
    m0 = mass(load_run(tmp_path / "run").system)

    urdf.write_text(_heavier(original))  # edited after training
    with pytest.warns(RuntimeWarning, match="differs from the URDF this run was trained on"):
        run = load_run(tmp_path / "run")
    assert mass(run.system) == m0
    with pytest.warns(RuntimeWarning, match="differs from the URDF"):
        agent = train(None, tmp_path / "run", resume=True, episodes=2, progress=False)
    assert mass(agent.system) == m0
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=True)
    assert ck["urdf"] == str(urdf) and ck["urdf_text"] == original  # still the original's provenance

    urdf.unlink()  # moved away
    with pytest.warns(RuntimeWarning, match="is missing"):
        assert mass(load_run(tmp_path / "run").system) == m0
    (tmp_path / "run" / "system.urdf").unlink()  # even without the copy file: the checkpoint's text
    with pytest.warns(RuntimeWarning, match="is missing"):
        assert mass(load_run(tmp_path / "run").system) == m0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        urdf.write_text(original)  # back as it was: silent
        assert mass(load_run(tmp_path / "run").system) == m0


# -- --resume keeps the run's configuration ------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("resume") / "run"
    train(MBRLConfig(urdf="pendulum", model="dnn", episodes=1, **TINY), out, progress=False)
    return out


def test_resume_refuses_options_that_would_change_the_run(tiny_run, capsys):
    code, err = _cli(capsys, "train", "--resume", tiny_run, "--lr", "0.5", "--horizon", "3", "--model", "xyz")
    line = _one_line_error(code, err, "--lr 0.5 (the run's: 0.0003)", "--horizon 3 (the run's: 4)",
                           "--model xyz (the run's: dnn)", "Only --episodes, --threads and --device may change")
    code, err = _cli(capsys, "train", "acrobot", "--resume", tiny_run)
    _one_line_error(code, err, "URDF acrobot")
    code, err = _cli(capsys, "train", "--resume", tiny_run, "--out", tiny_run.parent / "elsewhere")
    _one_line_error(code, err, "--out")
    assert len(RunDir(tiny_run).read_metrics()) == 1  # nothing ran
    assert "0.5" in line


def test_resume_accepts_options_equal_to_the_runs_and_the_changeable_ones(tiny_run, capsys):
    code, err = _cli(capsys, "train", "pendulum", "--resume", tiny_run, "--horizon", "4", "--model", "dnn",
                     "--episodes", "2", "--threads", "1", "--no-progress")
    assert code == 0, err
    assert len(RunDir(tiny_run).read_metrics()) == 2


# -- unreadable and foreign checkpoints ----------------------------------------------------------
@pytest.mark.parametrize("damage", ["garbage", "truncated"])
def test_resume_of_an_unreadable_checkpoint_is_one_line(tiny_run, tmp_path, capsys, damage):
    import shutil
    run = tmp_path / "run"
    shutil.copytree(tiny_run, run, ignore=shutil.ignore_patterns("LOCK"))
    ck = run / "checkpoint.pt"
    data = ck.read_bytes()
    ck.write_bytes(os.urandom(4096) if damage == "garbage" else data[: len(data) // 2])
    code, err = _cli(capsys, "train", "--resume", run)
    line = _one_line_error(code, err, "is not a readable physmbrl checkpoint")
    assert "weights_only=False" not in err and "weights_only" not in line


def test_resume_of_a_sac_run_says_so(tmp_path, capsys):
    rd = RunDir(tmp_path / "sac_run")
    rd.write_record(RunRecord("sac", urdf="urdf/pendulum.urdf", seed=0, dtype="float32"))
    rd.save_checkpoint({"episode": 1, "env_steps": 1000, "wall_time": 1.0, "metrics_rows": 1, "dir": "x"})
    code, err = _cli(capsys, "train", "--resume", tmp_path / "sac_run")
    _one_line_error(code, err, "not an MBRL checkpoint", "sac --resume")


def test_heldout_every_one_is_refused(capsys):
    code, err = _cli(capsys, "train", "pendulum", "--heldout-every", "1", "--episodes", "1")
    _one_line_error(code, err, "--heldout-every 1")


# -- the same for SAC runs --------------------------------------------------------------------------
def _tiny_sac(**kw):
    from physmbrl.agents.sac import SACConfig
    base = dict(steps=1000, seed=0, learning_starts=200, net_arch=[16, 16], batch_size=32, buffer_size=2000,
                eval_episodes=1, checkpoint_every=1)
    return SACConfig(**{**base, **kw})


def test_sac_run_directory_has_one_writer(tmp_path):
    from physmbrl.agents.sac import SACRun
    holder = RunDir(tmp_path / "sac").acquire()
    with pytest.raises(RunInUseError, match=f"PID {os.getpid()}"):
        SACRun("pendulum", tmp_path / "sac", _tiny_sac(), progress=False).run()
    holder.release()
    assert not (tmp_path / "sac" / "metrics.csv").exists()  # nothing was written by the refused run


def test_sac_run_keeps_the_system_it_was_trained_on(tmp_path):
    from physmbrl.agents.sac import SACRun
    from physmbrl.analysis.policies import load_policy
    urdf = tmp_path / "pendulum.urdf"
    original = (ROOT / "urdf" / "pendulum.urdf").read_text()
    urdf.write_text(original)
    SACRun(str(urdf), tmp_path / "sac", _tiny_sac(), progress=False).run()
    assert (tmp_path / "sac" / "system.urdf").read_text() == original
    mass = lambda system: sum(i.mass for i in system.model.inertias)  # noqa: E731
    m0 = mass(load_policy(tmp_path / "sac").system)
    urdf.write_text(_heavier(original))
    with pytest.warns(RuntimeWarning, match="differs from the URDF this run was trained on"):
        assert mass(load_policy(tmp_path / "sac").system) == m0
