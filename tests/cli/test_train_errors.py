"""`physmbrl train` and `physmbrl eval` on bad input: one line, exit 2, nothing of the user's
touched and no LOCK (nor half a run) left behind.

A --out holding a user's files, a simulation that diverges at the time step (and the --dt
that follows the advice), seeds and counts out of range, a run whose URDF and its copy were
both edited, and property-based tests (hypothesis) of the numeric options and of the
checkpoint reader.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import warnings
import zipfile
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from physmbrl.agents.mbrl import MBRLConfig, load_run, train
from physmbrl.cli import main
from physmbrl.errors import PhysmbrlError
from physmbrl.runs.directory import LOCK, RunDir
from tiny import tiny, tiny_cli

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[2]
TINY = tiny()
TINY_CLI = tiny_cli(TINY, model="dnn", episodes=1)
LIMITS_WARNING = "joint position limits in the URDF are ignored"


def _cli(capsys, *argv):
    try:
        code = main(list(map(str, argv)))
    except SystemExit as e:  # argparse's usage errors
        code = e.code
    out = capsys.readouterr()
    return code, out.err


def _limit_warnings(capsys, *argv):
    """(exit code, stderr, how many position-limit warnings were issued) of a command, every
    warning recorded (not only the first of each place, which hides a repeated load)."""
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        code, err = _cli(capsys, *argv)
    return code, err, sum(LIMITS_WARNING in str(w.message) for w in seen)


def _error_lines(err: str) -> list[str]:
    """stderr without warnings and argparse's usage lines: the error itself."""
    return [ln for ln in err.strip().splitlines()
            if ln.strip() and not ln.startswith(("usage:", " ", "physmbrl: warning:"))]


def _one_line_error(code, err, *needles) -> str:
    assert code == 2, err
    assert "Traceback" not in err, err
    lines = _error_lines(err)
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def _locks(root: Path) -> list[Path]:
    return list(root.rglob(LOCK))


def chain_urdf(path: Path, n: int, mass: float = 0.001, inertia: float = 1e-5) -> Path:
    """n revolute links in a chain, light enough that RK4 at dt = 0.01 s diverges within a few
    steps under random torques of 1 Nm; joint limits [-1, 1] (which physmbrl warns it ignores)."""
    links, joints = ['<link name="world"/>'], []
    for k in range(n):
        links.append(f'<link name="l{k}"><inertial><origin xyz="0 0 0.25"/><mass value="{mass}"/>'
                     f'<inertia ixx="{inertia}" ixy="0" ixz="0" iyy="{inertia}" iyz="0" izz="{inertia}"/>'
                     f'</inertial></link>')
        parent = "world" if k == 0 else f"l{k - 1}"
        joints.append(f'<joint name="j{k}" type="revolute"><parent link="{parent}"/><child link="l{k}"/>'
                      f'<origin xyz="0 0 {0.0 if k == 0 else 0.5}"/><axis xyz="0 1 0"/>'
                      f'<limit lower="-1" upper="1" effort="1.0" velocity="100"/></joint>')
    path.write_text(f'<?xml version="1.0"?><robot name="light_chain">{"".join(links)}{"".join(joints)}</robot>')
    return path


# -- 1. an --out holding a user's files ---------------------------------------------------------
def test_out_holding_a_users_metrics_csv_is_refused_and_left_untouched(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "metrics.csv").write_text("my,own\n1,2\n")
    (out / "notes.txt").write_text("keep me")
    code, err = _cli(capsys, "train", "pendulum", "--out", out, *TINY_CLI)
    _one_line_error(code, err, f"{out} holds files but no physmbrl run (metrics.csv without a checkpoint or "
                               f"config.json); choose an empty or new --out")
    assert sorted(p.name for p in out.iterdir()) == ["metrics.csv", "notes.txt"]  # no LOCK, nothing new
    assert (out / "metrics.csv").read_text() == "my,own\n1,2\n"


def test_out_holding_a_config_without_checkpoint_says_there_is_nothing_to_resume(tmp_path, capsys):
    out = tmp_path / "half"
    out.mkdir()
    (out / "config.json").write_text("{}")
    code, err = _cli(capsys, "train", "pendulum", "--out", out, *TINY_CLI)
    _one_line_error(code, err, "config.json but no checkpoint.pt", "nothing to resume")
    assert [p.name for p in out.iterdir()] == ["config.json"]


def test_out_that_is_a_file_is_refused(tmp_path, capsys):
    out = tmp_path / "file"
    out.write_text("x")
    code, err = _cli(capsys, "train", "pendulum", "--out", out, *TINY_CLI)
    _one_line_error(code, err, f"--out {out} is a file, not a run directory")
    assert out.read_text() == "x"


def test_a_run_leaves_no_lock_and_a_second_new_run_into_it_points_to_resume(tmp_path, capsys):
    out = tmp_path / "run"
    code, err = _cli(capsys, "train", "pendulum", "--out", out, *TINY_CLI)
    assert code == 0, err
    assert not (out / LOCK).exists() and (out / "DONE").exists()
    code, err = _cli(capsys, "train", "pendulum", "--out", out, *TINY_CLI)
    _one_line_error(code, err, "already holds a run; continue it with --resume")
    assert not (out / LOCK).exists()


def test_a_failing_resume_releases_and_removes_the_lock(tmp_path, monkeypatch):
    out = tmp_path / "run"
    train(MBRLConfig(urdf="pendulum", model="dnn", episodes=1, **TINY), out, progress=False)
    from physmbrl.agents.mbrl import agent as agent_mod

    def boom(self):
        raise OSError("disk full (simulated)")
    monkeypatch.setattr(agent_mod.MBRLAgent, "train_episode", boom)
    with pytest.raises(OSError, match="disk full"):
        train(None, out, resume=True, episodes=2, progress=False)
    assert not (out / LOCK).exists()
    assert (out / "checkpoint.pt").exists()  # the run itself is kept
    RunDir(out).acquire().release()  # and free


def test_a_new_run_failing_before_its_first_checkpoint_leaves_nothing(tmp_path, monkeypatch):
    out = tmp_path / "new"
    from physmbrl.agents.mbrl import agent as agent_mod

    def interrupted(self):
        raise KeyboardInterrupt
    monkeypatch.setattr(agent_mod.MBRLAgent, "collect_random", interrupted)
    with pytest.raises(KeyboardInterrupt):
        train(MBRLConfig(urdf="pendulum", model="dnn", episodes=1, **TINY), out, progress=False)
    assert not out.exists()  # no config.json without a checkpoint: the run can simply be started again
    keep = tmp_path / "keep"
    keep.mkdir()
    (keep / "README").write_text("mine")
    with pytest.raises(KeyboardInterrupt):
        train(MBRLConfig(urdf="pendulum", model="dnn", episodes=1, **TINY), keep, progress=False)
    assert [p.name for p in keep.iterdir()] == ["README"]


# -- 2. divergence, --dt and the position-limit warning ---------------------------------------------
def test_divergence_is_one_line_with_the_episode_step_and_dt_advice(tmp_path, capsys):
    urdf = chain_urdf(tmp_path / "light.urdf", 32)
    out = tmp_path / "run"
    code, err, limit_warnings = _limit_warnings(capsys, "train", urdf, "--out", out, *TINY_CLI)
    line = _one_line_error(code, err, "light_chain: the simulation diverged", "random episode 1 of 1",
                           "at dt = 0.01 s", "try a smaller --dt than 0.01", "--dt 0.0025")
    assert " step " in line and "q=" not in line and "[" not in line
    assert len(err.strip().splitlines()) == 1, err
    assert limit_warnings == 1  # the URDF is loaded once
    assert not out.exists()  # a run that never reached its first checkpoint leaves nothing


def test_train_dt_is_used_recorded_and_kept_on_resume(tmp_path, capsys):
    urdf = chain_urdf(tmp_path / "light.urdf", 2)
    out = tmp_path / "run"
    code, err, limit_warnings = _limit_warnings(capsys, "train", urdf, "--out", out, "--dt", "0.0005", *TINY_CLI)
    assert code == 0, err
    assert limit_warnings == 1
    record = json.loads((out / "config.json").read_text())
    assert record["hyperparameters"]["dt"] == 0.0005
    assert torch.load(out / "checkpoint.pt", weights_only=True)["config"]["dt"] == 0.0005
    assert load_run(out).system.dt == 0.0005
    code, err = _cli(capsys, "train", "--resume", out, "--dt", "0.01")
    _one_line_error(code, err, "--dt 0.01 (the run's: 0.0005)")
    code, err = _cli(capsys, "train", "--resume", out, "--dt", "0.0005", "--episodes", "2", "--no-progress")
    assert code == 0, err
    assert len(RunDir(out).read_metrics()) == 2 and not (out / LOCK).exists()


def test_train_records_the_systems_dt_by_default(tmp_path, capsys):
    out = tmp_path / "run"
    code, err = _cli(capsys, "train", "pendulum", "--out", out, *TINY_CLI)
    assert code == 0, err
    from physmbrl.physics.system import load_system
    assert load_system("pendulum").dt == 0.02  # its URDF's <physmbrl dt>
    assert json.loads((out / "config.json").read_text())["hyperparameters"]["dt"] == 0.02


@pytest.mark.parametrize("value, needle", [("0", "argument --dt: must be a positive finite number, got 0"),
                                           ("nan", "argument --dt: must be a positive finite number, got nan"),
                                           ("-1e-3", "argument --dt: must be a positive finite number"),
                                           ("fast", "argument --dt: expected a positive number, got 'fast'")])
def test_bad_dt_is_refused_by_name(tmp_path, capsys, value, needle):
    code, err = _cli(capsys, "train", "pendulum", "--out", tmp_path / "run", f"--dt={value}", *TINY_CLI)
    _one_line_error(code, err, needle)
    assert not (tmp_path / "run").exists()


# -- 3. numbers out of range ------------------------------------------------------------------------
HUGE = "99999999999999999999999"


@pytest.mark.parametrize("command", ["train", "eval", "simulate", "lyapunov", "analyze", "sac", "replay"])
def test_a_seed_beyond_numpys_range_is_refused_by_name(tmp_path, capsys, command):
    out = ["--out", tmp_path / "run"] if command in ("train", "sac") else []
    code, err = _cli(capsys, command, "pendulum", "--seed", HUGE, *out)
    _one_line_error(code, err, f"argument --seed: a seed must be at most 4294967295, got {HUGE}")
    assert not (tmp_path / "run").exists()


def test_the_largest_seed_trains(tmp_path, capsys):
    code, err = _cli(capsys, "train", "pendulum", "--out", tmp_path / "run", "--seed", str(2**32 - 1), *TINY_CLI)
    assert code == 0, err


@pytest.mark.parametrize("argv, needle", [
    (["train", "pendulum", "--threads", HUGE], "argument --threads: must be at most 1024"),
    (["train", "pendulum", "--threads", "0"], "argument --threads: must be at least 1, got 0"),
    (["train", "pendulum", "--episodes", HUGE], "argument --episodes: must be at most 2147483647"),
    (["train", "pendulum", "--episodes=-3"], "argument --episodes: must be non-negative, got -3"),
    (["train", "pendulum", "--model-batches", HUGE], "argument --model-batches: must be at most 2147483647"),
    (["train", "pendulum", "--model-hidden", "8", HUGE], "argument --model-hidden: must be at most"),
    (["eval", "pendulum", "--episodes", "0"], "argument --episodes: must be at least 1, got 0"),
    (["eval", "pendulum", "--threads", HUGE], "argument --threads: must be at most 1024"),
    (["lyapunov", "pendulum", "--episodes", "0"], "argument --episodes: must be at least 1, got 0"),
    (["analyze", "pendulum", "--starts", "0"], "argument --starts: must be at least 1, got 0"),
    # every other command's counts too (they were plain ints: a huge one got past parsing)
    (["replay", "x.npz", "--ghosts", HUGE], "argument --ghosts: must be at most 2147483647"),
    (["replay", "x.npz", "--horizon", HUGE], "argument --horizon: must be at most 2147483647"),
    (["replay", "x.npz", "--steps", HUGE], "argument --steps: must be at most 2147483647"),
    (["lyapunov", "pendulum", "--spectrum", HUGE], "argument --spectrum: must be at most 2147483647"),
    (["report", "sweep_dir", "--episodes", HUGE], "argument --episodes: must be at most 2147483647"),
    (["report", "sweep_dir", "--starts", HUGE], "argument --starts: must be at most 2147483647"),
    (["export", "run_dir", "--out", "a.pt", "--episodes", HUGE], "argument --episodes: must be at most 2147483647"),
    (["curves", "run_dir", "--window", HUGE], "argument --window: must be at most 2147483647"),
    (["sac", "pendulum", "--buffer-size", HUGE], "argument --buffer-size: must be at most 2147483647"),
    (["sac", "pendulum", "--gradient-steps", HUGE], "argument --gradient-steps: must be at most 2147483647"),
    (["sweep", "--out", "sw", "--systems", "pendulum", "--num-cpus", "0"], "argument --num-cpus: must be at least 1, got 0"),
])
def test_counts_out_of_range_are_refused_by_name(tmp_path, capsys, argv, needle):
    code, err = _cli(capsys, *argv, "--out", tmp_path / "run") if argv[0] == "train" else _cli(capsys, *argv)
    _one_line_error(code, err, needle)
    assert not (tmp_path / "run").exists()


# -- 4. a run whose URDF and its own copy were both edited ----------------------------------------
def test_eval_after_the_runs_copy_was_edited_names_it_and_leaves_no_temporary_file(tmp_path):
    urdf = tmp_path / "pendulum.urdf"
    original = (ROOT / "urdf" / "pendulum.urdf").read_text()
    urdf.write_text(original)
    run = tmp_path / "run"
    train(MBRLConfig(urdf=str(urdf), model="dnn", episodes=1, **TINY), run, progress=False)
    heavier = original.replace('<mass value="1.0"/>', '<mass value="3.0"/>')
    assert heavier != original
    urdf.write_text(heavier)
    (run / "system.urdf").write_text(heavier)
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    env = {**os.environ, "TMPDIR": str(tmp), "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    r = subprocess.run([sys.executable, "-m", "physmbrl.cli", "eval", str(run), "--episodes", "1"], env=env,
                       cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    warning = [ln for ln in r.stderr.splitlines() if "warning" in ln]
    assert len(warning) == 1, r.stderr
    assert f"the run's copy {run / 'system.urdf'} was edited too" in warning[0]
    assert "checkpoint" in warning[0] and "physmbrl_urdf_" not in r.stderr
    assert list(tmp.iterdir()) == []  # the temporary URDF went with the process
    assert (run / "system.urdf").read_text() == heavier  # a reader does not repair the run


# -- property-based: the numeric options --------------------------------------------------------------
class _Stop(PhysmbrlError):
    """Raised where training would start: the options got through."""


NUMBERS = st.one_of(
    st.integers(min_value=-2**80, max_value=2**80).map(str),
    st.integers(min_value=-3, max_value=40).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.sampled_from(["", " ", "1e3", "0x10", "1_000", "-0", "nan", "inf", "+5", "١٢", "3.", "--seed"]),
    st.text(max_size=8),
)
TRAIN_OPTIONS = ["--seed", "--episodes", "--threads", "--dt", "--random-episodes", "--episode-length",
                 "--model-batches", "--horizon", "--gamma", "--lr"]
PROPERTY = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


def _patched(monkeypatch):
    """Training stops at its first step (collect_random) and torch's thread count is left alone."""
    from physmbrl.agents.mbrl import agent as agent_mod

    def stop(self):
        raise _Stop("stopped where training starts")
    monkeypatch.setattr(agent_mod.MBRLAgent, "collect_random", stop)
    monkeypatch.setattr(torch, "set_num_threads", lambda n: None)


@PROPERTY
@given(option=st.sampled_from(TRAIN_OPTIONS), value=NUMBERS)
def test_train_numeric_options_end_in_one_line_and_leave_nothing(tmp_path_factory, capsys, option, value):
    base = tmp_path_factory.mktemp("prop")
    out = base / "run"
    with pytest.MonkeyPatch.context() as mp:
        _patched(mp)
        code, err = _cli(capsys, "train", "pendulum", "--out", out, *TINY_CLI, f"{option}={value}")
    assert code == 2, err  # a refusal, or the stop where training starts
    assert "Traceback" not in err
    assert len(_error_lines(err)) == 1, err
    assert _locks(base) == [] and not out.exists(), list(base.rglob("*"))


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "run"
    train(MBRLConfig(urdf="pendulum", model="dnn", episodes=1, **TINY), out, progress=False)
    return out


@PROPERTY
@given(option=st.sampled_from(["--seed", "--episodes", "--threads"]), value=NUMBERS)
def test_eval_numeric_options_end_in_one_line_or_a_result(tiny_run, capsys, option, value):
    import physmbrl.agents.mbrl as mbrl
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(torch, "set_num_threads", lambda n: None)
        mp.setattr(mbrl, "evaluate", lambda run, episodes, seed: [float(seed % 7)] * min(episodes, 3))
        try:
            code = main(["eval", str(tiny_run), f"{option}={value}"])
        except SystemExit as e:
            code = e.code
        out = capsys.readouterr()
    assert "Traceback" not in out.err
    if code == 0:
        assert "average return" in out.out and out.err == ""
    else:
        assert code == 2 and len(_error_lines(out.err)) == 1, out.err
    assert _locks(tiny_run.parent) == []


# -- property-based: the checkpoint reader -------------------------------------------------------------
def _pickle_span(data: bytes) -> tuple[int, int]:
    """Byte range of the checkpoint's data.pkl (its structure) inside torch's zip archive."""
    z = zipfile.ZipFile(io.BytesIO(data))
    info = next(i for i in z.infolist() if i.filename.endswith("data.pkl"))
    start = info.header_offset + 30 + len(info.filename.encode()) + len(info.extra)
    return start, start + info.compress_size


@st.composite
def damaged(draw, data: bytes):
    kind = draw(st.sampled_from(["random", "truncated", "structure", "anywhere"]))
    if kind == "random":
        return kind, draw(st.binary(max_size=4096))
    if kind == "truncated":
        return kind, data[:draw(st.integers(0, len(data) - 1))]
    lo, hi = _pickle_span(data) if kind == "structure" else (0, len(data))
    b = bytearray(data)
    for _ in range(draw(st.integers(1, 4))):
        b[draw(st.integers(lo, hi - 1))] = draw(st.integers(0, 255))
    return kind, bytes(b)


def test_damaged_checkpoint_property(tiny_run, tmp_path_factory):
    """Random bytes and truncations are refused in one line; changed bytes in the structure
    (data.pkl) or anywhere give one line or, where torch still reads a consistent checkpoint
    (a changed tensor value), the evaluation."""
    data = (tiny_run / "checkpoint.pt").read_bytes()
    base = tmp_path_factory.mktemp("damaged")

    @settings(max_examples=50, deadline=None)
    @given(case=damaged(data))
    def check(case):
        kind, blob = case
        run = base / "run"
        run.mkdir(exist_ok=True)
        (run / "checkpoint.pt").write_bytes(blob)
        err, out = io.StringIO(), io.StringIO()
        import contextlib
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            code = main(["eval", str(run), "--episodes", "1"])
        torch.set_num_threads(1)
        err = err.getvalue()
        assert "Traceback" not in err
        if kind in ("random", "truncated") or code != 0:
            assert code == 2, (kind, code, err)
            lines = _error_lines(err)
            assert len(lines) == 1, err
            if kind in ("random", "truncated"):
                assert str(run / "checkpoint.pt") in lines[0], err
        else:
            assert "average return" in out.getvalue()
        assert not (run / LOCK).exists()

    check()


JUNK = st.one_of(st.none(), st.text(max_size=5), st.integers(-5, 50), st.floats(allow_nan=True),
                 st.lists(st.integers(-2, 3), max_size=3), st.just(torch.zeros(2, 3)), st.just({}))


@st.composite
def garbled_contents(draw, ck: dict):
    """A checkpoint as torch still reads it, with one entry removed or replaced: at the top, in
    the config, the counters, or a network's state dict (integers stay small: no 10**12-row
    replay buffer is allocated)."""
    where = draw(st.sampled_from(["top", "config", "counters", "actor", "critic", "dynamics", "replay"]))
    ck = {k: (dict(v) if isinstance(v, dict) else v) for k, v in ck.items()}
    table = ck if where == "top" else ck[where]
    key = draw(st.sampled_from(sorted(k for k in table if where != "top" or k not in ("kind", "format"))))
    if draw(st.booleans()):
        del table[key]
    else:
        table[key] = draw(JUNK)
    return f"{where}[{key!r}]", ck


def test_checkpoint_with_garbled_contents_property(tiny_run, tmp_path_factory):
    """A checkpoint torch reads but whose contents are wrong (a key missing, a value of the
    wrong type, shape or range) gives one line naming the file, or, where the change does not
    matter to an evaluation (an optimiser state, a counter), the evaluation."""
    ck = torch.load(tiny_run / "checkpoint.pt", weights_only=True)
    base = tmp_path_factory.mktemp("garbled")

    @settings(max_examples=60, deadline=None)
    @given(case=garbled_contents(ck))
    def check(case):
        what, bad = case
        run = base / "run"
        run.mkdir(exist_ok=True)
        torch.save(bad, run / "checkpoint.pt")
        err, out = io.StringIO(), io.StringIO()
        import contextlib
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
            code = main(["eval", str(run), "--episodes", "1"])
        torch.set_num_threads(1)
        err = err.getvalue()
        assert "Traceback" not in err, (what, err)
        assert code in (0, 2), (what, code, err)
        if code == 2:
            lines = _error_lines(err)
            assert len(lines) == 1 and str(run) in lines[0], (what, err)
        else:
            assert "average return" in out.getvalue(), what

    check()


def test_a_checkpoint_without_an_actor_weight_is_one_line(tiny_run, tmp_path, capsys):
    ck = torch.load(tiny_run / "checkpoint.pt", weights_only=True)
    del ck["actor"][next(iter(ck["actor"]))]
    (tmp_path / "run").mkdir()
    torch.save(ck, tmp_path / "run" / "checkpoint.pt")
    code, err = _cli(capsys, "eval", tmp_path / "run")
    _one_line_error(code, err, f"{tmp_path / 'run' / 'checkpoint.pt'}: the checkpoint's contents are not those "
                               f"of a `physmbrl train` run", "Actor")


def test_train_out_into_a_sac_run_does_not_suggest_resume(tmp_path, capsys):
    """`train --out SAC_RUN` names the SAC run and how to continue it (was: "continue it with
    --resume", which `train --resume` then refused as a sac run)."""
    from physmbrl.cli import main
    from physmbrl.runs.directory import RunDir
    from physmbrl.runs.record import RunRecord

    d = tmp_path / "sacrun"
    RunDir(d, tensorboard=False).write_record(RunRecord("sac", system="pendulum", urdf="pendulum", seed=0))
    (d / "checkpoint.pt").write_bytes(b"x")
    before = sorted(p.name for p in d.iterdir())
    assert main(["train", "pendulum", "--out", str(d), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "SAC run" in err[0] and "physmbrl sac --resume" in err[0]
    assert "--resume " + str(d) + " or" not in err[0]
    assert sorted(p.name for p in d.iterdir()) == before  # nothing written, no LOCK


def test_a_refused_out_builds_no_kernel(tmp_path, capsys, monkeypatch):
    """Bad input is refused before expensive work: a --out that holds a user's files is refused
    before the native kernel is built (or even looked up), not after a ~30 s compile."""
    import physmbrl.backends.native.build as build

    calls = []
    monkeypatch.setattr(build, "load_extension", lambda *a, **k: calls.append(1))
    out = tmp_path / "mine"
    out.mkdir()
    (out / "metrics.csv").write_text("my,own\n1,2\n")
    code, err = _cli(capsys, "train", "pendulum", "--out", out, *TINY_CLI)
    _one_line_error(code, err, "holds files but no physmbrl run")
    assert calls == []


def test_resume_of_a_run_from_before_an_option_compares_with_its_default(tmp_path, capsys):
    """A run whose config predates an option trained with the option's default: --resume with
    that default is accepted, and with another value refused naming the run's (not 'not
    recorded')."""
    out = tmp_path / "run"
    code, err = _cli(capsys, "train", "pendulum", "--out", out, *TINY_CLI)
    assert code == 0, err
    ck = torch.load(out / "checkpoint.pt", weights_only=True)
    for k in ("bounded_speeds", "critic_huber"):
        del ck["config"][k]  # as a checkpoint written before these options existed
    torch.save(ck, out / "checkpoint.pt")
    code, err = _cli(capsys, "train", "--resume", out, "--bounded-speeds")
    _one_line_error(code, err, "--bounded-speeds True (the run's: False)")
    code, err = _cli(capsys, "train", "--resume", out, "--critic-huber", "0", "--episodes", "2", "--no-progress")
    assert code == 0, err
    assert len(RunDir(out).read_metrics()) == 2
