"""Training curves: the paper's Figure (evaluation return against environment steps).

Runs are found in sweep directories (``OUT/<system>/<method>/seed<k>/metrics.csv``) or given
as run directories (``metrics.csv`` + ``config.json``); system, method and seed are
:func:`physmbrl.runs.identity.identify`'s (the run record, then the sweep layout's directory
names), as in ``physmbrl report``.  The paper's returns (``--paper``) are
:data:`physmbrl.paper.RETURNS`.

Aggregation, per (system, method, options), where options are an MBRL run's departures from
the paper's algorithm (``--bounded-speeds``; :attr:`physmbrl.runs.identity.RunId.options`), so
that a sweep of the paper's algorithm and one of an option, given together, are two curves:

- the curves of the seeds are aligned on ``env_steps``; at each step the **mean** over the
  seeds that reached it is drawn as a solid line and the **min–max** range over those seeds
  as a shaded band (runs still going simply contribute fewer points);
- the **best average return after convergence** (the paper's dashed lines) is
  ``max_t MA_w(mean)(t)``: the maximum over the seed-mean curve of its trailing moving average
  over the last ``w`` evaluations (``w = 10`` by default, i.e. 10 episodes = 10 000 steps;
  for a curve shorter than ``w`` the average over all its points). A single lucky
  evaluation therefore cannot set it; a policy must hold the return for ``w`` evaluations.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..paper import RETURNS as PAPER_RETURNS, SYSTEMS as PAPER_SYSTEMS
from .table1 import EQUAL_STEPS, at_largest_budget, fmt_steps  # as the report's table
from .robustness import trailing_average
from ..runs.directory import DONE
from ..runs.identity import SET_ASIDE, identify
from ..runs.metrics import METRICS, MetricsError, read_metrics_table

METHOD_ORDER = ["mbrl-lnn", "mbrl-dlnn", "mbrl-dnn", "sac"]  # legend order
METHOD_LABEL = {"mbrl-lnn": "MBRL-LNN", "mbrl-dlnn": "MBRL-DLNN", "mbrl-dnn": "MBRL-DNN", "sac": "SAC"}
METHOD_COLOR = {"mbrl-lnn": "tab:blue", "mbrl-dlnn": "tab:purple", "mbrl-dnn": "tab:orange", "sac": "tab:green"}
OPTION_COLORS = ["tab:red", "tab:cyan", "tab:olive", "tab:brown", "tab:pink", "tab:gray"]  # curves with options


@dataclass
class Run:
    system: str
    method: str
    seed: int | None
    path: Path
    steps: np.ndarray
    returns: np.ndarray
    done: bool = False  # finished its budget (the run directory's DONE marker)
    options: str = ""   # departures from the paper's algorithm, as train flags ("": none)


@dataclass
class Curve:
    system: str
    method: str
    seeds: list = field(default_factory=list)
    steps: np.ndarray = None
    mean: np.ndarray = None
    lo: np.ndarray = None
    hi: np.ndarray = None
    n: np.ndarray = None          # seeds contributing at each step
    options: str = ""             # the runs' departures from the paper's algorithm ("": none)
    best_avg: float = math.nan    # best average return after convergence
    best_avg_step: int = 0
    unfinished: int = 0           # seeds whose runs have not finished (no DONE marker)
    finished_steps: list = field(default_factory=list)  # last env_steps of each finished run


def find_runs(paths: list[str | Path], warn=None) -> list[Run]:
    """Every run under the given sweep or run directories (a run: a directory with metrics.csv).

    Metrics are read with :func:`physmbrl.runs.metrics.read_metrics_table`: a run's truncated or
    non-finite rows are left out, and a metrics.csv it cannot read leaves the run out; each
    says so once through ``warn`` (one line; default :func:`warnings.warn`)."""
    if warn is None:
        import warnings

        def warn(msg):
            warnings.warn(msg, RuntimeWarning, stacklevel=3)
    dirs: dict[Path, Path | None] = {}  # run directory -> the sweep directory it was found in
    for p in map(Path, paths):
        if not p.exists():
            raise FileNotFoundError(f"no such directory: {p}")
        if (p / METRICS).exists():
            dirs.setdefault(p, None)
        else:
            found = sorted(m.parent for m in p.rglob(METRICS)  # not the copies a sweep set aside
                           if not SET_ASIDE.search(str(m.relative_to(p))))
            if not found:
                raise FileNotFoundError(f"{p}: no metrics.csv in it or below it (not a run or sweep directory)")
            for d in found:
                dirs.setdefault(d, p)
    runs = []
    for d, root in dirs.items():
        try:
            table = read_metrics_table(d)
        except MetricsError as err:
            warn(f"{err}; the run is left out")
            continue
        if table.warning:
            warn(table.warning)
        rows = table.rows
        if not rows:
            continue
        rid = identify(d, root)
        runs.append(Run(rid.system, rid.method, rid.seed, d, np.array([r["env_steps"] for r in rows], dtype=float),
                        np.array([r["eval_return"] for r in rows], dtype=float), (d / DONE).exists(), rid.options))
    return runs


def aggregate(runs: list[Run], window: int = 10) -> list[Curve]:
    groups: dict[tuple[str, str, str], list[Run]] = {}
    for r in runs:
        groups.setdefault((r.system, r.method, r.options), []).append(r)
    curves = []
    for (system, method, options), rs in groups.items():
        steps = np.unique(np.concatenate([r.steps for r in rs]))
        table = np.full((len(rs), len(steps)), np.nan)
        for i, r in enumerate(rs):
            _, keep = np.unique(r.steps, return_index=True)  # one value per step
            table[i, np.searchsorted(steps, r.steps[keep])] = r.returns[keep]
        n = np.sum(np.isfinite(table), axis=0)
        mean = np.nanmean(table, axis=0)
        c = Curve(system, method, sorted((r.seed for r in rs), key=str), steps, mean,
                  np.nanmin(table, axis=0), np.nanmax(table, axis=0), n, options=options)
        ma = trailing_average(mean, max(1, int(window)))
        k = int(np.argmax(ma))
        c.best_avg, c.best_avg_step = float(ma[k]), int(steps[k])
        c.unfinished = sum(not r.done for r in rs)
        c.finished_steps = sorted(float(r.steps[-1]) for r in rs if r.done)
        curves.append(c)
    return sorted(curves, key=lambda c: (_order(PAPER_SYSTEMS, c.system), _order(METHOD_ORDER, c.method), c.options))


def _order(order, x: str):
    return (order.index(x), x) if x in order else (len(order), x)


def first_step_reaching(c: Curve, threshold: float, window: int = 1) -> int | None:
    """First env_steps at which the (trailing-averaged) seed-mean curve is >= threshold, or None."""
    ma = trailing_average(c.mean, max(1, window))
    hit = np.nonzero(ma >= threshold)[0]
    return int(c.steps[hit[0]]) if len(hit) else None


def summary_rows(curves: list[Curve], window: int = 10) -> list[dict]:
    rows = []
    for c in curves:
        paper = PAPER_RETURNS.get(c.system, {}).get(c.method)
        rows.append({"system": c.system, "method": c.method, "options": c.options, "seeds": len(c.seeds),
                     "unfinished": c.unfinished,
                     "env_steps": int(c.steps[-1]), "last_mean": float(c.mean[-1]),
                     "max_eval": float(np.nanmax(c.hi)), "best_avg": c.best_avg, "best_avg_step": c.best_avg_step,
                     "paper_return": paper,
                     "steps_to_paper": first_step_reaching(c, paper) if paper is not None else None})
    return rows


def legend_label(c: Curve) -> str:
    """``MBRL-LNN (2 seeds)``, or ``MBRL-LNN (2 seeds, 1 unfinished)`` while some still run, and
    ``MBRL-LNN (2 seeds, 1 to 0.5 M)`` where finished seeds reached different budgets (beyond
    the shorter budget the mean and band are the longer runs' alone); with options,
    ``MBRL-LNN --bounded-speeds (3 seeds)``."""
    name = METHOD_LABEL.get(c.method, c.method) + (f" {c.options}" if c.options else "")
    label = f"{name} ({len(c.seeds)} seed{'s' * (len(c.seeds) != 1)}"
    top = at_largest_budget(c.finished_steps)
    if not all(top):
        label += f", {sum(top)} to {fmt_steps(max(c.finished_steps))}"
    return label + (f", {c.unfinished} unfinished)" if c.unfinished else ")")


def panel_grid(n: int) -> tuple[int, int]:
    """(rows, columns) for n panels: rows of at most 4, as even as can be (6 systems: 2 x 3,
    not 4 + 2 with two empty panels)."""
    nrow = math.ceil(n / 4)
    return nrow, math.ceil(n / nrow)


def plot(curves: list[Curve], out: str | Path, window: int = 10, paper: bool = False,
         title: str | None = None) -> Path:
    """The Figure (`figure`) saved to ``out``."""
    fig = figure(curves, window=window, paper=paper, title=title)  # selects the Agg backend first
    import matplotlib.pyplot as plt

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)
    return out


def figure(curves: list[Curve], window: int = 10, paper: bool = False, title: str | None = None):
    """One subplot per system: per method the seed mean, its min-max band and its best average
    return (dashed, labelled), with the paper's return (dotted) under ``paper``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    systems = list(dict.fromkeys(c.system for c in curves))
    nrow, ncol = panel_grid(len(systems))
    # at least 6 inches wide: the title and the note below must fit over a single subplot too
    fig, axes = plt.subplots(nrow, ncol, figsize=(max(4.2 * ncol, 6.0), 3.4 * nrow), squeeze=False)
    from matplotlib.ticker import FuncFormatter
    steps_k = FuncFormatter(lambda x, _: f"{x / 1e6:g} M" if x >= 1e6 else f"{x / 1e3:g} k")
    for ax in axes.flat[len(systems):]:
        ax.set_visible(False)
    beyond = False
    variants = list(dict.fromkeys((c.method, c.options) for c in curves if c.options))
    color_of = {v: OPTION_COLORS[i % len(OPTION_COLORS)] for i, v in enumerate(variants)}
    for ax, system in zip(axes.flat, systems):
        panel = [c for c in curves if c.system == system]
        for k, c in enumerate(panel):
            color = color_of[(c.method, c.options)] if c.options else METHOD_COLOR.get(c.method)
            line, = ax.plot(c.steps, c.mean, color=color, lw=1.4, label=legend_label(c))
            color = line.get_color()
            if len(c.seeds) > 1:
                ax.fill_between(c.steps, c.lo, c.hi, color=color, alpha=0.2, lw=0)
            ax.axhline(c.best_avg, color=color, ls="--", lw=1)
            # side by side, one label width apart: methods that reach the same return (the
            # reacher's 943 and 935) had their labels printed over each other
            ax.annotate(f"{c.best_avg:.0f}", (c.steps[0], c.best_avg), xytext=(24 * k, 0),
                        textcoords="offset points", color=color, fontsize=7, ha="left", va="bottom")
            if paper and not c.options and (pv := PAPER_RETURNS.get(system, {}).get(c.method)) is not None:
                ax.axhline(pv, color=color, ls=":", lw=1, alpha=0.7)
        if max(c.steps[-1] for c in panel) > 1.01 * EQUAL_STEPS:  # some method ran beyond the common budget
            ax.axvline(EQUAL_STEPS, color="grey", ls=":", lw=0.9)
            beyond = True
        ax.set_title(system)
        ax.set_xlabel("environment steps")
        ax.xaxis.set_major_formatter(steps_k)  # 150 k, not 150000 (the labels ran together)
        ax.set_ylabel("evaluation return")
        ax.set_ylim(-20, 1020)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower right")
    note = (f"solid: mean over seeds; band: min-max over seeds; dashed: best average return after "
            f"convergence (max of the {window}-evaluation trailing mean)"
            + ("; dotted: the paper's Table 1" if paper else "")
            + (f"; grey dotted: {EQUAL_STEPS / 1e3:g} k steps, the budget at which all methods compare" if beyond else ""))
    fig.suptitle(title or "Training curves", fontsize=11)
    import textwrap
    note = "\n".join(textwrap.wrap(note, 40 + 45 * max(ncol, 1.5)))
    fig.text(0.5, 0.005, note, ha="center", va="bottom", fontsize=7)
    fig.tight_layout(rect=(0, 0.02 + 0.03 * note.count("\n") + 0.03 / nrow, 1, 0.97))
    return fig
