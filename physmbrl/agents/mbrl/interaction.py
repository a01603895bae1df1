"""The environment side of the MBRL agent: episodes, the replay and held-out buffers' filling,
and the diagnostics of the models and of exploration.

:class:`AgentEnvironment` is the base of :class:`~physmbrl.agents.mbrl.agent.MBRLAgent`, which
adds the learning algorithm; its methods use the agent's ``env``, ``task``, ``actor``,
``dynamics``, ``reward_model``, ``replay`` and ``heldout``.  The environment steps in numpy on
the CPU, and the buffers live there; observations go to the agent's ``device`` and actions come
back at this boundary (no-ops on the CPU).
"""

from __future__ import annotations

import numpy as np
import torch

EPISODE_MODES = ("random", "explore", "eval")


def seed_for(seed: int, kind: int, episode: int) -> int:
    """Independent, reproducible numpy/env seed per (run seed, purpose, episode)."""
    return int(np.random.SeedSequence([int(seed), int(kind), int(episode)]).generate_state(1)[0])


class AgentEnvironment:
    """Environment interaction and model diagnostics of an MBRL agent."""

    def _probe_batch(self):
        """A few valid (obs, action) pairs, to find the dynamics parameters that get no gradient."""
        rng = np.random.default_rng(0)
        q = rng.uniform(-3, 3, (8, self.system.n))
        v = rng.uniform(-3, 3, (8, self.system.n))
        obs = torch.as_tensor(self.task.observation(q, v), dtype=self.dtype)
        act = torch.as_tensor(rng.uniform(-1, 1, (8, self.action_dim)), dtype=self.dtype)
        return obs.to(self.device), act.to(self.device)

    # -- environment -------------------------------------------------------------------
    def _store(self, obs, act, rew, nxt, miss=None) -> None:
        """Add an episode's transitions to the replay and the held-out set; ``miss``: its
        :meth:`_rk2_misses`, where already computed (needed only with ``followable_only``)."""
        n = len(rew)
        pos = self.transitions_seen + np.arange(n)
        hold = (pos % self.cfg.heldout_every == self.cfg.heldout_every - 1) if self.cfg.heldout_every else np.zeros(n, bool)
        self.heldout.add(obs[hold], act[hold], rew[hold], nxt[hold])
        keep = ~hold
        if self.cfg.followable_only and miss is None:
            miss = self._rk2_misses(obs, act, nxt)
        self.replay.add(obs[keep], act[keep], rew[keep], nxt[keep], None if miss is None else ~miss[keep])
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
            noise = torch.randn(L, m, generator=self.gen, dtype=self.dtype).to(self.device)
        with torch.no_grad():
            for t in range(L):
                if mode == "random":
                    a = actions[t]
                else:
                    o = torch.as_tensor(obs, dtype=self.dtype).unsqueeze(0).to(self.device)
                    if mode == "explore":
                        a = self.actor.sample(o, noise[t:t + 1])[0][0].cpu().numpy()
                    else:
                        a = self.actor.deterministic(o)[0].cpu().numpy()
                    if not np.isfinite(a).all():
                        raise FloatingPointError(f"the actor produced a non-finite action at step {t}")
                nobs, r, _, _, _ = env.step(a.astype(np.float64))
                O[t], A[t], R[t], N[t] = obs, a, r, nobs
                obs = nobs
        episode = {"obs": O, "action": A, "reward": R, "next_obs": N}
        if mode != "eval":
            if self.cfg.followable_only:  # once: the replay's mask and exploration_speeds use it
                episode["rk2_miss"] = self._rk2_misses(O, A, N)
            self._store(O, A, R, N, episode.get("rk2_miss"))
            self.env_steps += L
        return float(R.sum()), episode

    def collect_random(self) -> list[float]:
        return [self.run_episode("random", seed_for(self.cfg.seed, 0, k))[0]
                for k in range(self.cfg.random_episodes)]

    # -- evaluation of the models ------------------------------------------------------
    def heldout_errors(self) -> dict:
        """Mean L1 errors of the dynamics and reward models on the held-out transitions."""
        if len(self.heldout) == 0:
            return {"heldout_dynamics_error": float("nan"), "heldout_reward_error": float("nan")}
        n, dev = self.heldout.size, self.device
        obs, action, reward, next_obs = (getattr(self.heldout, k)[:n].to(dev) for k in self.heldout.KEYS)
        pred = self.dynamics.predict(obs, action)
        with torch.no_grad():
            r = self.reward_model(next_obs)
        return {"heldout_dynamics_error": float((pred - next_obs).abs().mean()),
                "heldout_reward_error": float((r - reward).abs().mean())}

    def exploration_speeds(self, episode: dict) -> dict:
        """``max_speed``: the largest |joint velocity| of an episode's transitions;
        ``rk2_miss_share``: the share of them that one RK2 step of the exact dynamics at the
        system's dt cannot follow (:func:`physmbrl.analysis.trajectory_check.rk2_step_misses`).
        A policy that spins the links puts such transitions in the replay and the held-out set;
        an RK2 model (LNN, DLNN) cannot fit them without learning wrong dynamics, so its held-out
        error rises while they are there."""
        _, v = self.task.state_from_observation(episode["obs"])
        _, v_next = self.task.state_from_observation(episode["next_obs"])
        miss = episode.get("rk2_miss")
        if miss is None:
            miss = self._rk2_misses(episode["obs"], episode["action"], episode["next_obs"])
        row = {"max_speed": float(max(np.abs(v).max(), np.abs(v_next).max())), "rk2_miss_share": float(miss.mean())}
        if self.cfg.followable_only:
            row["replay_unfollowable"] = self.replay.unfollowable_count()
        return row

    def _rk2_misses(self, obs, action, next_obs) -> np.ndarray:
        """(N,) True where one RK2 step of the exact dynamics cannot follow the transition."""
        from ...analysis.trajectory_check import rk2_step_misses

        q, v = self.task.state_from_observation(obs)
        _, v_next = self.task.state_from_observation(next_obs)
        return rk2_step_misses(self.system, q, v, self.system.torques(action), v_next)
