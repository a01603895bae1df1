"""A plain multilayer perceptron, the building block of the learned models, actor and critic."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn

ACTIVATIONS = {"relu": nn.ReLU, "softplus": nn.Softplus, "tanh": nn.Tanh}


def mlp(in_dim: int, hidden: Sequence[int], out_dim: int, activation: str = "relu",
        dtype: torch.dtype = torch.float64) -> nn.Sequential:
    """``Linear -> act -> ... -> Linear`` with PyTorch's default initialisation.

    ``hidden=(64, 64)`` gives the paper's "64, 64, out" networks.
    """
    if activation not in ACTIVATIONS:
        raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}, got {activation!r}")
    sizes = [int(in_dim), *map(int, hidden)]
    layers: list[nn.Module] = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b, dtype=dtype), ACTIVATIONS[activation]()]
    layers.append(nn.Linear(sizes[-1], int(out_dim), dtype=dtype))
    return nn.Sequential(*layers)
