"""The MBRL agent: the paper's Algorithm 1 in plain torch, and the state of one run.

::

    model learning      L_dyn = |f(s, a) - s'|_1,  L_rew = |r(s') - r|_1   (means over the batch)
                        clip each network's gradient norm, AdamW
    imagination         a_t, log pi_t = actor(s_t, eps_t);  s_{t+1} = f(s_t, a_t),  t < T
                        (with bounded_speeds, s_{t+1}'s velocities clamped to the replay's largest)
    lambda-returns      V^lambda_t from r_t = r(s_{t+1}) and the target critic V'(s_{t+1})
                        (with bounded_returns, r_t clamped to the replay's reward range and V' to
                        that range over 1 - gamma)
    critic loss         1/2 sum_t (V(s_t) - V^lambda_t)^2       (imagined states detached;
                        Huber with threshold delta instead, with critic_huber = delta > 0)
    actor loss          -sum_t (V^lambda_t - eta log pi_t)
                        one backward, clip per network, AdamW;
                        every target_update_every updates: V' <- V

Where they run is ``MBRLConfig.device``: networks, optimiser state and the batches of a learning
step live on it; the replay buffer, the random generator that samples it and the environment stay
on the CPU, and each chunk of batches is moved to the device at once (a no-op on the CPU, so a
CPU run does the same ops in the same order as before devices existed).

How fast the batches run is the backend's business (:mod:`physmbrl.backends`, chosen by
``MBRLConfig.backend``): the ``"torch"`` backend calls :meth:`MBRLAgent.model_step` and
:meth:`MBRLAgent.behaviour_step` below once per batch; the ``"native"`` one computes the same
numbers in compiled C++, whole chunks of batches per call (the tests compare the two).

Gradient routing in behaviour learning.  One backward pass of ``critic_loss + actor_loss``
gives each network exactly the gradient of its own loss, because the critic loss is evaluated
on *detached* imagined states, and the actor loss depends on the critic only through the
*target* critic, whose parameters, like the dynamics and reward models', do not require
gradients during behaviour learning.
"""

from __future__ import annotations

import copy
import time

import numpy as np
import torch
from torch import nn

from ...backends import make_backend
from ...models import make_dynamics_model, make_reward_model
from ...physics.observation import observation_dim
from . import checkpoint
from .config import MBRLConfig
from .interaction import AgentEnvironment, seed_for
from .networks import Actor, Critic, lambda_returns
from .optim import FlatParams
from .buffer import ReplayBuffer


def _unused_parameters(module: nn.Module, inputs) -> set[str]:
    """Names of the parameters that receive no gradient from ``module(*inputs)`` (on a copy)."""
    probe = copy.deepcopy(module)
    with torch.enable_grad():
        probe(*inputs).square().sum().backward()
    return {name for name, p in probe.named_parameters() if p.grad is None}


class MBRLAgent(AgentEnvironment):
    """Networks, optimisers, replay and counters of one MBRL run, and its learning steps."""

    def __init__(self, config: MBRLConfig, system=None):
        from ...env import PhysmbrlEnv
        from ...perf import tune_malloc
        from ...runs.provenance import urdf_provenance
        from ...physics.system import load_system
        from ...tasks import SwingUpTask

        config.validate()
        tune_malloc()  # large activations stay on the heap: no page faults per batch (physmbrl.perf)
        self.cfg = cfg = config
        cfg.resolve_placement()  # recorded: device "cpu" or "cuda", backend "native" or "torch"
        self.device = dev = torch.device(cfg.device)
        self.dtype = dt = getattr(torch, cfg.dtype)
        self.system = system if system is not None else load_system(cfg.urdf, dt=cfg.dt)
        self.task = SwingUpTask(self.system, episode_length=cfg.episode_length)
        self.env = PhysmbrlEnv(self.system, task=self.task)
        self.obs_dim = observation_dim(self.system)
        self.action_dim = self.system.n_actuators
        if self.action_dim == 0:
            raise ValueError(f"{self.system.name}: the system has no actuated joint; nothing to learn")

        torch.manual_seed(cfg.seed)
        self.gen = torch.Generator().manual_seed(cfg.seed)  # on the CPU: the same draws on every device
        # Built (initialised) on the CPU, then moved: the same initial weights on every device.
        self.dynamics = make_dynamics_model(cfg.model, self.system, hidden=cfg.model_hidden, dtype=dt).to(dev)
        self.reward_model = make_reward_model(self.system, hidden=cfg.reward_hidden, dtype=dt).to(dev)
        self.actor = Actor(self.obs_dim, self.action_dim, cfg.actor_hidden, dt, cfg.log_std_min,
                           cfg.log_std_max).to(dev)
        self.critic = Critic(self.obs_dim, cfg.critic_hidden, dt).to(dev)
        self.critic_target = copy.deepcopy(self.critic)
        self.critic_target.requires_grad_(False)

        # Each network's parameters in one flat buffer (.optim); one AdamW per learning step with
        # one parameter group per network: the same update as one AdamW per network.
        unused = {"dynamics": _unused_parameters(self.dynamics, self._probe_batch())}
        self.flat = {name: FlatParams(getattr(self, name), unused.get(name, set()))
                     for name in ("dynamics", "reward_model", "actor", "critic")}
        opt = dict(lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)  # fused: ~3x cheaper step than foreach
        self.model_opt = torch.optim.AdamW(
            [{"params": [self.flat[k].param]} for k in ("dynamics", "reward_model")], **opt)
        self.behaviour_opt = torch.optim.AdamW(
            [{"params": [self.flat[k].param]} for k in ("actor", "critic")], **opt)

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
        self._return_bounds = None  # bounded_returns: fixed while learn_behaviour runs
        self._state_bounds = None  # bounded_speeds: likewise
        # The URDF the run is of (path as given, content hash, text): checkpoints carry it so
        # that a changed or moved file cannot silently change what a resumed or loaded run is.
        self.urdf_provenance = urdf_provenance(self.system.path)
        self.backend = make_backend(cfg.backend, self)

    # -- model learning ----------------------------------------------------------------
    def model_step(self, o, a, r, o1):
        """One model batch: L1 dynamics loss + L1 reward loss, clip per network, AdamW."""
        fd, fr = self.flat["dynamics"], self.flat["reward_model"]
        fd.zero_grad()
        fr.zero_grad()
        dyn_loss = (self.dynamics(o, a) - o1).abs().mean()
        rew_loss = (self.reward_model(o1) - r).abs().mean()
        (dyn_loss + rew_loss).backward()
        ok = self._clip_and_check(fd, fr, dyn_loss, rew_loss)
        if ok:
            self.model_opt.step()
        return dyn_loss.detach(), rew_loss.detach(), ok

    def _clip_and_check(self, f1: FlatParams, f2: FlatParams, loss1, loss2) -> bool:
        """Clip both networks' gradient norms; False (skip the batch) if a norm or loss is not finite."""
        n1 = f1.clip_grad_norm_(self.cfg.grad_clip)
        n2 = f2.clip_grad_norm_(self.cfg.grad_clip)
        return bool(torch.isfinite(n1 + n2 + loss1.detach() + loss2.detach()))

    def learn_model(self, n_batches: int | None = None, chunk: int = 500) -> dict:
        """N1 model batches (the config's ``model_batches``), drawn ``chunk`` at a time."""
        cfg = self.cfg
        N = cfg.model_batches if n_batches is None else n_batches
        self.dynamics.requires_grad_(True)
        self.reward_model.requires_grad_(True)
        run, rb, results = self.backend.model_learning(), self.replay, []
        for start in range(0, N, chunk):
            k = min(chunk, N - start)
            idx = rb.sample_indices(k, cfg.model_batch_size, self.gen, cfg.followable_only)
            results.append(run(*(x[idx].to(self.device) for x in (rb.obs, rb.action, rb.reward, rb.next_obs))))
            if self.on_batches:
                self.on_batches(k)
        mean, skipped = _mean_of_applied(results, self.dtype)
        self.skipped_model_total += skipped
        return {"dynamics_loss": mean[0], "reward_loss": mean[1], "skipped_model_batches": skipped}

    # -- behaviour learning ------------------------------------------------------------
    def imagine(self, s0: torch.Tensor, eps: torch.Tensor):
        """Roll the actor and the learned dynamics for T = len(eps) steps from s0 (B, obs):
        states (T+1, B, obs) and log pi (T, B), both differentiable w.r.t. the actor."""
        states, logps = [s0], []
        lo, hi = self.state_bounds_tensors() if self.cfg.bounded_speeds else (None, None)
        for t in range(eps.shape[0]):
            a, logp = self.actor.sample(states[-1], eps[t])
            nxt = self.dynamics(states[-1], a)
            states.append(nxt if lo is None else torch.clamp(nxt, lo, hi))  # bounded_speeds
            logps.append(logp)
        return torch.stack(states), torch.stack(logps)

    def state_bounds(self) -> tuple[list[float], list[float]]:
        """(lo, hi) per observation component where ``bounded_speeds`` clamps imagined states:
        -+ the largest |v_j| in the replay for each joint's velocity, infinite elsewhere.  Fixed
        during one :meth:`learn_behaviour` (read from the replay when it starts), else read now."""
        if self._state_bounds is not None:
            return self._state_bounds
        n = self.system.n  # the velocities are the observation's last n components
        vmax = self.replay.obs[: self.replay.size, -n:].abs().amax(0).double().tolist()
        inf = float("inf")
        lo = [-inf] * (self.obs_dim - n) + [-x for x in vmax]
        hi = [inf] * (self.obs_dim - n) + vmax
        return lo, hi

    def state_bounds_tensors(self) -> tuple[torch.Tensor, torch.Tensor]:
        lo, hi = self.state_bounds()
        return (torch.tensor(lo, dtype=self.dtype, device=self.device),
                torch.tensor(hi, dtype=self.dtype, device=self.device))

    def behaviour_losses(self, S: torch.Tensor, logp: torch.Tensor):
        """Critic and actor losses of one imagined batch (states S (T+1, B, obs), log pi (T, B))."""
        cfg = self.cfg
        T, B = logp.shape
        flat_next = S[1:].reshape(T * B, -1)
        rewards = self.reward_model(flat_next).reshape(T, B)  # r_t = r(s_{t+1})
        next_values = self.critic_target(flat_next).reshape(T, B)  # V'(s_{t+1})
        if cfg.bounded_returns:  # an option (the paper's are unbounded): no gradient where clamped
            r_lo, r_hi, v_lo, v_hi = self.return_bounds()
            rewards, next_values = rewards.clamp(r_lo, r_hi), next_values.clamp(v_lo, v_hi)
        v_lambda = lambda_returns(rewards, next_values, cfg.gamma, cfg.lam)
        values = self.critic(S[:-1].detach().reshape(T * B, -1)).reshape(T, B)
        if cfg.critic_huber > 0:  # a robust critic loss (an option; the paper's is squared)
            per_state = nn.functional.huber_loss(values, v_lambda.detach(), reduction="none", delta=cfg.critic_huber)
            critic_loss = per_state.sum(0).mean()
        else:
            critic_loss = 0.5 * (values - v_lambda.detach()).square().sum(0).mean()
        actor_loss = -(v_lambda - cfg.entropy_weight * logp).sum(0).mean()
        return critic_loss, actor_loss

    def return_bounds(self) -> tuple[float, float, float, float]:
        """(r_min, r_max, r_min / (1 - gamma), r_max / (1 - gamma)) over the replay's rewards: where
        ``bounded_returns`` clamps imagined rewards and target values.  Fixed during one
        :meth:`learn_behaviour` (read from the replay when it starts), else read now."""
        if self._return_bounds is not None:
            return self._return_bounds
        r = self.replay.reward[: self.replay.size]
        lo, hi, k = float(r.min()), float(r.max()), 1.0 / (1.0 - self.cfg.gamma)
        return lo, hi, lo * k, hi * k

    def behaviour_step(self, s0: torch.Tensor, eps: torch.Tensor):
        """One behaviour batch: imagine, both losses, one backward, clip per network, AdamW."""
        fa, fc = self.flat["actor"], self.flat["critic"]
        fa.zero_grad()
        fc.zero_grad()
        critic_loss, actor_loss = self.behaviour_losses(*self.imagine(s0, eps))
        (critic_loss + actor_loss).backward()
        ok = self._clip_and_check(fa, fc, actor_loss, critic_loss)
        if ok:
            self.behaviour_opt.step()
            self.count_behaviour_update()
        return critic_loss.detach(), actor_loss.detach(), ok

    def count_behaviour_update(self) -> None:
        """After an applied behaviour update: every ``target_update_every``-th, copy V into V'."""
        self.critic_updates += 1
        if self.critic_updates % self.cfg.target_update_every == 0:
            with torch.no_grad():
                for target, p in zip(self.critic_target.parameters(), self.critic.parameters()):
                    target.copy_(p)

    def learn_behaviour(self, n_batches: int | None = None, chunk: int = 100) -> dict:
        """N2 behaviour batches (the config's ``behaviour_batches``), drawn ``chunk`` at a time."""
        cfg = self.cfg
        N = cfg.behaviour_batches if n_batches is None else n_batches
        B, T, m = cfg.behaviour_batch_size, cfg.horizon, self.action_dim
        # Only the actor and critic learn here; no gradient is even computed for the others.
        self.dynamics.requires_grad_(False)
        self.reward_model.requires_grad_(False)
        results = []
        try:
            self._return_bounds = self.return_bounds() if cfg.bounded_returns else None
            self._state_bounds = self.state_bounds() if cfg.bounded_speeds else None
            run = self.backend.behaviour_learning()
            for start in range(0, N, chunk):
                k = min(chunk, N - start)
                S0 = self.replay.obs[self.replay.sample_indices(k, B, self.gen, cfg.followable_only)]
                EPS = torch.randn(k, T, B, m, generator=self.gen, dtype=self.dtype)
                results.append(run(S0.to(self.device), EPS.to(self.device)))
                if self.on_batches:
                    self.on_batches(k)
        finally:
            self._return_bounds = self._state_bounds = None
            self.dynamics.requires_grad_(True)
            self.reward_model.requires_grad_(True)
        mean, skipped = _mean_of_applied(results, self.dtype)
        self.skipped_behaviour_total += skipped
        return {"critic_loss": mean[0], "actor_loss": mean[1], "skipped_behaviour_batches": skipped}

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

    # -- checkpoints (physmbrl.agents.mbrl.checkpoint) -------------------------------------
    def state_dict(self) -> dict:
        return checkpoint.agent_state(self)

    def load_state_dict(self, ck: dict, networks_only: bool = False) -> None:
        checkpoint.load_agent_state(self, ck, networks_only)


def _mean_of_applied(results, dtype) -> tuple[list[float], int]:
    """Mean losses over the applied batches of [(losses (k, 2), ok (k,)), ...] (NaN if none), and
    the number skipped (non-finite: they stay out of the logged mean)."""
    losses = torch.cat([r[0] for r in results]) if results else torch.zeros(1, 2, dtype=dtype)
    ok = torch.cat([r[1] for r in results]) if results else torch.zeros(1, dtype=torch.bool)
    good = losses[ok]
    mean = good.mean(0) if len(good) else torch.full((2,), float("nan"))
    return [float(mean[0]), float(mean[1])], int((~ok).sum()) if results else 0
