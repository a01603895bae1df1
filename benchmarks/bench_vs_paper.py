"""Same-run baseline: the paper's published MBRL code beside physmbrl, alternating processes.

The paper's code (github.com/adi3e08/Physics_Informed_Model_Based_RL) is imported from a
checkout given by ``--paper-code DIR`` or the environment variable ``PHYSMBRL_PAPER_CODE``;
nothing of it is copied into this repository.  Without a checkout the benchmark says how to get
one and exits 0 (skipped).  It needs the paper's own requirements besides torch and numpy:
``dill`` (its robot.p files are dill pickles), ``pygame`` (imported by its environments, used
only for rendering) and ``tensorboard`` (its training loop logs to a SummaryWriter); without
them it says so and skips.

For each (system, model), every round runs one child process for the paper's code and one per
physmbrl dtype, in alternating order (paper, physmbrl..., then physmbrl..., paper), each with one
torch thread.  Each child builds its agent with its own defaults (the paper's: its ``MBRL`` class
and ``parse_args`` defaults, batch 64, T = 16, the networks of Table 3; physmbrl:
``MBRLAgent(MBRLConfig(...))`` defaults), fills its replay with K random episodes of its own
environment, then runs through its real training loop

    warm-up model batches, one 1000-step episode, then --repeats times:
    [model batches, behaviour batches, one 1000-step episode with the stochastic policy]

* paper: its unmodified ``MBRL.train`` (learning episodes of --model-batches and
  --behaviour-batches, each followed by its environment-interaction episode).  The phases
  are timed by pass-through wrappers of its replay buffer's ``sample_transitions`` /
  ``sample_states`` and its environment's ``reset`` / ``step``: a model batch is one iteration of
  its model-learning loop (sampling, dynamics and reward update, gradient norms), a behaviour
  batch one iteration of its behaviour-learning loop (sampling, imagination, lambda-returns,
  critic and actor update).  Its failed or NaN behaviour batches are its own ``nan_count``
  (a batch that raises, or whose actor or critic gradient norm is NaN, is skipped by its code),
  read from the line its loop prints.
* physmbrl: ``agent.learn_model(n)``, ``agent.learn_behaviour(n)`` (both with replay sampling)
  and ``agent.run_episode("explore", ...)``; skipped batches are its own counters.

Statistic, the same for both: CPU time (``time.process_time``) of the child; per repeat the time
of the model (behaviour) batches divided by their number; per child the median over its repeats
(the episode: over all its 1 + repeats environment episodes); per row the median over rounds.
Episode = 1e4 model batches + 1e3 behaviour batches + one environment episode.  Speed-up = paper
episode / physmbrl episode (medians); the brackets give the range of the per-round ratios.

The paper's code is float64 only (its modules call ``torch.set_default_dtype(torch.float64)``
and build its buffers and constants as float64), so it runs in float64 for every row; a float32
row compares physmbrl float32 with the paper's code as published.

    .venv/bin/python benchmarks/bench_vs_paper.py --paper-code /path/to/Physics_Informed_Model_Based_RL \\
        [--systems acrobot cart3pole] [--models lnn dnn] [--dtypes float64 float32] [--rounds 3]
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import io
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PAPER_URL = "https://github.com/adi3e08/Physics_Informed_Model_Based_RL"
PAPER_FILES = ("mbrl.py", "models/mbrl.py", "env/utils.py", "env/base.py")
PAPER_PACKAGES = ("dill", "pygame", "tensorboard")
EPISODE = (1e4, 1e3)  # model batches, behaviour batches per learning episode (the paper's N1, N2)
TARGETS = [  # (system, model, dtype, minimum speed-up of the episode over the paper's code)
    ("acrobot", "lnn", "float32", 15.0),
    ("acrobot", "lnn", "float64", 8.0),
    ("acrobot", "dnn", "float32", 8.0),
]
CART3POLE_VS_ACROBOT = 1.3  # physmbrl's cart3pole LNN episode at most this times acrobot's


# ---------------------------------------------------------------------------------------------
# children
# ---------------------------------------------------------------------------------------------
class _Stop(Exception):
    """Raised from the environment wrapper after the last timed episode, to leave the paper's
    loop before its final evaluation and checkpoints (its env-interaction loop has no try)."""


def child_clock(a):
    """The children's clock: CPU time (``time.process_time``, the default), or with ``--clock wall``
    wall time after a CUDA synchronisation (a GPU's work is not the process's CPU time)."""
    if getattr(a, "clock", "process") == "process":
        return time.process_time
    import torch

    sync = torch.cuda.synchronize if getattr(a, "device", "cpu") == "cuda" else (lambda: None)

    def wall():
        sync()
        return time.perf_counter()
    return wall


def paper_to_device(agent, device: str) -> None:
    """Place the paper's agent on ``device`` after its construction: its ``MBRL.__init__`` hard-codes
    ``torch.device("cpu")``; every tensor it makes later follows ``agent.device``."""
    import torch

    agent.device = agent.replay_buffer.device = torch.device(device)
    for name in ("actor", "critic", "critic_target", "transition_model", "reward_model"):
        getattr(agent, name).to(device)  # the same Parameter objects: its optimisers keep them
    agent.a_scale = agent.a_scale.to(device)
    if getattr(agent.transition_model, "a_zeros", None) is not None:
        agent.transition_model.a_zeros = agent.transition_model.a_zeros.to(device)


def paper_child(a) -> dict:
    import torch

    torch.set_num_threads(1)
    clock = child_clock(a)
    paper = Path(a.paper_code).resolve()
    work = Path(tempfile.mkdtemp(prefix="paper_mbrl_"))
    try:
        # Its environments open "./env/<name>/robot.p" and its MBRL writes "./log/...": run in a
        # scratch folder that links the checkout's env/, so the checkout is never written to.
        (work / "env").symlink_to(paper / "env", target_is_directory=True)
        os.chdir(work)
        sys.path.insert(0, str(paper))
        import mbrl as P  # the paper's mbrl.py

        argv, sys.argv = sys.argv, ["mbrl.py", "--env", a.system, "--model", a.model, "--mode", "train",
                                    "--seed", str(a.seed), "--K", str(a.random_episodes)]
        try:
            arglist = P.parse_args()  # its own defaults: batch 64, T 16, lr 3e-4, clip 100, ...
        finally:
            sys.argv = argv

        class Built(P.MBRL):
            def train(self):  # its __init__ starts training; the published train() is called below
                pass

        with contextlib.redirect_stdout(io.StringIO()):
            agent = Built(arglist)
        if getattr(a, "device", "cpu") != "cpu":
            paper_to_device(agent, a.device)
        dtype = str(agent.actor.fc1.weight.dtype).replace("torch.", "")
        n_ep = 1 + a.repeats
        arglist.episodes = n_ep
        arglist.model_batches, arglist.behaviour_batches = a.warmup, 0  # episode 0: warm-up
        arglist.eval_over = 0  # its evaluation is not part of a learning episode
        rec = {"model": [], "beh": [], "env": []}
        st = {"phase": "fill", "t0": 0.0, "ep": 0}

        def close(now):
            ph, ep = st["phase"], st["ep"]
            if ph == "model" and ep > 0:
                rec["model"].append((now - st["t0"]) / a.model_batches)
            elif ph == "beh" and ep > 0:
                rec["beh"].append((now - st["t0"]) / a.behaviour_batches)

        def wrap(obj, name, before=None, after=None):
            orig = getattr(obj, name)

            def f(*args, **kw):
                if before:
                    before()
                out = orig(*args, **kw)
                if after:
                    after(out)
                return out
            setattr(obj, name, f)

        def start(phase):
            def g():
                if st["phase"] in ("fill", "env"):  # 'env': its episode ended without 'done' (a NaN action)
                    if st["phase"] == "env":
                        st["ep"] += 1
                    st["phase"] = "between"
                if st["phase"] != phase:
                    now = clock()
                    close(now)
                    st["phase"], st["t0"] = phase, now
            return g

        def on_reset():
            if st["phase"] in ("model", "beh"):
                now = clock()
                close(now)
                st["phase"], st["t0"] = "env", now
                arglist.model_batches, arglist.behaviour_batches = a.model_batches, a.behaviour_batches

        def on_step(out):
            if st["phase"] == "env" and out[2]:  # done: the 1000-step episode is over
                rec["env"].append(clock() - st["t0"])
                st["phase"] = "between"
                st["ep"] += 1
                if st["ep"] == n_ep:
                    raise _Stop

        wrap(agent.replay_buffer, "sample_transitions", before=start("model"))
        wrap(agent.replay_buffer, "sample_states", before=start("beh"))
        wrap(agent.env, "reset", before=on_reset)
        wrap(agent.env, "step", after=on_step)
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # np.mean of its empty loss lists in the warm-up episode
            try:
                P.MBRL.train(agent)
            except _Stop:
                pass
        log = buf.getvalue()
        nan = sum(int(m) for m in re.findall(r"got nan during behaviour learning nan count (\d+)", log))
        return {"model": statistics.median(rec["model"]), "beh": statistics.median(rec["beh"]),
                "env": statistics.median(rec["env"]), "failed_beh": nan, "beh_batches": a.repeats * a.behaviour_batches,
                "env_failed": len(re.findall(r"got nan during environment interaction", log)),
                "dtype": dtype, "random_episodes": arglist.K, "batch": arglist.batch_size, "T": arglist.T}
    finally:
        os.chdir(ROOT)
        shutil.rmtree(work, ignore_errors=True)


def physmbrl_child(a) -> dict:
    import torch

    torch.set_num_threads(1)
    sys.path.insert(0, str(ROOT))
    from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig, seed_for

    cfg = MBRLConfig(urdf=a.system, model=a.model, dtype=a.dtype, seed=a.seed, random_episodes=a.random_episodes,
                     device=getattr(a, "device", "cpu"))
    ag = MBRLAgent(cfg)
    ag.collect_random()
    rec = {"model": [], "beh": [], "env": []}
    pt = child_clock(a)

    def episode(k):
        t = pt()
        ag.run_episode("explore", seed_for(cfg.seed, 1, k))
        rec["env"].append(pt() - t)

    ag.learn_model(a.warmup)
    episode(0)
    skipped_model = skipped_beh = 0
    for k in range(a.repeats):
        t = pt()
        skipped_model += ag.learn_model(a.model_batches)["skipped_model_batches"]
        t1 = pt()
        skipped_beh += ag.learn_behaviour(a.behaviour_batches)["skipped_behaviour_batches"]
        t2 = pt()
        rec["model"].append((t1 - t) / a.model_batches)
        rec["beh"].append((t2 - t1) / a.behaviour_batches)
        episode(k + 1)
    return {"model": statistics.median(rec["model"]), "beh": statistics.median(rec["beh"]),
            "env": statistics.median(rec["env"]), "failed_beh": skipped_beh, "failed_model": skipped_model,
            "beh_batches": a.repeats * a.behaviour_batches, "dtype": str(ag.dtype).replace("torch.", ""),
            "random_episodes": cfg.random_episodes, "batch": cfg.model_batch_size, "T": cfg.horizon,
            "device": cfg.device, "backend": cfg.backend}


# ---------------------------------------------------------------------------------------------
# parent
# ---------------------------------------------------------------------------------------------
def run_child(which: str, system: str, model: str, dtype: str, seed: int, args) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child", which, "--system", system, "--model", model,
           "--dtype", dtype, "--seed", str(seed), "--warmup", str(args.warmup),
           "--model-batches", str(args.model_batches), "--behaviour-batches", str(args.behaviour_batches),
           "--repeats", str(args.repeats), "--random-episodes", str(args.random_episodes),
           "--device", getattr(args, "device", "cpu"), "--clock", getattr(args, "clock", "process")]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    if which == "paper":
        cmd += ["--paper-code", str(args.paper_code)]
        env["PYTHONDONTWRITEBYTECODE"] = "1"  # leave the checkout as it is
    if which == "physmbrl":
        env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    line = next((ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")), None)
    if r.returncode or line is None:
        raise RuntimeError(f"{which} {system} {model} {dtype} failed (exit {r.returncode}):\n"
                           f"{r.stdout[-2000:]}\n{r.stderr[-3000:]}")
    return json.loads(line[len("RESULT "):])


def episode_s(r: dict) -> float:
    return EPISODE[0] * r["model"] + EPISODE[1] * r["beh"] + r["env"]


def skip_reason(paper_code: str | None) -> str | None:
    how = (f"To run it: git clone {PAPER_URL} /some/dir, then pass --paper-code /some/dir "
           f"(or set PHYSMBRL_PAPER_CODE=/some/dir).")
    if not paper_code:
        return f"no checkout of the paper's code given. {how}"
    missing = [f for f in PAPER_FILES if not (Path(paper_code) / f).is_file()]
    if missing:
        return f"{paper_code} is not a checkout of the paper's code (missing {', '.join(missing)}). {how}"
    lacking = [p for p in PAPER_PACKAGES if importlib.util.find_spec(p) is None]
    if lacking:
        return (f"the paper's code needs {', '.join(lacking)}, not installed in {sys.executable}: "
                f"pip install {' '.join(lacking)} (they are not dependencies of physmbrl)")
    return None


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--paper-code", default=os.environ.get("PHYSMBRL_PAPER_CODE"),
                   help="checkout of the paper's code (default: $PHYSMBRL_PAPER_CODE)")
    p.add_argument("--systems", nargs="+", default=["acrobot", "cart3pole"])
    p.add_argument("--models", nargs="+", default=["lnn", "dnn"], choices=("lnn", "dnn"))
    p.add_argument("--dtypes", nargs="+", default=["float64", "float32"], choices=("float64", "float32"),
                   help="physmbrl's dtypes (the paper's code is float64 only)")
    p.add_argument("--rounds", type=int, default=3, help="rounds of alternating processes (medians over them)")
    p.add_argument("--warmup", type=int, default=300, help="warm-up model batches")
    p.add_argument("--model-batches", type=int, default=200, help="model batches per repeat")
    p.add_argument("--behaviour-batches", type=int, default=20, help="behaviour batches per repeat")
    p.add_argument("--repeats", type=int, default=5, help="repeats per process (median kept)")
    p.add_argument("--random-episodes", type=int, default=10,
                   help="K random episodes filling the replay before timing (the paper's K = 10), both codes")
    p.add_argument("--seed", type=int, default=0, help="seed of round 0 (round k uses seed + k, both codes)")
    p.add_argument("--child", choices=("paper", "physmbrl"), help=argparse.SUPPRESS)
    p.add_argument("--system", help=argparse.SUPPRESS)
    p.add_argument("--model", help=argparse.SUPPRESS)
    p.add_argument("--dtype", default="float64", help=argparse.SUPPRESS)
    p.add_argument("--device", default="cpu", choices=("cpu", "cuda"), help=argparse.SUPPRESS)  # gpu_device.py's
    p.add_argument("--clock", default="process", choices=("process", "wall"), help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.child:
        r = (paper_child if args.child == "paper" else physmbrl_child)(args)
        print("RESULT " + json.dumps(r), flush=True)
        return 0
    if min(args.warmup, args.model_batches, args.behaviour_batches, args.repeats, args.rounds) < 1:
        p.error("--warmup, --model-batches, --behaviour-batches, --repeats and --rounds must be >= 1")
    if not 1 <= args.random_episodes <= 10:
        p.error("--random-episodes must be within 1..10")
    why = skip_reason(args.paper_code)
    if why:
        print(f"bench_vs_paper: skipped: {why}")
        return 0
    args.paper_code = str(Path(args.paper_code).resolve())

    import torch
    print(f"paper's code: {args.paper_code}; torch {torch.__version__}, one thread per process, "
          f"CPU time (process_time)")
    print(f"{args.rounds} round(s) alternating paper/physmbrl processes; each: K = {args.random_episodes} random "
          f"episodes, {args.warmup} warm-up model batches, {args.repeats} x ({args.model_batches} model + "
          f"{args.behaviour_batches} behaviour batches + one 1000-step episode); medians")
    print("episode = 1e4 model batches + 1e3 behaviour batches + one 1000-step environment episode "
          "(stochastic policy, each code's own environment)\n", flush=True)
    rows, per_round = {}, {}
    for system in args.systems:
        for model in args.models:
            kinds = [("paper", "float64")] + [("physmbrl", d) for d in args.dtypes]
            res = {k: [] for k in kinds}
            for k in range(args.rounds):
                for which, dtype in (kinds if k % 2 == 0 else kinds[::-1]):
                    print(f"  round {k + 1}/{args.rounds}: {which} {system} {model} {dtype} ...",
                          file=sys.stderr, flush=True)
                    res[(which, dtype)].append(run_child(which, system, model, dtype, args.seed + k, args))
            paper = res[("paper", "float64")]
            for dtype in args.dtypes:
                ours = res[("physmbrl", dtype)]
                rows[(system, model, dtype)] = (paper, ours)
                per_round[(system, model, dtype)] = [episode_s(pp) / episode_s(oo) for pp, oo in zip(paper, ours)]

    paper_dtype = {r["dtype"] for paper, _ in rows.values() for r in paper}
    hdr = ["system", "model", "dtype", "paper model batch ms", "paper behaviour batch ms", "paper env episode s",
           "paper episode s", "physmbrl model batch ms", "physmbrl behaviour batch ms", "physmbrl env episode s",
           "physmbrl episode s", "speed-up (paper/physmbrl episode)", "paper failed/NaN behaviour batches",
           "physmbrl skipped behaviour batches"]
    print("| " + " | ".join(hdr) + " |")
    print("|" + "---|" * len(hdr))
    med = lambda rs, f: statistics.median(r[f] for r in rs)  # noqa: E731
    speed, ours_ep = {}, {}
    for (system, model, dtype), (paper, ours) in rows.items():
        pe, oe = statistics.median(map(episode_s, paper)), statistics.median(map(episode_s, ours))
        speed[(system, model, dtype)], ours_ep[(system, model, dtype)] = pe / oe, oe
        rr = per_round[(system, model, dtype)]
        spread = f" [{min(rr):.1f}-{max(rr):.1f}]" if len(rr) > 1 else ""
        cells = [system, model, dtype + ("" if dtype in paper_dtype else " (paper: " + "/".join(sorted(paper_dtype)) + ")")]
        for rs, e in ((paper, pe), (ours, oe)):
            cells += [f"{1e3 * med(rs, 'model'):.2f}", f"{1e3 * med(rs, 'beh'):.1f}", f"{med(rs, 'env'):.2f}", f"{e:.0f}"]
        cells += [f"{pe / oe:.1f}x{spread}",
                  f"{sum(r['failed_beh'] for r in paper)} of {sum(r['beh_batches'] for r in paper)}",
                  f"{sum(r['failed_beh'] for r in ours)} of {sum(r['beh_batches'] for r in ours)}"]
        print("| " + " | ".join(cells) + " |")
    env_failed = sum(r.get("env_failed", 0) for paper, _ in rows.values() for r in paper)
    if env_failed:
        print(f"\nthe paper's code broke off {env_failed} environment episode(s) on a NaN action")
    print(f"\nThe paper's code ran in {'/'.join(sorted(paper_dtype))}, its native (hard-coded) dtype, in every row; "
          "float32 rows are physmbrl float32 against the paper's code as published.")
    print("The paper's measurements of one (system, model) serve all its dtype rows: one paper process "
          "per round, alternating with one physmbrl process per dtype.")
    print("\nTargets (episode speed-up over the paper's code, same run):")
    for system, model, dtype, target in TARGETS:
        s = speed.get((system, model, dtype))
        label = f"{system} {model.upper()} {dtype}"
        print(f"  {label}: " + (f"{s:.1f}x (target >= {target:g}x){'' if s >= target else '  MISSED'}"
                                if s is not None else f"not measured (target >= {target:g}x)"))
    for dtype in args.dtypes:
        a, c = ours_ep.get(("acrobot", "lnn", dtype)), ours_ep.get(("cart3pole", "lnn", dtype))
        if a and c:
            print(f"  cart3pole LNN {dtype} episode / acrobot's: {c / a:.2f}x (target <= {CART3POLE_VS_ACROBOT:g}x)"
                  f"{'' if c / a <= CART3POLE_VS_ACROBOT else '  MISSED'}; paper's code: "
                  f"{statistics.median(map(episode_s, rows[('cart3pole', 'lnn', dtype)][0])) / statistics.median(map(episode_s, rows[('acrobot', 'lnn', dtype)][0])):.2f}x")
        else:
            print(f"  cart3pole LNN {dtype} episode / acrobot's: not measured "
                  f"(needs --systems acrobot cart3pole --models lnn; target <= {CART3POLE_VS_ACROBOT:g}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
