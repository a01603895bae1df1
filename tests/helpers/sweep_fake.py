"""TEST DOUBLE for the sweep tests: a fake, fast training method and a sweep driver that knows it.

``python tests/helpers/sweep_fake.py train SYSTEM --episodes N --seed S (--out DIR | --resume DIR) [--sleep T] [--fail]``
behaves like ``physmbrl train`` as far as the sweep can see: a RunDir with one metrics row per
episode (eval_return = episode number + seed), a checkpoint after every episode, resume from
the checkpoint (rows after it are dropped), DONE at the end. It learns nothing.

``python tests/helpers/sweep_fake.py sweep ARGS...`` runs ``physmbrl sweep ARGS...`` with the extra
method ``fake`` registered (it runs the fake trainer above); ``fake-fail`` always fails;
``fake-threads`` also writes ``env.json`` (thread variables and torch's thread count its process
sees, and the ``--threads`` it got) into its run directory.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve()


def fake_train(argv: list[str]) -> int:
    from physmbrl.runs.directory import RunDir

    p = argparse.ArgumentParser()
    p.add_argument("system")
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out")
    p.add_argument("--resume")
    # seconds per fake episode; the kill-and-resume test slows the runs down so that a run
    # caught half-way cannot finish before the killed sweep's processes are gone
    p.add_argument("--sleep", type=float, default=float(os.environ.get("PHYSMBRL_FAKE_SLEEP", 0.4)))
    p.add_argument("--fail", action="store_true")
    p.add_argument("--threads", type=int, default=None, help="recorded only (as `physmbrl train --threads`)")
    p.add_argument("--record-env", action="store_true",
                   help="write env.json into the run directory: thread variables, torch's threads, --threads")
    a = p.parse_args(argv)
    if a.fail:
        print("physmbrl train: error: fake failure requested", file=sys.stderr)
        return 2
    rd = RunDir(a.resume or a.out, tensorboard=False)
    start = 0
    if a.resume:
        ck = rd.load_checkpoint()
        start = int(ck["episode"])
        rd.truncate_metrics(start)
    else:
        rd.write_config({"method": "fake", "system": a.system, "seed": a.seed, "episodes": a.episodes})
    if a.record_env:
        import torch  # its intra-op thread count as this process starts it, from the environment
        names = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "PHYSMBRL_THREADS")
        (rd.path / "env.json").write_text(json.dumps({"env": {n: os.environ.get(n) for n in names},
                                                      "torch_threads": torch.get_num_threads(),
                                                      "threads_arg": a.threads}))
    t0 = time.time()
    for ep in range(start + 1, a.episodes + 1):
        time.sleep(a.sleep)
        rd.log({"episode": ep, "env_steps": 1000 * ep, "eval_return": float(ep + a.seed),
                "episode_return": float(ep), "wall_time": time.time() - t0})
        rd.save_checkpoint({"episode": ep})
    rd.mark_done()
    return 0


def fake_argv(spec, resume: bool) -> list[str]:
    argv = [str(HERE), "train", spec.system, "--episodes", str(spec.episodes), "--seed", str(spec.seed)]
    return argv + (["--resume", spec.path] if resume else ["--out", spec.path]) + list(spec.extra)


def register_fakes() -> None:
    from physmbrl.experiments import grid as sweep

    sweep.register_method("fake", fake_argv)
    sweep.register_method("fake-fail", lambda spec, resume: fake_argv(spec, resume) + ["--fail"])
    # records what its process sees; gets --threads from the spec like the real methods' builders
    sweep.register_method("fake-threads", lambda spec, resume: fake_argv(spec, resume)
                          + ["--record-env", "--threads", str(spec.threads)])


if __name__ == "__main__":
    if sys.argv[1] == "train":
        sys.exit(fake_train(sys.argv[2:]))
    if sys.argv[1] == "sweep":
        register_fakes()
        from physmbrl.cli import main
        sys.exit(main(sys.argv[1:]))
    raise SystemExit(f"unknown mode {sys.argv[1]}")
