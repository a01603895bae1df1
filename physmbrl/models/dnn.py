"""The DNN dynamics model of the paper: an MLP from (observation, scaled action) to the next observation.

As in the paper's code, the network predicts the next observation *directly* (no residual
``obs + f(obs, a)``), with ReLU activations and hidden sizes 64, 64.  The action in
[-1, 1]^m is clipped and multiplied by the System's actuation scales inside ``forward``,
so the network sees the physical torques/forces of the actuated joints, as in the paper
(``dnn(O, A * a_scale)``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from ..physics.observation import observation_dim
from .base import DynamicsModel
from .mlp import is_relu_mlp, mlp, relu_mlp_l1_backward


class DNN(DynamicsModel):
    """``forward(obs (B, obs_dim), action (B, m)) -> next_obs (B, obs_dim)``.

    Parameters
    ----------
    system : the :class:`~physmbrl.physics.system.System` (gives obs_dim, m and the action scales).
    hidden : hidden layer sizes (paper: 64, 64).
    dtype : parameter dtype (paper: float64).
    activation : hidden activation (paper's code: ReLU).
    """

    def __init__(self, system, hidden: Sequence[int] = (64, 64), dtype: torch.dtype = torch.float64,
                 activation: str = "relu"):
        super().__init__()
        self.obs_dim = observation_dim(system)
        self.action_dim = int(system.n_actuators)
        self.net = mlp(self.obs_dim + self.action_dim, hidden, self.obs_dim, activation, dtype)
        self.register_buffer("action_scale", torch.as_tensor(system.scales, dtype=dtype).reshape(-1))
        # Decided once: model learning calls l1_loss_backward ~1e4 times per episode.
        self.closed_form_l1 = is_relu_mlp(self.net)

    def features(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The network's input: [obs, clip(action, -1, 1) * scales]."""
        return torch.cat((obs, torch.clamp(action, -1.0, 1.0) * self.action_scale), dim=-1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.net(self.features(obs, action))

    def l1_loss_backward(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        """As :meth:`DynamicsModel.l1_loss_backward`; a ReLU MLP's gradient in closed form
        (:func:`~physmbrl.models.mlp.relu_mlp_l1_backward`: the same math, no graph)."""
        if self.closed_form_l1:
            return relu_mlp_l1_backward(self.net, self.features(obs, action), next_obs)
        return super().l1_loss_backward(obs, action, next_obs)
