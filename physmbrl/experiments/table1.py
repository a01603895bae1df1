"""The paper's Table 1 from a sweep directory (``physmbrl report SWEEP_DIR``).

Layout read (written by ``physmbrl sweep``; other layouts are tolerated): a directory below
SWEEP_DIR is a run when its ``metrics.csv`` has at least one row and it has a run record
(``config.json``) or, without one, sits at a ``SYSTEM/METHOD/seed<k>`` place of the sweep
layout; other directories with a ``metrics.csv`` or ``checkpoint.pt`` are skipped with a
warning.  A run's system, method (``mbrl-lnn``, ``mbrl-dnn``, ``sac``) and seed are
:func:`physmbrl.runs.identity.identify`'s, as in ``physmbrl curves`` and ``physmbrl sweep``: its
run record, and what the record lacks from the layout: the grand-parent directory's name
(system), the parent's (method), ``seed<k>`` (seed).  A run is identified by (system, method,
seed): when several directories
hold the same one (a run directory copied elsewhere under SWEEP_DIR, the remains of a killed
run), one is kept -- the one that got furthest (DONE, then most environment steps), then the
one at the sweep layout's place ``SYSTEM/METHOD/seed<k>``, then the first by path -- and a
warning names the others.  Each run's metrics.csv is read once (:attr:`RunInfo.rows`), and one
pass (:func:`build_report`) feeds Table 1 and the robustness table.  Rows are in the paper's order (:mod:`physmbrl.paper`).

One row per (system, method), over its seeds: its finished runs (``DONE``) where any has
finished, so that a seed just started does not cut the others' curves short (the seeds cell
says how many unfinished runs a row leaves out: ``1 (+1 unfinished)``), else all its runs so far.
Where its finished runs reached different budgets (a campaign's phase 2 takes seed 0 to 0.5 M
steps, seed 1 stays at 150 k), the row holds those at the largest, and the seeds cell counts the
others, which enter only the row at equal steps: ``1 (+1 at 0.15 M)``.

- **steps**: environment steps of the runs (the mean of each seed's last ``env_steps``).
- **dynamics error / reward error**: mean absolute error per component of the learned
  dynamics model (next observation) and of the reward model on the run's held-out
  transitions, as logged in the last row of metrics.csv (``heldout_dynamics_error``,
  ``heldout_reward_error``); mean over seeds.  MBRL only.
- **average return**: each seed's ``eval_return`` curve is smoothed by a trailing moving
  average over ``RETURN_WINDOW`` (10) evaluations; the curves are averaged over seeds at
  equal index (truncated to the shortest); the average return is the *best* value of that
  mean curve (the paper's "best average-return after convergence").
- **solved (Y/N)**: ``Y`` when the final policies reach the goal in at least half of the
  finite-time-MLE episodes pooled over seeds; the goal is
  :class:`physmbrl.analysis.finite_time.GoalRule`'s (the upright reward term stays >= 0.95 for
  0.5 s).  It is a property of the run's own behaviour, not of a return threshold.
- **finite-time MLE**: :func:`physmbrl.analysis.finite_time.finite_time_mle` of each seed's
  final deterministic policy over ``episodes`` episodes, averaged over episodes and seeds.
  ``system MLE`` averages the methods' values, as the paper reports one per system.
  ``MLE, whole episode``: the same episodes' estimate over the whole episode, ignoring the goal
  (``FiniteTimeMLE.whole_episode``): the paper does not say where its estimate stops beyond
  "once the agent reaches the goal state", and the sign can differ (swing-up against balancing).
- **trajectory error**: :func:`physmbrl.analysis.imagination.analyze_run` (10,000 starts,
  horizon 16), mean over seeds.  MBRL only.
- **energy error**: on the same imagined trajectories, the per-step energy-balance error
  |E(s_t) - E(s_t-1) - W_t-1| (W the actuators' work minus what joint friction dissipates),
  mean over steps, starts and seeds.  An energy-conserving model of a frictionless system
  keeps it near the RK2 floor; on a damped system it shows whether a model dissipates.
- **wall time**: hours of training per run (the last ``wall_time`` of metrics.csv, summed over
  resumed sessions), mean over seeds; the Markdown also gives each system's total over runs,
  so a reader knows what a reproduction costs on one core, and apart the hours so far of the
  unfinished runs a row leaves out.
- **at equal steps**: for a (system, method) whose runs went beyond ``equal_steps`` (150 k by
  default, the campaign's common budget), a second row ``<method> @ 150k`` over all the seeds
  (the shorter budgets' too) with what metrics.csv says at that point: steps, held-out errors (the last row at or before it) and the average
  return of the curves cut there; the MLE, solved and trajectory error need the checkpoint of
  that moment, which is not kept, so they are ``--``.
- The paper's value of each column (:mod:`physmbrl.paper`) is printed beside ours, in
  parentheses, and written to the CSV as ``paper_<column>``.

Computed values are cached per run in ``RUN_DIR/analysis/report_cache.json``, keyed by the
parameters, the steps the run reached and the checkpoint's modification time, so re-running the
report is cheap.  A run directory without its checkpoint (a finished run's small results, with
the cache, restored on another machine: ``scripts/restore_runs.sh``) takes those columns from
the cache when the steps and parameters match; ``--no-compute`` uses valid caches too.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .robustness import trailing_average

from .. import paper
from ..paper import METHODS, SYSTEMS
from ..runs.metrics import MetricsError

RETURN_WINDOW = 10
SOLVED_FRACTION = 0.5
METHOD_ORDER = list(METHODS)  # Table 1's order
EQUAL_STEPS = 150_000  # the campaign's common budget; physmbrl curves marks it too
CACHE_VERSION = 3  # 2: the imagined energy error; 3: the whole-episode MLE (older caches are recomputed)
CACHED = ("mle", "mle_whole_episode", "reached", "trajectory_error", "energy_error", "error", "unreliable_starts")
COLUMNS = ["system", "method", "seeds", "seeds_left_out", "seeds_failed", "seeds_shorter", "steps", "dynamics_error", "reward_error", "average_return", "solved",
           "goal_reached", "finite_time_mle", "finite_time_mle_std", "mle_whole_episode", "system_mle",
           "system_mle_over", "trajectory_error", "unreliable_starts", "energy_error", "wall_hours",
           "paper_steps", "paper_dynamics_error", "paper_reward_error", "paper_average_return", "paper_solved",
           "paper_system_mle", "paper_trajectory_error"]


def rules(episodes: int = 5, n_starts: int = 10_000) -> str:
    """The definitions printed under the table."""
    return RULES.format(episodes=episodes, n_starts=f"{n_starts:,}")


RULES = (
    "Seeds: a row's finished runs where any has finished (the unfinished runs it leaves out in parentheses), "
    "else its runs so far; where the finished runs reached different budgets, those at the largest (the others, "
    "counted as '+k at <steps>', enter only the row at equal steps); where the MLE and imagination analysis failed on some of them, how many (the MLE, "
    "solved, trajectory and energy columns are over the others; the errors are printed). Average return: best value of the seed-mean eval-return curve after a trailing moving average over "
    f"{RETURN_WINDOW} evaluations. Solved: Y when the final policies reach the goal (the upright reward term "
    "stays >= 0.95 for 0.5 s) in at least half of the finite-time-MLE episodes pooled over seeds. Dynamics and "
    "reward errors: mean absolute error on held-out transitions (last logged value). Finite-time MLE [1/s] (the paper prints no unit): "
    "from the episode start to the goal (or the episode end), mean over {episodes} episodes per seed and over "
    "seeds; MLE, whole episode: the same episodes' estimate over the whole episode, ignoring the goal (the "
    "balancing phase included); system MLE: mean over methods (of the goal-cut estimate). Trajectory error: sum over 16 imagined steps of the L1 state error, "
    "{n_starts} replay starts (those where the RK2 reference does not follow the environment's RK4 step are left out, "
    "counted under the table). Energy error [J]: on the same imagined trajectories, the mean over steps and starts "
    "of |E(s_t) - E(s_t-1) - W_t-1|, W the actuators' work minus the work joint friction dissipates (zero in a "
    "model that conserves energy exactly; the paper's section on imaginary trajectories).")


@dataclass
class RunInfo:
    path: Path
    system: str
    method: str
    seed: int | None
    done: bool = False  # finished its budget (the run directory's DONE marker)
    # its intact metrics rows, as discover_runs read them (None: read them from the path)
    rows: list | None = field(default=None, repr=False)
    options: str = ""  # departures from the paper's algorithm, as train flags (RunId.options)


def _read_json(p: Path) -> dict:
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError):
        return {}


def find_runs(sweep_dir) -> list[RunInfo]:
    """The runs under ``sweep_dir``, one per (system, method, seed) (module docstring)."""
    return discover_runs(sweep_dir)[0]


def discover_runs(sweep_dir) -> tuple[list[RunInfo], list[str]]:
    """(runs, warnings): the runs under ``sweep_dir``, one per (system, method, seed), and one
    line for each directory skipped (no run record, no metrics) or dropped as a duplicate."""
    from ..runs.directory import DONE
    from ..runs.identity import identify
    root = Path(sweep_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"sweep directory not found: {root}")
    dirs = _run_dirs(root, ("metrics.csv", "checkpoint.pt"))
    warnings: list[str] = []
    found: dict[tuple, list] = {}
    for d in dirs:
        try:
            table = _metrics_table(d)
        except MetricsError as err:
            warnings.append(f"{err}; the run is left out")
            continue
        if table.warning:
            warnings.append(table.warning)  # once per run: run_values reads the rows alone
        rows = table.rows
        if not rows:
            if not table.bad:
                warnings.append(f"{d}: skipped, not a run (no metrics.csv rows)")
            continue
        rid = identify(d, root)
        if not rid.known:
            warnings.append(f"{d}: skipped, not a run (no readable run record config.json, and not at a "
                            "SYSTEM/METHOD/seed<k> place of the sweep layout)")
            continue
        info = RunInfo(d, rid.system, rid.method, rid.seed, (d / DONE).exists(), rows, rid.options)
        found.setdefault((info.system, info.method, info.seed), []).append((info, rows))
    runs = []
    for (system, method, seed), copies in found.items():
        def rank(c, system=system, method=method, seed=seed):  # smallest first: the one kept
            info, rows = c
            steps = _num(rows[-1].get("env_steps"))
            canonical = info.path.relative_to(root).parts == (system, method, f"seed{seed}")
            return (not info.done, -steps if math.isfinite(steps) else 0.0,
                    not canonical, str(info.path))
        copies.sort(key=rank)
        runs.append(copies[0][0])
        if len(copies) > 1:
            kinds = list(dict.fromkeys(c[0].options or "paper" for c in copies))
            what = ("this run" if len(kinds) == 1 else
                    f"this run with other options ({', '.join(kinds)}; report each option's sweep on its own)")
            warnings.append(f"{system}/{method}/seed{seed}: {len(copies)} directories hold {what}; using "
                            f"{copies[0][0].path}, ignoring " + ", ".join(str(c[0].path) for c in copies[1:]))
    runs.sort(key=lambda r: str(r.path))
    return runs, warnings


def _run_dirs(root: Path, files: tuple[str, ...]) -> list[Path]:
    """Directories below ``root`` holding any of ``files``, outside the report's own
    ``RUN_DIR/analysis/`` folders."""
    return sorted({p.parent for pat in files for p in root.rglob(pat) if "analysis" not in p.relative_to(root).parts})


def _metrics_table(d: Path):
    """The run's metrics (:func:`physmbrl.runs.metrics.read_metrics_table`); an unreadable file
    (permissions) raises MetricsError too, so it is one warning like a garbled one."""
    from ..runs.metrics import read_metrics_table
    try:
        return read_metrics_table(d)
    except OSError as err:
        raise MetricsError(f"{d / 'metrics.csv'}: unreadable ({err.strerror or err})") from None


def _metrics(d: Path) -> list[dict]:
    """The run's intact metrics rows ([] where none can be read; discover_runs warned)."""
    try:
        return _metrics_table(d).rows
    except MetricsError:
        return []


def _num(x) -> float:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return float("nan")
    return v


def smoothed(values, window: int = RETURN_WINDOW) -> np.ndarray:
    """Trailing moving average (the first points average what exists so far)."""
    return trailing_average(np.asarray(values, float), window)


def average_return(curves: list) -> float:
    curves = [np.asarray(c, float) for c in curves if len(c)]
    curves = [c[np.isfinite(c)] for c in curves]
    curves = [c for c in curves if len(c)]
    if not curves:
        return float("nan")
    n = min(len(c) for c in curves)
    mean = np.mean([smoothed(c)[:n] for c in curves], axis=0)
    return float(mean.max())


def run_values(info: RunInfo, episodes: int = 5, n_starts: int = 10_000, compute: bool = True,
               seed: int = 0, physics: bool = False) -> dict:
    """Metrics-file values plus (computed or cached) MLE, goal and trajectory error of one run;
    with ``physics``, also the robustness table's :data:`PHYSICS_COLUMNS` (:func:`_physics`, from
    the same loaded checkpoint as the MLE where that is computed, else cached beside it)."""
    rows = info.rows if info.rows is not None else _metrics(info.path)
    last = rows[-1] if rows else {}
    out = {"steps": _num(last.get("env_steps")), "eval_curve": [_num(r.get("eval_return")) for r in rows],
           "steps_curve": [_num(r.get("env_steps")) for r in rows],
           "errors_curve": [(_num(r.get("heldout_dynamics_error")), _num(r.get("heldout_reward_error"))) for r in rows],
           "wall_time": _num(last.get("wall_time")),
           "dynamics_error": _num(last.get("heldout_dynamics_error")),
           "reward_error": _num(last.get("heldout_reward_error")),
           "mle": [], "mle_whole_episode": [], "reached": [], "trajectory_error": float("nan"),
           "energy_error": float("nan"), "error": "", "unreliable_starts": 0}
    ck = info.path / "checkpoint.pt"
    cache_file = info.path / "analysis" / "report_cache.json"
    # The cache is of the run's final policy and models: the parameters and the steps reached name
    # it; with the checkpoint at hand its modification time must match too.  Without the checkpoint
    # (a finished run restored on a new machine from its committed small results) the cache is the
    # only record of those columns, and it is used when the steps and parameters match.
    steps = out["steps"] if math.isfinite(out["steps"]) else None  # NaN never equals itself after JSON
    key = {"env_steps": steps, "episodes": episodes, "n_starts": n_starts, "seed": seed,
           "version": CACHE_VERSION}
    has_checkpoint = ck.is_file()
    if has_checkpoint:
        key["mtime"] = ck.stat().st_mtime
    cache = _read_json(cache_file) if cache_file.is_file() else {}
    cached_key = dict(cache.get("key") or {})
    if not has_checkpoint:
        cached_key.pop("mtime", None)
    want_physics = physics and _has_physics(info)
    # a cached failure is tried again (e.g. a SAC run given its policy.pt since)
    if cached_key == key and not cache.get("error"):
        out.update({k: cache[k] for k in CACHED if k in cache})
        if want_physics:
            if isinstance(cache.get("physics"), dict) and set(cache["physics"]) == set(PHYSICS_COLUMNS):
                out["physics"] = cache["physics"]
            else:  # a cache written without them (an older physmbrl, or a table without physics)
                out["physics"] = _physics(info)
                _write_cache(cache_file, key, out)
        return out
    if not compute or not has_checkpoint:
        if want_physics:
            out["physics"] = _physics(info)
        return out
    loaded = None
    try:
        from ..analysis.finite_time import finite_time_mle
        from ..analysis.policies import load_policy
        lp = load_policy(info.path)
        loaded = lp.loaded if lp.method.startswith("mbrl") else None  # the checkpoint is read once
        res = finite_time_mle(lp.system, lp.policy, episodes=episodes, seed=seed)
        out["mle"], out["reached"] = [float(x) for x in res.mle], [bool(x) for x in res.reached]
        out["mle_whole_episode"] = [float(x) for x in res.whole_episode]
        if info.method.startswith("mbrl"):
            from ..analysis.imagination import analyze_run
            im = analyze_run(info.path, n_starts=n_starts, seed=seed, loaded=loaded)
            out["trajectory_error"], out["energy_error"] = im.trajectory_error, float(np.mean(im.energy_error))
            out["unreliable_starts"] = im.n_unreliable  # left out: the RK2 reference failed there
    except Exception as err:  # noqa: BLE001 - one bad run must not stop the table
        out["error"] = f"{type(err).__name__}: {err}"
    if want_physics:
        out["physics"] = _physics(info, loaded)
    _write_cache(cache_file, key, out)
    return out


def _write_cache(cache_file: Path, key: dict, out: dict) -> None:
    """``RUN_DIR/analysis/report_cache.json`` of :func:`run_values`' computed values (the physics
    columns only when M(q)'s and dV/dq's are numbers: a failed measurement is tried again; the
    damping error is NaN wherever it does not apply)."""
    entry = {"key": key, **{k: out[k] for k in CACHED}}
    if "physics" in out and all(math.isfinite(out["physics"][k]) for k in PHYSICS_COLUMNS if k != "damping_error"):
        entry["physics"] = out["physics"]
    try:
        cache_file.parent.mkdir(exist_ok=True)
        cache_file.write_text(json.dumps(entry, indent=1))
    except OSError:
        pass


def _system_order(name: str) -> tuple:
    return (SYSTEMS.index(name) if name in SYSTEMS else len(SYSTEMS), name)


def _method_order(m: str) -> tuple:
    return (METHOD_ORDER.index(m) if m in METHOD_ORDER else len(METHOD_ORDER), m)


def _paper_values(system: str, method: str) -> dict:
    g = lambda table: table.get(system, {}).get(method)  # noqa: E731
    return {"paper_steps": paper.steps(method, system) if system in SYSTEMS else None,
            "paper_dynamics_error": g(paper.DYNAMICS_ERROR), "paper_reward_error": g(paper.REWARD_ERROR),
            "paper_average_return": g(paper.RETURNS), "paper_solved": g(paper.SOLVED),
            "paper_system_mle": paper.SYSTEM_MLE.get(system), "paper_trajectory_error": g(paper.TRAJECTORY_ERROR)}


def _at_steps(v: dict, limit: float) -> dict:
    """A run's metrics-file values cut at ``limit`` environment steps (the last row at or before it)."""
    keep = [i for i, st in enumerate(v["steps_curve"]) if math.isfinite(st) and st <= limit]
    if not keep:
        return {"steps": float("nan"), "eval_curve": [], "dynamics_error": float("nan"),
                "reward_error": float("nan"), "wall_time": float("nan")}
    k = keep[-1]
    return {"steps": v["steps_curve"][k], "eval_curve": v["eval_curve"][: k + 1],
            "dynamics_error": v["errors_curve"][k][0], "reward_error": v["errors_curve"][k][1],
            "wall_time": float("nan")}


def at_largest_budget(steps: list[float]) -> list[bool]:
    """Which of one (system, method)'s finished runs reached the largest budget: within 1 % of
    the most steps (all of them where a count is missing).  Phase 2 of a campaign takes seed 0
    to 0.5 M steps while seed 1 stays at 150 k; the table's row and the Figure's legend tell
    the two apart with this rule."""
    if not all(math.isfinite(x) for x in steps):
        return [True] * len(steps)
    top = max(steps, default=0.0)
    return [x >= 0.99 * top for x in steps]


def _longest_budget(finished: list[dict]) -> tuple[list[dict], list[dict]]:
    """(longest, shorter): finished runs split by :func:`at_largest_budget`.  Averaging two
    budgets would give neither's numbers (and the seed-mean curve is cut to the shorter one), so
    the row holds the longest, and the others enter only the ``@ equal_steps`` row."""
    top = at_largest_budget([v["steps"] for v in finished])
    return [v for v, t in zip(finished, top) if t], [v for v, t in zip(finished, top) if not t]


@dataclass
class Report:
    """What ``physmbrl report`` writes: Table 1's rows, the robustness table's, and the warnings."""

    rows: list[dict]
    robustness: list[dict]
    errors: list[str]


def build_table(sweep_dir, episodes: int = 5, n_starts: int = 10_000, compute: bool | str = True, progress: bool = False,
                equal_steps: int | None = EQUAL_STEPS):
    """(rows, errors) of Table 1 alone (:func:`build_report`, without the physics columns)."""
    r = build_report(sweep_dir, episodes, n_starts, compute, progress, equal_steps, physics=False)
    return r.rows, r.errors


def build_report(sweep_dir, episodes: int = 5, n_starts: int = 10_000, compute: bool | str = True,
                 progress: bool = False, equal_steps: int | None = EQUAL_STEPS, physics: bool = True) -> Report:
    """Table 1 and the robustness table in one pass over the runs: each is discovered, its
    metrics read and its checkpoint loaded once.

    Table 1's rows: one dict per (system, method) with the COLUMNS, plus an ``@ equal_steps``
    row where the runs went further (module docstring); errors lists runs that failed,
    directories skipped as not runs and duplicate copies of a run (one line each).  ``compute``:
    True analyses every run's checkpoint (cached), False none (metrics and valid caches only),
    ``"finished"`` only the runs with a DONE marker.  ``physics``: measure the robustness
    table's physics columns of every Lagrangian run with a checkpoint (cached likewise)."""
    from tqdm import tqdm
    from ..runs.metrics import why_none_usable
    runs, skipped = discover_runs(sweep_dir)
    if not runs:  # one line, with the reason
        raise FileNotFoundError(f"no run directories (with metrics.csv rows) under {sweep_dir}"
                                + why_none_usable(skipped))
    if isinstance(compute, str) and compute != "finished":
        raise ValueError(f"compute must be True, False or 'finished', got {compute!r}")
    values = {}
    for info in tqdm(runs, desc="report", unit="run", disable=not progress, leave=False):
        analyse = info.done if compute == "finished" else bool(compute)
        values[info.path] = (info, run_values(info, episodes, n_starts, analyse, physics=physics))
    groups: dict[tuple, list] = {}
    left_out: dict[tuple, int] = {}
    left_out_hours: dict[tuple, float] = {}
    for info, v in values.values():
        groups.setdefault((info.system, info.method), []).append((info, v))
    every: dict[tuple, list] = {}  # the runs a row would hold before the budget split: its @ equal_steps row's
    shorter: dict[tuple, list] = {}
    for key, members in groups.items():  # finished runs only, where any has finished
        finished = [v for info, v in members if info.done]
        every[key] = finished or [v for _, v in members]
        groups[key], shorter[key] = _longest_budget(finished) if finished else (every[key], [])
        left_out[key] = len(members) - len(finished) if finished else 0
        unfinished = [v["wall_time"] for info, v in members if finished and not info.done]
        left_out_hours[key] = float(np.nansum(unfinished)) / 3600 if unfinished else 0.0
    rows, errors = [], list(skipped)
    for info, v in values.values():
        if v["error"]:
            errors.append(f"{info.path}: {v['error']}")
    nanmean = lambda xs: float(np.nanmean(xs)) if np.isfinite(xs).any() else float("nan")  # noqa: E731
    for (system, method), vs in sorted(groups.items(), key=lambda kv: (_system_order(kv[0][0]), _method_order(kv[0][1]))):
        mle = [x for v in vs for x in v["mle"]]
        mle_whole = [x for v in vs for x in v["mle_whole_episode"]]
        reached = [x for v in vs for x in v["reached"]]
        short = shorter[(system, method)]
        rows.append({
            "system": system, "method": method, "seeds": len(vs), "seeds_left_out": left_out[(system, method)],
            "seeds_shorter": len(short), "shorter_steps": max((v["steps"] for v in short), default=float("nan")),
            "wall_hours_shorter": float(np.nansum([v["wall_time"] for v in short])) / 3600 if short else 0.0,
            "seeds_failed": sum(bool(v["error"]) for v in vs),  # their MLE and imagination columns are missing
            "steps": nanmean([v["steps"] for v in vs]),
            "dynamics_error": nanmean([v["dynamics_error"] for v in vs]) if method != "sac" else float("nan"),
            "reward_error": nanmean([v["reward_error"] for v in vs]) if method != "sac" else float("nan"),
            "average_return": average_return([v["eval_curve"] for v in vs]),
            "solved": ("Y" if np.mean(reached) >= SOLVED_FRACTION else "N") if reached else "--",
            "goal_reached": f"{int(np.sum(reached))}/{len(reached)}" if reached else "--",
            "finite_time_mle": float(np.mean(mle)) if mle else float("nan"),
            "mle_whole_episode": float(np.mean(mle_whole)) if mle_whole else float("nan"),
            "finite_time_mle_std": float(np.std(mle)) if mle else float("nan"),
            "trajectory_error": nanmean([v["trajectory_error"] for v in vs]),
            "energy_error": nanmean([v["energy_error"] for v in vs]),
            "unreliable_starts": sum(v["unreliable_starts"] for v in vs),
            "wall_hours": nanmean([v["wall_time"] for v in vs]) / 3600,
            "wall_hours_left_out": left_out_hours[(system, method)],
            **_paper_values(system, method),
        })
        whole = every[(system, method)]
        if equal_steps and any(v["steps"] > equal_steps for v in whole):
            cut = [_at_steps(v, equal_steps) for v in whole]
            rows.append({
                "system": system, "method": f"{method} @ {equal_steps // 1000}k", "seeds": len(whole),
                "seeds_left_out": left_out[(system, method)],
                "steps": nanmean([c["steps"] for c in cut]),
                "dynamics_error": nanmean([c["dynamics_error"] for c in cut]) if method != "sac" else float("nan"),
                "reward_error": nanmean([c["reward_error"] for c in cut]) if method != "sac" else float("nan"),
                "average_return": average_return([c["eval_curve"] for c in cut]),
                "solved": "--", "goal_reached": "--", "finite_time_mle": float("nan"), "mle_whole_episode": float("nan"),
                "finite_time_mle_std": float("nan"), "trajectory_error": float("nan"), "energy_error": float("nan"),
                "wall_hours": float("nan"),
                **{k: None for k in _paper_values(system, method)},
            })
    by_system: dict[str, dict[str, float]] = {}  # system -> method -> its MLE, where it has one
    for r in rows:
        if math.isfinite(r["finite_time_mle"]) and "@" not in r["method"]:
            by_system.setdefault(r["system"], {})[r["method"]] = r["finite_time_mle"]
    for r in rows:
        s = by_system.get(r["system"]) if "@" not in r["method"] else None
        r["system_mle"] = float(np.mean(list(s.values()))) if s else float("nan")
        r["system_mle_over"] = "+".join(s) if s else ""  # the methods that system MLE averages
    robust = _robustness_rows([(info, v.get("physics")) for info, v in values.values()])
    return Report(rows, robust, errors)


def _fmt_seeds(r: dict) -> str:
    k, failed, short = r.get("seeds_left_out") or 0, r.get("seeds_failed") or 0, r.get("seeds_shorter") or 0
    notes = (([f"+{short} at {fmt_steps(r['shorter_steps'])}"] if short else []) + ([f"+{k} unfinished"] if k else [])
             + ([f"analysis of {failed} failed"] if failed else []))
    return f"{r['seeds']} ({'; '.join(notes)})" if notes else str(r["seeds"])


def fmt_steps(x: float) -> str:
    if not math.isfinite(x):
        return "--"
    return f"{x / 1e6:.3g} M" if x >= 1e5 else f"{x:.0f}"


def _f(x: float, spec: str) -> str:
    return "--" if x is None or not math.isfinite(x) else format(x, spec)


def _p(r: dict, key: str, spec: str) -> str:
    """ `` (paper's value)`` after one of our cells, or nothing where the paper has none."""
    v = r.get(f"paper_{key}")
    if v is None:
        return ""
    if key == "steps":
        return f" ({fmt_steps(float(v))})"
    return f" ({v})" if isinstance(v, str) else f" ({format(v, spec)})"


def to_markdown(rows: list[dict], episodes: int = 5, n_starts: int = 10_000) -> str:
    from ..analysis.trajectory_check import REFERENCE_RTOL

    head = ("| system | method | seeds | steps | dynamics error | reward error | average return | solved (Y/N) "
            "| finite-time MLE | MLE, whole episode | system MLE | trajectory error | energy error | wall time h/run |")
    lines = ["Ours, with the paper's Table 1 value in parentheses.", "", head, "|" + "---|" * 14]
    for r in rows:
        lines.append(
            f"| {r['system']} | {r['method']} | {_fmt_seeds(r)} | {fmt_steps(r['steps'])}{_p(r, 'steps', '')} | "
            f"{_f(r['dynamics_error'], '.4e')}{_p(r, 'dynamics_error', '.4e')} | "
            f"{_f(r['reward_error'], '.4e')}{_p(r, 'reward_error', '.4e')} | "
            f"{_f(r['average_return'], '.1f')}{_p(r, 'average_return', '.1f')} | "
            f"{r['solved']} ({r['goal_reached']}){_p(r, 'solved', '')} | {_f(r['finite_time_mle'], '+.4f')} | "
            f"{_f(r.get('mle_whole_episode'), '+.4f')} | "
            f"{_f(r['system_mle'], '+.4f')}{_p(r, 'system_mle', '+.4f')} | "
            f"{_f(r['trajectory_error'], '.4f')}{_p(r, 'trajectory_error', '.4f')} | {_f(r.get('energy_error'), '.3e')} | "
            f"{_f(r.get('wall_hours'), '.2f')} |")
    totals: dict[str, float] = {}
    unfinished: dict[str, tuple[int, float]] = {}  # the runs a row leaves out still cost their hours
    for r in rows:
        h = r.get("wall_hours")
        if h is not None and math.isfinite(h):
            totals[r["system"]] = totals.get(r["system"], 0.0) + h * r["seeds"] + r.get("wall_hours_shorter", 0.0)
        if r.get("seeds_left_out") and "@" not in r["method"]:
            n, hours = unfinished.get(r["system"], (0, 0.0))
            unfinished[r["system"]] = (n + r["seeds_left_out"], hours + r.get("wall_hours_left_out", 0.0))

    def _total(system: str, hours: float) -> str:
        if system not in unfinished:
            return f"{system} {hours:.1f} h"
        n, extra = unfinished[system]
        return f"{system} {hours:.1f} h (+{extra:.1f} h so far in {n} unfinished run{'s' if n > 1 else ''})"
    if totals:
        lines += ["", "Wall time of all runs per system (one core each): "
                  + ", ".join(_total(k, v) for k, v in totals.items()) + "."]
    methods: dict[str, list[str]] = {}
    over: dict[str, str] = {}  # system -> the methods its system MLE averages (the same on each of its rows)
    for r in rows:
        if "@" not in r["method"]:
            methods.setdefault(r["system"], []).append(r["method"])
            over[r["system"]] = r.get("system_mle_over", "")
    for system, ms in methods.items():  # a system MLE over some of the methods only says so
        without = [m for m in ms if m not in over[system].split("+")]
        if over[system] and without:
            lines += ["", f"{system}: the system MLE is the mean over {over[system].replace('+', ', ')} only; "
                      f"{', '.join(without)} {'has' if len(without) == 1 else 'have'} no MLE here (no finished run "
                      "with a checkpoint to analyse, or its analysis failed)."]
    for r in rows:
        if r.get("unreliable_starts") and "@" not in r["method"]:
            lines += ["", f"{r['system']} {r['method']}: the trajectory error leaves out {r['unreliable_starts']} of the "
                      f"seeds' {r['seeds'] * n_starts:,} starts, where the RK2 reference leaves the environment's "
                      f"RK4 step by more than {REFERENCE_RTOL:g} (1 + |v|) at some step "
                      "(physmbrl.analysis.trajectory_check.reference_agrees): RK2 is unstable at a spinning "
                      "link's speeds, and drifts from RK4 under a policy that chatters at low speed."]
    return "\n".join(lines) + "\n\n" + rules(episodes, n_starts) + "\n"


def unfinished_rows(sweep_dir, warnings: list[str] | None = None) -> list[dict]:
    """One dict per run under ``sweep_dir`` without a DONE marker: where a run still training
    stands, from its metrics.csv alone (a campaign's phase 2 runs span sessions, and Table 1
    leaves unfinished runs out where a finished seed exists).  Named by their path below
    ``sweep_dir``; copies a sweep set aside (``seed<k>.incomplete-*``, ``seed<k>.done-*``: not
    training) are left out."""
    from ..runs.directory import DONE
    from ..runs.identity import SET_ASIDE
    root = Path(sweep_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"sweep directory not found: {root}")
    out = []
    for d in _run_dirs(root, ("metrics.csv",)):
        if (d / DONE).exists() or SET_ASIDE.search(d.relative_to(root).as_posix()):
            continue
        try:
            table = _metrics_table(d)
        except MetricsError as err:
            table = None
            if warnings is not None:
                warnings.append(f"{err}; the run is left out")
        if table is not None and table.warning and warnings is not None:
            warnings.append(table.warning)
        rows = table.rows if table is not None else []
        if not rows:
            continue
        last = rows[-1]
        curve = [_num(r.get("eval_return")) for r in rows]
        curve = [x for x in curve if math.isfinite(x)]
        out.append({"run": d.relative_to(root).as_posix() if d != root else d.name, "episodes": len(rows),
                    "steps": _num(last.get("env_steps")), "last_eval": curve[-1] if curve else float("nan"),
                    "best_average": float(smoothed(curve).max()) if curve else float("nan"),
                    "dynamics_error": _num(last.get("heldout_dynamics_error")),
                    "wall_hours": _num(last.get("wall_time")) / 3600})
    return sorted(out, key=lambda r: r["run"])


def unfinished_markdown(rows: list[dict]) -> str:
    lines = ["Runs still training (no DONE marker), from their metrics.csv.", "",
             "| run | episodes | steps | last evaluation | best average return | held-out dynamics error | hours so far |",
             "|" + "---|" * 7]
    for r in rows:
        lines.append(f"| {r['run']} | {r['episodes']} | {fmt_steps(r['steps'])} | {_f(r['last_eval'], '.1f')} | "
                     f"{_f(r['best_average'], '.1f')} | {_f(r['dynamics_error'], '.3e')} | {_f(r['wall_hours'], '.2f')} |")
    if not rows:
        lines.append("| (none) | | | | | | |")
    return "\n".join(lines) + (f"\n\nBest average return: the best {RETURN_WINDOW}-evaluation trailing mean so far; "
                               "held-out error: the last logged value.\n")


def write(rows: list[dict], out_dir, episodes: int = 5, n_starts: int = 10_000) -> tuple[Path, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md, cs = out / "table1.md", out / "table1.csv"
    md.write_text(to_markdown(rows, episodes, n_starts))
    with open(cs, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else ("" if v is None else v))
                        for k, v in r.items() if k in COLUMNS})
    return md, cs


PHYSICS_COLUMNS = ["mass_matrix_median", "mass_matrix_p90", "potential_grad_median", "potential_grad_p90",
                   "damping_error"]
ROBUSTNESS_COLUMNS = ["system", "method", "seed", "options", "evaluations", "skipped_behaviour_batches",
                      "dips", "best_average", "last_average", "heldout_dynamics_error", "wall_time_h", *PHYSICS_COLUMNS]


def _has_physics(info: RunInfo) -> bool:
    """A Lagrangian run with a checkpoint: one whose learned M(q) and dV/dq can be measured."""
    return info.method in ("mbrl-lnn", "mbrl-dlnn") and (info.path / "checkpoint.pt").is_file()


def _physics(info: RunInfo, loaded=None) -> dict:
    """The learned M(q) and dV/dq against Pinocchio (:mod:`.physics_check`) of a Lagrangian
    run with a checkpoint (``loaded``: its :class:`~physmbrl.agents.mbrl.LoadedRun` where the
    caller holds it, else it is loaded here); NaN otherwise."""
    none = {k: float("nan") for k in PHYSICS_COLUMNS}
    if not _has_physics(info):
        return none
    from ..agents.mbrl import load_run
    from ..analysis.physics_check import dissipation_errors, physics_errors
    try:
        run = loaded if loaded is not None else load_run(info.path)
        e = physics_errors(run.dynamics, run.system)
    except Exception:  # noqa: BLE001 - one unreadable run leaves its columns empty; Table 1 says why
        return none
    e["damping_error"] = float("nan")
    if info.method == "mbrl-dlnn" and any(d > 0 for d in run.system.friction.damping):
        e["damping_error"] = dissipation_errors(run.dynamics, run.system)["damping_error"]
    return {k: e[k] for k in PHYSICS_COLUMNS}


def _robustness_rows(runs: list[tuple[RunInfo, dict | None]]) -> list[dict]:
    """The robustness table of runs already discovered, each with its physics columns (None: not measured)."""
    from .robustness import robustness

    rows = []
    for info, physics in sorted(runs, key=lambda r: (_system_order(r[0].system), _method_order(r[0].method),
                                                      str(r[0].seed))):
        rows.append({"system": info.system, "method": info.method, "seed": info.seed,
                     "options": (info.options or "paper") if info.method != "sac" else None,
                     **robustness(info.rows if info.rows is not None else _metrics(info.path)),
                     **(physics or {k: float("nan") for k in PHYSICS_COLUMNS})})
    return rows


def robustness_markdown(rows: list[dict]) -> str:
    head = ("| system | method | seed | options | evaluations | skipped behaviour batches | dips | "
            "best average | last average | held-out dynamics error | wall time h | M(q) error median / p90 | "
            "dV/dq error median / p90 | damping error |")
    lines = ["Per run: how much training derailed.", "", head, "|" + "---|" * 14]
    for r in rows:
        lines.append(f"| {r['system']} | {r['method']} | {r['seed']} | {r['options'] or '--'} | {r['evaluations']} | "
                     f"{r['skipped_behaviour_batches']} | {r['dips']} | {_f(r['best_average'], '.1f')} | "
                     f"{_f(r['last_average'], '.1f')} | {_f(r['heldout_dynamics_error'], '.4e')} | "
                     f"{_f(r['wall_time_h'], '.2f')} | {_f(r['mass_matrix_median'], '.2%')} / "
                     f"{_f(r['mass_matrix_p90'], '.2%')} | {_f(r['potential_grad_median'], '.2%')} / "
                     f"{_f(r['potential_grad_p90'], '.2%')} | {_f(r['damping_error'], '.1%')} |")
    lines += ["", "Options: the run's departures from the paper's algorithm (train's flags; paper: none). Dips: evaluations below 50 % of the running best, counted after the run first reached 80 % of "
              "its best. Best average: the best trailing mean of 10 evaluations; last average: the mean of the last "
              "10. Skipped behaviour batches: batches whose loss or gradient was not finite (not applied). M(q) and dV/dq "
              "errors (Lagrangian runs with a checkpoint): the learned model against Pinocchio at 1,000 configurations "
              "drawn uniformly over the configuration space (physmbrl.analysis.physics_check). Damping error (MBRL-DLNN on a "
              "damped system): the largest relative error of a joint's learned mean D_ii against the URDF's damping."]
    return "\n".join(lines) + "\n"


def write_robustness(rows: list[dict], out_dir) -> tuple[Path, Path]:
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    md, cs = out / "robustness.md", out / "robustness.csv"
    md.write_text(robustness_markdown(rows))
    with open(cs, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=ROBUSTNESS_COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{r[k]:.6g}" if isinstance(r[k], float) else ("" if r[k] is None else r[k]))
                        for k in ROBUSTNESS_COLUMNS})
    return md, cs
