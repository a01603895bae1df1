"""MBRL on a GPU against the CPU: ``physmbrl train --device cuda`` (torch backend) beside the default
``--device cpu`` (native kernel), and optionally the paper's code on the same GPU and CPU.

Only for a machine with CUDA (never run in CI); ``--cpu-only`` runs the CPU half anywhere, to check
the script.  Each child process is ``bench_vs_paper.py``'s (its ``run_child``: the same agents, the
same training loop and phase timers), here with ``--device`` and wall time after a CUDA
synchronisation (``--clock wall``: a GPU's work is not the process's CPU time), one torch thread.
Every round runs each kind once, alternating the order (round 2 backwards), so drift of the
machine hits all kinds alike; per kind the median over rounds.  Kinds, for acrobot LNN and DNN:

    physmbrl cpu   MBRLConfig(device="cpu")  -> the native backend (the default)
    physmbrl cuda  MBRLConfig(device="cuda") -> the torch backend on the GPU
    paper cpu / paper cuda   with --paper-code DIR (a checkout of the paper's public repository,
                   adi3e08/Physics_Informed_Model_Based_RL; nothing of it is copied here): its
                   unmodified MBRL.train; it hard-codes torch.device("cpu"), so for cuda its modules
                   are moved to the GPU after construction (bench_vs_paper.paper_to_device)

Ratios printed: per (model, kind) model-batch and behaviour-batch time, and cuda / cpu of each.

    .venv/bin/python benchmarks/gpu_device.py [--paper-code DIR] [--rounds 3] [--batches 200]
    .venv/bin/python benchmarks/gpu_device.py --cpu-only --batches 5 --rounds 1   # anywhere
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_vs_paper as bvp  # noqa: E402  (its child runner and the paper's child)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--paper-code", default=None, metavar="DIR",
                   help="a checkout of the paper's code, to time it too (default: physmbrl only)")
    p.add_argument("--cpu-only", action="store_true", help="only the CPU kinds (checks the script without a GPU)")
    p.add_argument("--models", nargs="+", default=["lnn", "dnn"], choices=("lnn", "dnn"))
    p.add_argument("--system", default="acrobot")
    p.add_argument("--dtype", default="float32", choices=("float32", "float64"),
                   help="physmbrl's dtype (the paper's code is float64 only)")
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--batches", type=int, default=200, help="model batches per repeat (behaviour: a tenth, >= 1)")
    p.add_argument("--warmup", type=int, default=50, help="warm-up model batches (CUDA kernels, caches)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--random-episodes", type=int, default=2, help="random episodes filling the replay (1..10)")
    args = p.parse_args(argv)
    if min(args.rounds, args.batches, args.warmup, args.repeats) < 1 or not 1 <= args.random_episodes <= 10:
        p.error("--rounds, --batches, --warmup and --repeats must be >= 1; --random-episodes within 1..10")
    devices = ["cpu"] if args.cpu_only else ["cpu", "cuda"]
    if "cuda" in devices:
        import torch
        if not torch.cuda.is_available():
            p.error("torch sees no CUDA GPU here; --cpu-only runs the CPU half")
        print(f"GPU: {torch.cuda.get_device_name(0)}; torch {torch.__version__}, CUDA {torch.version.cuda}")
    codes = ["physmbrl"]
    if args.paper_code:
        why = bvp.skip_reason(args.paper_code)
        if why:
            p.error(why)
        args.paper_code = str(Path(args.paper_code).resolve())
        codes.append("paper")
    kinds = [(c, d) for c in codes for d in devices]
    child = argparse.Namespace(paper_code=args.paper_code, warmup=args.warmup, model_batches=args.batches,
                               behaviour_batches=max(1, args.batches // 10), repeats=args.repeats,
                               random_episodes=args.random_episodes, clock="wall")
    print(f"{args.system}, {args.rounds} round(s) alternating {', '.join(f'{c} {d}' for c, d in kinds)}; each: "
          f"{args.warmup} warm-up + {args.repeats} x ({child.model_batches} model + {child.behaviour_batches} "
          f"behaviour batches + one episode); wall time, medians\n", flush=True)
    res = {(m, c, d): [] for m in args.models for c, d in kinds}
    for k in range(args.rounds):
        for model in args.models:
            for code, device in (kinds if k % 2 == 0 else kinds[::-1]):
                print(f"  round {k + 1}/{args.rounds}: {code} {device} {model} ...", file=sys.stderr, flush=True)
                dtype = args.dtype if code == "physmbrl" else "float64"
                res[(model, code, device)].append(
                    bvp.run_child(code, args.system, model, dtype, k, argparse.Namespace(**vars(child), device=device)))
    med = lambda rs, f: statistics.median(r[f] for r in rs)  # noqa: E731
    print("| model | code | device | backend | dtype | model batch ms | behaviour batch ms | env episode s | "
          "model cuda/cpu | behaviour cuda/cpu |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for (model, code, device), rs in res.items():
        cpu = res[(model, code, "cpu")]
        ratio = lambda f: f"{med(rs, f) / med(cpu, f):.2f}x" if device != "cpu" else ""  # noqa: E731
        print(f"| {model} | {code} | {device} | {rs[0].get('backend', 'its own')} | {rs[0]['dtype']} | "
              f"{1e3 * med(rs, 'model'):.2f} | {1e3 * med(rs, 'beh'):.1f} | {med(rs, 'env'):.2f} | "
              f"{ratio('model')} | {ratio('beh')} |")
    if "paper" in codes:
        for model in args.models:
            for device in devices:
                ours, paper = res[(model, "physmbrl", device)], res[(model, "paper", device)]
                print(f"paper / physmbrl on {device}, {model}: model batch "
                      f"{med(paper, 'model') / med(ours, 'model'):.1f}x, behaviour batch "
                      f"{med(paper, 'beh') / med(ours, 'beh'):.1f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
