"""``physmbrl curves``: the paper's Figure from sweep or run directories; see :mod:`physmbrl.experiments.learning_curves`."""

from __future__ import annotations

from .argtypes import Formatter, bounded_int


def register(sub) -> None:
    p = sub.add_parser(
        "curves", help="plot evaluation return against environment steps (the paper's Figure)",
        description="Plot evaluation return against environment steps, one subplot per system: per method the "
                    "mean over seeds (solid), the min-max range over seeds (band) and the best average return "
                    "after convergence (dashed) = the maximum over the seed-mean curve of its trailing moving "
                    "average over --window evaluations. Also prints a table per (system, method), with the "
                    "first environment step at which the seed-mean curve reaches the paper's Table 1 return.",
        formatter_class=Formatter)
    p.add_argument("dirs", nargs="+", metavar="DIR",
                   help="sweep directories (OUT/<system>/<method>/seed<k>/) and/or run directories")
    p.add_argument("--out", default="curves.png", help="image file to write (.png, .pdf, .svg)")
    p.add_argument("--window", type=bounded_int, default=10,
                   help="evaluations (episodes) in the trailing average that defines the best average return")
    p.add_argument("--paper", action="store_true", help="also draw the paper's Table 1 returns (dotted)")
    p.add_argument("--title", default=None, help="figure title")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..experiments import learning_curves as cv
    from ..errors import PhysmbrlError

    if args.window < 1:
        raise PhysmbrlError("--window must be at least 1")
    import sys

    from ..runs.metrics import why_none_usable

    warnings: list[str] = []
    runs = cv.find_runs(args.dirs, warn=warnings.append)
    if not runs:  # one line, the reason included
        raise PhysmbrlError("no run with evaluation returns found in " + ", ".join(args.dirs)
                            + why_none_usable(warnings))
    for w in warnings:
        print(f"physmbrl curves: warning: {w}", file=sys.stderr)
    curves = cv.aggregate(runs, args.window)
    out = cv.plot(curves, args.out, window=args.window, paper=args.paper, title=args.title)
    rows = cv.summary_rows(curves, args.window)
    width = max([9] + [len(_method(r)) for r in rows])
    print(f"{'system':10s} {'method':{width}s} {'seeds':>5s} {'unfinished':>10s} {'env steps':>10s} {'last mean':>9s} {'max eval':>8s} "
          f"{'best avg':>8s} {'at step':>8s} {'paper':>6s} {'steps to paper':>14s}")
    for r in rows:
        paper = "-" if r["paper_return"] is None else f"{r['paper_return']:.1f}"
        reach = "-" if r["steps_to_paper"] is None else str(r["steps_to_paper"])
        print(f"{r['system']:10s} {_method(r):{width}s} {r['seeds']:5d} {r['unfinished']:10d} {r['env_steps']:10d} {r['last_mean']:9.1f} "
              f"{r['max_eval']:8.1f} {r['best_avg']:8.1f} {r['best_avg_step']:8d} {paper:>6s} {reach:>14s}")
    print(f"figure: {out}")
    return 0


def _method(row: dict) -> str:
    """``mbrl-lnn``, or ``mbrl-lnn --bounded-speeds`` for runs with options."""
    return row["method"] + (f" {row['options']}" if row["options"] else "")
