"""``physmbrl analyze``: quality of a trained run's imagined trajectories (CSV + plots)."""

from __future__ import annotations

from .argtypes import Formatter, positive_int, seed_int


def register(sub) -> None:
    p = sub.add_parser(
        "analyze", help="imagined vs true trajectories of trained MBRL runs: energy, state, trajectory errors",
        description="For each MBRL run directory: draw --starts start states from its replay buffer, imagine "
                    "--horizon-step trajectories with its learned dynamics model and (deterministic) actor, step "
                    "the true system (compiled RK2) from the same states with the same actions, and report per "
                    "time step the energy error |dE - W| and the L1 state error, the trajectory error (sum of "
                    "state errors over the horizon) and the dynamics and reward errors on the run's held-out "
                    "transitions. Writes imagination_per_step.csv, imagination_summary.csv and the plots "
                    "energy_error_vs_time[_SYSTEM].png and state_error_vs_time[_SYSTEM].png (all runs of a "
                    "system in one plot, e.g. DNN and LNN side by side).",
        formatter_class=Formatter)
    p.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run directories of `physmbrl train` (or checkpoints), or pretrained:NAME")
    p.add_argument("--out", default=None, metavar="DIR",
                   help="output directory (default: RUN_DIR/analysis for one run, ./analysis for several)")
    p.add_argument("--starts", type=positive_int, default=10_000, help="start states drawn from each replay buffer")
    p.add_argument("--horizon", type=positive_int, default=16, help="imagination horizon (steps)")
    p.add_argument("--seed", type=seed_int, default=0, help="seed of the start-state draw")
    p.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    import torch
    from tqdm import tqdm

    from ..analysis import imagination as im

    torch.set_num_threads(1)
    if args.starts < 1 or args.horizon < 1:
        raise ValueError("--starts and --horizon must be at least 1")
    from ..pretrained import is_reference, resolve_run
    runs = [Path(resolve_run(r)) for r in args.runs]
    for r in runs:
        if not r.exists():
            raise FileNotFoundError(f"run directory not found: {r}")
    here = len(runs) > 1 or not runs[0].is_dir() or any(is_reference(r) for r in args.runs)
    out = Path(args.out) if args.out else (Path("analysis") if here else runs[0] / "analysis")
    results = []
    for r in tqdm(runs, desc="analyze", unit="run", leave=False, disable=len(runs) == 1):
        results.append(im.analyze_run(r, n_starts=args.starts, horizon=args.horizon, seed=args.seed))
    per, summ = im.write_csv(results, out)
    print(f"{'run':<40} {'system':<10} {'method':<9} {'traj err':>9} {'energy err':>11} {'(floor)':>9} "
          f"{'dyn err':>9} {'rew err':>9} held-out")
    for res in results:
        s = res.summary_row()
        print(f"{str(res.run)[-40:]:<40} {res.system:<10} {res.method:<9} {s['trajectory_error']:>9.4g} "
              f"{s['energy_error_mean']:>11.3e} {s['energy_error_true_mean']:>9.1e} {s['dynamics_error']:>9.3e} "
              f"{s['reward_error']:>9.3e} {res.n_heldout} ({res.heldout_source})")
    plots = im.plot_by_system(results, out)
    print(f"csv    {per}\n       {summ}")
    print("plots  " + "\n       ".join(str(p) for p in plots))
    return 0
