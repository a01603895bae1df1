"""The Lagrangian network (LNN) of the paper: a learned M(q) = L(q) L(q)^T and V(q).

Why this module is shaped the way it is
---------------------------------------
The model-based agent calls this model ~1e4 times per episode for model learning and
backpropagates through 16-step imagined rollouts ~1e3 times, always at batch 64.  The
straightforward implementation builds reverse-mode Jacobians of the networks with
``create_graph``.  The *fast path* here instead differentiates the two MLPs in closed form
(softplus' = sigmoid), forming no Jacobian at all: the dynamics need only

    Ldot = sum_k dL/dq_k qdot_k            one forward-mode pass of the L-net along qdot,
    [qdot^T dL/dq_k L^T qdot]_k           one reverse pass of the L-net (fixed cotangent),
    dV/dq                                 one reverse pass of the V-net's hidden layers,

each a chain of matrix products and products with sigmoid(z_l).  The whole acceleration is
one autograd node (``_FastAcceleration``) whose backward is the hand-derived adjoint of that
computation; ``derivatives="autograd"`` runs the same closed-form forward under autograd
instead (the reference for the hand-written backward).

A *generic path* (:func:`acceleration_generic`) takes any torch callables q -> L(q) and
q -> V(q) and differentiates them with ``torch.func.jvp``, applying the textbook formula
literally.  It is the correctness anchor of the hand-derived fast path (the tests compare
the two to 1e-10 in float64) and it lets a user plug in other networks or a known L, V.

Model
-----
- Input transform x(q): prismatic coordinates raw, revolute ones as (cos q, sin q); read
  from the System, never from its name.
- L-net: MLP(x; hidden, softplus) -> n(n+1)/2 numbers: the n diagonal entries first, passed
  through ``softplus(.) + diag_eps`` so the diagonal is strictly positive (then L is
  invertible and M = L L^T symmetric positive definite for *any* weights), then the strictly
  lower entries in row-major order, unconstrained.
- V-net: MLP(x; hidden, softplus) -> 1.
- q'' = M^{-1}(tau - C(q, q') q' - dV/dq) with
  C q' = (d(M q')/dq) q' - 1/2 d(q'^T M q')/dq, tau = B clip(a, -1, 1) (B the System's
  actuation matrix: zero torque on passive joints).  M^{-1} is applied with two triangular
  solves on L (``torch.cholesky_solve``), never an explicit inverse.
- One step: Ralston's RK2 (alpha = 2/3, weights 1/4, 3/4) over the System's dt, the same
  scheme as ``Simulator(integrator='rk2')``.
- ``forward(obs, action) -> next_obs`` in the observation layout of
  :class:`physmbrl.tasks.SwingUpTask`: [prismatic x, (cos q_i, sin q_i) interleaved per
  revolute joint, all velocities].

Everything public works on every path.
"""

from __future__ import annotations

from functools import partial
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

RALSTON_ALPHA = 2.0 / 3.0
DERIVATIVES = ("fast", "autograd", "generic")
KERNELS = ("auto", "native", "torch")
DEFAULT_DIAG_EPS = 1e-3

__all__ = ["LNN", "SoftplusMLP", "acceleration_generic", "mass_matrix_coriolis_generic"]


class SoftplusMLP(nn.Module):
    """Plain MLP with softplus hidden activations and a linear output layer.

    Softplus (not ReLU) because the LNN needs smooth second derivatives of L(q): the
    Coriolis term contains dL/dq, and training backpropagates through it.
    """

    def __init__(self, n_in: int, hidden: Sequence[int], n_out: int):
        super().__init__()
        sizes = [n_in, *hidden, n_out]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:]))

    def forward(self, x: Tensor) -> Tensor:
        for lin in self.layers[:-1]:
            x = F.softplus(lin(x))
        return self.layers[-1](x)


def _directional_derivatives(fn: Callable[[Tensor], Tensor], q: Tensor) -> list[Tensor]:
    """[d fn(q) / d q_k for k in range(n)] by forward mode, one jvp per coordinate.

    ``fn`` maps a batch (B, n) row-wise to (B, ...); the tangent e_k is the same for every
    row, so each jvp gives the per-sample partial derivative.
    """
    n = q.shape[-1]
    out = []
    for k in range(n):
        e = torch.zeros_like(q)
        e[..., k] = 1.0
        out.append(torch.func.jvp(fn, (q,), (e,))[1])
    return out


def mass_matrix_coriolis_generic(L_fn: Callable[[Tensor], Tensor], q: Tensor, v: Tensor
                                 ) -> tuple[Tensor, Tensor]:
    """M(q) = L L^T and C(q, v) v = (d(M v)/dq) v - 1/2 d(v^T M v)/dq, literally.

    Obviously-correct reference: forward-mode jvp of the two expressions in each coordinate.
    """
    def M_fn(qq):
        L = L_fn(qq)
        return L @ L.transpose(-1, -2)

    def Mv_fn(qq):
        return (M_fn(qq) @ v.unsqueeze(-1)).squeeze(-1)

    def T2_fn(qq):  # v^T M v
        return (v * Mv_fn(qq)).sum(-1)

    M = M_fn(q)
    dMv = torch.stack(_directional_derivatives(Mv_fn, q), dim=-1)  # (B, n, n): [.., i, k]
    dT2 = torch.stack(_directional_derivatives(T2_fn, q), dim=-1)  # (B, n)
    Cv = (dMv @ v.unsqueeze(-1)).squeeze(-1) - 0.5 * dT2
    return M, Cv


def acceleration_generic(L_fn: Callable[[Tensor], Tensor], V_fn: Callable[[Tensor], Tensor],
                         q: Tensor, v: Tensor, tau: Tensor) -> Tensor:
    """q'' = M^{-1}(tau - C v - dV/dq) for arbitrary torch callables q -> L(q), q -> V(q).

    ``L_fn``: (B, n) -> (B, n, n) (any square matrix; M = L L^T), ``V_fn``: (B, n) -> (B,)
    or (B, 1).  Derivatives by ``torch.func.jvp``; the solve by ``torch.linalg.solve``.
    Slow but independent of the fast path's hand-derived formulas.
    """
    M, Cv = mass_matrix_coriolis_generic(L_fn, q, v)

    def V_flat(qq):
        return V_fn(qq).reshape(qq.shape[:-1])

    dV = torch.stack(_directional_derivatives(V_flat, q), dim=-1)
    return torch.linalg.solve(M, (tau - Cv - dV).unsqueeze(-1)).squeeze(-1)


def _cholesky_solve_unrolled(L: Tensor, r: Tensor) -> Tensor:
    """(L L^T)^{-1} r by forward and back substitution unrolled over n (for torch.compile)."""
    n = L.shape[-1]
    y: list[Tensor] = []
    for i in range(n):
        acc = r[:, i]
        for j in range(i):
            acc = acc - L[:, i, j] * y[j]
        y.append(acc / L[:, i, i])
    x: list[Tensor | None] = [None] * n
    for i in reversed(range(n)):
        acc = y[i]
        for j in range(i + 1, n):
            acc = acc - L[:, j, i] * x[j]
        x[i] = acc / L[:, i, i]
    return torch.stack(x, dim=1)


class _CholeskySolve(torch.autograd.Function):
    """x = (L L^T)^{-1} r for lower-triangular L, with a cheap hand-written backward.

    torch.cholesky_solve's own backward costs ~10x its forward for batches of tiny
    matrices; this one needs one more solve and three small batched products:
    grad_r = M^{-1} g,  grad_M = -grad_r x^T,  grad_L = tril((grad_M + grad_M^T) L).
    First-order only (the LNN's training needs no double backward through the solve).
    """

    @staticmethod
    def forward(ctx, L: Tensor, r: Tensor) -> Tensor:
        x = torch.cholesky_solve(r, L)
        ctx.save_for_backward(L, x)
        return x

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g: Tensor):
        L, x = ctx.saved_tensors
        gr = torch.cholesky_solve(g, L)
        gL = None
        if ctx.needs_input_grad[0]:
            S = torch.bmm(gr, x.transpose(1, 2))
            gL = torch.bmm(S + S.transpose(1, 2), L).neg_().tril_()
        return gL, gr


def _fast_forward(n: int, n_p: int, n_r: int, K: int, eps: float, S, ST, mask, pri, rev,
                  q, v, tau, *params):
    """Forward of :class:`_FastAcceleration`: (q'', *the tensors its backward needs)."""
    nl = 2 * (K + 1)
    lW, lb = params[0:nl:2], params[1:nl:2]
    vW, vb = params[nl::2], params[nl + 1::2]
    B = q.shape[0]
    qr, vr = q[:, rev], v[:, rev]
    c, s = torch.cos(qr), torch.sin(qr)
    x = torch.cat([q[:, pri], c, s], dim=1)
    dx = torch.cat([v[:, pri], -s * vr, c * vr], dim=1)
    # L-net forward and JVP along v
    hs, dhs, sig, es = [x], [dx], [], []
    h, dh = x, dx
    for l in range(K):
        z = torch.addmm(lb[l], h, lW[l].t())
        sg = torch.sigmoid(z)
        e = dh @ lW[l].t()
        dh = sg * e
        h = F.softplus(z)
        sig.append(sg); es.append(e); hs.append(h); dhs.append(dh)
    out = torch.addmm(lb[K], h, lW[K].t())
    dout = dh @ lW[K].t()
    so = torch.sigmoid(out)
    lp = torch.where(mask, F.softplus(out) + eps, out)
    gd = torch.where(mask, so, 1.0)
    ldot = gd * dout
    L = (lp @ S).view(B, n, n)
    Ld = (ldot @ S).view(B, n, n)
    vc = v.unsqueeze(2)
    u = torch.bmm(L.transpose(1, 2), vc)
    w = torch.bmm(Ld.transpose(1, 2), vc)
    Mdv = torch.bmm(Ld, u) + torch.bmm(L, w)
    gath = (vc * u.transpose(1, 2)).view(B, n * n) @ ST
    cot = gd * gath
    # L-net reverse pass: g_K = cot W_o, a_l = g_l * sigma_l, g_{l-1} = a_l W_l
    g = cot @ lW[K]
    gl, al = [None] * K, [None] * K
    for l in reversed(range(K)):
        gl[l] = g
        al[l] = g * sig[l]
        g = al[l] @ lW[l]
    gxL = g
    # V-net hidden layers and reverse pass
    hV, hVs, sigV = x, [x], []
    for l in range(K):
        z = torch.addmm(vb[l], hV, vW[l].t())
        sigV.append(torch.sigmoid(z))
        if l < K - 1:
            hV = F.softplus(z)
            hVs.append(hV)
    g = vW[K].expand(B, -1)
    gVl, aVl = [None] * K, [None] * K
    for l in reversed(range(K)):
        gVl[l] = g
        aVl[l] = g * sigV[l]
        g = aVl[l] @ vW[l]
    gp, gc, gs = (gxL - g).split([n_p, n_r, n_r], dim=1)
    gq = torch.empty_like(q)
    gq[:, pri] = gp
    gq[:, rev] = c * gs - s * gc
    rhs = (tau + gq).unsqueeze(2) - Mdv
    qdd = torch.cholesky_solve(rhs, L)
    return (qdd.squeeze(2), v, c, s, gc, gs, out, dout, so, gd, gath, cot, L, Ld, u, w, qdd,
            *hs, *dhs, *sig, *es, *gl, *al, *hVs, *sigV, *gVl, *aVl)


def _fast_backward(n: int, n_p: int, n_r: int, K: int, wgrad: bool, S, ST, mask, pri, rev,
                   gbar, v, c, s, gc, gs, out, dout, so, gd, gath, cot, L, Ld, u, w, qdd, *sv):
    """Backward of :class:`_FastAcceleration`: gradients of (q, v, tau, *params)."""
    npar = 4 * (K + 1)
    params, sv = sv[:npar], sv[npar:]
    nl = 2 * (K + 1)
    lW, vW = params[0:nl:2], params[nl::2]
    hs, sv = sv[:K + 1], sv[K + 1:]
    dhs, sv = sv[:K + 1], sv[K + 1:]
    sig, sv = sv[:K], sv[K:]
    es, sv = sv[:K], sv[K:]
    gl, sv = sv[:K], sv[K:]
    al, sv = sv[:K], sv[K:]
    hVs, sv = sv[:K], sv[K:]
    sigV, sv = sv[:K], sv[K:]
    gVl, aVl = sv[:K], sv[K:2 * K]
    B = v.shape[0]
    gW = [None] * (2 * (K + 1))   # L-net (W, b) grads, then V-net below
    gVW = [None] * (2 * (K + 1))
    # qdd = M^{-1} rhs, rhs = tau + gq - Mdv
    rb = torch.cholesky_solve(gbar.unsqueeze(2), L)           # rhs bar (B, n, 1)
    Lbar = -torch.bmm(rb, qdd.transpose(1, 2))
    Lbar = torch.bmm(Lbar + Lbar.transpose(1, 2), L)
    r = rb.squeeze(2)
    # gq[pri] = gp, gq[rev] = c*gs - s*gc
    gqr = r[:, rev]
    gx = torch.cat([r[:, pri], -s * gqr, c * gqr], dim=1)      # d/d(gxL - gV)
    cbar = gs * gqr
    sbar = -gc * gqr
    # V-net reverse chain: g_{l-1} = a_l W_l, a_l = g_l * sigmaV_l, g_K = wV_o
    g = -gx
    sigVbar = [None] * K
    for l in range(K):
        if wgrad:
            gVW[2 * l] = aVl[l].t() @ g
        abar = g @ vW[l].t()
        sigVbar[l] = abar * gVl[l]
        g = abar * sigV[l]
    if wgrad:
        gVW[2 * K] = g.sum(0, keepdim=True)
    # V-net forward chain: z_l = h_{l-1} W_l^T + b_l, sigmaV_l = sig(z_l), h_l = sp(z_l)
    hbar = None
    for l in reversed(range(K)):
        sg = sigV[l]
        zbar = sigVbar[l] * sg * (1 - sg)
        if hbar is not None:
            zbar = zbar + hbar * sg
        if wgrad:
            gVW[2 * l] = gVW[2 * l] + zbar.t() @ hVs[l]
            gVW[2 * l + 1] = zbar.sum(0)
        hbar = zbar @ vW[l]
    xbar = hbar
    # L-net reverse chain: g_K = cot W_o, a_l = g_l * sigma_l, g_{l-1} = a_l W_l
    g = gx
    sigbar = [None] * K
    for l in range(K):
        if wgrad:
            gW[2 * l] = al[l].t() @ g
        abar = g @ lW[l].t()
        sigbar[l] = abar * gl[l]
        g = abar * sig[l]
    if wgrad:
        gW[2 * K] = cot.t() @ g
    cotbar = g @ lW[K].t()
    # cot = gd * gath, gath = gather(v u^T)
    gdbar = cotbar * gath
    Nbar = ((cotbar * gd) @ S).view(B, n, n)
    vc = v.unsqueeze(2)
    vbar = torch.bmm(Nbar, u)
    ubar = torch.bmm(Nbar.transpose(1, 2), vc)
    # Mdv = Ld u + L w  (rhs -= Mdv)
    Mb = -rb
    Ldbar = torch.bmm(Mb, u.transpose(1, 2))
    ubar = ubar + torch.bmm(Ld.transpose(1, 2), Mb)
    Lbar = Lbar + torch.bmm(Mb, w.transpose(1, 2))
    wbar = torch.bmm(L.transpose(1, 2), Mb)
    # u = L^T v, w = Ld^T v
    Lbar = Lbar + torch.bmm(vc, ubar.transpose(1, 2))
    vbar = vbar + torch.bmm(L, ubar)
    Ldbar = Ldbar + torch.bmm(vc, wbar.transpose(1, 2))
    vbar = vbar + torch.bmm(Ld, wbar)
    # L = mat(lp), Ld = mat(ldot)
    lpbar = Lbar.view(B, n * n) @ ST
    ldbar = Ldbar.view(B, n * n) @ ST
    # ldot = gd * dout; lp = where(mask, sp(out) + eps, out); gd = where(mask, sig(out), 1)
    gdbar = gdbar + ldbar * dout
    doutbar = ldbar * gd
    outbar = torch.where(mask, (lpbar + gdbar * (1 - so)) * so, lpbar)
    # out = h_K W_o^T + b_o, dout = dh_K W_o^T
    if wgrad:
        gW[2 * K] = gW[2 * K] + outbar.t() @ hs[K] + doutbar.t() @ dhs[K]
        gW[2 * K + 1] = outbar.sum(0)
    hbar = outbar @ lW[K]
    dhbar = doutbar @ lW[K]
    # hidden layers: z = h W^T + b, sg = sig(z), e = dh W^T, dh' = sg * e, h' = sp(z)
    for l in reversed(range(K)):
        sg = sig[l]
        sb = sigbar[l] + dhbar * es[l]
        ebar = dhbar * sg
        zbar = hbar * sg + sb * sg * (1 - sg)
        if wgrad:
            gW[2 * l] = gW[2 * l] + zbar.t() @ hs[l] + ebar.t() @ dhs[l]
            gW[2 * l + 1] = zbar.sum(0)
        hbar = zbar @ lW[l]
        dhbar = ebar @ lW[l]
    xbar = xbar + hbar
    # x = [q_p, c, s], dx = [v_p, -s v_r, c v_r], c = cos q_r, s = sin q_r
    xp, xc, xs = xbar.split([n_p, n_r, n_r], dim=1)
    dp, dc, ds = dhbar.split([n_p, n_r, n_r], dim=1)
    vr = v[:, rev]
    cbar = cbar + xc + ds * vr
    sbar = sbar + xs - dc * vr
    qbar = torch.empty_like(v)
    qbar[:, pri] = xp
    qbar[:, rev] = c * sbar - s * cbar
    vbar = vbar.squeeze(2)
    vbar[:, pri] += dp
    vbar[:, rev] += c * ds - s * dc
    grads = []
    for i in range(K + 1):
        grads += [gW[2 * i], gW[2 * i + 1]]
    for i in range(K + 1):
        grads += [gVW[2 * i], gVW[2 * i + 1]]
    grads[-1] = None  # V-net output bias: dV/dq does not depend on it
    if not wgrad:
        grads = [None] * len(grads)
    return (qbar, vbar, r, *grads)


class _FastAcceleration(torch.autograd.Function):
    """q'' of the standard LNN with a hand-written backward (the whole acceleration = 1 node).

    The forward (:func:`_fast_forward`) is the closed-form computation of the module
    docstring; the backward (:func:`_fast_backward`) is its adjoint, derived by hand line by
    line (comments name the forward line each block reverses).  (Compiling these two plain
    tensor functions with ``torch.compile`` gained only ~10-15 %; ``LNN(compile=True)``
    compiles the whole closed-form forward with AOTAutograd instead.)  The tests compare
    values and gradients
    (weights, q, v, tau) with autograd and with ``torch.func.jvp`` of the generic path.
    First order only (training needs no double backward).
    """

    @staticmethod
    def forward(ctx, model, q, v, tau, *params):
        K = len(model.hidden)
        native = model._native_handle()
        ctx.native, ctx.model, ctx.K = native, model, K
        if native is not None:  # the same computation in C++ (lnn_native.cpp)
            ext, cfg = native
            qdd, ctx.intermediates = ext.forward(cfg, q, v, tau, list(params))
            ctx.save_for_backward(*params)  # version-checked: no in-place update before backward
            return qdd
        outs = _fast_forward(model.n, model.n_p, model.n_r, K, model.diag_eps, model._S,
                             model._ST, model._diag_mask, model._pri, model._rev,
                             q, v, tau, *params)
        ctx.model, ctx.K = model, K
        ctx.save_for_backward(*outs[1:17], *params, *outs[17:])
        return outs[0]

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gbar):
        model, K = ctx.model, ctx.K
        need = ctx.needs_input_grad
        wgrad = any(need[4:])
        if ctx.native is not None:
            ext, cfg = ctx.native
            grads = ext.backward(cfg, gbar, ctx.intermediates, list(ctx.saved_tensors), wgrad)
            del ctx.intermediates
            qbar, vbar, r = grads[:3]
            return (None, qbar if need[1] else None, vbar if need[2] else None,
                    r if need[3] else None, *grads[3:])
        grads = _fast_backward(model.n, model.n_p, model.n_r, K, wgrad, model._S, model._ST,
                               model._diag_mask, model._pri, model._rev, gbar.contiguous(),
                               *ctx.saved_tensors)
        qbar, vbar, r = grads[:3]
        return (None, qbar if need[1] else None, vbar if need[2] else None,
                r if need[3] else None, *grads[3:])


class _NativeStep(torch.autograd.Function):
    """The whole observation-space RK2 step (``LNN._forward_impl`` on the fast path) as one
    node of the native kernel: atan2, torques, two accelerations, the Ralston combination
    and the trig observation, forward and adjoint in C++ (``lnn_native.cpp``)."""

    @staticmethod
    def forward(ctx, model, native, obs, action, *params):
        ext, cfg = native
        out, ctx.intermediates = ext.step_forward(cfg, obs, action, model._BT, model.dt, list(params))
        ctx.ext, ctx.cfg, ctx.model = ext, cfg, model
        ctx.save_for_backward(*params)  # version-checked: no in-place update before backward
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gout):
        need = ctx.needs_input_grad
        grads = ctx.ext.step_backward(ctx.cfg, gout, ctx.intermediates, ctx.model._BT, ctx.model.dt,
                                      list(ctx.saved_tensors), any(need[4:]))
        del ctx.intermediates  # free the intermediates now, as autograd would
        return (None, None, grads[0] if need[2] else None, grads[1] if need[3] else None, *grads[2:])


class LNN(nn.Module):
    """Lagrangian dynamics model: observation and action in, next observation out.

    Parameters
    ----------
    system : :class:`physmbrl.system.System` (joint kinds, actuation matrix, dt).
    hidden : hidden widths of both the L-net and the V-net (paper: (64, 64)).
    dtype : torch.float64 (paper, default) or torch.float32.
    dt : integration step; default ``system.dt``.
    diag_eps : added to softplus of L's diagonal, so diag(L) > diag_eps > 0.
    l_net, v_net : optional torch callables replacing the standard MLPs: ``l_net(q)`` maps
        (B, n) to a lower-triangular (B, n, n) with positive diagonal, ``v_net(q)`` maps
        (B, n) to (B,) or (B, 1).  If either is given, the generic derivative path is used.
        (nn.Modules are registered, so their parameters train.)
    derivatives : "fast" (default for the standard MLPs: closed-form forward-mode
        derivatives, the whole acceleration one autograd node with a hand-written backward),
        "autograd" (the same closed-form forward, backpropagated by autograd op by op: the
        reference for the hand-written backward) or "generic" (torch.func.jvp on the
        networks; forced when l_net or v_net is given).
    kernel : how the fast path runs: "auto" (default: the native C++ kernel of
        ``lnn_native.cpp`` if it builds, else pure torch), "native" (raise
        :class:`physmbrl.errors.CompilationError` if it cannot be built) or "torch" (the
        pure-torch ``_fast_forward`` / ``_fast_backward``, the reference of the native one).
        Same math either way; the native kernel is ~2-3x faster per batch of 64.
    compile : run ``forward`` of the fast path through ``torch.compile`` (inductor fuses the
        many small elementwise ops; about 2x faster per batch of 64 than the pure-torch
        kernel on one CPU thread, but slower than the native kernel, which it bypasses).  The
        first call of each new configuration (batch size, grad mode, frozen or trainable
        weights) compiles for one to a few minutes, so this pays off only for long runs;
        off by default.  The eager fast path is the fallback and the reference.
    """

    def __init__(self, system, hidden: Sequence[int] = (64, 64), dtype: torch.dtype = torch.float64,
                 dt: float | None = None, diag_eps: float = DEFAULT_DIAG_EPS,
                 l_net: Callable[[Tensor], Tensor] | None = None,
                 v_net: Callable[[Tensor], Tensor] | None = None,
                 derivatives: str = "fast", compile: bool = False, kernel: str = "auto", **kw):
        super().__init__()
        if kw:
            raise TypeError(f"LNN got unexpected options: {sorted(kw)}")
        if derivatives not in DERIVATIVES:
            raise ValueError(f"derivatives must be one of {DERIVATIVES}, got {derivatives!r}")
        if kernel not in KERNELS:
            raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
        self.kernel = kernel
        self.system = system
        n = int(system.n)
        self.n = n
        self.dt = float(dt if dt is not None else system.dt)
        self.diag_eps = float(diag_eps)
        self.hidden = tuple(int(h) for h in hidden)
        pri = np.asarray(system.prismatic_idx, dtype=int)
        rev = np.asarray(system.revolute_idx, dtype=int)
        self.n_p, self.n_r = len(pri), len(rev)
        self.n_in = self.n_p + 2 * self.n_r
        self.obs_dim = self.n_in + n
        self.n_actuators = int(system.n_actuators)
        P = n * (n + 1) // 2
        self.n_L = P

        # --- networks ------------------------------------------------------------------
        self.custom = l_net is not None or v_net is not None
        self.derivatives = "generic" if self.custom else derivatives
        self.l_net = l_net if l_net is not None else SoftplusMLP(self.n_in, self.hidden, P)
        self.v_net = v_net if v_net is not None else SoftplusMLP(self.n_in, self.hidden, 1)
        self._std_l = l_net is None
        self._std_v = v_net is None

        # --- constant index maps as buffers (follow .to(dtype/device)) -------------------
        # Joint order <-> [prismatic..., revolute...] order.
        order = np.concatenate([pri, rev])
        self._identity_order = bool(np.array_equal(order, np.arange(n)))
        self.register_buffer("_order", torch.as_tensor(order, dtype=torch.long), persistent=False)
        self.register_buffer("_inv_order", torch.as_tensor(np.argsort(order), dtype=torch.long),
                             persistent=False)
        self.register_buffer("_pri", torch.as_tensor(pri, dtype=torch.long), persistent=False)
        self.register_buffer("_rev", torch.as_tensor(rev, dtype=torch.long), persistent=False)
        # Input Jacobian dx/dq (B, n, n_in) = J0 + [-sin q_r, cos q_r] @ E.
        J0 = np.zeros((n, self.n_in))
        J0[pri, np.arange(self.n_p)] = 1.0
        E = np.zeros((2 * self.n_r, n, self.n_in))
        for r, j in enumerate(rev):
            E[r, j, self.n_p + r] = 1.0                 # d cos q_j / d q_j = -sin q_j
            E[self.n_r + r, j, self.n_p + self.n_r + r] = 1.0  # d sin q_j / d q_j = cos q_j
        self.register_buffer("_J0", torch.as_tensor(J0.reshape(-1), dtype=dtype), persistent=False)
        self.register_buffer("_E", torch.as_tensor(E.reshape(2 * self.n_r, -1), dtype=dtype),
                             persistent=False)
        # Cholesky-vector -> flat matrix scatter: L.flatten() = l @ S.  Diagonal first.
        rows = list(range(n))
        cols = list(range(n))
        ti = torch.tril_indices(n, n, offset=-1)
        rows += ti[0].tolist()
        cols += ti[1].tolist()
        self._tril_rows, self._tril_cols = rows, cols  # entry p of the Cholesky vector is L[row, col]
        S = np.zeros((P, n * n))
        S[np.arange(P), np.array(rows) * n + np.array(cols)] = 1.0
        self.register_buffer("_S", torch.as_tensor(S, dtype=dtype), persistent=False)
        self.register_buffer("_ST", torch.as_tensor(S.T.copy(), dtype=dtype), persistent=False)
        flat = np.array(rows) * n + np.array(cols)          # flat (i, j) of each entry p
        gather = np.full(n * n, P)                             # P: the zero pad
        gather[flat] = np.arange(P)
        self.register_buffer("_tril_flat", torch.as_tensor(flat, dtype=torch.long), persistent=False)
        self.register_buffer("_tril_gather", torch.as_tensor(gather, dtype=torch.long), persistent=False)
        mask = np.zeros(P, dtype=bool)
        mask[:n] = True
        self.register_buffer("_diag_mask", torch.as_tensor(mask), persistent=False)
        # Actuation: tau = clip(a) @ B^T.
        self.register_buffer("_BT", torch.as_tensor(np.asarray(system.actuation_matrix).T.copy(),
                                                    dtype=dtype), persistent=False)
        # Observation layout.
        self.compile = bool(compile)
        self._compiled_forward = None
        self.to(dtype)

    def __getstate__(self):  # a compiled function does not pickle / deepcopy; rebuilt lazily
        state = super().__getstate__() if hasattr(super(), "__getstate__") else self.__dict__.copy()
        state = dict(state)
        state["_compiled_forward"] = None
        state.pop("_native", None)  # a pybind object; rebuilt lazily
        return state

    def kernel_params(self) -> list[Tensor]:
        """The L-net's then the V-net's parameters: the order the fast-path kernels take them in."""
        return [*self.l_net.parameters(), *self.v_net.parameters()]

    def _native_handle(self):
        """(extension module, its Config for this model) or None for the pure-torch kernel."""
        if self.kernel == "torch" or not self._std_l or not self._std_v or self.n > 16 or not self._BT.is_cpu:
            return None  # the kernel is CPU-only and sized for n <= 16 joints
        h = self.__dict__.get("_native")
        if h is None:
            from .native import load_lnn_extension

            ext = load_lnn_extension(required=self.kernel == "native")
            if ext is None:
                self.__dict__["_native"] = False
                return None
            cfg = ext.Config(self.n, self._pri.tolist(), self._rev.tolist(), len(self.hidden),
                             self.diag_eps, self._tril_rows, self._tril_cols)
            h = self.__dict__["_native"] = (ext, cfg)
        return h or None

    # ------------------------------------------------------------------------------------
    @property
    def dtype(self) -> torch.dtype:
        return self._BT.dtype

    # -- coordinates ----------------------------------------------------------------------
    def _from_sorted(self, x: Tensor) -> Tensor:
        """[prismatic..., revolute...] order -> joint order (last dim)."""
        return x if self._identity_order else x.index_select(-1, self._inv_order)

    def net_input(self, q: Tensor) -> Tensor:
        """x(q) = [q_prismatic, cos q_revolute, sin q_revolute]  (B, n_p + 2 n_r)."""
        qr = q[..., self._rev] if not self._identity_order else q[..., self.n_p:]
        qp = q[..., self._pri] if not self._identity_order else q[..., :self.n_p]
        return torch.cat([qp, torch.cos(qr), torch.sin(qr)], dim=-1)

    def state_from_obs(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """Observation (B, obs_dim) -> (q, v), revolute angles by atan2."""
        xp, trig, v = obs.split([self.n_p, 2 * self.n_r, self.n], dim=-1)
        c, s = trig.unflatten(-1, (self.n_r, 2)).unbind(-1)
        return self._from_sorted(torch.cat([xp, torch.atan2(s, c)], dim=-1)), v

    def obs_from_state(self, q: Tensor, v: Tensor) -> Tensor:
        """(q, v) -> observation [q_prismatic, (cos, sin) interleaved, v]."""
        qp, qr = self._split(q)
        trig = torch.stack([torch.cos(qr), torch.sin(qr)], dim=-1).flatten(-2)
        return torch.cat([qp, trig, v], dim=-1)

    def torques(self, action: Tensor) -> Tensor:
        """Action in [-1, 1]^m (clipped) -> joint torques tau = B clip(a)  (B, n)."""
        return action.clamp(-1.0, 1.0) @ self._BT

    # -- the two networks -----------------------------------------------------------------
    def _l_vector_to_matrix(self, out: Tensor) -> Tensor:
        lp = torch.where(self._diag_mask, F.softplus(out) + self.diag_eps, out)
        return (lp @ self._S).unflatten(-1, (self.n, self.n))

    def cholesky_factor(self, q: Tensor) -> Tensor:
        """L(q): lower triangular with positive diagonal, (B, n, n)."""
        if self._std_l:
            return self._l_vector_to_matrix(self.l_net(self.net_input(q)))
        return self.l_net(q)

    def mass_matrix(self, q: Tensor) -> Tensor:
        """M(q) = L L^T, symmetric positive definite (B, n, n)."""
        L = self.cholesky_factor(q)
        return L @ L.transpose(-1, -2)

    def potential(self, q: Tensor) -> Tensor:
        """V(q), (B,)."""
        if self._std_v:
            return self.v_net(self.net_input(q)).squeeze(-1)
        return self.v_net(q).reshape(q.shape[:-1])

    def potential_grad(self, q: Tensor) -> Tensor:
        """dV/dq (B, n) (the generalised gravity force G(q))."""
        if self.derivatives != "generic" and self._std_v:
            return self._vnet_grad(q, self._input_jacobian(q))
        return torch.stack(_directional_derivatives(self.potential, q), dim=-1)

    # -- fast path: closed-form forward-mode derivatives of the MLPs ----------------------
    def _input_jacobian(self, q: Tensor) -> Tensor:
        """dx/dq as (B, n, n_in): row k is the directional derivative of x along e_k."""
        qr = q[..., self._rev] if not self._identity_order else q[..., self.n_p:]
        B = q.shape[0]
        if self.n_r == 0:
            return self._J0.view(1, self.n, self.n_in).expand(B, -1, -1)
        trig = torch.cat([-torch.sin(qr), torch.cos(qr)], dim=-1)
        return torch.addmm(self._J0, trig, self._E).view(B, self.n, self.n_in)

    @staticmethod
    def _mlp_with_derivs(mlp: SoftplusMLP, x: Tensor, dx: Tensor) -> tuple[Tensor, Tensor]:
        """Output y (B, out) and dy (B, n, out) of the MLP, forward mode in n directions."""
        h, dh = x, dx
        layers = mlp.layers
        for lin in layers[:-1]:
            z = F.linear(h, lin.weight, lin.bias)
            dz = dh @ lin.weight.T
            h = F.softplus(z)
            dh = torch.sigmoid(z).unsqueeze(-2) * dz
        last = layers[-1]
        return F.linear(h, last.weight, last.bias), dh @ last.weight.T

    def _vnet_grad(self, q: Tensor, dx: Tensor) -> Tensor:
        _, dV = self._mlp_with_derivs(self.v_net, self.net_input(q), dx)
        return dV.squeeze(-1)

    def _split(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(prismatic part, revolute part) of a joint-ordered (B, n) tensor."""
        if self._identity_order:  # split: one cheap backward node, no zero-filled slices
            return x.split([self.n_p, self.n_r], dim=-1)
        return x[..., self._pri], x[..., self._rev]

    def _acceleration_fast(self, q: Tensor, v: Tensor, tau: Tensor) -> Tensor:
        """The closed-form q'' below as one autograd node with a hand-written backward."""
        if q.dim() != 2:  # any leading dimensions: flattened into one batch
            n = self.n
            out = self._acceleration_fast(q.reshape(-1, n), v.reshape(-1, n), tau.reshape(-1, n))
            return out.reshape(q.shape)
        return _FastAcceleration.apply(self, q, v, tau, *self.kernel_params())

    def _acceleration_autograd(self, q: Tensor, v: Tensor, tau: Tensor, elementwise: bool = False) -> Tensor:
        """q'' by closed-form derivatives: one forward-mode pass along v, one reverse pass.

        Only two directional quantities of L are needed, so the n-direction Jacobian is
        never formed:

        - Ldot = sum_k (dL/dq_k) v_k: forward mode (JVP) through the L-net along dx/dt.
        - [1/2 d(v^T M v)/dq_k]_k = [v^T (dL/dq_k) L^T v]_k: the gradient of the scalar
          <c, l(q)> with the cotangent c_p = v_{i_p} (L^T v)_{j_p} held fixed, i.e. one
          hand-written reverse pass (VJP) through the L-net.
        - dV/dq: one reverse pass through the V-net's hidden layers (V itself is not
          needed), merged with the L-net's at the input x.

        With softplus' = sigmoid every pass is a chain of matrix products and elementwise
        products with sigmoid(z_l), which autograd differentiates once more for training.
        (Stacking the two nets' passes into batched products was measured slower at this
        size; ``split``/``unbind`` are used instead of indexing because their backward is
        one cat/stack, where each slice's backward zero-fills a full-size tensor.)
        """
        n = self.n
        B = q.shape[0]
        qp, qr = self._split(q)
        vp, vr = self._split(v)
        c, s = torch.cos(qr), torch.sin(qr)
        x = torch.cat([qp, c, s], dim=-1)
        dx = torch.cat([vp, -s * vr, c * vr], dim=-1)             # dx/dt along v
        # L-net: forward and JVP along v.
        lin_L = self.l_net.layers
        h, dh, sig_L = x, dx, []
        for lin in lin_L[:-1]:
            z = F.linear(h, lin.weight, lin.bias)
            sg = torch.sigmoid(z)
            dh = sg * F.linear(dh, lin.weight)
            h = F.softplus(z)
            sig_L.append(sg)
        W_out = lin_L[-1].weight
        out = F.linear(h, W_out, lin_L[-1].bias)                   # (B, P)
        mask = self._diag_mask
        lp = torch.where(mask, F.softplus(out) + self.diag_eps, out)
        gd = torch.where(mask, torch.sigmoid(out), 1.0)          # d lp / d out
        ldot = gd * F.linear(dh, W_out)
        if elementwise:
            # For torch.compile: the n x n algebra as broadcasts, gathers and an unrolled
            # substitution, which inductor fuses (no tiny bmm / LAPACK calls).
            zero = lp.new_zeros(B, 1)
            L = torch.cat([lp, zero], 1)[:, self._tril_gather].view(B, n, n)
            Ldot = torch.cat([ldot, zero], 1)[:, self._tril_gather].view(B, n, n)
            u = (L * v.unsqueeze(2)).sum(1)                       # L^T v
            w = (Ldot * v.unsqueeze(2)).sum(1)                    # Ldot^T v
            Mdot_v = (Ldot * u.unsqueeze(1)).sum(2) + (L * w.unsqueeze(1)).sum(2)
            vu = (v.unsqueeze(2) * u.unsqueeze(1)).reshape(B, n * n)[:, self._tril_flat]
        else:
            L, Ldot = (torch.cat([lp, ldot]) @ self._S).view(2, B, n, n).unbind(0)
            vc = v.unsqueeze(2)                                   # (B, n, 1)
            u = torch.bmm(L.transpose(1, 2), vc)                  # L^T v
            w = torch.bmm(Ldot.transpose(1, 2), vc)               # Ldot^T v
            Mdot_v = torch.bmm(Ldot, u) + torch.bmm(L, w)         # (Ldot L^T + L Ldot^T) v
            vu = (vc * u.transpose(1, 2)).view(B, n * n) @ self._ST
        # Reverse pass through the L-net with cotangent gd * (v u^T)_p.
        g = (gd * vu) @ W_out
        for lin, sg in zip(reversed(lin_L[:-1]), reversed(sig_L)):
            g = (g * sg) @ lin.weight
        # Reverse pass through the V-net's hidden layers with cotangent 1.
        lin_V = self.v_net.layers
        h, sig_V = x, []
        for i, lin in enumerate(lin_V[:-1]):
            z = F.linear(h, lin.weight, lin.bias)
            sig_V.append(torch.sigmoid(z))
            if i < len(lin_V) - 2:
                h = F.softplus(z)
        gV = lin_V[-1].weight
        for lin, sg in zip(reversed(lin_V[:-1]), reversed(sig_V)):
            gV = (gV * sg) @ lin.weight
        gp, gc, gs = (g - gV).split([self.n_p, self.n_r, self.n_r], dim=-1)  # d(vMv/2 - V)/dx
        gq = self._from_sorted(torch.cat([gp, c * gs - s * gc], dim=-1))
        if elementwise:
            return _cholesky_solve_unrolled(L, tau + gq - Mdot_v)
        rhs = (tau + gq).unsqueeze(2) - Mdot_v
        return _CholeskySolve.apply(L, rhs).squeeze(2)

    # -- dynamics -------------------------------------------------------------------------
    def acceleration(self, q: Tensor, v: Tensor, tau: Tensor) -> Tensor:
        """q'' = M^{-1}(tau - C v - dV/dq) for joint torques tau, all (B, n)."""
        if self.derivatives == "fast":
            return self._acceleration_fast(q, v, tau)
        if self.derivatives == "autograd":
            return self._acceleration_autograd(q, v, tau)
        return acceleration_generic(self.cholesky_factor, self.potential, q, v, tau)

    def step(self, q: Tensor, v: Tensor, tau: Tensor, _acc=None) -> tuple[Tensor, Tensor]:
        """One Ralston RK2 step over dt with torque held constant; angles not wrapped."""
        acc = self.acceleration if _acc is None else _acc
        h = self.dt
        al = RALSTON_ALPHA
        a1 = acc(q, v, tau)
        v2 = v + (al * h) * a1
        a2 = acc(q + (al * h) * v, v2, tau)
        w2 = 1.0 / (2.0 * al)
        w1 = 1.0 - w2
        q_next = q + h * (w1 * v + w2 * v2)
        v_next = v + h * (w1 * a1 + w2 * a2)
        return q_next, v_next

    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        """Next observation (B, obs_dim) from observation (B, obs_dim), action (B, m) in [-1, 1]."""
        if obs.dtype != self.dtype:
            obs = obs.to(self.dtype)
        if action.dtype != self.dtype:
            action = action.to(self.dtype)
        if obs.dim() != 2 and self.derivatives == "fast":  # any leading dimensions: one batch
            out = self.forward(obs.reshape(-1, obs.shape[-1]), action.reshape(-1, action.shape[-1]))
            return out.reshape(*obs.shape[:-1], out.shape[-1])
        if self.compile and self.derivatives != "generic":
            if self._compiled_forward is None:
                # Every LNN instance and input configuration (batch size, grad mode, frozen
                # weights) is one more guarded variant of the same code object; dynamo's
                # default limit of 8 per code object was reached with two systems in one
                # process (then it silently runs eager).  Raise it for this code.
                import torch._dynamo

                torch._dynamo.config.recompile_limit = max(torch._dynamo.config.recompile_limit, 64)
                # A plain attribute (not a submodule): state_dict and parameters unchanged.
                self.__dict__["_compiled_forward"] = torch.compile(self._forward_compilable, dynamic=False)
            return self._compiled_forward(obs, action)
        native = self._native_handle() if self.derivatives == "fast" and obs.is_cpu else None
        if native is not None:
            return _NativeStep.apply(self, native, obs, action, *self.kernel_params())
        return self._forward_impl(obs, action)

    def _forward_impl(self, obs: Tensor, action: Tensor, _acc=None) -> Tensor:
        q, v = self.state_from_obs(obs)
        q1, v1 = self.step(q, v, self.torques(action), _acc)
        return self.obs_from_state(q1, v1)

    def _forward_compilable(self, obs: Tensor, action: Tensor) -> Tensor:
        # Inductor derives (and fuses) the backward itself, so the compiled graph is the
        # closed-form forward of the "autograd" path, not the hand-written Function.
        return self._forward_impl(obs, action, partial(self._acceleration_autograd, elementwise=True))
