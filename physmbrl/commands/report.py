"""``physmbrl report``: the paper's Table 1 from a sweep directory (Markdown + CSV)."""

from __future__ import annotations

from .argtypes import Formatter, bounded_int


def register(sub) -> None:
    p = sub.add_parser(
        "report", help="assemble the paper's Table 1 (Markdown + CSV) from a sweep directory",
        description="Assemble Table 1 of the paper from SWEEP_DIR/<system>/<method>/seed<k>/ run directories "
                    "(physmbrl sweep; other layouts are tolerated): system, method, steps, dynamics error, "
                    "reward error, average return, solved (Y/N), finite-time MLE, trajectory error and the imagined "
                    "trajectories' energy error, one row per (system, method) over its seeds. The MLE, the goal "
                    "(solved) and the trajectory and energy errors "
                    "are computed from each run's checkpoint and cached in RUN_DIR/analysis/. The rules are "
                    "printed under the table; see physmbrl/experiments/table1.py.",
        formatter_class=Formatter)
    p.add_argument("sweep_dir", metavar="SWEEP_DIR", help="sweep directory")
    p.add_argument("--out", default=None, metavar="DIR", help="where table1.md and table1.csv go (default SWEEP_DIR)")
    p.add_argument("--episodes", type=bounded_int, default=5, help="finite-time-MLE (and goal) episodes per run")
    p.add_argument("--starts", type=bounded_int, default=10_000, help="imagination start states per MBRL run")
    what = p.add_mutually_exclusive_group()
    what.add_argument("--no-compute", action="store_true",
                      help="only read metrics.csv and valid caches (no new MLE, solved, trajectory or energy "
                           "error; fast)")
    what.add_argument("--finished-only", action="store_true",
                      help="compute those columns for finished runs (DONE) only: runs still training are "
                           "reported from metrics.csv and valid caches, so a report beside a running sweep "
                           "neither analyses half-trained policies nor competes with them for long")
    what.add_argument("--unfinished", action="store_true",
                      help="only list the runs still training (no DONE marker) with their episodes, steps, "
                           "last and best average return, held-out error and hours so far, from metrics.csv; "
                           "written to unfinished.md (Table 1 is not rebuilt)")
    p.set_defaults(func=run)


def run(args) -> int:
    import sys

    import torch

    from ..experiments import table1 as rp

    torch.set_num_threads(1)
    if args.unfinished:
        from pathlib import Path
        warnings: list[str] = []
        text = rp.unfinished_markdown(rp.unfinished_rows(args.sweep_dir, warnings))
        for w in warnings:
            print(f"warning: {w}", file=sys.stderr)
        out = Path(args.out or args.sweep_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "unfinished.md").write_text(text)
        print(text + f"\nmarkdown {out / 'unfinished.md'}")
        return 0
    if args.episodes < 1 or args.starts < 1:
        raise ValueError("--episodes and --starts must be at least 1")
    report = rp.build_report(args.sweep_dir, episodes=args.episodes, n_starts=args.starts,
                             compute="finished" if args.finished_only else not args.no_compute, progress=True,
                             physics=not args.no_compute)
    md, cs = rp.write(report.rows, args.out or args.sweep_dir, args.episodes, args.starts)
    print(rp.to_markdown(report.rows, args.episodes, args.starts))
    print(f"markdown {md}\ncsv      {cs}")
    rmd, rcs = rp.write_robustness(report.robustness, args.out or args.sweep_dir)
    print("\n" + rp.robustness_markdown(report.robustness))
    print(f"markdown {rmd}\ncsv      {rcs}")
    for e in report.errors:
        print(f"warning: {e}", file=sys.stderr)
    return 0
