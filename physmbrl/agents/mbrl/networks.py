"""The actor, the critic and the lambda-return of behaviour learning."""

from __future__ import annotations

import math

import torch
from torch import nn

from ...models import mlp

LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


class Actor(nn.Module):
    """tanh-squashed Gaussian policy: MLP -> (mean, log std), a = tanh(mean + std * eps)."""

    def __init__(self, obs_dim: int, action_dim: int, hidden=(256, 256), dtype=torch.float64,
                 log_std_min: float = -20.0, log_std_max: float = 2.0):
        super().__init__()
        self.action_dim = int(action_dim)
        self.net = mlp(obs_dim, hidden, 2 * action_dim, "relu", dtype)
        self.log_std_min, self.log_std_max = float(log_std_min), float(log_std_max)

    def sample(self, obs: torch.Tensor, eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised action and its log-probability, given standard normal noise ``eps``."""
        mu, log_std = self.net(obs).split(self.action_dim, dim=-1)
        log_std = log_std.clamp(self.log_std_min, self.log_std_max)
        x = mu + log_std.exp() * eps
        a = torch.tanh(x)
        # log N(x; mu, std) = -eps^2/2 - log std - log sqrt(2 pi); tanh correction as the paper's code
        logp = (-0.5 * eps.square() - log_std - LOG_SQRT_2PI).sum(-1) \
            - torch.log(torch.clamp(1.0 - a.square(), min=1e-6)).sum(-1)
        return a, logp

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """tanh(mean): the evaluation policy."""
        return torch.tanh(self.net(obs)[..., : self.action_dim])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.deterministic(obs)


class Critic(nn.Module):
    """State-value network V(s): MLP (256, 256, 1)."""

    def __init__(self, obs_dim: int, hidden=(256, 256), dtype=torch.float64):
        super().__init__()
        self.net = mlp(obs_dim, hidden, 1, "relu", dtype)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


class DeterministicPolicy(nn.Module):
    """obs (B, obs_dim) -> tanh(mean) (B, m); differentiable (for da/ds by autograd)."""

    def __init__(self, actor: Actor):
        super().__init__()
        self.actor = actor

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor.deterministic(obs)


def lambda_returns_recursive(rewards: torch.Tensor, next_values: torch.Tensor, gamma: float,
                             lam: float) -> torch.Tensor:
    """The paper's recursion, for reference and tests.

    ``rewards[t]`` is the reward of the step s_t -> s_{t+1} and ``next_values[t] = V'(s_{t+1})``,
    t = 0..T-1 (shape (T, ...)).  Returns V_lambda(s_t), t = 0..T-1::

        V_lambda(s_T) = V'(s_T)
        V_lambda(s_t) = r_t + gamma ((1 - lam) V'(s_{t+1}) + lam V_lambda(s_{t+1}))
    """
    T = rewards.shape[0]
    out = [None] * T
    nxt = next_values[T - 1]  # V_lambda(s_T)
    for t in reversed(range(T)):
        nxt = rewards[t] + gamma * ((1 - lam) * next_values[t] + lam * nxt)
        out[t] = nxt
    return torch.stack(out)


_LAMBDA_CACHE: dict = {}


def lambda_returns(rewards: torch.Tensor, next_values: torch.Tensor, gamma: float, lam: float) -> torch.Tensor:
    """Same as :func:`lambda_returns_recursive`, as one matrix product.

    Unrolling the recursion, V_lambda(s_t) = sum_{k>=t} (gamma lam)^(k-t) c_k with
    c_k = r_k + gamma (1 - lam) V'(s_{k+1}) for k < T-1 and c_{T-1} = r_{T-1} + gamma V'(s_T).
    """
    T = rewards.shape[0]
    key = (T, float(gamma), float(lam), rewards.dtype, rewards.device)
    if key not in _LAMBDA_CACHE:
        k = torch.arange(T, dtype=torch.float64)
        expo = k[None, :] - k[:, None]
        W = torch.where(expo >= 0, (gamma * lam) ** expo.clamp(min=0), torch.zeros(()))
        coef = torch.full((T,), gamma * (1 - lam), dtype=torch.float64)
        coef[-1] = gamma
        _LAMBDA_CACHE[key] = (W.to(rewards.dtype).to(rewards.device), coef.to(rewards.dtype).to(rewards.device))
    W, coef = _LAMBDA_CACHE[key]
    c = rewards + coef.reshape((T,) + (1,) * (rewards.dim() - 1)) * next_values
    return (W @ c.reshape(T, -1)).reshape(rewards.shape)
