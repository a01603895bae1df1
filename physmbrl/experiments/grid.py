"""Experiment grids on Ray: every (system, method, seed) as one Ray task.

Layout: ``OUT/<system>/<method>/seed<k>/`` (:func:`physmbrl.runs.identity.sweep_path`, the
place :func:`physmbrl.runs.identity.identify` reads a run's identity from), each a :class:`physmbrl.runs.directory.RunDir` written by
the method's own command (``physmbrl train`` for ``mbrl-lnn``/``mbrl-dnn``, ``physmbrl sac``
for ``sac``), run as a subprocess inside the Ray task, its stdout/stderr appended to
``sweep.log`` in the run directory. The sweep itself records ``OUT/sweep.json`` (its
configuration) and ``OUT/summary.csv`` (one row per run, rewritten at the end).

Idempotence, decided per run by the driver from the run directory:

- ``DONE`` present: skipped (nothing is started), unless an MBRL run has fewer learning
  episodes than the budget asked now: it is resumed to the larger budget from its checkpoint;
  without one (a finished run's small results restored on a new machine) it cannot be
  extended, so it is moved aside to ``seed<k>.done-<N>ep-<time>/`` and started afresh to the
  larger budget (``physmbrl report`` prefers the finished copy until the new run finishes;
  ``physmbrl curves`` leaves set-aside copies out);
- ``checkpoint.pt`` present: resumed with the command's ``--resume DIR``;
- otherwise: started afresh (the remains of a run killed before its first checkpoint, if
  any, are moved aside to ``seed<k>.incomplete-<time>/``).

A run whose command exits non-zero (or whose Ray worker dies) is reported as failed with the
last line of its log; the other runs go on. Running the sweep again retries it.

Killing the sweep (SIGINT/SIGTERM, or SIGKILL of the driver) stops its local Ray and with it
the run subprocesses (they are started with a parent-death signal on Linux); their
checkpoints let the next invocation continue.
"""

from __future__ import annotations

import csv
import os
import signal
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

from .. import paper
from ..errors import PhysmbrlError
from ..runs.identity import SET_ASIDE, sweep_path

EPISODE_STEPS = 1000
MBRL_RANDOM_EPISODES = 10  # `physmbrl train`'s default K: its --episodes counts the learning episodes after them
DEFAULT_STEPS = 1_000_000  # a method the paper does not have (e.g. one added with register_method)
DAMPED_SUFFIX = "_damped"  # the bundled damped variants: acrobot_damped is the acrobot with joint friction


def default_steps(method: str, system: str) -> int:
    """The default budget of a run: the paper's Table 1 (:func:`physmbrl.paper.steps`).

    The paper has neither the DLNN nor the damped systems, so each takes the budget of what it
    extends: MBRL-DLNN (the LNN plus learned friction) the MBRL-LNN's, and a damped variant of a
    paper system its undamped system's (the damped pendulum is as simple as the pendulum).
    """
    base = system.removesuffix(DAMPED_SUFFIX)
    if base in paper.SYSTEMS:
        system = base
    return paper.steps("mbrl-lnn" if method == "mbrl-dlnn" else method, system, default=DEFAULT_STEPS)


@dataclass
class RunSpec:
    system: str
    method: str
    seed: int
    path: str                 # absolute run directory
    episodes: int             # budget: SAC: all episodes; MBRL: learning episodes after the random ones
    threads: int = 1
    extra: list[str] = field(default_factory=list)   # extra options passed to the command

    @property
    def key(self) -> str:
        return f"{self.system}/{self.method}/seed{self.seed}"


# -- methods: how to run one spec as a command line ---------------------------------------
# A builder returns the arguments after the Python executable: ["-m", "physmbrl.cli", ...].
# ``resume`` is true when the run directory holds a checkpoint.

def _mbrl_argv(model: str):
    def build(spec: RunSpec, resume: bool) -> list[str]:
        if resume:  # the run's stored hyperparameters are used; --episodes, --threads may change
            argv = ["-m", "physmbrl.cli", "train", "--resume", spec.path]
        else:
            argv = ["-m", "physmbrl.cli", "train", spec.system, "--model", model, "--seed", str(spec.seed),
                    "--out", spec.path]
        argv += ["--episodes", str(spec.episodes), "--threads", str(spec.threads), "--no-progress"]
        return argv + ([] if resume else list(spec.extra))
    return build


def _sac_argv(spec: RunSpec, resume: bool) -> list[str]:
    if spec.episodes < 1:
        raise PhysmbrlError(f"{spec.key}: a budget of {spec.episodes} episodes; it must be at least 1")
    steps = str(spec.episodes * EPISODE_STEPS)
    if resume:
        argv = ["-m", "physmbrl.cli", "sac", "--resume", spec.path, "--steps", steps]
    else:
        argv = ["-m", "physmbrl.cli", "sac", spec.system, "--steps", steps, "--seed", str(spec.seed),
                "--out", spec.path]
    return argv + ["--threads", str(spec.threads), "--no-progress"] + list(spec.extra)


METHODS: dict[str, Callable[[RunSpec, bool], list[str]]] = {
    "mbrl-lnn": _mbrl_argv("lnn"),
    "mbrl-dnn": _mbrl_argv("dnn"),
    "mbrl-dlnn": _mbrl_argv("dlnn"),
    "sac": _sac_argv,
}


def register_method(name: str, build: Callable[[RunSpec, bool], list[str]]) -> None:
    """Add a method to the sweep (e.g. a variant with other options); the builder runs in the driver."""
    METHODS[name] = build


# -- parsing --------------------------------------------------------------------------

def parse_seeds(text: str) -> list[int]:
    """``"0-4"`` → [0, 1, 2, 3, 4]; ``"0,3,7"``; ``"0-2,5"``."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if not part:
                continue
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if b < a:
                    raise ValueError
                seeds.extend(range(a, b + 1))
            else:
                seeds.append(int(part))
    except (ValueError, TypeError):
        raise PhysmbrlError(f"--seeds: expected e.g. 0-4 or 0,2,5, got {text!r}") from None
    if not seeds:
        raise PhysmbrlError("--seeds: no seeds given")
    return sorted(set(seeds))


def parse_list(text: str, what: str) -> list[str]:
    items = [x.strip() for x in text.split(",") if x.strip()]
    if not items:
        raise PhysmbrlError(f"--{what}: empty list")
    return list(dict.fromkeys(items))


def plan(out: str | os.PathLike, systems: list[str], methods: list[str], seeds: list[int],
         episodes: int | None = None, steps: int | None = None, threads: int = 1,
         extra: dict[str, list[str]] | None = None) -> list[RunSpec]:
    """The grid, in order system → method → seed. ``episodes`` sets the MBRL budget (learning
    episodes after the 10 random ones, as ``physmbrl train --episodes``), ``steps`` the SAC
    budget; both default to :func:`default_steps`, the paper's Table 1 (e.g. pendulum: MBRL-LNN
    0.125 M env steps = 10 random + 115 learning episodes, SAC 1.25 M). Other methods get ``episodes``."""
    from ..physics.system import resolve_urdf

    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise PhysmbrlError(f"--methods: unknown {unknown}; choose from {sorted(METHODS)}")
    for s in systems:
        if not Path(resolve_urdf(s)).is_file():
            raise PhysmbrlError(f"--systems: no such URDF or paper system: {s}")
    if steps is not None and (steps < 1 or steps % EPISODE_STEPS):
        raise PhysmbrlError(f"--steps must be a positive multiple of {EPISODE_STEPS}, got {steps}")
    if episodes is not None and episodes < 1:
        raise PhysmbrlError(f"--episodes must be at least 1, got {episodes}")
    out = Path(out).resolve()
    specs = []
    for system in systems:
        name = Path(system).stem
        for method in methods:
            if method == "sac":
                n = (steps if steps is not None else default_steps(method, name)) // EPISODE_STEPS
            else:  # physmbrl train's --episodes: learning episodes after the K random ones
                n = (episodes if episodes is not None else
                     default_steps(method, name) // EPISODE_STEPS - MBRL_RANDOM_EPISODES)
            if n < 1:
                raise PhysmbrlError(f"{name}/{method}: a budget of {n} episodes; give a larger --steps/--episodes")
            for seed in seeds:
                specs.append(RunSpec(name if system == name else str(resolve_urdf(system)), method, seed,
                                     str(sweep_path(out, name, method, seed)), int(n), threads,
                                     list((extra or {}).get(method, []))))
    return specs


def _finished(spec: RunSpec, episodes_done: int, done_marker: bool) -> bool:
    """A run is finished when it has its DONE marker, except an MBRL run given a larger budget
    than it ran to (e.g. phase 2 of a campaign extending phase 1's runs): ``train --resume
    --episodes N`` continues it from its checkpoint, or, with none, it starts over."""
    if not done_marker:
        return False
    return not (spec.method.startswith("mbrl-") and episodes_done < spec.episodes)


SKIP_DONE = "skip (done)"
SKIP_BEYOND = "skip (beyond budget)"


def skipped(state: str) -> bool:
    """Whether a :func:`run_state` leaves the run alone (nothing is started)."""
    return state in (SKIP_DONE, SKIP_BEYOND)


def _state(spec: RunSpec) -> tuple[str, int]:
    """``run_state``'s answer and the learning episodes the run directory records.

    An unfinished MBRL run that a sweep with a larger budget trains is left alone by a sweep with a
    smaller one (a campaign reruns its phase-1 sweep before phase 2's): resumed to the smaller
    budget it would be marked done there and, at fewer episodes, trained in the wrong sweep's turn.
    Such a run is past this budget (more learning episodes than it asks: ``skip (beyond
    budget)``), or the place's finished run at this budget was moved aside when it started over
    (``seed<k>.done-<N>ep-*`` with N at least this budget: ``skip (done)``)."""
    from ..runs.checkpoint import CHECKPOINT

    p = Path(spec.path)
    checkpoint = (p / CHECKPOINT).exists()
    if not (p / "DONE").exists():
        if spec.method.startswith("mbrl-"):
            n = metrics_table(p).total
            if checkpoint and n > spec.episodes:
                return SKIP_BEYOND, n
            if (aside := finished_aside(spec)) is not None:
                return SKIP_DONE, _aside_episodes(aside)
        return ("resume" if checkpoint else "start"), 0
    n = metrics_table(p).total
    if _finished(spec, n, True):
        return SKIP_DONE, n
    return ("resume" if checkpoint else "start over"), n


def run_state(spec: RunSpec) -> str:
    """What the driver does with a spec now: 'skip (done)', 'skip (beyond budget)' (an unfinished
    MBRL run past this budget, trained on to a larger one), 'resume', 'start', or 'start over' (a
    finished run without its checkpoint, given a larger budget). The dry run shows it and
    ``run_sweep`` acts on it, so the two cannot disagree."""
    return _state(spec)[0]


# _aside names its copies as physmbrl.runs.identity.SET_ASIDE reads them (the same run's place):
# seed<k>.incomplete-<time> and seed<k>.done-<N>ep-<time>

def _aside_episodes(path: Path) -> int:
    """N of a finished copy's name, ``seed<k>.done-<N>ep-<time>``."""
    return int(SET_ASIDE.match(path.name).group("episodes"))


def _finished_copies(spec: RunSpec) -> list[Path]:
    """The finished runs a sweep moved aside at this place when it started it over to a larger
    budget (``seed<k>.done-<N>ep-<time>``), oldest first."""
    p = Path(spec.path)
    return sorted(c for c in p.parent.glob(f"{p.name}.done-*ep-*")
                  if SET_ASIDE.match(c.name) and (c / "DONE").exists())


def finished_aside(spec: RunSpec) -> Path | None:
    """The latest of :func:`_finished_copies` that reached this spec's budget (N ≥ it), or None."""
    copies = [c for c in _finished_copies(spec) if _aside_episodes(c) >= spec.episodes]
    return copies[-1] if copies else None


def _aside(spec: RunSpec, tag: str) -> Path:
    """Move a run directory that cannot be resumed out of the way, keeping it (``SET_ASIDE``)."""
    stale = Path(f"{spec.path}.{tag}-{time.strftime('%Y%m%dT%H%M%S')}")
    os.replace(spec.path, stale)
    return stale


_WARNED: set[str] = set()  # metrics warnings already printed by this process


def metrics_table(path: str | os.PathLike):
    """A run's metrics (:func:`physmbrl.runs.metrics.read_metrics_table`) for the driver's counts and
    timings, saying once per run and process what it left out; an unreadable metrics.csv reads
    as one with no rows (a warning says why).  Never creates the directory."""
    from ..runs.metrics import MetricsError, MetricsTable, read_metrics_table

    try:
        table = read_metrics_table(path)
        msg = table.warning
    except (MetricsError, OSError) as err:
        table, msg = MetricsTable(Path(path), [], []), f"{err}; read as no rows"
    if msg and msg not in _WARNED:
        _WARNED.add(msg)
        print(f"sweep: warning: {msg}", file=sys.stderr)
    return table


def _seconds_per_episode(rows: list[dict]) -> float | None:
    """:func:`episode_seconds` of metrics rows already read."""
    import math
    from statistics import median_high

    def finite(x) -> bool:
        return isinstance(x, (int, float)) and math.isfinite(x)

    d = [b["wall_time"] - a["wall_time"] for a, b in zip(rows, rows[1:])
         if finite(a.get("wall_time")) and finite(b.get("wall_time")) and b["wall_time"] > a["wall_time"]
         and ("actor_loss" not in b or finite(b["actor_loss"]))]
    return median_high(d[-20:]) if d else None


def episode_seconds(path: str | os.PathLike) -> float | None:
    """Median wall-clock seconds per episode over a run's last 20 learning episodes
    (metrics.csv's ``wall_time``), or None with fewer than one timed.  A SAC run's warm-up
    episodes (random actions, no gradient step: ``actor_loss`` not yet finite) take a fraction of
    a learning episode and are left out.  The median ignores one long gap (a pause, a machine
    that was busy for a while)."""
    return _seconds_per_episode(metrics_table(path).rows)


def _rows_kept_on_resume(spec: RunSpec, n_rows: int) -> int:
    """The metrics rows a resume keeps.  An MBRL run checkpoints after every episode; a SAC run
    every ``checkpoint_every`` episodes, and its resume drops the rows past the checkpoint's
    ``metrics_rows``.  An unreadable checkpoint keeps the rows' count: the resume itself will
    say what is wrong with it."""
    if spec.method != "sac":
        return n_rows
    from ..runs.directory import RunDir

    try:
        ck = RunDir(spec.path, tensorboard=False).load_checkpoint()
        return min(n_rows, int(ck["metrics_rows"]))
    except (ValueError, TypeError, KeyError):
        return n_rows


def hours_left(specs: list[RunSpec], states: dict[str, tuple[str, int]] | None = None
               ) -> dict[str, tuple[float | None, str]]:
    """Per spec key, (the wall-clock hours its run still needs, how that was timed): the episodes
    left times its ``"own"`` recent seconds per episode (a run started over to a larger budget: its
    finished copy's, ``seed<k>.done-*``); for a run with no timing of its own, the
    median of the plan's runs of the same system and method (``"same"``), else of the same method
    on other systems (``"other systems"``: a rough guess, episode times grow with the system).
    (0, "done") for a finished run, (None, "") where nothing in the plan times the method."""
    from statistics import median_high

    states = states or {s.key: _state(s) for s in specs}
    tables = {s.key: metrics_table(s.path) for s in specs
              if (Path(s.path) / "metrics.csv").exists()}  # each run's metrics, read once
    own = {k: _seconds_per_episode(t.rows) for k, t in tables.items()}
    for s in specs:  # a place started over to a larger budget: timed by its finished copy set aside
        if own.get(s.key) is None and (copies := _finished_copies(s)):
            own[s.key] = _seconds_per_episode(metrics_table(copies[-1]).rows)
    by_kind: dict[tuple[str, str], list[float]] = {}
    by_method: dict[str, list[float]] = {}
    for s in specs:
        if own.get(s.key) is not None:
            by_kind.setdefault((s.system, s.method), []).append(own[s.key])
            by_method.setdefault(s.method, []).append(own[s.key])

    out: dict[str, tuple[float | None, str]] = {}
    for s in specs:
        state, _ = states[s.key]
        if skipped(state):
            out[s.key] = (0.0, "done")
            continue
        if own.get(s.key) is not None:
            sec, how = own[s.key], "own"
        elif (s.system, s.method) in by_kind:
            sec, how = median_high(by_kind[(s.system, s.method)]), "same"
        elif s.method in by_method:
            sec, how = median_high(by_method[s.method]), "other systems"
        else:
            out[s.key] = (None, "")
            continue
        # metrics.csv has one row per learning episode (an MBRL run's random episodes are in its first)
        done = _rows_kept_on_resume(s, tables[s.key].total if s.key in tables else 0) if state == "resume" else 0
        out[s.key] = (max(0, s.episodes - done) * sec / 3600, how)
    return out


def describe_plan(specs: list[RunSpec], runs_at_once: int | None = None) -> list[str]:
    """The dry run's lines: per run its budget (episodes; SAC also in environment steps), what
    the driver would do, the hours it still needs (:func:`hours_left`; ``*``: timed on other
    systems; ``?``: no run in the plan has timed its method), and the command line it would run (nothing for
    a finished run); then the total, and at ``runs_at_once`` runs at a time a lower bound on the
    wall-clock time."""
    import shlex

    states = {s.key: _state(s) for s in specs}
    left = hours_left(specs, states)
    lines = []
    for s in specs:
        state, n = states[s.key]
        budget = (f"{s.episodes} episodes = {s.episodes * EPISODE_STEPS} env steps" if s.method == "sac" else
                  f"{s.episodes} learning episodes" if s.method.startswith("mbrl-") else f"{s.episodes} episodes")
        h, how = left[s.key]
        eta = "" if skipped(state) else ("?" if h is None else f"~{h:.2f} h" + "*" * (how == "other systems"))
        lines.append(f"{s.key:40s} {budget:36s} {state:12s} {eta:>9s}  {s.path}")
        if not skipped(state):
            lines.append("    $ " + shlex.join(["python", *METHODS[s.method](s, state == "resume")]))
        if state == "start over":
            lines.append(f"    (finished at {n} learning episodes, with no checkpoint to extend: moved aside to "
                         f"{Path(s.path).name}.done-{n}ep-<time>/ and trained again from the start)")
    todo = [k for k, (state, _) in states.items() if not skipped(state)]
    known = [left[k][0] for k in todo if left[k][0] is not None]
    total = f"left: {len(todo)} of {len(specs)} runs"
    if todo and not known:
        total += " (none timed yet: no estimate)"
    elif todo:
        total += f", ~{sum(known):.1f} run-hours"
    if known and len(known) < len(todo):
        total += f" (+ {len(todo) - len(known)} runs with no estimate, '?')"
    if runs_at_once and known:  # the work spread over the slots, but never less than the longest run
        bound = max(sum(known) / min(runs_at_once, len(todo)), max(known))
        total += f"; at {runs_at_once} at a time, at least ~{bound:.1f} h"
    lines.append(total)
    if any(left[k][1] == "other systems" for k in todo):
        lines.append("  * timed on other systems with the same method (episode times grow with the system)")
    return lines


# -- the Ray task -----------------------------------------------------------------------

def _set_pdeathsig():  # runs in the child between fork and exec
    try:
        import ctypes
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except Exception:
        pass


def execute(argv: list[str], path: str, threads: int, resume_argv: list[str] | None = None) -> dict:
    """Run one command line (after the Python executable) with its output appended to
    ``path/sweep.log``; returns {"rc", "error", "seconds"}. This is the body of the Ray task.

    ``resume_argv`` is run instead when the run directory holds a checkpoint by the time the
    task starts: the plan said "start", but the run was begun after it (by hand, or by another
    sweep of the same directory while this one's task waited for a CPU).  Starting it afresh
    would be refused (the directory already holds a run), so it is continued instead."""
    import subprocess

    from ..runs.checkpoint import CHECKPOINT

    Path(path).mkdir(parents=True, exist_ok=True)
    if resume_argv is not None and (Path(path) / CHECKPOINT).exists():
        argv = resume_argv
    env = dict(os.environ)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "PHYSMBRL_THREADS"):
        env[var] = str(threads)
    log = Path(path) / "sweep.log"
    cmd = [sys.executable, *argv]
    t0 = time.time()
    with open(log, "a") as fh:
        fh.write(f"\n=== {time.strftime('%Y-%m-%dT%H:%M:%S')} host {os.uname().nodename} pid {os.getpid()}: "
                 f"{' '.join(cmd)}\n")
        fh.flush()
        proc = subprocess.run(cmd, stdout=fh, stderr=subprocess.STDOUT, env=env,
                              preexec_fn=_set_pdeathsig if sys.platform.startswith("linux") else None)
        fh.write(f"=== exit code {proc.returncode} after {time.time() - t0:.1f} s\n")
    error = ""
    if proc.returncode != 0:
        error = _last_error_line(log) or f"exit code {proc.returncode}"
    return {"rc": proc.returncode, "error": error, "seconds": time.time() - t0}


def _last_error_line(log: Path) -> str:
    lines = [ln.strip() for ln in log.read_text(errors="replace").splitlines()
             if ln.strip() and not ln.startswith("===")]
    for ln in reversed(lines):  # prefer the exception line of a traceback or a "physmbrl X: error:" line
        if "error" in ln.lower() or "Error" in ln or "Exception" in ln:
            return ln[-300:]
    return lines[-1][-300:] if lines else ""


# -- results ----------------------------------------------------------------------------

def run_result(spec: RunSpec) -> dict:
    """Summary of a run directory: episodes, env steps, last and best eval return, wall time."""
    from ..runs.directory import DONE

    table = metrics_table(spec.path)
    rows = table.rows  # the intact ones; the episodes count every row logged
    evals = [r["eval_return"] for r in rows]
    return {"episodes": table.total, "env_steps": rows[-1].get("env_steps", "") if rows else 0,
            "last_eval": evals[-1] if evals else float("nan"),
            "best_eval": max(evals) if evals else float("nan"),
            "wall_time": rows[-1].get("wall_time", float("nan")) if rows else float("nan"),
            "done": _finished(spec, table.total, (Path(spec.path) / DONE).exists())}


SUMMARY_FIELDS = ["system", "method", "seed", "status", "episodes", "budget_episodes", "env_steps",
                  "last_eval", "best_eval", "wall_time", "error", "path"]


def format_table(rows: list[dict]) -> str:
    cols = ["system", "method", "seed", "status", "episodes", "env_steps", "last_eval", "best_eval",
            "wall_time", "error"]

    def fmt(v):
        if isinstance(v, float):
            return "nan" if v != v else f"{v:.1f}"
        return str(v)
    table = [[fmt(r.get(c, "")) for c in cols] for r in rows]
    widths = [max(len(c), *(len(t[i]) for t in table)) if table else len(c) for i, c in enumerate(cols)]
    widths[-1] = len(cols[-1])
    line = "  ".join(c.ljust(w) for c, w in zip(cols, widths))
    out = [line, "  ".join("-" * w for w in widths)]
    out += ["  ".join(t[i].ljust(widths[i]) if i < len(cols) - 1 else t[i] for i in range(len(cols)))
            for t in table]
    return "\n".join(out)


def write_summary(out: Path, rows: list[dict]) -> Path:
    f = out / "summary.csv"
    tmp = out / "summary.csv.tmp"
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=SUMMARY_FIELDS, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    os.replace(tmp, f)
    return f


# -- the driver -------------------------------------------------------------------------

def start_ray(address: str | None = None, num_cpus: int | None = None, attempts: int = 3, **kwargs) -> None:
    """``ray.init`` on a cluster (``address``) or a new local instance, retried: on a loaded
    machine a local Ray can miss its fixed 30 s start-up deadline."""
    import ray

    kw = {"include_dashboard": False, "log_to_driver": False, **kwargs}
    if not address:
        kw.setdefault("object_store_memory", 200 * 2**20)  # tasks pass only small dicts
        kw.update(address="local", num_cpus=num_cpus or os.cpu_count())
    else:
        kw["address"] = address
    for attempt in range(1, attempts + 1):
        try:
            ray.init(**kw)
            return
        except (ConnectionError, RuntimeError, Exception) as err:  # Ray raises a bare Exception on time-outs
            ray.shutdown()
            if attempt == attempts or address:
                where = f"the Ray cluster at {address}" if address else "a local Ray instance"
                raise PhysmbrlError(f"could not start or join {where}: {err}") from err
            time.sleep(2 * attempt)


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def _resume_argv(spec: RunSpec) -> list[str] | None:
    """The resume command of a run planned to start (None where the method's builder cannot
    make one: the task then runs as planned)."""
    try:
        return METHODS[spec.method](spec, True)
    except Exception:  # noqa: BLE001 - a registered builder's own failure must not stop the sweep
        return None


def run_sweep(specs: list[RunSpec], out: str | os.PathLike, address: str | None = None,
              cpus_per_run: float = 1, num_cpus: int | None = None, progress: bool = True,
              config: dict | None = None, ray_init_kwargs: dict | None = None) -> list[dict]:
    """Run the specs as Ray tasks; returns one summary row per spec (also written to summary.csv)."""
    import json

    import ray
    from tqdm import tqdm

    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    from ..runs.directory import atomic_write_text
    from .. import __version__
    atomic_write_text(out / "sweep.json", json.dumps({"physmbrl_version": __version__, "argv": sys.argv,
                                                      "started": time.strftime("%Y-%m-%dT%H:%M:%S"),
                                                      "runs": [asdict(s) for s in specs], **(config or {})},
                                                     indent=2, default=str))
    rows: dict[str, dict] = {}
    todo: list[tuple[RunSpec, bool]] = []
    for s in specs:
        state, n = _state(s)
        base = {"system": s.system, "method": s.method, "seed": s.seed, "budget_episodes": s.episodes,
                "path": s.path, "error": ""}
        if skipped(state):
            aside = finished_aside(s) if state == SKIP_DONE and not (Path(s.path) / "DONE").exists() else None
            rows[s.key] = {**base, **run_result(replace(s, path=str(aside)) if aside else s),
                           "status": state.replace("skip", "skipped"), **({"path": str(aside)} if aside else {})}
            continue
        if state == "start over":
            # finished, but restored without its checkpoint: it cannot be extended to the
            # larger budget, so it starts over (the finished copy is kept beside it)
            stale = _aside(s, f"done-{n}ep")
            print(f"sweep: {s.key} finished {n} of {s.episodes} learning episodes and has no "
                  f"checkpoint to extend: starting over (the finished run is kept in {stale.name})",
                  file=sys.stderr)
        elif state == "start" and any((Path(s.path) / f).exists() for f in ("metrics.csv", "config.json")):
            # killed before its first checkpoint: nothing to resume; keep the remains aside
            _aside(s, "incomplete")
        todo.append((s, state == "resume"))
        rows[s.key] = {**base, **run_result(s), "status": "pending"}

    old = None
    started_ray = False
    bar = tqdm(total=len(specs), initial=len(specs) - len(todo), desc="sweep", unit="run",
               disable=not progress, dynamic_ncols=True)
    try:
        if todo and ray.is_initialized():  # a caller's Ray session (e.g. a notebook or a test)
            started_ray = False
        elif todo:
            start_ray(address, num_cpus, **(ray_init_kwargs or {}))
            started_ray = True
        try:  # SIGTERM: stop like Ctrl-C (installed after ray.init, which has its own handler)
            old = signal.signal(signal.SIGTERM, _raise_interrupt)
        except ValueError:  # not the main thread
            old = None
        if todo:
            task = ray.remote(execute)
            pending = {}
            for s, resume in todo:
                argv = METHODS[s.method](s, resume)
                resume_argv = None if resume else _resume_argv(s)  # if begun before the task starts
                ref = task.options(num_cpus=cpus_per_run, max_retries=0, name=s.key).remote(
                    argv, s.path, s.threads, resume_argv)
                pending[ref] = s
                rows[s.key]["status"] = "resuming" if resume else "started"
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    s = pending.pop(ref)
                    try:
                        r = ray.get(ref)
                    except Exception as err:  # a dead worker, an OOM kill, ...
                        r = {"rc": -1, "error": f"{type(err).__name__}: {str(err).splitlines()[0][:300]}"}
                    res = run_result(s)
                    if r["rc"] == 0 and res["done"]:
                        status = "finished"
                    elif r["rc"] == 0:
                        status, r["error"] = "failed", "command exited 0 but the run has no DONE marker"
                    else:
                        status = "failed"
                    rows[s.key].update(res, status=status, error=r.get("error", ""))
                    bar.write(f"{s.key}: {status}" + (f" ({r['error']})" if status == "failed" else
                                                     f", best eval {res['best_eval']:.1f}"))
                    bar.update(1)
    finally:
        bar.close()
        if old is not None:
            signal.signal(signal.SIGTERM, old)
        if started_ray:
            ray.shutdown()
        for s in specs:  # runs stopped by an interrupt: record how far they got
            if rows[s.key]["status"] in ("started", "resuming", "pending"):
                rows[s.key].update(run_result(s), status="interrupted")
        write_summary(out, [rows[s.key] for s in specs])
    return [rows[s.key] for s in specs]
