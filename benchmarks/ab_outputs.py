"""Bitwise A/B check of two checkouts: the same agent, the same batches, the same numbers?

For every (system, model, dtype) each checkout builds an MBRL agent from a fixed seed in its own
subprocess (``PYTHONPATH=<checkout>``), fills the replay with one random episode and then
records sha256 digests of: the dynamics model's prediction on a fixed batch, its L1 gradient on
that batch (by whatever that checkout's agent uses for it), every network's parameters and the
optimisers' state after ``learn_model(3)`` + ``learn_behaviour(3)`` (twice: the first call of
each starts per batch, the second runs whole chunks), and the logged losses.  The table says,
per case, ``identical`` or which digests are ``DIFFERENT``; the exit status is 1 on any
difference.

    .venv/bin/python benchmarks/ab_outputs.py /tmp/before . [--systems acrobot] [--models lnn]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ab_checkouts import run_child  # the same child runner (benchmarks/ is on the path when run)

CHILD = r'''
import hashlib, json, sys
import torch
torch.set_num_threads(1)
from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig

def digest(t):
    return hashlib.sha256(t.detach().contiguous().cpu().numpy().tobytes()).hexdigest()[:16]

out = {}
for system, model, dtype in json.loads(sys.argv[1]):
    cfg = MBRLConfig(urdf=system, model=model, dtype=dtype, seed=3, random_episodes=1, episode_length=200,
                     heldout_every=0, eval_episodes=0)
    ag = MBRLAgent(cfg)
    ag.collect_random()
    rb, d = ag.replay, {}
    o, a, o1 = rb.obs[:64], rb.action[:64], rb.next_obs[:64]
    d["predict"] = digest(ag.dynamics.predict(o, a))
    fd = ag.flat["dynamics"]
    fd.zero_grad()
    if hasattr(ag, "backend"):   # B: the backend's per-batch gradient of the dynamics model
        loss = ag.backend.dynamics_l1(o, a, o1) if ag.backend.name == "native" else ag.dynamics.l1_loss_backward(o, a, o1)
    else:                        # A: the model's (native where it applies)
        loss = ag.dynamics.l1_loss_backward(o, a, o1)
    d["l1_loss"], d["l1_grad"] = digest(loss), digest(fd.param.grad)
    fd.zero_grad()
    logged = []
    for _ in range(2):
        logged.append(ag.learn_model(3))
        logged.append(ag.learn_behaviour(3))
    d["logged"] = hashlib.sha256(json.dumps(logged, sort_keys=True).encode()).hexdigest()[:16]
    for name in ("dynamics", "reward_model", "actor", "critic", "critic_target"):
        d[name] = digest(torch.cat([p.reshape(-1) for p in getattr(ag, name).parameters()]))
    for name in ("model_opt", "behaviour_opt"):
        st = getattr(ag, name).state
        d[name] = digest(torch.cat([v.reshape(-1).double() for s in st.values() for v in s.values()]))
    d["critic_updates"] = ag.critic_updates
    out[f"{system} {model} {dtype}"] = d
print("RESULT " + json.dumps(out))
'''


def run_side(checkout: Path, cases: list) -> dict:
    try:
        return run_child(checkout, [CHILD, json.dumps(cases)], "the A/B child")
    except RuntimeError as err:
        raise SystemExit(str(err)) from None


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", type=Path, help="checkout A (the baseline)")
    p.add_argument("b", type=Path, help="checkout B")
    p.add_argument("--systems", nargs="+", default=["acrobot", "cart3pole", "pendulum"])
    p.add_argument("--models", nargs="+", default=["lnn", "dlnn", "dnn"])
    p.add_argument("--dtypes", nargs="+", default=["float64", "float32"])
    args = p.parse_args()
    cases = [(s, m, d) for s in args.systems for m in args.models for d in args.dtypes]
    A, B = run_side(args.a.resolve(), cases), run_side(args.b.resolve(), cases)
    print(f"A = {args.a.resolve()}\nB = {args.b.resolve()}\n")
    print("| system | model | dtype | outputs | digests compared |")
    print("|---|---|---|---|---|")
    bad = 0
    for key in A:
        diff = [k for k in A[key] if A[key][k] != B[key].get(k)]
        bad += bool(diff)
        verdict = "identical" if not diff else "DIFFERENT: " + ", ".join(diff)
        print(f"| {' | '.join(key.split())} | {verdict} | {len(A[key])} |")
    print(f"\n{len(A) - bad} of {len(A)} cases identical")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
