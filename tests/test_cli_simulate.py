"""`physmbrl simulate` end to end, as a user runs it (a subprocess of the console script)."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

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


def test_help_explains_every_option():
    p = run("simulate", "--help")
    assert p.returncode == 0
    for opt in ("--steps", "--dt", "--policy", "--seed", "--q0", "--v0", "--out", "--plot", "--integrator"):
        assert opt in p.stdout
