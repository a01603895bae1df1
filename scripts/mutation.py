"""Mutation testing of the core modules with mutmut: which plausible bugs does no test catch?

    .venv/bin/python scripts/mutation.py                 # every group, one after another
    .venv/bin/python scripts/mutation.py lnn agent       # some groups
    .venv/bin/python scripts/mutation.py --list          # the groups, their modules and tests

Each group mutates some core modules and runs the fast tests that guard them.  It runs in a
scratch copy of the working tree (``$PHYSMBRL_MUTATION_DIR``, default
``/tmp/physmbrl-mutation/<group>``) whose ``[tool.mutmut]`` is this group's, so the checkout
is never touched and an interrupted group resumes where it stopped (mutmut keeps its results
in the copy).  A report per group goes to ``benchmarks/results/mutation/<group>.md``: the
counts and, for each surviving mutant, its diff.  What was done about the survivors is
recorded in ``docs/results.md``.

Not part of CI: a group takes minutes (sim) to hours (agent) on one core.  Needs
``pip install -e .[dev]`` (mutmut).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# group -> (modules to mutate, tests that guard them)
GROUPS: dict[str, tuple[list[str], list[str]]] = {
    "sim": (["physmbrl/physics/sim.py"],
            ["tests/physics/test_system.py", "tests/tasks/test_tasks_env.py", "tests/physics/test_derivatives.py",
             "tests/cli/test_cli_simulate.py", "tests/physics/test_sim_checks.py"]),
    "derivatives": (["physmbrl/physics/derivatives.py", "physmbrl/physics/integrators.py"],
                    ["tests/physics/test_derivatives.py", "tests/analysis/test_lyapunov.py", "tests/physics/test_derivative_guards.py",
                     "tests/physics/test_observation.py"]),
    "lyapunov": (["physmbrl/analysis/variational.py", "physmbrl/analysis/finite_time.py"],
                 ["tests/analysis/test_lyapunov.py", "tests/analysis/test_lyapunov_mutants.py"]),
    "lnn": (["physmbrl/models/lnn/*"], ["tests/models/test_lnn.py", "tests/physics/test_dynamics_interface.py"]),
    # the joint-friction law (simulator, Jacobians, CasADi step) and the dissipative model's tests
    "friction": (["physmbrl/physics/friction.py"],
                 ["tests/physics/test_friction.py", "tests/cli/test_cli_simulate.py", "tests/models/test_dlnn.py",
                  "tests/physics/test_symbolic.py", "tests/physics/test_derivatives.py"]),
    # The agent's learning code; not its config, loop or the paper-style reference (the oracle).
    "agent": (["physmbrl/agents/mbrl/agent.py", "physmbrl/agents/mbrl/networks.py",
               "physmbrl/agents/mbrl/buffer.py", "physmbrl/agents/mbrl/optim.py",
               "physmbrl/agents/mbrl/interaction.py", "physmbrl/agents/mbrl/checkpoint.py"],
              ["tests/agents/test_mbrl.py", "tests/agents/test_mbrl_learning.py", "tests/physics/test_dynamics_interface.py",
               "tests/agents/test_followable.py"]),
    "backends": (["physmbrl/backends/__init__.py", "physmbrl/backends/torch.py"],
                 ["tests/backends/test_backends.py", "tests/agents/test_mbrl.py"]),
}


def scratch_copy(group: str, commit: str | None = None) -> Path:
    """The working tree's files (tracked and untracked, not ignored), or those of ``commit``,
    in a scratch directory.  Unchanged files keep their mtime, so mutmut's resume stays valid."""
    dest = Path(os.environ.get("PHYSMBRL_MUTATION_DIR", "/tmp/physmbrl-mutation")) / group
    git = lambda *a: subprocess.run(["git", *a], cwd=ROOT, capture_output=True, check=True).stdout  # noqa: E731
    if commit:
        tree = [line.split("\t", 1) for line in git("ls-tree", "-r", commit).decode().splitlines()]
        files = [f for meta, f in tree]
        links = {f: git("show", f"{commit}:{f}").decode() for meta, f in tree if meta.startswith("120000")}
        read = lambda f: git("show", f"{commit}:{f}")  # noqa: E731
    else:
        files = git("ls-files", "--cached", "--others", "--exclude-standard").decode().split()
        links = {f: os.readlink(ROOT / f) for f in files if (ROOT / f).is_symlink()}
        read = lambda f: (ROOT / f).read_bytes() if (ROOT / f).is_file() else None  # noqa: E731
    for f, target in links.items():  # e.g. urdf -> physmbrl/urdf: kept a link, not a copy
        dst = dest / f
        if dst.is_symlink() and os.readlink(dst) == target:
            continue
        if dst.is_dir() and not dst.is_symlink():
            shutil.rmtree(dst)
        elif dst.exists() or dst.is_symlink():
            dst.unlink()
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.symlink_to(target)
    for f in (f for f in files if f not in links):
        data, dst = read(f), dest / f
        if data is None or (dst.exists() and dst.read_bytes() == data):
            continue
        dst.parent.mkdir(parents=True, exist_ok=True)
        dst.write_bytes(data)
    return dest


def configure(copy: Path, modules: list[str], tests: list[str]) -> None:
    """Replace the copy's [tool.mutmut] table with this group's."""
    py = copy / "pyproject.toml"
    text = re.sub(r"\n\[tool\.mutmut\]\n(?:[^\[].*\n|\n)*", "\n", py.read_text())
    lst = lambda xs: "[" + ", ".join(f'"{x}"' for x in xs) + "]"  # noqa: E731
    text += ("\n[tool.mutmut]\n"
             'source_paths = ["physmbrl/"]\n'
             f"only_mutate = {lst(modules)}\n"
             'also_copy = ["physmbrl/urdf/", "urdf/", "scripts/", "notebooks/"]\n'
             'pytest_add_cli_args = ["-p", "no:cacheprovider", "-q", "-m", "not slow"]\n'
             f"pytest_add_cli_args_test_selection = {lst(tests)}\n")
    py.write_text(text)


def mutmut(copy: Path, *args: str, capture: bool = True) -> str:
    exe = Path(sys.executable).with_name("mutmut")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(copy)}
    r = subprocess.run([str(exe), *args], cwd=copy, env=env, text=True,
                       capture_output=capture)
    return r.stdout if capture else ""


def report(group: str, copy: Path, modules: list[str], tests: list[str], source: str) -> Path:
    lines = mutmut(copy, "results", "--all", "true").splitlines()
    status = {}
    for line in lines:
        m = re.match(r"\s*(\S+): (.+)$", line)
        if m:
            status[m.group(1)] = m.group(2).strip()
    counts: dict[str, int] = {}
    for s in status.values():
        counts[s] = counts.get(s, 0) + 1
    survivors = [k for k, s in status.items() if s in ("survived", "no tests")]
    out = ROOT / "benchmarks" / "results" / "mutation" / f"{group}.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    body = [f"# Mutation testing: {group}", "",
            f"Modules: {', '.join(modules)}  ", f"Tests: {' '.join(tests)}  ",
            f"Command: `.venv/bin/python scripts/mutation.py {group}`  ", f"Code: {source}", "",
            "| status | mutants |", "|---|---|", *[f"| {k} | {v} |" for k, v in sorted(counts.items())], "",
            f"## Surviving mutants ({len(survivors)})", ""]
    for name in survivors:
        diff = mutmut(copy, "show", name).strip()
        body += [f"### {name} ({status[name]})", "", "```diff", diff, "```", ""]
    out.write_text("\n".join(body))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("groups", nargs="*", help=f"groups to run (default all: {', '.join(GROUPS)})")
    ap.add_argument("--list", action="store_true", help="list the groups and exit")
    ap.add_argument("--max-children", type=int, default=1, help="parallel mutant runs (default 1: one core)")
    ap.add_argument("--report-only", action="store_true", help="rewrite the reports from the last results")
    ap.add_argument("--commit", default=None, help="mutate this commit's files instead of the working tree")
    args = ap.parse_args(argv)
    if args.list:
        for g, (mods, tests) in GROUPS.items():
            print(f"{g}: {' '.join(mods)}  <-  {' '.join(tests)}")
        return 0
    unknown = [g for g in args.groups if g not in GROUPS]
    if unknown:
        ap.error(f"unknown group(s) {', '.join(unknown)}; choose from {', '.join(GROUPS)}")
    if shutil.which("mutmut", path=str(Path(sys.executable).parent)) is None:
        ap.error("mutmut is not installed in this environment: pip install -e '.[dev]'")
    for g in args.groups or list(GROUPS):
        mods, tests = GROUPS[g]
        copy = scratch_copy(g, args.commit)
        configure(copy, mods, tests)
        if not args.report_only:
            print(f"== {g}: mutating {' '.join(mods)} in {copy}", flush=True)
            mutmut(copy, "run", "--max-children", str(args.max_children), capture=False)
        source = f"commit {args.commit}" if args.commit else "working tree"
        print(f"== {g}: report {report(g, copy, mods, tests, source)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
