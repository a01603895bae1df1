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


def is_relu_mlp(net: nn.Module) -> bool:
    """True for the ``Linear, ReLU, ..., Linear`` stacks built by :func:`mlp` with ReLU."""
    if not isinstance(net, nn.Sequential) or len(net) % 2 == 0:
        return False
    return all(isinstance(m, nn.Linear) if i % 2 == 0 else isinstance(m, nn.ReLU) for i, m in enumerate(net))


@torch.no_grad()
def relu_mlp_l1_backward(net: nn.Sequential, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean L1 loss ``|net(x) - target|.mean()`` and its parameter gradients in closed form.

    The gradients are *written* (not accumulated) into each parameter's ``.grad`` in place
    (created where it is None).  The math is exactly that of autograd (``d|e|/de =
    sign(e)``, 0 at 0; ReLU passes the gradient where its output is positive), only without
    the graph: at the paper's batch of 64 the per-op overhead of autograd is most of the
    cost of a model-learning batch.
    """
    layers = [m for m in net if isinstance(m, nn.Linear)]
    for lin in layers:
        if lin.weight.grad is None:  # out=None would silently drop the result
            lin.weight.grad = torch.empty_like(lin.weight)
        if lin.bias.grad is None:
            lin.bias.grad = torch.empty_like(lin.bias)
    hs = [x]
    h = x
    for i, lin in enumerate(layers):
        h = torch.addmm(lin.bias, h, lin.weight.t())
        if i < len(layers) - 1:
            h = torch.relu(h)
            hs.append(h)
    err = h - target
    loss = err.abs().mean()
    g = torch.sign(err).div_(err.numel())
    for i in range(len(layers) - 1, -1, -1):
        lin, inp = layers[i], hs[i]
        torch.mm(g.t(), inp, out=lin.weight.grad)
        torch.sum(g, 0, out=lin.bias.grad)
        if i > 0:
            g = torch.mm(g, lin.weight).mul_(inp > 0)
    return loss

