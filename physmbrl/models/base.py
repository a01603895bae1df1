"""The interface every dynamics model offers the agent and the analysis code.

A dynamics model is a ``forward(obs, action) -> next_obs`` torch module.  What the agent
does with one (predict held-out transitions, take a model-learning step, imagine rollouts
for behaviour learning) goes through the three methods below, so the agent never needs to
know which model it holds.  The defaults here are plain autograd; a model overrides one
where it has a faster torch way to compute the same numbers (the DNN's closed-form ReLU-MLP
gradient).  Compiled fast paths of the learning steps live in :mod:`physmbrl.backends`.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn


class DynamicsModel(nn.Module):
    """Base class of the learned dynamics models: ``forward(obs, action) -> next_obs``."""

    def predict(self, obs: Tensor, action: Tensor) -> Tensor:
        """Next observations, detached, without building a graph (held-out errors, analysis).

        Callers need no ``torch.enable_grad()``: a model that differentiates internally does
        it inside ``forward`` (forward-mode ``torch.func.jvp`` works under ``no_grad``).
        """
        with torch.no_grad():
            return self(obs, action)

    def l1_loss_backward(self, obs: Tensor, action: Tensor, next_obs: Tensor) -> Tensor:
        """Mean L1 loss of the prediction (a detached scalar) and its parameter gradients.

        The gradients are written into each parameter's existing ``.grad`` (overwriting it:
        the same numbers as ``zero_grad()`` then ``loss.backward()``), in place, because the
        agent's ``.grad`` tensors are views into one flat buffer.  A parameter that gets no
        gradient (or does not require one) is left untouched.
        """
        params = [p for p in self.parameters() if p.requires_grad]
        with torch.enable_grad():
            loss = (self(obs, action) - next_obs).abs().mean()
        if not params:
            return loss.detach()
        grads = torch.autograd.grad(loss, params, allow_unused=True)
        with torch.no_grad():
            for p, g in zip(params, grads):
                if g is None:
                    continue
                if p.grad is None:
                    p.grad = g
                else:
                    p.grad.copy_(g)
        return loss.detach()

    def imagine(self, actor, s0: Tensor, eps: Tensor) -> tuple[Tensor, Tensor]:
        """Roll ``actor`` and this model for T = len(eps) steps from ``s0`` (B, obs_dim).

        ``actor.sample(s, eps[t]) -> (action, log pi)`` is called at each step.  Returns the
        states (T+1, B, obs_dim) and log pi (T, B), differentiable with respect to the
        actor's parameters (and to the model's, if they require gradients).
        """
        states = [s0]
        logps = []
        s = s0
        for t in range(eps.shape[0]):
            a, logp = actor.sample(s, eps[t])
            s = self(s, a)
            states.append(s)
            logps.append(logp)
        return torch.stack(states), torch.stack(logps)

