"""The native kernel's autograd nodes and direct calls, and the LNN's handle on the kernel.

Each node is one call of the kernel forward and one of its adjoint: the LNN's acceleration
(:class:`NativeAcceleration`), its whole observation-space RK2 step (:class:`NativeStep`, the
DLNN's dissipation inside where its ``Config`` asks), a whole imagined rollout with the LNN's
step (:class:`NativeImagination`) or with a ReLU-MLP dynamics model's (the DNN,
:class:`NativeMLPImagination`).  :func:`step_l1_loss_backward` and :func:`mlp_l1_backward` are
the model-learning gradients called directly, without an autograd graph.  The nodes take
tensors and the kernel's ``Config``, never a model; :func:`lnn_kernel` builds the ``Config``
of an LNN (or DLNN) from its layout.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from ...models.mlp import relu_mlp_l1_backward
from .build import load_extension


class LNNKernel(NamedTuple):
    """The extension and its ``Config`` for one LNN layout; what the LNN's forward runs on."""

    ext: object
    config: object

    def acceleration(self, q, v, tau, params):
        return NativeAcceleration.apply(self.ext, self.config, q, v, tau, *params)

    def step(self, action_to_torque, dt, obs, action, params):
        return NativeStep.apply(self.ext, self.config, action_to_torque, dt, obs, action, *params)


def lnn_kernel(model, required: bool) -> LNNKernel | None:
    """The kernel for ``model``'s layout (an LNN or a DLNN with the standard networks), or None
    if the kernel is unavailable (``required``: raise :class:`~physmbrl.errors.CompilationError`).

    A DLNN's standard dissipation (the D-net or per-joint coefficients, Coulomb terms) is set in
    the ``Config``'s dissipation fields; the plain LNN's Config has none."""
    ext = load_extension(required=required)
    if ext is None:
        return None
    config = ext.Config(model.n, model._prismatic_idx.tolist(), model._revolute_idx.tolist(), len(model.hidden),
                        model.diag_eps, model._tril_rows, model._tril_cols)
    from ...models.lnn.dissipative import DIAGONAL_SHIFT, DLNN

    if isinstance(model, DLNN) and model._standard_d_net:
        config.dissipation = 1 if model.dissipation == "full" else 2
        config.coulomb = model.coulomb_raw is not None
        config.coulomb_eps = model.coulomb_smoothing
        config.diagonal_shift = DIAGONAL_SHIFT
    return LNNKernel(ext, config)


class NativeAcceleration(torch.autograd.Function):
    """q'' (B, n) of (q, v, tau) as one node of the kernel (``forward`` / ``backward``)."""

    @staticmethod
    def forward(ctx, ext, config, q, v, tau, *params):
        qdd, ctx.intermediates = ext.forward(config, q, v, tau, list(params))
        ctx.ext, ctx.config = ext, config
        ctx.save_for_backward(*params)  # version-checked: no in-place update before backward
        return qdd

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, qdd_bar):
        need = ctx.needs_input_grad
        grads = ctx.ext.backward(ctx.config, qdd_bar, ctx.intermediates, list(ctx.saved_tensors), any(need[5:]))
        del ctx.intermediates  # free the intermediates now, as autograd would
        q_bar, v_bar, tau_bar = grads[:3]
        return (None, None, q_bar if need[2] else None, v_bar if need[3] else None,
                tau_bar if need[4] else None, *grads[3:])


class NativeStep(torch.autograd.Function):
    """The LNN's whole observation-space step (atan2, torques, two accelerations, the Ralston
    combination, the trig observation) as one node of the kernel (``step_forward`` /
    ``step_backward``); ``action_to_torque`` (m, n): tau = clip(a, -1, 1) @ action_to_torque."""

    @staticmethod
    def forward(ctx, ext, config, action_to_torque, dt, obs, action, *params):
        out, ctx.intermediates = ext.step_forward(config, obs, action, action_to_torque, dt, list(params))
        ctx.ext, ctx.config, ctx.action_to_torque, ctx.dt = ext, config, action_to_torque, dt
        ctx.save_for_backward(*params)  # version-checked: no in-place update before backward
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, out_bar):
        need = ctx.needs_input_grad
        grads = ctx.ext.step_backward(ctx.config, out_bar, ctx.intermediates, ctx.action_to_torque, ctx.dt,
                                      list(ctx.saved_tensors), any(need[6:]))
        del ctx.intermediates  # free the intermediates now, as autograd would
        return (None, None, None, None, grads[0] if need[4] else None, grads[1] if need[5] else None, *grads[2:])


class NativeImagination(torch.autograd.Function):
    """A whole imagined rollout, T steps of ``a, logp = actor.sample(s, eps[t]); s = lnn(s, a)``,
    as one node of the kernel (``imagine_forward`` / ``imagine_backward``): states (T+1, B, obs)
    and log pi (T, B), differentiable with respect to the actor's parameters only.

    The actor is a ReLU MLP with outputs (mean, raw log std) and the agent's tanh-Gaussian
    sampling (log std clamped to [log_std_min, log_std_max]); the LNN is frozen (its parameters
    ``lnn_params`` get no gradient) and ``s0`` is data (no gradient).
    """

    @staticmethod
    def forward(ctx, ext, config, action_to_torque, dt, lnn_params, log_std_min, log_std_max, s0, eps,
                *actor_params):
        states, logp, ctx.intermediates = ext.imagine_forward(config, s0, eps, action_to_torque, dt,
                                                              list(actor_params), lnn_params,
                                                              log_std_min, log_std_max)
        ctx.ext, ctx.config, ctx.action_to_torque, ctx.dt = ext, config, action_to_torque, dt
        ctx.lnn_params, ctx.log_std_range = lnn_params, (log_std_min, log_std_max)
        ctx.save_for_backward(eps, *actor_params)
        return states, logp

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, states_bar, logp_bar):
        eps, *actor_params = ctx.saved_tensors
        grads = ctx.ext.imagine_backward(ctx.config, states_bar, logp_bar, ctx.intermediates, eps,
                                         ctx.action_to_torque, ctx.dt, actor_params, ctx.lnn_params,
                                         *ctx.log_std_range)
        del ctx.intermediates
        return (None,) * 9 + tuple(grads)


class NativeMLPImagination(torch.autograd.Function):
    """:class:`NativeImagination` for a ReLU-MLP dynamics model (the DNN): T steps of
    ``a, logp = actor.sample(s, eps[t]); s = net([s, clip(a, -1, 1) * action_scale])``, as one
    node of the kernel (``mlp_imagine_forward`` / ``mlp_imagine_backward``); differentiable with
    respect to the actor's parameters only (the model's ``model_params`` are frozen, ``s0`` is data).
    """

    @staticmethod
    def forward(ctx, ext, action_scale, model_params, log_std_min, log_std_max, s0, eps, *actor_params):
        states, logp, ctx.intermediates = ext.mlp_imagine_forward(s0, eps, action_scale, list(actor_params),
                                                                  model_params, log_std_min, log_std_max)
        ctx.ext, ctx.action_scale, ctx.model_params = ext, action_scale, model_params
        ctx.log_std_range = (log_std_min, log_std_max)
        ctx.save_for_backward(eps, *actor_params)
        return states, logp

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, states_bar, logp_bar):
        eps, *actor_params = ctx.saved_tensors
        grads = ctx.ext.mlp_imagine_backward(states_bar, logp_bar, ctx.intermediates, eps, ctx.action_scale,
                                             actor_params, ctx.model_params, *ctx.log_std_range)
        del ctx.intermediates
        return (None,) * 7 + tuple(grads)


@torch.no_grad()
def step_l1_loss_backward(ext, config, action_to_torque: torch.Tensor, dt: float, params: list[torch.Tensor],
                     obs: torch.Tensor, action: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean L1 loss of the next observation and its parameter gradients, written into the
    parameters' ``.grad`` in place: the step's forward and adjoint called directly, without an
    autograd graph, with autograd's conventions (d|e|/de = sign(e), 0 at 0).

    The same numbers as ``(lnn(obs, action) - target).abs().mean().backward()`` after zeroing
    the gradients; the V-net's output bias gets no gradient (dV/dq does not depend on it).
    """
    y, saved = ext.step_forward(config, obs, action, action_to_torque, dt, params)
    err = y - target
    loss = err.abs().mean()
    g = torch.sign(err).div_(err.numel())
    grads = ext.step_backward(config, g, saved, action_to_torque, dt, params, True)[2:]
    dst = [p.grad for p, gr in zip(params, grads) if gr is not None]
    src = [gr for gr in grads if gr is not None]
    try:
        torch._foreach_copy_(dst, src)
    except (TypeError, RuntimeError):  # a .grad that does not exist yet: create it this once
        for p, gr in zip(params, grads):
            if gr is not None:
                if p.grad is None:
                    p.grad = gr
                else:
                    p.grad.copy_(gr)
    return loss


@torch.no_grad()
def mlp_l1_backward(net, x: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """:func:`~physmbrl.models.mlp.relu_mlp_l1_backward` (mean L1 loss, gradients written into
    ``.grad``) as one call of the kernel where it applies (CPU float tensors of one dtype,
    contiguous parameters and ``.grad`` tensors, the kernel built), else those torch ops: the
    same numbers either way (the tests compare the two)."""
    layers = [m for m in net if isinstance(m, nn.Linear)]
    params = [p for lin in layers for p in (lin.weight, lin.bias)]
    for p in params:
        if p.grad is None:  # out=None would silently drop the result
            p.grad = torch.empty_like(p)
    ext = _mlp_l1_kernel(x, target, params)
    if ext is None:
        return relu_mlp_l1_backward(net, x, target)
    return ext.mlp_l1_backward(x, target, params, [p.grad for p in params])


def _mlp_l1_kernel(x: torch.Tensor, target: torch.Tensor, params: list[torch.Tensor]):
    """The extension if ``mlp_l1_backward`` applies to these tensors, else None."""
    if not x.is_cpu or x.dtype not in (torch.float32, torch.float64) or target.dtype != x.dtype:
        return None
    for p in params:
        if (p.dtype != x.dtype or p.grad.dtype != x.dtype or not p.is_cpu or not p.is_contiguous()
                or not p.grad.is_contiguous()):
            return None
    return load_extension()
