"""Packaging: every file the package reads at run time is package data, the wheel installed
non-editable runs outside the repository, and the metadata a release needs is there."""

import fnmatch
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import physmbrl
from physmbrl.physics.system import URDF_DIR, bundled_systems

tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
ROOT = Path(__file__).resolve().parents[2]
PYPROJECT = tomllib.loads((ROOT / "pyproject.toml").read_text())


def tracked_files() -> list[str]:
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"],
                         cwd=ROOT, capture_output=True, text=True)
    if out.returncode != 0:
        pytest.skip("not a git checkout")
    return out.stdout.split()


def test_bundled_urdfs_live_inside_the_package():
    """A wheel carries only what is under physmbrl/: the URDFs must be there (they were in
    ./urdf, and an installed wheel found no bundled system at all)."""
    pkg = Path(physmbrl.__file__).resolve().parent
    assert URDF_DIR == pkg / "urdf"
    assert set(bundled_systems()) >= {"reacher", "pendulum", "cartpole", "cart2pole", "acrobot",
                                      "cart3pole", "acro3bot", "pendulum_damped"}


def test_repository_root_urdf_is_a_relative_link_to_the_package_urdfs():
    """`physmbrl simulate urdf/acrobot.urdf` from a clone keeps working."""
    link = ROOT / "urdf"
    assert link.is_symlink() and os.readlink(link) == "physmbrl/urdf"
    assert (link / "acrobot.urdf").read_bytes() == (URDF_DIR / "acrobot.urdf").read_bytes()


def test_every_non_python_file_of_the_package_is_package_data():
    """setuptools installs only .py files unless package-data names the others."""
    data = PYPROJECT["tool"]["setuptools"]["package-data"]
    missing = []
    for f in tracked_files():
        if not f.startswith("physmbrl/") or f.endswith(".py"):
            continue
        parts = Path(f).parts
        # the deepest package (a folder with __init__.py) holding the file, and its patterns
        pkg_len = max(i for i in range(1, len(parts)) if (ROOT.joinpath(*parts[:i]) / "__init__.py").is_file())
        pkg, rel = ".".join(parts[:pkg_len]), "/".join(parts[pkg_len:])
        if not any(fnmatch.fnmatch(rel, pat) for pat in data.get(pkg, [])):
            missing.append(f)
    assert missing == []
    assert "physmbrl/py.typed" in tracked_files()


def test_license_is_an_spdx_string_with_its_file():
    """The TOML-table form makes setuptools >= 77 warn on every build."""
    project = PYPROJECT["project"]
    assert project["license"] == "BSD-3-Clause" and project["license-files"] == ["LICENSE"]
    text = (ROOT / "LICENSE").read_text()
    assert text.startswith("BSD 3-Clause License") and "Copyright (c) 2026 The physmbrl developers" in text
    req = PYPROJECT["build-system"]["requires"]
    assert req == ["setuptools>=77"]  # the first setuptools that reads license-files (PEP 639)
    assert set(project["urls"]) == {"Homepage", "Source", "Issues", "Documentation"}
    assert project["authors"] == [{"name": "The physmbrl developers"}]
    assert "Typing :: Typed" in project["classifiers"] and project["keywords"]


def test_python_dash_m_physmbrl_is_the_cli(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    p = subprocess.run([sys.executable, "-m", "physmbrl", "simulate", "acrobott"], cwd=tmp_path,
                       env=env, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    assert p.stderr.startswith("physmbrl simulate: error: URDF file not found: acrobott")
    assert "did you mean 'acrobot'?" in p.stderr and "Traceback" not in p.stderr


@pytest.mark.skipif(bool(os.environ.get("PHYSMBRL_WHEEL_CHECK_IN_CI")),
                    reason=".ci/run runs scripts/check_wheel.sh itself after the tests")
@pytest.mark.skipif(shutil.which("git") is None, reason="needs git (the check builds from a clean copy)")
def test_wheel_installed_non_editable_runs_outside_the_repository():
    """scripts/check_wheel.sh (about 20 s): no setuptools warning, the URDFs, C++ sources and
    py.typed once in the wheel and the sdist, `physmbrl simulate acrobot` and `python -m
    physmbrl` from /tmp, the gymnasium ids of the installed wheel."""
    tracked_files()
    p = subprocess.run(["bash", str(ROOT / "scripts" / "check_wheel.sh"), sys.executable],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "check_wheel: OK" in p.stderr and f"{len(bundled_systems())} gymnasium ids make and render" in p.stdout + p.stderr
