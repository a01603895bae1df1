"""Option values the commands must refuse at once: one line naming the option, exit code 2, and
no run directory left behind (a refused run must not look like a started one)."""

import pytest

from physmbrl.cli import main


def _cli(capsys, *argv):
    try:
        code = main(list(map(str, argv)))
    except SystemExit as e:  # argparse's own usage errors
        code = e.code
    return code, capsys.readouterr().err


def _one_line(code, err, needle):
    assert code == 2, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert "Traceback" not in err and needle in lines[-1], err
    assert len(lines) == 1 or lines[0].startswith("usage:"), err  # argparse prints its usage first


@pytest.mark.parametrize("args, needle", [
    (["--log-std-min", "5"], "--log-std-min must be below --log-std-max, got 5.0 and 2.0"),
    (["--model-hidden", "0"], "--model-hidden must be one or more layer sizes of at least 1, got 0"),
    (["--critic-hidden", "64", "-3"], "--critic-hidden must be one or more layer sizes of at least 1, got 64,-3"),
    (["--entropy-weight=-1e-4"], "--entropy-weight must be non-negative"),
    (["--weight-decay=-0.5"], "--weight-decay must be non-negative"),
    (["--seed=-1"], "argument --seed: a seed must be non-negative, got -1"),
    (["--model", "gnn"], "--model must be one of dnn, lnn, dlnn, got 'gnn'"),
])
def test_train_refuses_bad_options_before_making_the_run(tmp_path, capsys, args, needle):
    out = tmp_path / "run"
    code, err = _cli(capsys, "train", "pendulum", "--out", out, "--no-progress", *args)
    _one_line(code, err, needle)
    assert not out.exists()


@pytest.mark.parametrize("args, needle", [
    (["--learning-starts=-5"], "--learning-starts must be non-negative, got -5"),
    (["--ent-coef", "foo"], "--ent-coef must be 'auto', 'auto_<initial value>' or a fixed value"),
    (["--ent-coef", "auto_-0.1"], "--ent-coef must be"),
    (["--ent-coef", "0"], "--ent-coef must be"),
    (["--target-entropy", "high"], "--target-entropy must be 'auto' or a number, got 'high'"),
    (["--tau", "0"], "--tau must lie in (0, 1], got 0.0"),
    (["--gamma", "1.5"], "--gamma must lie in [0, 1], got 1.5"),
    (["--batch-size", "0"], "--batch-size must be at least 1, got 0"),
    (["--lr=-1"], "--lr must be positive, got -1.0"),
    (["--net-arch", "0"], "--net-arch must be one or more layer sizes of at least 1"),
    (["--steps", "1500"], "--steps must be a multiple of the episode length 1000, got 1500"),
    (["--seed=-2"], "argument --seed: a seed must be non-negative, got -2"),
    (["--threads", "0"], "argument --threads: must be at least 1, got 0"),
])
def test_sac_refuses_bad_options_before_making_the_run(tmp_path, capsys, args, needle):
    out = tmp_path / "run"
    code, err = _cli(capsys, "sac", "pendulum", "--steps", "2000", "--out", out, "--no-progress", *args)
    _one_line(code, err, needle)
    assert not out.exists()


def test_sac_options_that_are_fine_pass_validation():
    from physmbrl.agents.sac import SACConfig
    for ent in ("auto", "auto_0.1", "0.2"):
        SACConfig(steps=3000, ent_coef=ent, target_entropy="-1.5", learning_starts=0).validate()


@pytest.mark.parametrize("flag, extra, needle", [
    ("--train-args", "--horizn 5", "--train-args: unrecognized arguments: --horizn 5"),
    ("--train-args", "--dtype float32 --horizon 0", "--train-args: --horizon must be at least 1, got 0"),
    ("--sac-args", "--ent-coef foo", "--sac-args: --ent-coef must be"),
])
def test_sweep_checks_the_runs_options_before_starting(tmp_path, capsys, flag, extra, needle):
    out = tmp_path / "sweep"
    code, err = _cli(capsys, "sweep", "--out", out, "--systems", "pendulum", "--methods", "mbrl-lnn,sac",
                     "--seeds", "0", "--episodes", "2", "--steps", "2000", flag, extra, "--dry-run")
    _one_line(code, err, needle)
    assert not out.exists()


@pytest.mark.parametrize("command", ["simulate", "lyapunov", "analyze", "replay", "eval"])
def test_a_negative_seed_is_refused_by_name(tmp_path, capsys, command):
    code, err = _cli(capsys, command, "pendulum", "--seed=-1")
    _one_line(code, err, "argument --seed: a seed must be non-negative, got -1")


def test_lyapunov_names_spectrum_when_it_exceeds_the_state_dimension(capsys):
    code, err = _cli(capsys, "lyapunov", "pendulum", "--spectrum", "3")
    _one_line(code, err, "--spectrum must be between 1 and the state dimension 2n = 2 of pendulum, got 3")


def test_a_file_that_is_not_a_checkpoint_says_so_once(tmp_path, capsys):
    text = tmp_path / "metrics.csv"
    text.write_text("episode,env_steps\n1,1000\n")
    code, err = _cli(capsys, "eval", text)
    _one_line(code, err, "is not a readable physmbrl checkpoint (not a torch checkpoint; give a run directory "
                         "or its checkpoint.pt)")
    assert err.count(str(text)) == 1
