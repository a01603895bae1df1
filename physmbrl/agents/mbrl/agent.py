"""The MBRL agent: networks, optimisers, replay and counters of one run, and its learning steps.

The agent holds a dynamics model through the interface of
:class:`physmbrl.models.base.DynamicsModel` (``predict``, ``l1_loss_backward``,
``imagine``) and never asks which model it is: the DNN's closed-form gradients and the
LNN's native kernels live in the models.

Why it is organised for speed: at batch 64 the costs are per-op overhead and Python in the
loop (model learning) and the matrix products of the 256-wide actor and critic (behaviour
learning).  So indices for many batches are drawn at once from the preallocated replay; each
network's parameters live in one flat buffer (:mod:`.optim`); rewards and values of a whole
rollout are evaluated in one call after it; the lambda-return is one (T x T) matrix product;
one backward pass serves actor and critic; losses go into preallocated tensors; the
finiteness check is one ``bool`` per batch (free on a CPU, which has no device to wait for).

Gradient routing in behaviour learning.  One backward pass of ``critic_loss + actor_loss``
gives each network exactly the gradient of its own loss, because

* the critic loss is evaluated on *detached* imagined states (the paper backpropagates it with
  ``inputs=critic.parameters()``: same gradient for the critic, none for the actor);
* the actor loss depends on the critic only through the *target* critic, whose parameters,
  like the dynamics and reward models', do not require gradients during behaviour learning.
"""

from __future__ import annotations

import copy
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ...models import make_dynamics_model, make_reward_model, observation_dim
from ...models.mlp import is_relu_mlp, relu_mlp_l1_backward
from .config import CHECKPOINT_FORMAT, MBRLConfig
from .networks import Actor, Critic, lambda_returns
from .optim import FlatParams, lean_adamw_applies, lean_adamw_step
from .replay import ReplayBuffer


EPISODE_MODES = ("random", "explore", "eval")


def seed_for(seed: int, kind: int, episode: int) -> int:
    """Independent, reproducible numpy/env seed per (run seed, purpose, episode)."""
    return int(np.random.SeedSequence([int(seed), int(kind), int(episode)]).generate_state(1)[0])


def _unused_parameters(module: nn.Module, inputs) -> set[str]:
    """Names of the parameters that receive no gradient from ``module(*inputs)`` (on a copy)."""
    probe = copy.deepcopy(module)
    with torch.enable_grad():
        probe(*inputs).square().sum().backward()
    return {name for name, p in probe.named_parameters() if p.grad is None}


def _params_finite(norm: torch.Tensor) -> bool:
    return bool(torch.isfinite(norm))


class MBRLAgent:
    """Networks, optimisers, replay and counters of one MBRL run, and its learning steps."""

    def __init__(self, config: MBRLConfig, system=None):
        from ...env import PhysmbrlEnv
        from ...perf import tune_malloc
        from ...system import load_system
        from ...tasks import SwingUpTask

        config.validate()
        tune_malloc()  # large activations stay on the heap: no page faults per batch (physmbrl.perf)
        self.cfg = cfg = config
        self.dtype = getattr(torch, cfg.dtype)
        self.system = system if system is not None else load_system(cfg.urdf, dt=cfg.dt)
        self.task = SwingUpTask(self.system, episode_length=cfg.episode_length)
        self.env = PhysmbrlEnv(self.system, task=self.task)
        self.obs_dim = observation_dim(self.system)
        self.action_dim = self.system.n_actuators
        if self.action_dim == 0:
            raise ValueError(f"{self.system.name}: the system has no actuated joint; nothing to learn")

        torch.manual_seed(cfg.seed)
        self.gen = torch.Generator().manual_seed(cfg.seed)
        dt = self.dtype
        self.dynamics = make_dynamics_model(cfg.model, self.system, hidden=cfg.model_hidden, dtype=dt)
        self.reward_model = make_reward_model(self.system, hidden=cfg.reward_hidden, dtype=dt)
        self.actor = Actor(self.obs_dim, self.action_dim, cfg.actor_hidden, dt, cfg.log_std_min, cfg.log_std_max)
        self.critic = Critic(self.obs_dim, cfg.critic_hidden, dt)
        self.critic_target = copy.deepcopy(self.critic)
        self.critic_target.requires_grad_(False)

        unused = {"dynamics": _unused_parameters(self.dynamics, self._probe_batch()),
                  "reward_model": set(), "actor": set(), "critic": set()}
        self.flat = {name: FlatParams(getattr(self, name), unused[name])
                     for name in ("dynamics", "reward_model", "actor", "critic")}
        opt = dict(lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)  # fused: ~3x cheaper step than foreach
        # One AdamW per learning step with one parameter (group) per network: the same update
        # as one AdamW per network over its separate tensors.
        self.model_opt = torch.optim.AdamW(
            [{"params": [self.flat[k].param]} for k in ("dynamics", "reward_model")], **opt)
        self.behaviour_opt = torch.optim.AdamW(
            [{"params": [self.flat[k].param]} for k in ("actor", "critic")], **opt)
        self._lean_opt = lean_adamw_applies(self.model_opt) and lean_adamw_applies(self.behaviour_opt)
        # Closed-form gradient of the reward model's L1 loss (see relu_mlp_l1_backward).
        self.fast_reward = is_relu_mlp(self.reward_model.net)
        # Model batches in chunks end to end in the native kernel where it applies
        # (native_model_learning); False: one model_step per batch (the same numbers).
        self.native_model = True
        # The heads of behaviour learning in the native kernel where it applies
        # (native_behaviour_heads); False: behaviour_losses and autograd (the same numbers).
        self.native_heads = True
        self._heads = None  # (kernel or None, reward, critic, target parameters), decided on first use
        # Behaviour batches in chunks end to end in the native kernel where it applies
        # (native_behaviour_learning); False: one behaviour_step per batch (the same numbers).
        self.native_behaviour = True

        self.replay = ReplayBuffer(cfg.replay_size, self.obs_dim, self.action_dim, dt)
        self.heldout = ReplayBuffer(cfg.heldout_size, self.obs_dim, self.action_dim, dt)
        self.episode = 0  # learning episodes completed
        self.env_steps = 0
        self.transitions_seen = 0  # counts every env transition (decides which are held out)
        self.critic_updates = 0  # applied behaviour updates (drives the target copy)
        self.skipped_model_total = 0
        self.skipped_behaviour_total = 0
        self.wall_time = 0.0  # seconds of training, summed over resumed sessions
        self.on_batches = None  # optional callback(n): n more batches done (progress bars)
        # The URDF the run is of (path as given, content hash, text): checkpoints carry it so
        # that a changed or moved file cannot silently change what a resumed or loaded run is.
        from ...runlog import sha256_text
        text = Path(self.system.path).read_text()
        self.urdf_provenance = {"urdf": str(self.system.path), "urdf_sha256": sha256_text(text), "urdf_text": text}

    def _probe_batch(self):
        """A few valid (obs, action) pairs, to find the dynamics parameters that get no gradient."""
        rng = np.random.default_rng(0)
        q = rng.uniform(-3, 3, (8, self.system.n))
        v = rng.uniform(-3, 3, (8, self.system.n))
        obs = torch.as_tensor(self.task.observation(q, v), dtype=self.dtype)
        act = torch.as_tensor(rng.uniform(-1, 1, (8, self.action_dim)), dtype=self.dtype)
        return obs, act

    # -- environment -------------------------------------------------------------------
    def _store(self, obs, act, rew, nxt) -> None:
        n = len(rew)
        pos = self.transitions_seen + np.arange(n)
        hold = (pos % self.cfg.heldout_every == self.cfg.heldout_every - 1) if self.cfg.heldout_every else np.zeros(n, bool)
        self.heldout.add(obs[hold], act[hold], rew[hold], nxt[hold])
        keep = ~hold
        self.replay.add(obs[keep], act[keep], rew[keep], nxt[keep])
        self.transitions_seen += n

    def run_episode(self, mode: str, episode_seed: int) -> tuple[float, dict]:
        """One environment episode.  mode: 'random' (uniform actions), 'explore' (stochastic
        actor, stored in the replay) or 'eval' (deterministic actor, not stored)."""
        if mode not in EPISODE_MODES:
            raise ValueError(f"unknown episode mode {mode!r}; choose from {', '.join(EPISODE_MODES)}")
        env, L = self.env, self.cfg.episode_length
        obs, _ = env.reset(seed=episode_seed)
        m = self.action_dim
        O = np.empty((L, self.obs_dim))
        A = np.empty((L, m))
        R = np.empty(L)
        N = np.empty((L, self.obs_dim))
        rng = np.random.default_rng(episode_seed)
        if mode == "random":
            actions = rng.uniform(-1.0, 1.0, (L, m))
        elif mode == "explore":
            noise = torch.randn(L, m, generator=self.gen, dtype=self.dtype)
        with torch.no_grad():
            for t in range(L):
                if mode == "random":
                    a = actions[t]
                else:
                    o = torch.as_tensor(obs, dtype=self.dtype).unsqueeze(0)
                    if mode == "explore":
                        a = self.actor.sample(o, noise[t:t + 1])[0][0].numpy()
                    else:
                        a = self.actor.deterministic(o)[0].numpy()
                    if not np.isfinite(a).all():
                        raise FloatingPointError(f"the actor produced a non-finite action at step {t}")
                nobs, r, _, _, _ = env.step(a.astype(np.float64))
                O[t], A[t], R[t], N[t] = obs, a, r, nobs
                obs = nobs
        if mode != "eval":
            self._store(O, A, R, N)
            self.env_steps += L
        return float(R.sum()), {"obs": O, "action": A, "reward": R, "next_obs": N}

    def collect_random(self) -> list[float]:
        return [self.run_episode("random", seed_for(self.cfg.seed, 0, k))[0]
                for k in range(self.cfg.random_episodes)]

    # -- model learning ----------------------------------------------------------------
    def model_step(self, o, a, r, o1):
        """One model batch: L1 dynamics loss + L1 reward loss, clip per network, AdamW."""
        fd, fr = self.flat["dynamics"], self.flat["reward_model"]
        dyn_loss = self.dynamics.l1_loss_backward(o, a, o1)
        if self.fast_reward:
            rew_loss = relu_mlp_l1_backward(self.reward_model.net, o1, r.unsqueeze(-1))
        else:
            fr.zero_grad()
            rew_loss = (self.reward_model(o1) - r).abs().mean()
            rew_loss.backward()
            rew_loss = rew_loss.detach()
        n_dyn = fd.clip_grad_norm_(self.cfg.grad_clip)
        n_rew = fr.clip_grad_norm_(self.cfg.grad_clip)
        ok = _params_finite(n_dyn + n_rew + dyn_loss + rew_loss)  # skip a non-finite batch
        if ok:
            lean_adamw_step(self.model_opt) if self._lean_opt else self.model_opt.step()
        return dyn_loss, rew_loss, ok

    def native_model_learning(self):
        """A function running k model batches end to end in the native kernel, or None.

        ``f(O, A, R, O1) -> (losses (k, 2), ok (k))`` does for each batch what
        :meth:`model_step` does (the tests compare the two), with no Python between batches.
        It needs the dynamics model's native learning kernel
        (:meth:`~physmbrl.models.base.DynamicsModel.native_learning_kernel`), a ReLU-MLP reward
        model, the lean AdamW and the optimiser's state (created by the first
        :meth:`model_step`).
        """
        if not (self._lean_opt and self.fast_reward and self.native_model):
            return None
        fd, fr = self.flat["dynamics"], self.flat["reward_model"]
        state = [self.model_opt.state.get(f.param) for f in (fd, fr)]
        if not all(state):
            return None
        kernel = self.dynamics.native_learning_kernel()
        if kernel is None:
            return None
        g = self.model_opt.param_groups[0]
        hyper = [g["lr"], *g["betas"], g["eps"], g["weight_decay"], self.cfg.grad_clip]
        rparams = list(self.reward_model.net.parameters())
        opt = [[f.param.detach(), f.param.grad, st["exp_avg"], st["exp_avg_sq"]] for f, st in zip((fd, fr), state)]

        def run(O, A, R, O1):
            return kernel(rparams, [p.grad for p in rparams], O, A, R, O1, *opt, state[0]["step"],
                          state[1]["step"], hyper)
        return run

    def learn_model(self, n_batches: int | None = None, chunk: int = 500) -> dict:
        cfg = self.cfg
        N = cfg.model_batches if n_batches is None else n_batches
        self.dynamics.requires_grad_(True)
        self.reward_model.requires_grad_(True)
        losses = torch.zeros(max(N, 1), 2, dtype=self.dtype)
        ok_mask = torch.zeros(max(N, 1), dtype=torch.bool)  # skipped batches stay out of the logged mean
        skipped = 0
        rb = self.replay
        native = self.native_model_learning()
        retry = native is None  # once more after the first step (which creates the optimiser's state)
        for start in range(0, N, chunk):
            k = min(chunk, N - start)
            idx = rb.sample_indices(k, cfg.model_batch_size, self.gen)
            O, A, R, O1 = rb.obs[idx], rb.action[idx], rb.reward[idx], rb.next_obs[idx]
            i = 0
            while i < k and native is None:  # per batch
                dl, rl, ok = self.model_step(O[i], A[i], R[i], O1[i])
                losses[start + i, 0] = dl
                losses[start + i, 1] = rl
                ok_mask[start + i] = ok
                skipped += not ok
                i += 1
                if retry:
                    native, retry = self.native_model_learning(), False
            if i < k:
                L, ok = native(O[i:], A[i:], R[i:], O1[i:])
                losses[start + i:start + k] = L
                ok_mask[start + i:start + k] = ok
                skipped += int((~ok).sum())
            if self.on_batches:
                self.on_batches(k)
        self.skipped_model_total += skipped
        good = losses[:N][ok_mask[:N]]
        mean = good.mean(0) if len(good) else torch.full((2,), float("nan"))
        return {"dynamics_loss": float(mean[0]), "reward_loss": float(mean[1]), "skipped_model_batches": skipped}

    # -- behaviour learning ------------------------------------------------------------
    def imagine(self, s0: torch.Tensor, eps: torch.Tensor):
        """Roll the actor and the learned dynamics for T = len(eps) steps from s0 (B, obs):
        states (T+1, B, obs) and log pi (T, B), both differentiable w.r.t. the actor."""
        return self.dynamics.imagine(self.actor, s0, eps)

    def behaviour_losses(self, s0: torch.Tensor, eps: torch.Tensor):
        """Critic and actor losses of one behaviour batch (the paper's equations)."""
        cfg = self.cfg
        S, logp = self.imagine(s0, eps)
        T, B = logp.shape
        flat_next = S[1:].reshape(T * B, -1)
        rewards = self.reward_model(flat_next).reshape(T, B)  # r_t = r(s_{t+1})
        next_values = self.critic_target(flat_next).reshape(T, B)  # V'(s_{t+1})
        v_lambda = lambda_returns(rewards, next_values, cfg.gamma, cfg.lam)
        values = self.critic(S[:-1].detach().reshape(T * B, -1)).reshape(T, B)
        critic_loss = 0.5 * (values - v_lambda.detach()).square().sum(0).mean()
        actor_loss = -(v_lambda - cfg.entropy_weight * logp).sum(0).mean()
        return critic_loss, actor_loss

    def native_behaviour_heads(self):
        """The native kernel if :meth:`behaviour_step` may run its heads there, else None.

        The heads are what follows the imagined rollout: the reward model, the target critic and
        the critic on the imagined states, the lambda-returns, both losses and their adjoint up
        to the rollout (the critic's gradients written, the states' and log pi's gradients
        handed to the rollout's backward).  The same numbers as :meth:`behaviour_losses` and
        autograd (the tests compare the two), without an autograd graph over the 1024-row
        products.  It needs ``native_heads``, ReLU-MLP reward model and critics, and the kernel.
        """
        if not self.native_heads:
            return None
        if self._heads is None:
            nets = (self.reward_model.net, self.critic.net, self.critic_target.net)
            ext = None
            if all(is_relu_mlp(n) for n in nets) and all(p.is_cpu for n in nets for p in n.parameters()):
                from ...models.lnn.native import load_lnn_extension
                ext = load_lnn_extension()
            self._heads = (ext, *[list(n.parameters()) for n in nets])
        return self._heads[0]

    def _native_heads_backward(self, ext, s0: torch.Tensor, eps: torch.Tensor):
        """(critic loss, actor loss) of one behaviour batch; the critic's gradients written by the
        kernel, the actor's accumulated by the rollout's backward."""
        cfg = self.cfg
        _, rparams, cparams, tparams = self._heads
        S, logp = self.imagine(s0, eps)
        losses, gS, glogp = ext.behaviour_heads(S.detach(), logp.detach(), rparams, cparams,
                                                [p.grad for p in cparams], tparams, cfg.gamma, cfg.lam,
                                                cfg.entropy_weight)
        torch.autograd.backward((S, logp), (gS, glogp))
        return losses[0], losses[1]

    def behaviour_step(self, s0: torch.Tensor, eps: torch.Tensor):
        fa, fc = self.flat["actor"], self.flat["critic"]
        ext = self.native_behaviour_heads()
        fa.zero_grad()
        if ext is not None:
            critic_loss, actor_loss = self._native_heads_backward(ext, s0, eps)
        else:
            critic_loss, actor_loss = self.behaviour_losses(s0, eps)
            fc.zero_grad()
            (critic_loss + actor_loss).backward()
        n_act = fa.clip_grad_norm_(self.cfg.grad_clip)
        n_cri = fc.clip_grad_norm_(self.cfg.grad_clip)
        ok = _params_finite(n_act + n_cri + actor_loss.detach() + critic_loss.detach())
        if ok:
            lean_adamw_step(self.behaviour_opt) if self._lean_opt else self.behaviour_opt.step()
            self.critic_updates += 1
            if self.critic_updates % self.cfg.target_update_every == 0:
                with torch.no_grad():
                    torch._foreach_copy_(list(self.critic_target.parameters()), list(self.critic.parameters()))
        return critic_loss.detach(), actor_loss.detach(), ok

    def native_behaviour_learning(self):
        """A function running k behaviour batches end to end in the native kernel, or None.

        ``f(S0 (k, B, obs), EPS (k, T, B, m)) -> (losses (k, 2), ok (k))`` does for each batch
        what :meth:`behaviour_step` does (the tests compare the two): the rollout, the heads, the
        adjoint, the clipping, the skip check, AdamW and the target copy, and it advances
        ``critic_updates``; no Python, tensor or autograd node between batches.  It needs
        ``native_behaviour``, the native heads (:meth:`native_behaviour_heads`), the lean AdamW,
        the optimiser's state (created by the first :meth:`behaviour_step`) and the frozen
        dynamics model's kernel (:meth:`~physmbrl.models.base.DynamicsModel.native_behaviour_kernel`).
        """
        if not (self.native_behaviour and self._lean_opt) or self.native_behaviour_heads() is None:
            return None
        fa, fc = self.flat["actor"], self.flat["critic"]
        state = [self.behaviour_opt.state.get(f.param) for f in (fa, fc)]
        if not all(state):
            return None
        kernel = self.dynamics.native_behaviour_kernel(self.actor)
        if kernel is None:
            return None
        cfg = self.cfg
        g = self.behaviour_opt.param_groups[0]
        hyper = [g["lr"], *g["betas"], g["eps"], g["weight_decay"], cfg.grad_clip]
        _, rparams, cparams, tparams = self._heads
        aparams = list(self.actor.net.parameters())
        opt = [[f.param.detach(), f.param.grad, st["exp_avg"], st["exp_avg_sq"]] for f, st in zip((fa, fc), state)]

        def run(S0, EPS):
            losses, ok, self.critic_updates = kernel(
                aparams, [p.grad for p in aparams], opt[0], state[0]["step"], cparams, [p.grad for p in cparams],
                opt[1], state[1]["step"], tparams, rparams, S0, EPS, hyper, cfg.gamma, cfg.lam, cfg.entropy_weight,
                self.actor.log_std_min, self.actor.log_std_max, self.critic_updates, cfg.target_update_every)
            return losses, ok
        return run

    def learn_behaviour(self, n_batches: int | None = None, chunk: int = 100) -> dict:
        cfg = self.cfg
        N = cfg.behaviour_batches if n_batches is None else n_batches
        # Only the actor and critic learn here; no gradient is even computed for the others.
        self.dynamics.requires_grad_(False)
        self.reward_model.requires_grad_(False)
        losses = torch.zeros(max(N, 1), 2, dtype=self.dtype)
        ok_mask = torch.zeros(max(N, 1), dtype=torch.bool)
        skipped = 0
        B, T, m = cfg.behaviour_batch_size, cfg.horizon, self.action_dim
        try:
            native = self.native_behaviour_learning()
            retry = native is None  # once more after the first step (which creates the optimiser's state)
            for start in range(0, N, chunk):
                k = min(chunk, N - start)
                idx = self.replay.sample_indices(k, B, self.gen)
                S0 = self.replay.obs[idx]
                EPS = torch.randn(k, T, B, m, generator=self.gen, dtype=self.dtype)
                i = 0
                while i < k and native is None:  # per batch
                    try:
                        cl, al, ok = self.behaviour_step(S0[i], EPS[i])
                    except (RuntimeError, FloatingPointError):  # e.g. a singular LNN mass matrix
                        cl = al = torch.tensor(float("nan"))
                        ok = False
                    losses[start + i, 0], losses[start + i, 1] = cl, al
                    ok_mask[start + i] = ok
                    skipped += not ok
                    i += 1
                    if retry:
                        native, retry = self.native_behaviour_learning(), False
                if i < k:
                    L, ok = native(S0[i:], EPS[i:])
                    losses[start + i:start + k] = L
                    ok_mask[start + i:start + k] = ok
                    skipped += int((~ok).sum())
                if self.on_batches:
                    self.on_batches(k)
        finally:
            self.dynamics.requires_grad_(True)
            self.reward_model.requires_grad_(True)
        self.skipped_behaviour_total += skipped
        good = losses[:N][ok_mask[:N]]
        mean = good.mean(0) if len(good) else torch.full((2,), float("nan"))
        return {"critic_loss": float(mean[0]), "actor_loss": float(mean[1]), "skipped_behaviour_batches": skipped}

    # -- evaluation of the models ------------------------------------------------------
    def heldout_errors(self) -> dict:
        """Mean L1 errors of the dynamics and reward models on the held-out transitions."""
        if len(self.heldout) == 0:
            return {"heldout_dynamics_error": float("nan"), "heldout_reward_error": float("nan")}
        h, n = self.heldout, self.heldout.size
        pred = self.dynamics.predict(h.obs[:n], h.action[:n])
        with torch.no_grad():
            r = self.reward_model(h.next_obs[:n])
        return {"heldout_dynamics_error": float((pred - h.next_obs[:n]).abs().mean()),
                "heldout_reward_error": float((r - h.reward[:n]).abs().mean())}

    # -- one learning episode ----------------------------------------------------------
    def train_episode(self) -> dict:
        t0 = time.perf_counter()
        cfg = self.cfg
        m = self.learn_model()
        t1 = time.perf_counter()
        b = self.learn_behaviour()
        t2 = time.perf_counter()
        ep_return, explored = self.run_episode("explore", seed_for(cfg.seed, 1, self.episode))
        speeds = self.exploration_speeds(explored)
        evals = [self.run_episode("eval", seed_for(cfg.seed, 2, self.episode * 1000 + k))[0]
                 for k in range(cfg.eval_episodes)]
        t3 = time.perf_counter()
        held = self.heldout_errors()
        self.episode += 1
        self.wall_time += time.perf_counter() - t0
        return {"episode": self.episode, "env_steps": self.env_steps,
                "eval_return": float(np.mean(evals)) if evals else float("nan"),
                "episode_return": ep_return, **m, **b, **held, **speeds,
                "critic_updates": self.critic_updates,
                "model_time": t1 - t0, "behaviour_time": t2 - t1, "env_time": t3 - t2,
                "wall_time": self.wall_time}

    def exploration_speeds(self, episode: dict) -> dict:
        """``max_speed``: the largest |joint velocity| of an episode's transitions;
        ``rk2_miss_share``: the share of them that one RK2 step of the exact dynamics at the
        system's dt cannot follow (:func:`physmbrl.analysis.trajectory_check.rk2_step_misses`).
        A policy that spins the links puts such transitions in the replay and the held-out set;
        an RK2 model (LNN, DLNN) cannot fit them without learning wrong dynamics, so its held-out
        error rises while they are there."""
        from ...analysis.trajectory_check import rk2_step_misses

        q, v = self.task.state_from_observation(episode["obs"])
        _, v_next = self.task.state_from_observation(episode["next_obs"])
        miss = rk2_step_misses(self.system, q, v, self.system.torques(episode["action"]), v_next)
        return {"max_speed": float(max(np.abs(v).max(), np.abs(v_next).max())),
                "rk2_miss_share": float(miss.mean())}

    # -- checkpoints -------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "format": CHECKPOINT_FORMAT, "kind": "mbrl", "config": self.cfg.to_dict(),
            **self.urdf_provenance,
            "dynamics": self.dynamics.state_dict(), "reward_model": self.reward_model.state_dict(),
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "model_opt": self.model_opt.state_dict(), "behaviour_opt": self.behaviour_opt.state_dict(),
            "replay": self.replay.state_dict(), "heldout": self.heldout.state_dict(),
            "rng": {"torch_generator": self.gen.get_state(), "torch_global": torch.get_rng_state(),
                    "numpy_global": _numpy_global_state()},
            "counters": {"episode": self.episode, "env_steps": self.env_steps,
                         "transitions_seen": self.transitions_seen, "critic_updates": self.critic_updates,
                         "skipped_model_total": self.skipped_model_total,
                         "skipped_behaviour_total": self.skipped_behaviour_total,
                         "wall_time": self.wall_time},
        }

    def load_state_dict(self, ck: dict, networks_only: bool = False) -> None:
        self.dynamics.load_state_dict(ck["dynamics"])
        self.reward_model.load_state_dict(ck["reward_model"])
        self.actor.load_state_dict(ck["actor"])
        self.critic.load_state_dict(ck["critic"])
        self.critic_target.load_state_dict(ck["critic_target"])
        self.replay.load_state_dict(ck["replay"])
        self.heldout.load_state_dict(ck["heldout"])
        if networks_only:
            return
        self.model_opt.load_state_dict(ck["model_opt"])
        self.behaviour_opt.load_state_dict(ck["behaviour_opt"])
        self.gen.set_state(ck["rng"]["torch_generator"])
        torch.set_rng_state(ck["rng"]["torch_global"])
        _set_numpy_global_state(ck["rng"]["numpy_global"])
        c = ck["counters"]
        self.episode, self.env_steps = int(c["episode"]), int(c["env_steps"])
        self.transitions_seen, self.critic_updates = int(c["transitions_seen"]), int(c["critic_updates"])
        self.skipped_model_total = int(c["skipped_model_total"])
        self.skipped_behaviour_total = int(c["skipped_behaviour_total"])
        self.wall_time = float(c["wall_time"])


def _numpy_global_state() -> dict:
    """numpy's legacy global RNG state as plain lists (physmbrl does not use it; saved anyway)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {"keys": torch.as_tensor(keys.astype(np.int64)), "pos": int(pos), "has_gauss": int(has_gauss),
            "cached": float(cached)}


def _set_numpy_global_state(d: dict) -> None:
    np.random.set_state(("MT19937", d["keys"].numpy().astype(np.uint32), d["pos"], d["has_gauss"], d["cached"]))
