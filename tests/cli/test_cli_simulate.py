"""`physmbrl simulate` end to end, as a user runs it (a subprocess of the console script)."""

import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from physmbrl import paper

PHYSMBRL = [sys.executable, "-m", "physmbrl.cli"]
ROOT = Path(__file__).resolve().parents[2]


def run(*args, cwd=ROOT):
    return subprocess.run([*PHYSMBRL, *map(str, args)], capture_output=True, text=True, cwd=cwd, timeout=120)


def test_simulate_acrobot_writes_trajectory_and_plot(tmp_path):
    out, png = tmp_path / "traj.npz", tmp_path / "traj.png"
    p = run("simulate", "urdf/acrobot.urdf", "--steps", "300", "--policy", "random", "--out", out, "--plot", png)
    assert p.returncode == 0, p.stderr
    assert "steps/s" in p.stdout and "return" in p.stdout and "energy balance" in p.stdout
    d = np.load(out)
    assert d["q"].shape == (301, 2) and d["action"].shape == (300, 1) and d["tau"].shape == (300, 2)
    assert d["t"][-1] == pytest.approx(3.0)
    np.testing.assert_array_equal(d["tau"][:, 0], 0.0)  # passive first joint
    np.testing.assert_allclose(d["tau"][:, 1], 1.75 * d["action"][:, 0])
    assert int(d["format"]) == 1 and str(d["system"]) == "acrobot"
    assert png.stat().st_size > 10_000


def test_simulate_passive_reports_drift():
    p = run("simulate", "acrobot", "--q0", "2.0", "0.5", "--steps", "200")
    assert p.returncode == 0, p.stderr
    line = next(x for x in p.stdout.splitlines() if x.startswith("energy drift"))
    assert float(line.split("relative")[1].split()[0].rstrip(",)")) < 1e-6


def test_simulate_example_robot_data_double_pendulum(erd_double_pendulum):
    p = run("simulate", erd_double_pendulum, "--steps", "100", "--q0", "1", "0")
    assert p.returncode == 0, p.stderr
    assert "2 DoF" in p.stdout


@pytest.mark.parametrize("args, message", [
    (["missing.urdf"], "URDF file not found"),
    (["urdf/acrobot.urdf", "--q0", "1", "2", "3"], "--q0 must have 2 entries"),
    (["urdf/acrobot.urdf", "--dt", "5", "--policy", "random"], "diverged"),
    (["urdf/acrobot.urdf", "--q0", "nan", "0"], "NaN"),
    (["pendulum", "--dt", "nan"], "time step dt must be a finite number, got nan"),
    (["pendulum", "--steps", str(10**14)], "--steps 100000000000000 is too many: the maximum is 10,000,000"),
])
def test_bad_input_is_one_line_no_traceback(args, message):
    p = run("simulate", *args)
    assert p.returncode == 2
    assert "Traceback" not in p.stderr
    lines = [x for x in p.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and message in lines[0], p.stderr


def test_bad_urdf_files_one_line(tmp_path):
    bad = tmp_path / "bad.urdf"
    bad.write_text("<robot name='x'><link name='a'>")
    flo = tmp_path / "flo.urdf"
    flo.write_text("<robot name='f'><link name='world'/><link name='b'><inertial><mass value='1'/>"
                   "<inertia ixx='1' ixy='0' ixz='0' iyy='1' iyz='0' izz='1'/></inertial></link>"
                   "<joint name='base' type='floating'><parent link='world'/><child link='b'/></joint></robot>")
    for f, msg in ((bad, "malformed URDF"), (flo, "joint 'base' is of type 'floating'")):
        p = run("simulate", f)
        assert p.returncode == 2 and "Traceback" not in p.stderr and msg in p.stderr, p.stderr


def one_line_error(p) -> str:
    assert p.returncode == 2, (p.stdout, p.stderr)
    assert "Traceback" not in p.stderr
    lines = [x for x in p.stderr.splitlines() if x.strip()]
    assert len(lines) == 1, p.stderr
    return lines[0]


PENDULUM = (ROOT / "urdf" / "pendulum.urdf").read_text()


@pytest.mark.parametrize("old, new, named", [
    ('ixx="0"', 'ixx="abc"', """link 'link1': <inertial> <inertia ixx="abc">: 'abc' is not a finite number"""),
    ('<mass value="1.0"/>', '<mass value="0"/>', "joint 'link1_joint' moves link 'link1' with no mass"),
    ('dt="0.02"', 'dt="abc"', """<physmbrl dt="abc">: time step dt must be a finite number, got 'abc'"""),
])
def test_bad_physics_in_urdf_is_one_line_at_load(tmp_path, old, new, named):
    bad = tmp_path / "bad.urdf"
    bad.write_text(PENDULUM.replace(old, new))
    line = one_line_error(run("simulate", bad, "--steps", "10"))
    assert named in line and str(bad) in line, line


def test_huge_steps_refused_before_allocating():
    line = one_line_error(run("simulate", "acrobot", "--steps", 10**14))
    assert "the maximum is 10,000,000" in line and "PB of memory" in line, line


def test_unreliable_integration_warns_in_one_line_and_exits_0():
    p = run("simulate", "pendulum", "--dt", "1", "--steps", "200")
    assert p.returncode == 0, p.stderr
    lines = [x for x in p.stderr.splitlines() if x.strip()]
    assert len(lines) == 1 and "warning: the integration is unreliable at dt = 1 s" in lines[0], p.stderr
    assert "energy drift reaches 42%" in lines[0] and "threshold 10%" in lines[0]
    assert "energy drift" in p.stdout  # the summary is still printed


def test_unreliable_integration_from_stiff_friction_names_the_joint_and_the_stable_dt(tmp_path):
    """Coulomb friction f = 5 on the pendulum (I = 1), smoothed with eps = 0.01: near v = 0 it damps
    at f/eps = 500 1/s, which RK4 follows only for dt < 2.785/500. At dt = 0.05 the smoothed law
    chatters rather than diverges; the warning names the joint, that dt and the smoothing."""
    from urdf_variants import with_dynamics
    urdf = with_dynamics(tmp_path, "pendulum", [0.0], [5.0], name="coulomb")
    p = run("simulate", urdf, "--dt", "0.05", "--steps", "500", "--q0", "3.64")
    assert p.returncode == 0, p.stderr
    line, = [x for x in p.stderr.splitlines() if x.strip()]
    assert "unreliable at dt = 0.05 s" in line and "the friction of joint 'link1_joint' is too stiff" in line
    assert f"dt below about {2.785 / 500:.2g} s; use a smaller --dt or a larger --coulomb-smoothing" in line


@pytest.mark.parametrize("name", paper.SYSTEMS)
def test_default_runs_give_no_energy_warning(name):
    p = run("simulate", name)
    assert p.returncode == 0 and p.stderr == "", p.stderr


def test_out_directory_is_refused_before_simulating(tmp_path):
    p = run("simulate", "pendulum", "--steps", "10", "--out", tmp_path)
    line = one_line_error(p)
    assert f"--out {tmp_path} is a directory" in line, line
    assert p.stdout == "" and list(tmp_path.iterdir()) == []  # numpy would have written DIR/.npz


def test_out_in_missing_directory_is_refused_before_simulating(tmp_path):
    target = tmp_path / "nowhere" / "traj.npz"
    p = run("simulate", "pendulum", "--steps", "10", "--out", target)
    line = one_line_error(p)
    assert f"the directory {target.parent} does not exist" in line, line
    assert p.stdout == ""  # nothing was simulated


def test_printed_paths_are_the_written_paths(tmp_path):
    """numpy appends .npz, matplotlib .png: the summary names the files really written, and
    an existing file there is overwritten as before."""
    (tmp_path / "traj.npz").write_bytes(b"old")
    p = run("simulate", "pendulum", "--steps", "10", "--out", tmp_path / "traj", "--plot", tmp_path / "pic")
    assert p.returncode == 0, p.stderr
    assert f"trajectory   {tmp_path / 'traj.npz'}" in p.stdout.splitlines()
    assert f"plot         {tmp_path / 'pic.png'}" in p.stdout.splitlines()
    assert sorted(x.name for x in tmp_path.iterdir()) == ["pic.png", "traj.npz"]
    assert np.load(tmp_path / "traj.npz")["q"].shape == (11, 1)


def test_unwritable_plot_format_is_refused_before_simulating(tmp_path):
    p = run("simulate", "pendulum", "--steps", "10", "--plot", tmp_path / "pic.foo")
    assert "Matplotlib cannot write '.foo' files" in one_line_error(p) and p.stdout == ""


def test_help_explains_every_option():
    p = run("simulate", "--help")
    assert p.returncode == 0
    for opt in ("--steps", "--dt", "--policy", "--seed", "--q0", "--v0", "--out", "--plot", "--integrator"):
        assert opt in p.stdout


# -- runaway and non-finite runs: one line naming the cause, nothing written ----------------------
ACROBOT = (ROOT / "urdf" / "acrobot.urdf").read_text()


def _cli(capsys, *argv):
    """physmbrl in-process: (exit code, stdout, the non-empty stderr lines), asserting that no
    numpy RuntimeWarning was raised on the way."""
    import warnings

    from physmbrl.cli import main

    capsys.readouterr()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    assert not [w for w in caught if issubclass(w.category, RuntimeWarning)], [str(w.message) for w in caught]
    return rc, out, [x for x in err.splitlines() if x.strip()]


def test_nan_energy_with_a_finite_state_is_an_error_not_a_nan_summary(tmp_path, capsys, monkeypatch):
    """Past the load checks (lifted here), a 1e308 kg pendulum keeps a finite state but its energy
    overflows: this printed four numpy warnings, "energy drift nan J", exit 0, and wrote the file."""
    import physmbrl.physics.urdf as ux

    monkeypatch.setattr(ux, "MAX_MASS", float("inf"))
    heavy = tmp_path / "heavy.urdf"
    heavy.write_text(PENDULUM.replace('<mass value="1.0"/>', '<mass value="1e308"/>'))
    rc, out, err = _cli(capsys, "simulate", heavy, "--steps", "20", "--out", tmp_path / "t.npz")
    assert rc == 2 and len(err) == 1, err
    assert err[0] == (f"physmbrl simulate: error: {heavy}: the energy of the initial state is not a finite "
                      "number (-inf) although the state is: the URDF's masses, inertias, lengths or efforts "
                      "overflow double precision; check their values")
    assert "nan" not in out and not (tmp_path / "t.npz").exists()


def test_huge_effort_is_named_not_blamed_on_dt(tmp_path, capsys):
    """An effort of 1e10 on the acrobot's 0.1 kg links: "try a smaller --dt" was wrong, the torque
    alone takes the joint beyond 1e8 rad/s; the joint and its effort are named."""
    p = tmp_path / "strong.urdf"
    p.write_text(ACROBOT.replace('effort="1.75"', 'effort="1e10"'))
    rc, out, err = _cli(capsys, "simulate", p, "--steps", "100", "--policy", "random", "--out", tmp_path / "t.npz")
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith("physmbrl simulate: error: the simulation diverged at step 1 (|v| = ")
    assert ("joint 'link2_joint' has <limit effort=\"1e+10\"> N m, which accelerates it at up to 3e+11 rad/s^2, "
            "beyond 1e+08 rad/s within 1 s: a smaller --dt does not help") in err[0]
    assert "smaller --dt than" not in err[0] and out == "" and not (tmp_path / "t.npz").exists()


def test_dt_is_blamed_only_when_sub_steps_stay_bounded(tmp_path, capsys):
    """An effort of 1e6 under the sine policy: RK4 at dt = 0.01 s explodes, 64 sub-steps do not."""
    p = tmp_path / "strong.urdf"
    p.write_text(ACROBOT.replace('effort="1.75"', 'effort="1e6"'))
    rc, out, err = _cli(capsys, "simulate", p, "--steps", "100", "--policy", "sine")
    assert rc == 2 and len(err) == 1, err
    assert err[0].endswith("try a smaller --dt than 0.01 (the same step in 64 sub-steps stays bounded)"), err


def test_nan_state_from_the_step_names_the_step_and_cause(capsys, monkeypatch):
    """A step that returns NaN (here forced) is reported as a divergence at that step with a cause,
    not as the simulator's bare "state became non-finite (q=..., v=..., tau=...)"."""
    from physmbrl.physics.sim import Simulator

    real = Simulator._integrate
    calls = {"n": 0}

    def integrate(self, q, v, tau, acc):
        calls["n"] += 1
        qn, vn, d = real(self, q, v, tau, acc)
        if calls["n"] == 3:
            vn = vn * np.nan
        return qn, vn, d

    monkeypatch.setattr(Simulator, "_integrate", integrate)
    rc, out, err = _cli(capsys, "simulate", "pendulum", "--steps", "10")
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith("physmbrl simulate: error: the simulation diverged at step 3 (non-finite); "), err


def test_simulate_q0_v0_checked_up_front_naming_the_joint(capsys):
    rc, out, err = _cli(capsys, "simulate", "acrobot", "--q0", "0", "inf")
    assert rc == 2 and err == ["physmbrl simulate: error: --q0 has inf for joint 'link2_joint' (NaN and inf "
                               "cannot be simulated); give 2 finite number(s)"]
    rc, out, err = _cli(capsys, "simulate", "acrobot", "--v0", "0", "1e9")
    assert rc == 2 and err == ["physmbrl simulate: error: --v0 has 1e+09 for joint 'link2_joint' (beyond 1e+08, "
                               "where the simulation counts as diverged); give 2 finite number(s)"]


@pytest.mark.parametrize("target, expect", [
    ("/etc/hostname/x.npz", "--out /etc/hostname/x.npz: /etc/hostname is a file, not a directory"),
    ("/proc/x.npz", "--out /proc/x.npz: cannot write there ("),
])
def test_unwritable_out_is_refused_before_simulating(capsys, target, expect):
    """A parent that is a file was called a directory that "does not exist"; a directory that
    cannot take a file (/proc, even for root) failed only after the whole run."""
    if not Path(target).parent.exists():
        pytest.skip(f"{Path(target).parent} does not exist here")
    rc, out, err = _cli(capsys, "simulate", "pendulum", "--steps", "10", "--out", target)
    assert rc == 2 and len(err) == 1 and expect in err[0], err
    assert out == ""  # nothing was simulated


def test_writability_probe_leaves_existing_and_new_files_alone(tmp_path):
    from physmbrl.commands.argtypes import output_path

    old = tmp_path / "old.npz"
    old.write_bytes(b"keep")
    mtime = old.stat().st_mtime_ns
    assert output_path(str(old), ".npz", "--out") == old
    assert old.read_bytes() == b"keep" and old.stat().st_mtime_ns == mtime
    assert output_path(str(tmp_path / "new"), ".npz", "--out") == tmp_path / "new.npz"
    assert sorted(x.name for x in tmp_path.iterdir()) == ["old.npz"]  # the probe file is gone


# -- golden summaries: the text and key numbers of the CLI, pinned across refactors --------------
def _summary(capsys, *argv):
    """stdout with the wall-time line (machine-dependent) blanked, and the stderr lines."""
    rc, out, err = _cli(capsys, "simulate", *argv)
    assert rc == 0, err
    lines = ["wall time    X" if x.startswith("wall time ") else x for x in out.splitlines()]
    return lines, err


ACROBOT_HEAD = ["acrobot: 2 DoF, dt=0.01, g=9.8",
                "  link1_joint      revolute  passive",
                "  link2_joint      revolute  actuated x1.75"]


def test_golden_passive_acrobot_summary(capsys):
    """`physmbrl simulate acrobot --steps 50`: the summary physmbrl printed before simulate() and
    the energy checks moved out of the command (physmbrl.physics.trajectory / .energy)."""
    lines, err = _summary(capsys, "acrobot", "--steps", "50")
    assert lines[:6] == ACROBOT_HEAD + ["steps        50 (dt 0.01 s, 0.50 s simulated, rk4)", "wall time    X",
                                        "return       0.000 (sum of the swing-up task's rewards)"]
    assert len(lines) == 7 and err == []
    m = re.fullmatch(r"energy drift (\S+) J \(relative (\S+), passive run\)", lines[6])
    assert m and float(m[1]) < 1e-12 and float(m[2]) < 1e-12  # round-off only (4.9e-14 J here)


def test_golden_driven_acrobot_summary(capsys):
    lines, err = _summary(capsys, "acrobot", "--steps", "50", "--policy", "random", "--seed", "3")
    assert lines == ACROBOT_HEAD + [
        "steps        50 (dt 0.01 s, 0.50 s simulated, rk4)", "wall time    X",
        "return       0.158 (sum of the swing-up task's rewards)",
        "energy balance max |E(t) - E(0) - W(t)| = 4.134e-06 J (relative 2.110e-06)"]
    assert err == []


def test_golden_damped_acrobot_summary(capsys):
    lines, err = _summary(capsys, "acrobot_damped", "--steps", "50", "--policy", "random")
    assert lines[-3:] == ["return       0.544 (sum of the swing-up task's rewards)",
                          "dissipated   0.01811 J by joint friction, actuator work 0.1244 J",
                          "energy balance max |E(t) - E(0) - W(t) + W_diss(t)| = 2.234e-06 J (relative 1.140e-06)"]
    assert err == []


def test_golden_unreliable_warning(capsys):
    lines, err = _summary(capsys, "pendulum", "--steps", "1000", "--dt", "1", "--q0", "2")
    assert lines[-2:] == ["return       59.770 (sum of the swing-up task's rewards)",
                          "energy drift 1.580e+00 J (relative 3.555e-01, passive run)"]
    assert err == ["physmbrl simulate: warning: the integration is unreliable at dt = 1 s: the energy drift "
                   "reaches 100% of the energy scale (threshold 10%); try a smaller --dt than 1.0"]


def test_golden_trajectory_file(tmp_path, capsys):
    """The .npz the command writes: the keys, the format and the last state of a sine run."""
    lines, _ = _summary(capsys, "acrobot", "--steps", "30", "--policy", "sine", "--out", tmp_path / "a")
    assert lines[-1] == f"trajectory   {tmp_path / 'a.npz'}"
    d = np.load(tmp_path / "a.npz")
    assert sorted(d.files) == sorted(["t", "q", "v", "action", "tau", "work", "dissipated", "energy", "reward",
                                      "joint_names", "urdf", "system", "dt", "format"])
    np.testing.assert_allclose(d["q"][-1], [2.70180282, 1.61610441], rtol=1e-8)
    np.testing.assert_allclose(d["v"][-1], [-1.6713173, 9.28420069], rtol=1e-8)
    assert d["reward"].sum() == pytest.approx(1.0562222322857273, rel=1e-10)
    assert d["work"].sum() == pytest.approx(1.6225286575783615, rel=1e-10)
    assert d["energy"][-1] == pytest.approx(-0.33747067045598644, rel=1e-10)
