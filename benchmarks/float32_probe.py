"""Same parameters, same batch, two arithmetics: does float32 lose what float64 keeps?

Loads a float32 MBRL checkpoint, runs the next episode's model learning in float32 (as the
run did), then behaviour batches: the float32 agent learns as the run does, and before each
batch a float64 twin receives the float32 agent's exact parameters and evaluates the same
batch (same start states, same noise, drawn in float64 and rounded for float32).  Batches
where float32 skips or explodes while float64 stays finite and small are precision losses.

Used on the float32-evidence run acrobot LNN seed 1 (its blow-ups from episode 7 on), recreated
to episode 6 by the run's own command with ``--episodes 6`` (runs are deterministic):

    .venv/bin/physmbrl train acrobot --model lnn --seed 1 --dtype float32 --episodes 6 --threads 1 \
        --no-progress --out runs/diag_acro32_s1
    .venv/bin/python benchmarks/float32_probe.py runs/diag_acro32_s1 --out probe.csv
"""
import argparse
import csv
import json
import math
import statistics
import time

import torch

from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig
from physmbrl.runs.checkpoint import read_checkpoint

torch.set_num_threads(1)

p = argparse.ArgumentParser()
p.add_argument("run"); p.add_argument("--batches", type=int, default=1000); p.add_argument("--out", default=None)
a = p.parse_args()
ck = read_checkpoint(f"{a.run}/checkpoint.pt")
cfg = MBRLConfig.from_dict(ck["config"])
ag32 = MBRLAgent(cfg); ag32.load_state_dict(ck)
t0 = time.time(); m = ag32.learn_model(); print("model learning", m, f"{time.time()-t0:.0f}s", flush=True)
cfg64 = MBRLConfig.from_dict({**ck["config"], "dtype": "float64"})
ag64 = MBRLAgent(cfg64, system=ag32.system)
NETS = ("dynamics", "reward_model", "actor", "critic", "critic_target")
def sync():
    with torch.no_grad():
        for name in NETS:
            for p64, p32 in zip(getattr(ag64, name).parameters(), getattr(ag32, name).parameters()):
                p64.copy_(p32)
for ag in (ag32, ag64):
    ag.dynamics.requires_grad_(False); ag.reward_model.requires_grad_(False)
def steps(ag):
    """The per-batch steps the run takes: its native backend's where the kernel builds, else the agent's."""
    return ag.backend if ag.backend.name == "native" else ag
gen = torch.Generator().manual_seed(1234)
B, T, mdim = cfg.behaviour_batch_size, cfg.horizon, ag32.action_dim
rows = []
def stats(ag, s0, eps):
    with torch.no_grad():
        S, logp = steps(ag).imagine(s0, eps)
    return float(S.abs().max()), float(logp.abs().max()), bool(torch.isfinite(S).all())
for i in range(a.batches):
    idx = torch.randint(len(ag32.replay), (B,), generator=gen)
    s0_64 = ag32.replay.obs[idx].to(torch.float64)
    eps64 = torch.randn(T, B, mdim, generator=gen, dtype=torch.float64)
    sync()
    try:
        with torch.no_grad():
            c64, l64 = ag64.behaviour_losses(*steps(ag64).imagine(s0_64, eps64))
        c64, l64 = float(c64), float(l64)
    except (RuntimeError, FloatingPointError):
        c64 = l64 = float("nan")
    smax64, lpmax64, fin64 = stats(ag64, s0_64, eps64)
    s0_32, eps32 = s0_64.float(), eps64.float()
    smax32, lpmax32, fin32 = stats(ag32, s0_32, eps32)
    try:
        c32, l32, ok = steps(ag32).behaviour_step(s0_32, eps32)
        c32, l32 = float(c32), float(l32)
    except (RuntimeError, FloatingPointError):
        c32 = l32 = float("nan"); ok = False
    rows.append(dict(batch=i, ok32=bool(ok), critic32=c32, actor32=l32, critic64=c64, actor64=l64,
                     smax32=smax32, smax64=smax64, logpmax32=lpmax32, logpmax64=lpmax64))
    r = rows[-1]
    if (not ok) or abs(l32) > 1e4 or abs(c32) > 1e4 or abs(l64) > 1e4 or i % 100 == 0:
        print(json.dumps(r), flush=True)
if a.out:
    with open(a.out, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def bad(r, k):
    return not math.isfinite(r[k]) or abs(r[k]) > 1e4


bad32 = [r for r in rows if not r["ok32"] or bad(r, "actor32") or bad(r, "critic32")]
bad64 = [r for r in rows if bad(r, "actor64") or bad(r, "critic64")]
sane = [abs(r["actor32"] - r["actor64"]) / abs(r["actor64"]) for r in rows if r not in bad64 and r not in bad32]
print(f"{len(rows)} batches: float32 exploded or skipped {len(bad32)} (skipped {sum(not r['ok32'] for r in rows)}); "
      f"float64 at the same parameters exploded on {len(bad64)}, "
      f"{sum(r in bad64 for r in bad32)} of them the same batches; "
      f"actor loss float32 vs float64 on the others: median relative difference {statistics.median(sane):.1e}, "
      f"max {max(sane):.1e}")
