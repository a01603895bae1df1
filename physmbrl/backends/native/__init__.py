"""The native backend: the agent's learning steps on the C++ kernel, the same numbers faster.

Per batch (the first of each learning call, before the optimiser's state exists, and wherever
a chunk kernel does not apply) it runs the agent's step with the fast parts: the models' L1
gradients in closed form in one kernel call (the LNN's whole step and its adjoint, a ReLU MLP's
``mlp_l1_backward``), the imagined rollout as one autograd node, the heads of behaviour learning
(rewards, values, lambda-returns, both losses and their adjoint) in the kernel, the lean fused
AdamW.  Then whole chunks of batches in one call each (``*_model_learning``,
``*_behaviour_learning``): no Python between batches.  The tests compare every part with the
torch backend (:mod:`physmbrl.backends.torch`) and the paper's losses of the agent.

Layout.  The kernel is one extension module compiled from one translation unit,
``kernel.cpp``, which includes its headers in dependency order, grouped by what they compute:

- ``csrc/infra/``: BLAS calls, the per-call workspace, row-chunk threads, SIMD elementwise
  functions, checked tensor inputs and dense layers;
- ``csrc/lnn/``: the LNN's layout (``config.h``), its acceleration and adjoint, the DLNN's
  dissipation torque, the LNN's RK2 step in observation space;
- ``csrc/networks/``: ReLU MLPs, the tanh-Gaussian actor, the DNN's step;
- ``csrc/learning/``: the imagined rollout and its adjoint, the tensor-level calls, model
  learning with AdamW, the behaviour heads (lambda-returns, losses), behaviour learning.

The LNN-specific headers stay here rather than beside :mod:`physmbrl.models.lnn` because the
build compiles one tree into one module (the rollouts and learning loops call the LNN step
inline); their folder says what they compute.  Python: :mod:`.build` (build and load),
:mod:`.nodes` (autograd nodes, direct calls, the LNN's kernel handle), :mod:`.accelerator` (the
LNN's forward on the kernel, installed on the model), :mod:`.dynamics` (the kernel's calls for
each dynamics model), :mod:`.adamw`, and this module (the backend object:
the glue that binds the agent's networks and optimisers to the kernel's calls).
"""

from __future__ import annotations

import torch

from ...models.mlp import is_relu_mlp
from .. import accelerate
from ..torch import BEHAVIOUR_ERRORS, empty_results, one_batch
from . import dynamics
from .adamw import lean_adamw_applies, lean_adamw_step
from .build import load_extension
from .nodes import mlp_l1_backward


def _finite(norm: torch.Tensor) -> bool:
    return bool(torch.isfinite(norm))


class NativeBackend:
    """The agent's learning steps on the native kernel.

    Switches (all True; False gives the plain per-batch path of that part, the same numbers):
    ``model_chunks`` / ``behaviour_chunks`` (chunks of batches in one kernel call), ``heads``
    (the heads of a per-batch behaviour step in the kernel), ``direct`` (the dynamics model's
    gradient and rollout called directly in the kernel, not through autograd).
    """

    name = "native"

    def __init__(self, agent):
        self.agent = agent
        self.ext = load_extension(required=True)
        accelerate(agent.dynamics, "native")  # the model's own forward on the kernel too (an LNN's)
        self.model_chunks = self.behaviour_chunks = self.heads = self.direct = True
        self.fast_reward = is_relu_mlp(agent.reward_model.net)  # closed-form reward gradient
        self.lean = lean_adamw_applies(agent.model_opt) and lean_adamw_applies(agent.behaviour_opt)
        self._heads = None  # (kernel or None, reward, critic, target parameters), decided on first use

    # -- the dynamics model's kernels (.dynamics) ----------------------------------------
    def _lnn(self):
        return dynamics.lnn_kernel(self.agent.dynamics, self.direct)

    def dynamics_l1(self, o, a, o1):
        """The dynamics model's mean L1 loss, its gradients written into ``.grad``."""
        return dynamics.l1_loss_backward(self.agent.dynamics, o, a, o1, self.direct)

    def imagine(self, s0, eps):
        """The agent's imagined rollout (states, log pi), as one kernel node where it applies (with
        bounded_speeds, the agent's own torch rollout: the node has no clamp)."""
        if self.agent.cfg.bounded_speeds:
            return self.agent.imagine(s0, eps)
        return dynamics.imagine(self.agent.dynamics, self.agent.actor, s0, eps, self.direct)

    def dynamics_learning_kernel(self):
        return dynamics.learning_kernel(self.agent.dynamics, self.direct)

    def dynamics_behaviour_kernel(self):
        return dynamics.behaviour_kernel(self.agent.dynamics, self.agent.actor, self.direct)

    # -- model learning ------------------------------------------------------------------
    def model_step(self, o, a, r, o1):
        """:meth:`MBRLAgent.model_step` with the closed-form gradients and the lean AdamW."""
        ag = self.agent
        fd, fr = ag.flat["dynamics"], ag.flat["reward_model"]
        dyn_loss = self.dynamics_l1(o, a, o1)
        if self.fast_reward:
            rew_loss = mlp_l1_backward(ag.reward_model.net, o1, r.unsqueeze(-1))
        else:
            fr.zero_grad()
            rew_loss = (ag.reward_model(o1) - r).abs().mean()
            rew_loss.backward()
            rew_loss = rew_loss.detach()
        n_dyn = fd.clip_grad_norm_(ag.cfg.grad_clip)
        n_rew = fr.clip_grad_norm_(ag.cfg.grad_clip)
        ok = _finite(n_dyn + n_rew + dyn_loss + rew_loss)  # skip a non-finite batch
        if ok:
            lean_adamw_step(ag.model_opt) if self.lean else ag.model_opt.step()
        return dyn_loss, rew_loss, ok

    def model_kernel(self):
        """``f(O, A, R, O1) -> (losses (k, 2), ok (k))``: k model batches end to end in the kernel,
        what :meth:`model_step` does for each; or None (no optimiser state yet, a model without
        one, ``model_chunks`` off)."""
        ag = self.agent
        if not (self.lean and self.fast_reward and self.model_chunks):
            return None
        fd, fr = ag.flat["dynamics"], ag.flat["reward_model"]
        state = [ag.model_opt.state.get(f.param) for f in (fd, fr)]
        if not all(state):
            return None
        kernel = self.dynamics_learning_kernel()
        if kernel is None:
            return None
        g = ag.model_opt.param_groups[0]
        hyper = [g["lr"], *g["betas"], g["eps"], g["weight_decay"], ag.cfg.grad_clip]
        rparams = list(ag.reward_model.net.parameters())
        opt = [[f.param.detach(), f.param.grad, st["exp_avg"], st["exp_avg_sq"]] for f, st in zip((fd, fr), state)]

        def run(O, A, R, O1):
            return kernel(rparams, [p.grad for p in rparams], O, A, R, O1, *opt, state[0]["step"],
                          state[1]["step"], hyper)
        return run

    def model_learning(self):
        """``run(O, A, R, O1) -> (losses (k, 2), ok (k,))`` for the chunks of one ``learn_model``:
        per batch until the chunk kernel applies (it is asked once more after the first batch,
        whose step creates the optimiser's state), then the rest of each chunk in one call."""
        return self._runner(self.model_step, self.model_kernel, ())

    # -- behaviour learning --------------------------------------------------------------
    def heads_kernel(self):
        """The extension if :meth:`behaviour_step` may run its heads there, else None: ``heads``
        on, ReLU-MLP reward model and critics on the CPU."""
        if not self.heads:
            return None
        if self._heads is None:
            ag = self.agent
            nets = (ag.reward_model.net, ag.critic.net, ag.critic_target.net)
            ok = all(is_relu_mlp(n) for n in nets) and all(p.is_cpu for n in nets for p in n.parameters())
            self._heads = (self.ext if ok else None, *[list(n.parameters()) for n in nets])
        return self._heads[0]

    def _bounds(self) -> list[float]:
        """The kernel's ``bounds``: [] (unbounded, the paper's) or the agent's ``return_bounds()``."""
        ag = self.agent
        return list(ag.return_bounds()) if ag.cfg.bounded_returns else []

    def _state_bounds(self) -> tuple[list[float], list[float]]:
        """The kernel's ``state_lo, state_hi``: empty (the paper's rollout) or ``state_bounds()``."""
        ag = self.agent
        return ag.state_bounds() if ag.cfg.bounded_speeds else ([], [])

    def heads_backward(self, s0, eps):
        """(critic loss, actor loss) of one behaviour batch: the heads in the kernel (the critic's
        gradients written), the actor's gradients accumulated by the rollout's backward."""
        cfg = self.agent.cfg
        ext, rparams, cparams, tparams = self._heads
        S, logp = self.imagine(s0, eps)
        losses, gS, glogp = ext.behaviour_heads(S.detach(), logp.detach(), rparams, cparams,
                                                [p.grad for p in cparams], tparams, cfg.gamma, cfg.lam,
                                                cfg.entropy_weight, cfg.critic_huber, self._bounds())
        torch.autograd.backward((S, logp), (gS, glogp))
        return losses[0], losses[1]

    def behaviour_step(self, s0, eps):
        """:meth:`MBRLAgent.behaviour_step` with the kernel's rollout and heads and the lean AdamW."""
        ag = self.agent
        fa, fc = ag.flat["actor"], ag.flat["critic"]
        ext = self.heads_kernel()
        fa.zero_grad()
        if ext is not None:
            critic_loss, actor_loss = self.heads_backward(s0, eps)
        else:
            critic_loss, actor_loss = ag.behaviour_losses(*self.imagine(s0, eps))
            fc.zero_grad()
            (critic_loss + actor_loss).backward()
        n_act = fa.clip_grad_norm_(ag.cfg.grad_clip)
        n_cri = fc.clip_grad_norm_(ag.cfg.grad_clip)
        ok = _finite(n_act + n_cri + actor_loss.detach() + critic_loss.detach())
        if ok:
            lean_adamw_step(ag.behaviour_opt) if self.lean else ag.behaviour_opt.step()
            ag.count_behaviour_update()
        return critic_loss.detach(), actor_loss.detach(), ok

    def behaviour_kernel(self):
        """``f(S0 (k, B, obs), EPS (k, T, B, m)) -> (losses (k, 2), ok (k))``: k behaviour batches
        end to end in the kernel (rollout, heads, adjoint, clipping, skip check, AdamW, target
        copy; it advances ``agent.critic_updates``), what :meth:`behaviour_step` does for each;
        or None (``behaviour_chunks`` off, no heads kernel, no optimiser state yet, a model or
        actor without a rollout kernel)."""
        ag = self.agent
        if not (self.behaviour_chunks and self.lean) or self.heads_kernel() is None:
            return None
        fa, fc = ag.flat["actor"], ag.flat["critic"]
        state = [ag.behaviour_opt.state.get(f.param) for f in (fa, fc)]
        if not all(state):
            return None
        kernel = self.dynamics_behaviour_kernel()
        if kernel is None:
            return None
        cfg = ag.cfg
        g = ag.behaviour_opt.param_groups[0]
        hyper = [g["lr"], *g["betas"], g["eps"], g["weight_decay"], cfg.grad_clip]
        _, rparams, cparams, tparams = self._heads
        aparams = list(ag.actor.net.parameters())
        opt = [[f.param.detach(), f.param.grad, st["exp_avg"], st["exp_avg_sq"]] for f, st in zip((fa, fc), state)]

        def run(S0, EPS):
            losses, ok, ag.critic_updates = kernel(
                aparams, [p.grad for p in aparams], opt[0], state[0]["step"], cparams, [p.grad for p in cparams],
                opt[1], state[1]["step"], tparams, rparams, S0, EPS, hyper, cfg.gamma, cfg.lam, cfg.entropy_weight,
                ag.actor.log_std_min, ag.actor.log_std_max, ag.critic_updates, cfg.target_update_every,
                cfg.critic_huber, self._bounds(), *self._state_bounds())
            return losses, ok
        return run

    def behaviour_learning(self):
        """``run(S0, EPS) -> (losses (k, 2), ok (k,))`` for the chunks of one ``learn_behaviour``,
        as :meth:`model_learning`; a per-batch step that raises (e.g. a singular LNN mass matrix)
        counts as a skipped batch."""
        return self._runner(self.behaviour_step, self.behaviour_kernel, BEHAVIOUR_ERRORS)

    def _runner(self, step, kernel_of, catch):
        kernel = kernel_of()
        retry = kernel is None  # once more after the first step (which creates the optimiser's state)

        def run(*chunk):
            nonlocal kernel, retry
            k = len(chunk[0])
            losses, ok = empty_results(k, self.agent.dtype)
            i = 0
            while i < k and kernel is None:  # per batch
                one_batch(step, tuple(x[i] for x in chunk), losses, ok, i, catch)
                i += 1
                if retry:
                    kernel, retry = kernel_of(), False
            if i < k:
                losses[i:], ok[i:] = kernel(*(x[i:] for x in chunk))
            return losses, ok
        return run
