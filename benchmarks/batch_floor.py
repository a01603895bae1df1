"""Where a batch's time goes: its matrix-product floor, its parts, and what is left.

For each batch kind (model batch, behaviour batch) of acrobot MBRL-DNN and MBRL-LNN at the
paper's hyperparameters, in float32 and float64, one torch thread, CPU time (best of repeats,
parts timed in the same process right after the whole):

* total: what training runs, per batch, on a fixed batch: for model batches a chunk of 200
  end to end in the native kernel (``agent.backend.model_kernel()``) where it applies, else
  the backend's ``model_step``; for behaviour batches a chunk of 10 end to end in the native
  kernel (``agent.backend.behaviour_kernel()``) where it applies, else ``behaviour_step``;
* native heads path (behaviour batches): the backend's ``behaviour_step``, one batch at a time
  from Python, its heads in the native kernel (``agent.backend.heads``);
* per-batch path (model batches): the backend's ``model_step``, one batch at a time from Python;
  autograd heads path (behaviour batches): ``behaviour_step`` with the heads (reward, critics,
  lambda-returns, losses) in torch ops and autograd (``agent.backend.heads = False``);
* parts, each timed alone on the same inputs:
  - model batch: the dynamics loss and its gradient (``backend.dynamics_l1``: the LNN's native
    kernel, the DNN's closed form), the reward loss and gradient (closed form), the gradient
    clipping and finiteness check, the AdamW step;
  - behaviour batch: the imagined rollout with its graph (``backend.imagine``: for the LNN its
    native kernel), rewards, values, lambda-returns and losses on it, the backward pass, the
    clipping and check, the AdamW step;
* floor: every matrix product the batch dispatches (``aten::mm``/``addmm``/``bmm``/``addmv``/
  ``mv``, recorded with their shapes by ``torch.profiler``, and those the native kernel calls on
  BLAS directly, recorded by the kernel), replayed back to back on random operands of the same
  shapes: the time no code around the products can go below;
* hot floor: the same products with their operands in cache (each distinct shape timed alone,
  times its count): a lower bound, where the replay floor charges every call cold operands;
* ops: how many ATen ops the batch dispatches, and how many host synchronisations
  (``aten::_local_scalar_dense``, i.e. ``.item()``/``bool(tensor)``) it makes;
* rest = the per-batch / autograd heads path - sum of parts (what the isolated parts do
  not explain: per-op dispatch between them, allocation, Python).

    .venv/bin/python benchmarks/batch_floor.py [--systems acrobot] [--models dnn lnn]
        [--dtypes float32 float64] [--repeats 5]

Never run it beside other work on the machine (it measures CPU time, but a shared core's
caches and frequency still move it).
"""

from __future__ import annotations

import argparse

import torch

from bench_mbrl import best_time  # same directory: best-of-repeats CPU time per call

PRODUCTS = {"aten::mm", "aten::addmm", "aten::bmm", "aten::addmv", "aten::mv", "aten::baddbmm"}


def record_products(fn) -> tuple[list[tuple[str, list]], int, int]:
    """(name, input shapes) of every matrix product ``fn`` dispatches, the number of ATen ops
    and the number of host synchronisations."""
    from torch.profiler import ProfilerActivity, profile

    from physmbrl.backends.native.build import load_extension as load_lnn_extension

    ext = load_lnn_extension()  # its products are BLAS calls, not ATen ops: it records them itself
    fn()
    if ext is not None:
        ext.record_products(True)
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        fn()
    kernel = ext.record_products(False) if ext is not None else []
    prods, n_ops, n_sync = [("aten::mm", [[M, K], [K, N]]) for M, N, K in kernel], 0, 0
    for ev in prof.events():
        if not ev.name.startswith("aten::"):
            continue
        n_ops += 1
        if ev.name == "aten::_local_scalar_dense":
            n_sync += 1
        if ev.name in PRODUCTS:
            prods.append((ev.name, [list(s) for s in ev.input_shapes]))
    return prods, n_ops, n_sync


def product_replay(prods, dtype):
    """A function that runs the recorded products back to back on random operands."""
    g = torch.Generator().manual_seed(0)
    calls = []
    for name, shapes in prods:
        t = [torch.randn(*s, generator=g, dtype=dtype) if s else None for s in shapes]
        if name == "aten::mm":
            calls.append((torch.mm, (t[0], t[1])))
        elif name == "aten::addmm":
            calls.append((torch.addmm, (t[0], t[1], t[2])))
        elif name == "aten::bmm":
            calls.append((torch.bmm, (t[0], t[1])))
        elif name == "aten::baddbmm":
            calls.append((torch.baddbmm, (t[0], t[1], t[2])))
        elif name == "aten::addmv":
            calls.append((torch.addmv, (t[0], t[1], t[2])))
        elif name == "aten::mv":
            calls.append((torch.mv, (t[0], t[1])))

    def run():
        for f, a in calls:
            f(*a)
    flops = 0
    for name, s in prods:
        if name in ("aten::mm",):
            flops += 2 * s[0][0] * s[0][1] * s[1][1]
        elif name == "aten::addmm":
            flops += 2 * s[1][0] * s[1][1] * s[2][1]
        elif name in ("aten::bmm",):
            flops += 2 * s[0][0] * s[0][1] * s[0][2] * s[1][2]
        elif name == "aten::baddbmm":
            flops += 2 * s[1][0] * s[1][1] * s[1][2] * s[2][2]
        elif name in ("aten::mv", "aten::addmv"):
            m = s[-2]
            flops += 2 * m[0] * m[1]
    return run, flops


def hot_floor(prods, dtype, repeats: int) -> float:
    """The products' time with their operands in cache: each distinct (product, shapes) timed
    alone on one set of operands, times how often the batch calls it.  A lower bound the
    replay floor is not: it gives every call its own operands, so its weights come from memory
    even where the batch reuses one weight matrix for many calls (the actor's 16 steps)."""
    from collections import Counter

    total = 0.0
    for (name, shapes), count in Counter((n, tuple(map(tuple, s))) for n, s in prods).items():
        run, _ = product_replay([(name, [list(x) for x in shapes])], dtype)
        total += count * best_time(run, 20, repeats)
    return total


def bench(system: str, model: str, dtype: str, repeats: int) -> dict:
    from physmbrl.agents.mbrl import MBRLAgent, MBRLConfig
    from physmbrl.backends.native.adamw import lean_adamw_step
    from physmbrl.backends.native.nodes import mlp_l1_backward

    ag = MBRLAgent(MBRLConfig(urdf=system, model=model, random_episodes=1, dtype=dtype))
    # The per-batch steps training runs: the native backend's where the kernel builds, else the
    # agent's plain-torch ones (then there is no chunk kernel and no native heads).
    native_backend = ag.backend.name == "native"
    steps = ag.backend if native_backend else ag
    dynamics_l1 = ag.backend.dynamics_l1 if native_backend else ag.dynamics.l1_loss_backward
    ag.collect_random()
    g = torch.Generator().manual_seed(0)
    idx = torch.randint(len(ag.replay), (64,), generator=g)
    o, a, r, o1 = ag.replay.obs[idx], ag.replay.action[idx], ag.replay.reward[idx], ag.replay.next_obs[idx]
    eps = torch.randn(16, 64, ag.action_dim, generator=g, dtype=ag.dtype)
    fd, fr, fa, fc = (ag.flat[k] for k in ("dynamics", "reward_model", "actor", "critic"))
    out = {}

    # -- model batch ---------------------------------------------------------------------
    ag.dynamics.requires_grad_(True)
    ag.reward_model.requires_grad_(True)
    step = lambda: steps.model_step(o, a, r, o1)  # noqa: E731
    for _ in range(3):  # the optimiser state exists, the kernel is loaded
        step()
    n = 200
    m = {"per-batch path": best_time(step, n, repeats),
         "dynamics loss+grad": best_time(lambda: dynamics_l1(o, a, o1), n, repeats),
         "reward loss+grad": best_time(lambda: mlp_l1_backward(ag.reward_model.net, o1, r.unsqueeze(-1)),
                                       n, repeats),
         "clip + check": best_time(lambda: bool(torch.isfinite(fd.clip_grad_norm_(1e9) + fr.clip_grad_norm_(1e9))),
                                   n, repeats),
         "AdamW": best_time(lambda: lean_adamw_step(ag.model_opt), n, repeats)}
    # What training runs: a chunk of batches end to end in the native kernel where it applies
    # (the backend's model_kernel), else the per-batch path; per batch.
    native = ag.backend.model_kernel() if native_backend else None
    m["total"] = m["per-batch path"]
    if native is not None:
        rep = [t.unsqueeze(0).expand(n, *t.shape).contiguous() for t in (o, a, r, o1)]
        m["total"] = best_time(lambda: native(*rep), 1, repeats) / n
    prods, m["ops"], m["syncs"] = record_products(step)
    run, m["floor flop"] = product_replay(prods, ag.dtype)
    m["floor"] = best_time(run, n, repeats)
    m["hot floor"] = hot_floor(prods, ag.dtype, repeats)
    m["products"] = len(prods)
    out["model"] = m

    # -- behaviour batch -----------------------------------------------------------------
    ag.dynamics.requires_grad_(False)
    ag.reward_model.requires_grad_(False)
    step = lambda: steps.behaviour_step(o, eps)  # noqa: E731
    for _ in range(3):
        step()

    def heads(S, logp):
        critic_loss, actor_loss = ag.behaviour_losses(S, logp)  # the paper's losses, in torch
        return critic_loss + actor_loss

    S, logp = steps.imagine(o, eps)

    def backward_only():
        loss = heads(*steps.imagine(o, eps))
        loss.backward()

    n = 10
    ag.backend.heads = False  # the parts below are those of the autograd path
    b = {"autograd heads path": best_time(step, n, repeats),
         "imagination (fwd)": best_time(lambda: steps.imagine(o, eps), n, repeats),
         "heads + losses (fwd)": best_time(lambda: heads(S.detach().requires_grad_(), logp.detach().requires_grad_()),
                                           n, repeats)}
    fwd_bwd = best_time(backward_only, n, repeats)
    b["backward"] = fwd_bwd - b["imagination (fwd)"] - b["heads + losses (fwd)"]
    b["clip + check"] = best_time(lambda: bool(torch.isfinite(fa.clip_grad_norm_(1e9) + fc.clip_grad_norm_(1e9))),
                                  n, repeats)
    b["AdamW"] = best_time(lambda: lean_adamw_step(ag.behaviour_opt), n, repeats)
    ag.backend.heads = True  # the per-batch path with the heads in the native kernel
    b["native heads path"] = best_time(step, n, repeats)
    # What training runs: a chunk of batches end to end in the native kernel where it applies
    # (the backend's behaviour_kernel), else the per-batch path; per batch.
    native = ag.backend.behaviour_kernel() if native_backend else None
    b["total"] = b["native heads path"]
    if native is not None:
        S0, E = (t.unsqueeze(0).expand(n, *t.shape).contiguous() for t in (o, eps))
        b["total"] = best_time(lambda: native(S0, E), 1, repeats) / n
    prods, b["ops"], b["syncs"] = record_products(step)
    run, b["floor flop"] = product_replay(prods, ag.dtype)
    b["floor"] = best_time(run, n, repeats)
    b["hot floor"] = hot_floor(prods, ag.dtype, repeats)
    b["products"] = len(prods)
    out["behaviour"] = b
    return out


PARTS = {"model": ["dynamics loss+grad", "reward loss+grad", "clip + check", "AdamW"],
         "behaviour": ["imagination (fwd)", "heads + losses (fwd)", "backward", "clip + check", "AdamW"]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--systems", nargs="+", default=["acrobot"])
    p.add_argument("--models", nargs="+", default=["dnn", "lnn"])
    p.add_argument("--dtypes", nargs="+", default=["float32", "float64"])
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    torch.set_num_threads(1)
    rows = []
    for system in args.systems:
        for model in args.models:
            for dtype in args.dtypes:
                rows.append(((system, model, dtype), bench(system, model, dtype, args.repeats)))
    for kind in ("model", "behaviour"):
        unit, scale = ("µs", 1e6) if kind == "model" else ("ms", 1e3)
        print(f"\n{kind} batch ({unit}, CPU time, 1 thread, best of {args.repeats})\n")
        lead = ["total", "per-batch path"] if kind == "model" else ["total", "native heads path", "autograd heads path"]
        cols = [*lead, *PARTS[kind], "rest", "floor", "total/floor", "hot floor", "total/hot floor", "products", "GFLOP/s at floor", "ops", "syncs"]
        print("| system | model | dtype | " + " | ".join(cols) + " |")
        print("|" + "---|" * (3 + len(cols)))
        for (system, model, dtype), res in rows:
            d = res[kind]
            rest = d[lead[-1]] - sum(d[k] for k in PARTS[kind])  # what the parts of the per-batch path leave
            vals = [*[f"{scale * d[k]:.1f}" for k in lead], *[f"{scale * d[k]:.1f}" for k in PARTS[kind]],
                    f"{scale * rest:.1f}",
                    f"{scale * d['floor']:.1f}", f"{d['total'] / d['floor']:.2f}",
                    f"{scale * d['hot floor']:.1f}", f"{d['total'] / d['hot floor']:.2f}", str(d["products"]),
                    f"{d['floor flop'] / d['floor'] / 1e9:.1f}", str(d["ops"]), str(d["syncs"])]
            print(f"| {system} | {model} | {dtype} | " + " | ".join(vals) + " |")


if __name__ == "__main__":
    main()
