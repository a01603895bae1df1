"""The LNN's fast path in pure torch: the closed-form acceleration and its hand-derived adjoint.

What the model runs unless a backend has installed a faster equivalent of it (see
:attr:`LNN.accelerator <physmbrl.models.lnn.model.LNN>`); such an equivalent computes the
same quantities in the same order, and this module is its line-by-line reference in the tests.

The acceleration q'' = M^{-1}(tau + d(T - V)/dq - Mdot v), with T = 1/2 v^T M v, M = L L^T
and Mdot = Ldot L^T + L Ldot^T, needs only three passes through the two softplus MLPs, each a
chain of matrix products and products with sigmoid(z) (softplus' = sigmoid), no Jacobian:

- Ldot = sum_k dL/dq_k v_k: the L-net's forward pass with its JVP along dx/dt (x = x(q));
- dT/dq: with the cotangent dT/dl = [v_i (L^T v)_j] at each Cholesky entry l_p = L_ij held
  fixed, one hand-written reverse pass (VJP) through the L-net;
- dV/dq: one reverse pass through the V-net's hidden layers (V itself is not needed).

Naming: ``l_*`` / ``v_*`` belong to the L-net / V-net; ``l_vec`` is the net's output mapped to
the n(n+1)/2 Cholesky entries (diagonal first), ``dkin_*`` derivatives of the kinetic energy
T, ``dlag_*`` of T - V; ``*_dot`` a time derivative (the JVP along v); ``grad_h`` / ``grad_z``
the reverse pass's gradient at a hidden layer's output / pre-activation; in the backward,
``<name>_bar`` is the adjoint of the forward quantity ``<name>``.

Parameters are taken in the order of :meth:`LNN.lagrangian_params`: W_0, b_0, ..., W_K, b_K of
the L-net, then of the V-net (K hidden layers).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor


class FastLayout(NamedTuple):
    """What the fast acceleration needs of the LNN besides the inputs and parameters."""

    n: int
    n_prismatic: int
    n_revolute: int
    n_hidden: int                 # K hidden layers in each net
    diag_eps: float
    cholesky_scatter: Tensor      # (P, n*n): L.flatten() = l_vec @ cholesky_scatter
    cholesky_gather: Tensor       # (n*n, P): its transpose, flat n x n -> Cholesky entries
    diag_mask: Tensor             # (P,) bool: the diagonal entries (the first n)
    prismatic_idx: Tensor
    revolute_idx: Tensor


N_FIXED_SAVED = 15  # the tensors of acceleration_forward's saved tuple before the per-layer ones


def acceleration_forward(layout: FastLayout, q: Tensor, v: Tensor, tau: Tensor,
                         params: tuple[Tensor, ...]) -> tuple[Tensor, tuple[Tensor, ...]]:
    """q'' (B, n) and the tensors :func:`acceleration_backward` needs."""
    n, n_p, n_r, K = layout.n, layout.n_prismatic, layout.n_revolute, layout.n_hidden
    pri, rev, mask = layout.prismatic_idx, layout.revolute_idx, layout.diag_mask
    n_l = 2 * (K + 1)
    l_weights, l_biases = params[0:n_l:2], params[1:n_l:2]
    v_weights, v_biases = params[n_l::2], params[n_l + 1::2]
    B = q.shape[0]
    q_rev, v_rev = q[:, rev], v[:, rev]
    cos_q, sin_q = torch.cos(q_rev), torch.sin(q_rev)
    x = torch.cat([q[:, pri], cos_q, sin_q], dim=1)
    x_dot = torch.cat([v[:, pri], -sin_q * v_rev, cos_q * v_rev], dim=1)
    # L-net forward and its JVP along v
    l_h, l_h_dot, l_sigmoid, l_z_dot = [x], [x_dot], [], []
    h, h_dot = x, x_dot
    for l in range(K):
        z = torch.addmm(l_biases[l], h, l_weights[l].t())
        sg = torch.sigmoid(z)
        z_dot = h_dot @ l_weights[l].t()
        h_dot = sg * z_dot
        h = F.softplus(z)
        l_sigmoid.append(sg); l_z_dot.append(z_dot); l_h.append(h); l_h_dot.append(h_dot)
    l_out = torch.addmm(l_biases[K], h, l_weights[K].t())
    l_out_dot = h_dot @ l_weights[K].t()
    sigmoid_out = torch.sigmoid(l_out)
    l_vec = torch.where(mask, F.softplus(l_out) + layout.diag_eps, l_out)
    dlvec_dout = torch.where(mask, sigmoid_out, 1.0)
    l_vec_dot = dlvec_dout * l_out_dot
    L = (l_vec @ layout.cholesky_scatter).view(B, n, n)
    L_dot = (l_vec_dot @ layout.cholesky_scatter).view(B, n, n)
    v_col = v.unsqueeze(2)
    LT_v = torch.bmm(L.transpose(1, 2), v_col)
    LdotT_v = torch.bmm(L_dot.transpose(1, 2), v_col)
    Mdot_v = torch.bmm(L_dot, LT_v) + torch.bmm(L, LdotT_v)
    dkin_dlvec = (v_col * LT_v.transpose(1, 2)).view(B, n * n) @ layout.cholesky_gather
    dkin_dout = dlvec_dout * dkin_dlvec
    # L-net reverse pass with cotangent dT/d(l_out): grad_h_K = dkin_dout W_K, ...
    g = dkin_dout @ l_weights[K]
    l_grad_h, l_grad_z = [None] * K, [None] * K
    for l in reversed(range(K)):
        l_grad_h[l] = g
        l_grad_z[l] = g * l_sigmoid[l]
        g = l_grad_z[l] @ l_weights[l]
    dkin_dx = g
    # V-net hidden layers and reverse pass with cotangent 1 (from W_K of its linear output)
    h, v_h, v_sigmoid = x, [x], []
    for l in range(K):
        z = torch.addmm(v_biases[l], h, v_weights[l].t())
        v_sigmoid.append(torch.sigmoid(z))
        if l < K - 1:
            h = F.softplus(z)
            v_h.append(h)
    g = v_weights[K].expand(B, -1)
    v_grad_h, v_grad_z = [None] * K, [None] * K
    for l in reversed(range(K)):
        v_grad_h[l] = g
        v_grad_z[l] = g * v_sigmoid[l]
        g = v_grad_z[l] @ v_weights[l]
    dlag_dx_pri, dlag_dx_cos, dlag_dx_sin = (dkin_dx - g).split([n_p, n_r, n_r], dim=1)
    dlag_dq = torch.empty_like(q)
    dlag_dq[:, pri] = dlag_dx_pri
    dlag_dq[:, rev] = cos_q * dlag_dx_sin - sin_q * dlag_dx_cos
    rhs = (tau + dlag_dq).unsqueeze(2) - Mdot_v
    qdd = torch.cholesky_solve(rhs, L)
    saved = (v, cos_q, sin_q, dlag_dx_cos, dlag_dx_sin, l_out_dot, sigmoid_out, dlvec_dout, dkin_dlvec,
             dkin_dout, L, L_dot, LT_v, LdotT_v, qdd,
             *l_h, *l_h_dot, *l_sigmoid, *l_z_dot, *l_grad_h, *l_grad_z, *v_h, *v_sigmoid, *v_grad_h, *v_grad_z)
    return qdd.squeeze(2), saved


def acceleration_backward(layout: FastLayout, wgrad: bool, qdd_bar: Tensor, saved: tuple[Tensor, ...],
                          params: tuple[Tensor, ...]) -> tuple:
    """Gradients of (q, v, tau, *params) from that of q''; parameter gradients only if ``wgrad``.

    Each block reverses the forward lines its comment names.
    """
    n, n_p, n_r, K = layout.n, layout.n_prismatic, layout.n_revolute, layout.n_hidden
    pri, rev, mask = layout.prismatic_idx, layout.revolute_idx, layout.diag_mask
    (v, cos_q, sin_q, dlag_dx_cos, dlag_dx_sin, l_out_dot, sigmoid_out, dlvec_dout, dkin_dlvec,
     dkin_dout, L, L_dot, LT_v, LdotT_v, qdd) = saved[:N_FIXED_SAVED]
    per_layer = saved[N_FIXED_SAVED:]
    l_h, l_h_dot = per_layer[:K + 1], per_layer[K + 1:2 * K + 2]
    (l_sigmoid, l_z_dot, l_grad_h, l_grad_z, v_h, v_sigmoid, v_grad_h, v_grad_z) = (
        per_layer[2 * K + 2 + i * K:2 * K + 2 + (i + 1) * K] for i in range(8))
    n_l = 2 * (K + 1)
    l_weights, v_weights = params[0:n_l:2], params[n_l::2]
    B = v.shape[0]
    l_param_bar = [None] * n_l   # (W, b) gradients of the L-net, layer by layer
    v_param_bar = [None] * n_l
    # qdd = M^{-1} rhs, rhs = tau + dlag_dq - Mdot_v
    rhs_bar = torch.cholesky_solve(qdd_bar.unsqueeze(2), L)
    L_bar = -torch.bmm(rhs_bar, qdd.transpose(1, 2))
    L_bar = torch.bmm(L_bar + L_bar.transpose(1, 2), L)
    tau_bar = rhs_bar.squeeze(2)  # also the adjoint of dlag_dq
    # dlag_dq[pri] = dlag_dx_pri, dlag_dq[rev] = cos_q * dlag_dx_sin - sin_q * dlag_dx_cos
    dlag_dq_rev_bar = tau_bar[:, rev]
    dlag_dx_bar = torch.cat([tau_bar[:, pri], -sin_q * dlag_dq_rev_bar, cos_q * dlag_dq_rev_bar], dim=1)
    cos_q_bar = dlag_dx_sin * dlag_dq_rev_bar
    sin_q_bar = -dlag_dx_cos * dlag_dq_rev_bar
    # V-net reverse chain (dlag_dx = dkin_dx - dV_dx): grad_z_l = grad_h_l * sig_l, grad_h_{l-1} = grad_z_l W_l
    g = -dlag_dx_bar
    v_sigmoid_bar = [None] * K
    for l in range(K):
        if wgrad:
            v_param_bar[2 * l] = v_grad_z[l].t() @ g
        grad_z_bar = g @ v_weights[l].t()
        v_sigmoid_bar[l] = grad_z_bar * v_grad_h[l]
        g = grad_z_bar * v_sigmoid[l]
    if wgrad:
        v_param_bar[2 * K] = g.sum(0, keepdim=True)
    # V-net forward chain: z_l = h_{l-1} W_l^T + b_l, sig_l = sigmoid(z_l), h_l = softplus(z_l)
    h_bar = None
    for l in reversed(range(K)):
        sg = v_sigmoid[l]
        z_bar = v_sigmoid_bar[l] * sg * (1 - sg)
        if h_bar is not None:
            z_bar = z_bar + h_bar * sg
        if wgrad:
            v_param_bar[2 * l] = v_param_bar[2 * l] + z_bar.t() @ v_h[l]
            v_param_bar[2 * l + 1] = z_bar.sum(0)
        h_bar = z_bar @ v_weights[l]
    x_bar = h_bar
    # L-net reverse chain: grad_h_K = dkin_dout W_K, grad_z_l = grad_h_l * sig_l, grad_h_{l-1} = grad_z_l W_l
    g = dlag_dx_bar
    l_sigmoid_bar = [None] * K
    for l in range(K):
        if wgrad:
            l_param_bar[2 * l] = l_grad_z[l].t() @ g
        grad_z_bar = g @ l_weights[l].t()
        l_sigmoid_bar[l] = grad_z_bar * l_grad_h[l]
        g = grad_z_bar * l_sigmoid[l]
    if wgrad:
        l_param_bar[2 * K] = dkin_dout.t() @ g
    dkin_dout_bar = g @ l_weights[K].t()
    # dkin_dout = dlvec_dout * dkin_dlvec, dkin_dlvec = the Cholesky entries of v (L^T v)^T
    dlvec_dout_bar = dkin_dout_bar * dkin_dlvec
    v_LTv_bar = ((dkin_dout_bar * dlvec_dout) @ layout.cholesky_scatter).view(B, n, n)
    v_col = v.unsqueeze(2)
    v_bar = torch.bmm(v_LTv_bar, LT_v)
    LT_v_bar = torch.bmm(v_LTv_bar.transpose(1, 2), v_col)
    # Mdot_v = L_dot LT_v + L LdotT_v  (rhs -= Mdot_v)
    Mdot_v_bar = -rhs_bar
    L_dot_bar = torch.bmm(Mdot_v_bar, LT_v.transpose(1, 2))
    LT_v_bar = LT_v_bar + torch.bmm(L_dot.transpose(1, 2), Mdot_v_bar)
    L_bar = L_bar + torch.bmm(Mdot_v_bar, LdotT_v.transpose(1, 2))
    LdotT_v_bar = torch.bmm(L.transpose(1, 2), Mdot_v_bar)
    # LT_v = L^T v, LdotT_v = L_dot^T v
    L_bar = L_bar + torch.bmm(v_col, LT_v_bar.transpose(1, 2))
    v_bar = v_bar + torch.bmm(L, LT_v_bar)
    L_dot_bar = L_dot_bar + torch.bmm(v_col, LdotT_v_bar.transpose(1, 2))
    v_bar = v_bar + torch.bmm(L_dot, LdotT_v_bar)
    # L = mat(l_vec), L_dot = mat(l_vec_dot)
    l_vec_bar = L_bar.view(B, n * n) @ layout.cholesky_gather
    l_vec_dot_bar = L_dot_bar.view(B, n * n) @ layout.cholesky_gather
    # l_vec_dot = dlvec_dout * l_out_dot; l_vec = where(mask, softplus(l_out) + eps, l_out);
    # dlvec_dout = where(mask, sigmoid(l_out), 1)
    dlvec_dout_bar = dlvec_dout_bar + l_vec_dot_bar * l_out_dot
    l_out_dot_bar = l_vec_dot_bar * dlvec_dout
    l_out_bar = torch.where(mask, (l_vec_bar + dlvec_dout_bar * (1 - sigmoid_out)) * sigmoid_out, l_vec_bar)
    # l_out = h_K W_K^T + b_K, l_out_dot = h_dot_K W_K^T
    if wgrad:
        l_param_bar[2 * K] = l_param_bar[2 * K] + l_out_bar.t() @ l_h[K] + l_out_dot_bar.t() @ l_h_dot[K]
        l_param_bar[2 * K + 1] = l_out_bar.sum(0)
    h_bar = l_out_bar @ l_weights[K]
    h_dot_bar = l_out_dot_bar @ l_weights[K]
    # hidden layers: z = h W^T + b, sg = sigmoid(z), z_dot = h_dot W^T, h_dot' = sg * z_dot, h' = softplus(z)
    for l in reversed(range(K)):
        sg = l_sigmoid[l]
        sg_bar = l_sigmoid_bar[l] + h_dot_bar * l_z_dot[l]
        z_dot_bar = h_dot_bar * sg
        z_bar = h_bar * sg + sg_bar * sg * (1 - sg)
        if wgrad:
            l_param_bar[2 * l] = l_param_bar[2 * l] + z_bar.t() @ l_h[l] + z_dot_bar.t() @ l_h_dot[l]
            l_param_bar[2 * l + 1] = z_bar.sum(0)
        h_bar = z_bar @ l_weights[l]
        h_dot_bar = z_dot_bar @ l_weights[l]
    x_bar = x_bar + h_bar
    # x = [q_pri, cos q_rev, sin q_rev], x_dot = [v_pri, -sin q_rev v_rev, cos q_rev v_rev]
    x_pri_bar, x_cos_bar, x_sin_bar = x_bar.split([n_p, n_r, n_r], dim=1)
    xd_pri_bar, xd_cos_bar, xd_sin_bar = h_dot_bar.split([n_p, n_r, n_r], dim=1)
    v_rev = v[:, rev]
    cos_q_bar = cos_q_bar + x_cos_bar + xd_sin_bar * v_rev
    sin_q_bar = sin_q_bar + x_sin_bar - xd_cos_bar * v_rev
    q_bar = torch.empty_like(v)
    q_bar[:, pri] = x_pri_bar
    q_bar[:, rev] = cos_q * sin_q_bar - sin_q * cos_q_bar
    v_bar = v_bar.squeeze(2)
    v_bar[:, pri] += xd_pri_bar
    v_bar[:, rev] += cos_q * xd_sin_bar - sin_q * xd_cos_bar
    grads = []
    for i in range(K + 1):
        grads += [l_param_bar[2 * i], l_param_bar[2 * i + 1]]
    for i in range(K + 1):
        grads += [v_param_bar[2 * i], v_param_bar[2 * i + 1]]
    grads[-1] = None  # V-net output bias: dV/dq does not depend on it
    if not wgrad:
        grads = [None] * len(grads)
    return (q_bar, v_bar, tau_bar, *grads)


class FastAcceleration(torch.autograd.Function):
    """q'' as one autograd node: forward :func:`acceleration_forward`, backward its adjoint
    :func:`acceleration_backward`.  First order only (training needs no double backward)."""

    @staticmethod
    def forward(ctx, layout: FastLayout, q, v, tau, *params):
        qdd, saved = acceleration_forward(layout, q, v, tau, params)
        ctx.layout = layout
        ctx.save_for_backward(*params, *saved)
        return qdd

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, qdd_bar):
        need = ctx.needs_input_grad
        n_params = 4 * (ctx.layout.n_hidden + 1)
        saved = ctx.saved_tensors
        grads = acceleration_backward(ctx.layout, any(need[4:]), qdd_bar.contiguous(), saved[n_params:],
                                      saved[:n_params])
        q_bar, v_bar, tau_bar = grads[:3]
        return (None, q_bar if need[1] else None, v_bar if need[2] else None,
                tau_bar if need[3] else None, *grads[3:])
