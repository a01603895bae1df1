"""Time the LNN dynamics model at the paper's hyperparameters (batch 64, float64, 1 thread).

Two workloads, each for the native kernel (the fast path in C++,
``physmbrl/backends/native/kernel.cpp``, installed by ``physmbrl.backends.accelerate``; what the
agent's default backend runs), the fast path in pure torch (closed-form forward-mode
derivatives, hand-written backward; the model as built), a
paper-style path (reverse-mode ``jacrev`` Jacobians, as the
paper's published code) and the generic path (``torch.func.jvp`` on the same networks),
measured in the same run:

- model batch: forward + L1 loss + backward + AdamW step (what the agent does 1e4 times
  per episode);
- rollout: a 16-step imagined rollout through the LNN alone, forward + backward, with the
  model's parameters frozen (as in behaviour learning) and the actions produced from the
  observations by a small tanh-linear "actor", so the gradient flows through the whole
  imagined trajectory (a proxy for the LNN's share of one behaviour batch, done 1e3 times).

Each path's model batch is also given as a ratio to the paper-style path measured in the same
run ("vs paper-style"); the comparison with the paper's *published* code itself, run beside
physmbrl from a checkout of it, is ``benchmarks/bench_vs_paper.py``.  Times are medians over
repetitions of wall-clock time and of this thread's CPU time (the CPU time is the steadier
number on a shared machine).

    .venv/bin/python benchmarks/bench_lnn.py [--systems acrobot cart3pole] [--reps 200]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from physmbrl.physics.system import System, resolve_urdf  # noqa: E402
from physmbrl.backends import accelerate  # noqa: E402
from physmbrl.models.lnn import LNN  # noqa: E402

B, T = 64, 16


class PaperStyleLNN(LNN):
    """The same networks, differentiated the way the paper's published code does it.

    Reverse-mode Jacobians (``torch.func.jacrev``) of the batch-summed L(q) (n x n) and of
    the summed V(q) with respect to the batch of q, the Coriolis term by einsum over
    dM/dq, and M^{-1} by ``torch.cholesky_inverse``: a same-machine, same-run stand-in for
    the paper's baseline numbers.
    """

    def acceleration(self, q, v, tau):
        dL, L = torch.func.jacrev(lambda qq: (lambda L_: (L_.sum(0), L_))(self.cholesky_factor(qq)),
                                  has_aux=True)(q)                  # dL: (n, n, B, n)
        dL = dL.permute(2, 3, 0, 1)                                # [b, k, i, j] = dL_ij/dq_k
        t1 = torch.einsum("bkij,blj->bkil", dL, L)                 # (dL_k L^T)_il
        dM = t1 + t1.transpose(2, 3)                               # [b, k, i, j] = dM_ij/dq_k
        Cv = torch.einsum("bkij,bk,bj->bi", dM, v, v) - 0.5 * torch.einsum("bkij,bi,bj->bk", dM, v, v)
        dV = torch.func.jacrev(lambda qq: self.potential(qq).sum())(q)
        Minv = torch.cholesky_inverse(L)
        return (Minv @ (tau - Cv - dV).unsqueeze(2)).squeeze(2)

    def step(self, q, v, tau):
        h, al = self.dt, 2.0 / 3.0
        a1 = self.acceleration(q, v, tau)
        v2 = v + al * h * a1
        a2 = self.acceleration(q + al * h * v, v2, tau)
        return q + h * (0.25 * v + 0.75 * v2), v + h * (0.25 * a1 + 0.75 * a2)


def timeit(fn, reps: int, warmup: int = 3) -> tuple[float, float]:
    """Median wall and thread-CPU time of fn() in milliseconds."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    return 1e3 * statistics.median(wall), 1e3 * statistics.median(cpu)


def workloads(model: torch.nn.Module, system: System, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    obs_dim = model.obs_dim
    m = system.n_actuators
    obs = torch.randn(B, obs_dim, generator=g, dtype=torch.float64)
    obs[:, model.n_p:model.n_in] = 0.0
    obs[:, model.n_p:model.n_in:2] = 1.0  # angle 0: valid (cos, sin) pairs
    act = torch.rand(B, m, generator=g, dtype=torch.float64) * 2 - 1
    target = obs + 0.01 * torch.randn(B, obs_dim, generator=g, dtype=torch.float64)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-4)
    actor = torch.nn.Linear(obs_dim, m, dtype=torch.float64)

    def model_batch():
        loss = (model(obs, act) - target).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    def rollout():
        model.requires_grad_(False)
        o, total = obs, 0.0
        for _ in range(T):
            o = model(o, torch.tanh(actor(o)))
            total = total + o.square().sum()
        actor.zero_grad()
        total.backward()
        model.requires_grad_(True)

    return model_batch, rollout


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--systems", nargs="+", default=["acrobot", "cart3pole"])
    ap.add_argument("--reps", type=int, default=200, help="repetitions of a model batch (fast path)")
    ap.add_argument("--generic-reps", type=int, default=10)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, batch {B}, horizon {T}, float64")
    print(f"{'system':<10} {'path':<9} {'model batch ms (wall/cpu)':>26} {'vs paper-style':>14} "
          f"{'rollout16 ms (wall/cpu)':>24} {'LNN part of episode s':>22}")
    for name in args.systems:
        system = System(resolve_urdf(name))
        paths = [("native", dict(derivatives="fast"), args.reps),
                 ("fast", dict(derivatives="fast"), args.reps),
                 ("paper", dict(derivatives="generic"), args.generic_reps),
                 ("generic", dict(derivatives="generic"), args.generic_reps)]
        rows = []
        for label, kw, reps in paths:
            torch.manual_seed(0)
            model = (PaperStyleLNN if label == "paper" else LNN)(system, **kw)
            if label == "native":
                accelerate(model, "native", required=True)
            mb, ro = workloads(model, system)
            mw, mc = timeit(mb, reps)
            rw, rc = timeit(ro, max(3, reps // 16), warmup=1)
            rows.append((label, mw, mc, rw, rc))
        paper_mc = next(mc for label, _, mc, _, _ in rows if label == "paper")
        for label, mw, mc, rw, rc in rows:
            episode = (1e4 * mc + 1e3 * rc) / 1e3
            print(f"{name:<10} {label:<9} {mw:>12.2f} / {mc:>10.2f} {paper_mc / mc:>13.1f}x "
                  f"{rw:>11.1f} / {rc:>10.1f} {episode:>22.1f}")
    print("episode estimate = 1e4 model batches + 1e3 LNN rollouts (CPU times); vs paper-style = the "
          "paper-style path's model batch (same run) / this path's; against the paper's published "
          "code: benchmarks/bench_vs_paper.py")


if __name__ == "__main__":
    main()
