"""The native kernel's calls for each dynamics model: what it offers the LNN, the DLNN, the DNN.

Each function takes the model (and the actor), never the agent, and returns None (or falls back
to the model's own torch method) where the kernel does not apply; ``direct=False`` turns the
direct calls off (the model's autograd path instead: the same numbers).  Formerly methods of
the models (``native_learning_kernel``, ``native_imagination_kernel``, ...): the models now
know nothing of the learning kernels.
"""

from __future__ import annotations

import functools

import torch

from ...models.dnn import DNN
from ...models.mlp import is_relu_mlp
from .accelerator import LNNAccelerator
from .build import load_extension
from .nodes import NativeImagination, NativeMLPImagination, mlp_l1_backward, step_l1_loss_backward


def bound_gradients(params: list[torch.Tensor]) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """(params, their ``.grad`` tensors) for a learning kernel; an empty tensor stands for a
    parameter without a gradient (the kernel writes the gradients in place)."""
    none = torch.empty(0, dtype=params[0].dtype) if params else None
    return list(params), [none if p.grad is None else p.grad for p in params]


def lnn_kernel(model, direct: bool = True):
    """The LNN's (or DLNN's) kernel handle if its gradient and rollout may be called directly:
    the fast derivatives, the model accelerated (:func:`physmbrl.backends.accelerate`) with the
    whole step on the kernel (a DLNN's with its dissipation inside)."""
    acc = getattr(model, "accelerator", None)
    if not direct or not isinstance(acc, LNNAccelerator) or model.derivatives != "fast":
        return None
    return acc.step_handle(model)


def relu_dnn(model, direct: bool = True):
    """The DNN if it is a ReLU MLP on the CPU whose step may be called directly, else None."""
    ok = isinstance(model, DNN) and direct and model.closed_form_l1 and model.action_scale.is_cpu
    return model if ok else None


def frozen_with_relu_actor(model, actor) -> bool:
    """A frozen dynamics model (behaviour learning) and a ReLU-MLP actor: what the rollout kernels need."""
    return is_relu_mlp(getattr(actor, "net", None)) and not any(p.requires_grad for p in model.parameters())


def l1_loss_backward(model, o, a, o1, direct: bool = True):
    """:meth:`~physmbrl.models.base.DynamicsModel.l1_loss_backward` (mean L1 loss, gradients
    written into ``.grad``): the LNN's step and adjoint called directly, a ReLU MLP's in one
    kernel call; else the model's own."""
    lnn = lnn_kernel(model, direct)
    if lnn is not None:
        return step_l1_loss_backward(*lnn, model.action_to_torque, model.dt, model.step_params(), o, a, o1)
    if getattr(model, "closed_form_l1", False):
        return mlp_l1_backward(model.net, model.features(o, a), o1)
    return model.l1_loss_backward(o, a, o1)


def imagine(model, actor, s0, eps, direct: bool = True):
    """:meth:`~physmbrl.models.base.DynamicsModel.imagine` (states, log pi) as one kernel node
    where it applies: a frozen model, a ReLU-MLP actor, start states that are data."""
    if not s0.requires_grad and frozen_with_relu_actor(model, actor):
        lnn = lnn_kernel(model, direct)
        if lnn is not None:
            return NativeImagination.apply(*lnn, model.action_to_torque, model.dt, model.step_params(),
                                           actor.log_std_min, actor.log_std_max, s0, eps, *actor.net.parameters())
        if s0.is_cpu and relu_dnn(model, direct) is not None:
            return NativeMLPImagination.apply(load_extension(), model.action_scale, list(model.net.parameters()),
                                              actor.log_std_min, actor.log_std_max, s0, eps, *actor.net.parameters())
    return model.imagine(actor, s0, eps)


def learning_kernel(model, direct: bool = True):
    """The kernel's model-learning call with the model's parameters and gradients bound
    (``lnn_model_learning`` or ``mlp_model_learning``), or None for a model without one."""
    lnn, dnn = lnn_kernel(model, direct), relu_dnn(model, direct)
    if lnn is not None:
        return functools.partial(lnn.ext.lnn_model_learning, lnn.config, model.action_to_torque, model.dt,
                                 *bound_gradients(model.step_params()))
    if dnn is not None:
        return functools.partial(load_extension().mlp_model_learning, dnn.action_scale,
                                 *bound_gradients(list(dnn.net.parameters())))
    return None


def behaviour_kernel(model, actor, direct: bool = True):
    """The kernel's behaviour-learning call with the frozen model bound (``lnn_behaviour_learning``
    or ``mlp_behaviour_learning``), or None: it needs a frozen model with a rollout kernel and a
    ReLU-MLP actor."""
    if not frozen_with_relu_actor(model, actor):
        return None
    lnn, dnn = lnn_kernel(model, direct), relu_dnn(model, direct)
    if lnn is not None:
        return functools.partial(lnn.ext.lnn_behaviour_learning, lnn.config, model.action_to_torque, model.dt,
                                 model.step_params())
    if dnn is not None:
        return functools.partial(load_extension().mlp_behaviour_learning, dnn.action_scale,
                                 list(dnn.net.parameters()))
    return None
