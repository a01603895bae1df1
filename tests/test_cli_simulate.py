"""`physmbrl simulate` end to end, as a user runs it (a subprocess of the console script)."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from physmbrl.paper import SYSTEMS as PAPER_SYSTEMS

PHYSMBRL = [sys.executable, "-m", "physmbrl.cli"]
ROOT = Path(__file__).resolve().parent.parent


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
    from test_friction import with_dynamics
    urdf = with_dynamics(tmp_path, "pendulum", [0.0], [5.0], name="coulomb")
    p = run("simulate", urdf, "--dt", "0.05", "--steps", "500", "--q0", "3.64")
    assert p.returncode == 0, p.stderr
    line, = [x for x in p.stderr.splitlines() if x.strip()]
    assert "unreliable at dt = 0.05 s" in line and "the friction of joint 'link1_joint' is too stiff" in line
    assert f"dt below about {2.785 / 500:.2g} s; use a smaller --dt or a larger --coulomb-smoothing" in line


@pytest.mark.parametrize("name", PAPER_SYSTEMS)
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
