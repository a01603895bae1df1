"""The MBRL agent's checkpoint state: what a resumed or loaded run is made of."""

from __future__ import annotations

import copy

import numpy as np
import torch

from .config import CHECKPOINT_FORMAT


def agent_state(agent) -> dict:
    """Everything a resumed run needs: config, URDF provenance, networks, optimisers, buffers, RNGs, counters."""
    return {
        "format": CHECKPOINT_FORMAT, "kind": "mbrl", "config": agent.cfg.to_dict(),
        **agent.urdf_provenance,
        "dynamics": agent.dynamics.state_dict(), "reward_model": agent.reward_model.state_dict(),
        "actor": agent.actor.state_dict(), "critic": agent.critic.state_dict(),
        "critic_target": agent.critic_target.state_dict(),
        "model_opt": agent.model_opt.state_dict(), "behaviour_opt": agent.behaviour_opt.state_dict(),
        "replay": agent.replay.state_dict(), "heldout": agent.heldout.state_dict(),
        "rng": {"torch_generator": agent.gen.get_state(), "torch_global": torch.get_rng_state(),
                "numpy_global": _numpy_global_state()},
        "counters": {"episode": agent.episode, "env_steps": agent.env_steps,
                     "transitions_seen": agent.transitions_seen, "critic_updates": agent.critic_updates,
                     "skipped_model_total": agent.skipped_model_total,
                     "skipped_behaviour_total": agent.skipped_behaviour_total,
                     "wall_time": agent.wall_time},
    }


def load_agent_state(agent, ck: dict, networks_only: bool = False) -> None:
    """Restore :func:`agent_state` (``networks_only``: networks and buffers, not optimisers, RNGs, counters)."""
    agent.dynamics.load_state_dict(ck["dynamics"])
    agent.reward_model.load_state_dict(ck["reward_model"])
    agent.actor.load_state_dict(ck["actor"])
    agent.critic.load_state_dict(ck["critic"])
    agent.critic_target.load_state_dict(ck["critic_target"])
    agent.replay.load_state_dict(ck["replay"])
    agent.heldout.load_state_dict(ck["heldout"])
    if networks_only:
        return
    # Copies: torch's Optimizer.load_state_dict keeps the given moment tensors, and training would
    # then change ``ck`` in place (a second agent loaded from the same dict would start elsewhere).
    agent.model_opt.load_state_dict(copy.deepcopy(ck["model_opt"]))
    agent.behaviour_opt.load_state_dict(copy.deepcopy(ck["behaviour_opt"]))
    agent.gen.set_state(ck["rng"]["torch_generator"])
    torch.set_rng_state(ck["rng"]["torch_global"])
    _set_numpy_global_state(ck["rng"]["numpy_global"])
    c = ck["counters"]
    agent.episode, agent.env_steps = int(c["episode"]), int(c["env_steps"])
    agent.transitions_seen, agent.critic_updates = int(c["transitions_seen"]), int(c["critic_updates"])
    agent.skipped_model_total = int(c["skipped_model_total"])
    agent.skipped_behaviour_total = int(c["skipped_behaviour_total"])
    agent.wall_time = float(c["wall_time"])


def _numpy_global_state() -> dict:
    """numpy's legacy global RNG state as plain lists (physmbrl does not use it; saved anyway)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {"keys": torch.as_tensor(keys.astype(np.int64)), "pos": int(pos), "has_gauss": int(has_gauss),
            "cached": float(cached)}


def _set_numpy_global_state(d: dict) -> None:
    np.random.set_state(("MT19937", d["keys"].numpy().astype(np.uint32), d["pos"], d["has_gauss"], d["cached"]))
