"""Learned models: dynamics (DNN, LNN) and reward, all torch ``nn.Module``s built from a System.

Every dynamics model is a :class:`DynamicsModel`::

    model = make_dynamics_model("lnn", system)      # or "dnn", or "dlnn" (LNN + learned friction)
    next_obs = model(obs, action)                    # (B, obs_dim), (B, m) in [-1, 1] -> (B, obs_dim)
    model.predict(obs, action)                       # the same, detached, no graph
    loss = model.l1_loss_backward(obs, action, next_obs)   # model learning: loss, grads in .grad
    states, logp = model.imagine(actor, s0, eps)     # behaviour learning: an imagined rollout

The action is clipped to [-1, 1] and multiplied by the System's actuation scales inside the
model.  ``lnn`` is imported lazily (it is the heavier package).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .base import DynamicsModel
from .dnn import DNN
from .mlp import mlp
from .reward import RewardModel

DYNAMICS_MODELS = ("dnn", "lnn", "dlnn")

__all__ = ["DNN", "DynamicsModel", "RewardModel", "make_dynamics_model", "make_reward_model", "mlp",
           "DYNAMICS_MODELS"]


def make_dynamics_model(kind: str, system, hidden: Sequence[int] = (64, 64),
                        dtype: torch.dtype = torch.float64) -> DynamicsModel:
    """A dynamics model of the given kind (``"dnn"``, ``"lnn"`` or ``"dlnn"``) for ``system``."""
    if kind == "dnn":
        return DNN(system, hidden=tuple(hidden), dtype=dtype)
    if kind == "lnn":
        from .lnn import LNN
        return LNN(system, hidden=tuple(hidden), dtype=dtype)
    if kind == "dlnn":
        from .lnn import DLNN
        return DLNN(system, hidden=tuple(hidden), dtype=dtype)
    raise ValueError(f"unknown dynamics model {kind!r}; choose one of {', '.join(DYNAMICS_MODELS)}")


def make_reward_model(system, hidden: Sequence[int] = (64, 64), dtype: torch.dtype = torch.float64):
    return RewardModel(system, hidden=tuple(hidden), dtype=dtype)
