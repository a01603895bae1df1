"""The DNN dynamics model of the paper: an MLP from (observation, scaled action) to the next observation.

As in the paper's code, the network predicts the next observation *directly* (no residual
``obs + f(obs, a)``), with ReLU activations and hidden sizes 64, 64.  The action in
[-1, 1]^m is clipped and multiplied by the System's actuation scales inside ``forward``,
so the network sees the physical torques/forces of the actuated joints, as in the paper
(``dnn(O, A * a_scale)``).
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import torch

from ..observation import observation_dim  # noqa: F401 (re-exported: models.observation_dim)
from .base import DynamicsModel, bound_gradients
from .mlp import is_relu_mlp, mlp, relu_mlp_l1_backward


class DNN(DynamicsModel):
    """``forward(obs (B, obs_dim), action (B, m)) -> next_obs (B, obs_dim)``.

    Parameters
    ----------
    system : the :class:`~physmbrl.system.System` (gives obs_dim, m and the action scales).
    hidden : hidden layer sizes (paper: 64, 64).
    dtype : parameter dtype (paper: float64).
    activation : hidden activation (paper's code: ReLU).

    ``direct_native`` (attribute, default True): :meth:`imagine` is one call of the native
    kernel where it can (see :meth:`native_imagination_kernel`); False gives the step-by-step
    autograd loop (the same numbers; the tests compare the two).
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
        self.direct_native = True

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

    def native_learning_kernel(self):
        """As :meth:`DynamicsModel.native_learning_kernel`: the native kernel's
        ``mlp_model_learning`` (the loss of :meth:`l1_loss_backward`), with this model's
        parameters and gradients bound; it needs ``direct_native``, a ReLU MLP on the CPU and
        the kernel."""
        if not self.direct_native or not self.closed_form_l1 or not self.action_scale.is_cpu:
            return None
        from .lnn.native import load_lnn_extension  # the LNN package, imported only when needed
        ext = load_lnn_extension()
        if ext is None:
            return None
        return functools.partial(ext.mlp_model_learning, self.action_scale, *bound_gradients(list(self.net.parameters())))

    def _native_rollout_kernel(self, actor):
        """The native extension if this model and ``actor`` allow a rollout in the kernel, else
        None: ``direct_native``, a frozen model (behaviour learning) that is a ReLU MLP on the
        CPU, a ReLU-MLP actor (``actor.net``) and the kernel (built on first use, shared with the
        LNN)."""
        if (not self.direct_native or not self.closed_form_l1 or not self.action_scale.is_cpu
                or not is_relu_mlp(getattr(actor, "net", None)) or any(p.requires_grad for p in self.parameters())):
            return None
        from .lnn.native import load_lnn_extension  # the LNN package, imported only when needed
        return load_lnn_extension()

    def native_imagination_kernel(self, actor, s0: torch.Tensor):
        """The native extension if :meth:`imagine` may be one kernel call, else None: as
        :meth:`LNN.native_imagination_kernel <physmbrl.models.lnn.LNN.native_imagination_kernel>`,
        the conditions of :meth:`_native_rollout_kernel` and a CPU start state that needs no
        gradient (replay data)."""
        if s0.requires_grad or not s0.is_cpu:
            return None
        return self._native_rollout_kernel(actor)

    def native_behaviour_kernel(self, actor):
        """As :meth:`DynamicsModel.native_behaviour_kernel`: the native kernel's
        ``mlp_behaviour_learning`` with this (frozen) model bound, under the conditions of
        :meth:`_native_rollout_kernel` (its start states are replay data)."""
        ext = self._native_rollout_kernel(actor)
        if ext is None:
            return None
        return functools.partial(ext.mlp_behaviour_learning, self.action_scale, list(self.net.parameters()))

    def imagine(self, actor, s0: torch.Tensor, eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """As :meth:`DynamicsModel.imagine`; one kernel call where :meth:`native_imagination_kernel`
        allows (the actor's sampling is then the kernel's copy of the agent's ``Actor.sample``)."""
        ext = self.native_imagination_kernel(actor, s0)
        if ext is None:
            return super().imagine(actor, s0, eps)
        from .lnn.native import NativeMLPImagination
        return NativeMLPImagination.apply(ext, self.action_scale, list(self.net.parameters()), actor.log_std_min,
                                          actor.log_std_max, s0, eps, *actor.net.parameters())
