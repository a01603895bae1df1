"""The reward model: an MLP (64, 64, 1) on the *next* observation.

The swing-up reward depends only on the state reached, so, as in the paper, the model maps
the next observation to the reward of the transition.  ReLU activations (paper's code).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

from ..physics.observation import observation_dim
from .mlp import mlp


class RewardModel(nn.Module):
    """``forward(next_obs (..., obs_dim)) -> reward (...)``."""

    def __init__(self, system, hidden: Sequence[int] = (64, 64), dtype: torch.dtype = torch.float64,
                 activation: str = "relu"):
        super().__init__()
        self.obs_dim = observation_dim(system)
        self.net = mlp(self.obs_dim, hidden, 1, activation, dtype)

    def forward(self, next_obs: torch.Tensor) -> torch.Tensor:
        return self.net(next_obs).squeeze(-1)
