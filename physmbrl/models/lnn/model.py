"""The Lagrangian network (LNN) of the paper: a learned M(q) = L(q) L(q)^T and V(q).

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
  solves on L, never an explicit inverse.
- One step: Ralston's RK2 (alpha = 2/3, weights 1/4, 3/4) over the System's dt, the same
  scheme as ``Simulator(integrator='rk2')``.
- ``forward(obs, action) -> next_obs`` in the observation layout of
  :class:`physmbrl.tasks.SwingUpTask`: [prismatic x, (cos q_i, sin q_i) interleaved per
  revolute joint, all velocities].

How q'' is computed: see the package docstring (:mod:`physmbrl.models.lnn`).
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ...physics.integrators import ralston_step
from ...physics.observation import ObservationCodec
from ..base import DynamicsModel
from .generic import acceleration_generic, directional_derivatives
from .fast import FastAcceleration, FastLayout

DERIVATIVES = ("fast", "generic")
DEFAULT_DIAG_EPS = 1e-3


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


class LNN(DynamicsModel):
    """Lagrangian dynamics model: observation and action in, next observation out.

    Parameters
    ----------
    system : :class:`physmbrl.physics.system.System` (joint kinds, actuation matrix, dt).
    hidden : hidden widths of both the L-net and the V-net (paper: (64, 64)).
    dtype : torch.float64 (paper, default) or torch.float32.
    dt : integration step; default ``system.dt``.
    diag_eps : added to softplus of L's diagonal, so diag(L) > diag_eps > 0.
    l_net, v_net : optional torch callables replacing the standard MLPs: ``l_net(q)`` maps
        (B, n) to a lower-triangular (B, n, n) with positive diagonal, ``v_net(q)`` maps
        (B, n) to (B,) or (B, 1).  If either is given, the generic derivative path is used.
        (nn.Modules are registered, so their parameters train.)
    derivatives : "fast" (default for the standard MLPs: closed-form derivatives, the whole
        acceleration or step one autograd node with a hand-written backward) or "generic"
        (``torch.func.jvp`` on the networks; forced when l_net or v_net is given).

    The model is plain torch.  Its one hook for speed is :attr:`accelerator` (None here):
    :func:`physmbrl.backends.accelerate` sets it to an object that computes the fast path's
    numbers faster, ``accelerator.acceleration(model, q, v, tau)`` and
    ``accelerator.step(model, obs, action)``, each returning None where it does not apply
    (then this class's torch code runs).  The agent's backend installs it on the agent's model.
    """

    def __init__(self, system, hidden: Sequence[int] = (64, 64), dtype: torch.dtype = torch.float64,
                 dt: float | None = None, diag_eps: float = DEFAULT_DIAG_EPS,
                 l_net: Callable[[Tensor], Tensor] | None = None,
                 v_net: Callable[[Tensor], Tensor] | None = None,
                 derivatives: str = "fast", **kw):
        super().__init__()
        if kw:
            raise TypeError(f"LNN got unexpected options: {sorted(kw)}")
        if derivatives == "autograd":
            raise ValueError("derivatives='autograd' was removed: 'fast' (default) is the closed form with its "
                             "hand-derived backward, 'generic' the torch.func.jvp path it is tested against")
        if derivatives not in DERIVATIVES:
            raise ValueError(f"derivatives must be one of {DERIVATIVES}, got {derivatives!r}")
        self.accelerator = None  # the hook of physmbrl.backends.accelerate (see the class docstring)
        self.system = system
        self.codec = ObservationCodec(system)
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
        P = n * (n + 1) // 2  # entries of L's lower triangle, the L-net's output size

        # --- networks ------------------------------------------------------------------
        self.custom = l_net is not None or v_net is not None
        self.derivatives = "generic" if self.custom else derivatives
        self.l_net = l_net if l_net is not None else SoftplusMLP(self.n_in, self.hidden, P)
        self.v_net = v_net if v_net is not None else SoftplusMLP(self.n_in, self.hidden, 1)
        self._standard_l_net = l_net is None
        self._standard_v_net = v_net is None

        # --- constant index maps as buffers (they follow .to(dtype/device)) ---------------
        # Joints already in [prismatic..., revolute...] order: split() instead of indexing.
        self._joints_sorted = bool(np.array_equal(np.concatenate([pri, rev]), np.arange(n)))
        self.register_buffer("_prismatic_idx", torch.as_tensor(pri, dtype=torch.long), persistent=False)
        self.register_buffer("_revolute_idx", torch.as_tensor(rev, dtype=torch.long), persistent=False)
        # Input Jacobian dx/dq (B, n, n_in) = constant part + [-sin q_r, cos q_r] @ trig part.
        jac_const = np.zeros((n, self.n_in))
        jac_const[pri, np.arange(self.n_p)] = 1.0
        jac_trig = np.zeros((2 * self.n_r, n, self.n_in))
        for r, j in enumerate(rev):
            jac_trig[r, j, self.n_p + r] = 1.0                      # d cos q_j / d q_j = -sin q_j
            jac_trig[self.n_r + r, j, self.n_p + self.n_r + r] = 1.0  # d sin q_j / d q_j = cos q_j
        self.register_buffer("_input_jacobian_const", torch.as_tensor(jac_const.reshape(-1), dtype=dtype),
                             persistent=False)
        self.register_buffer("_input_jacobian_trig",
                             torch.as_tensor(jac_trig.reshape(2 * self.n_r, n * self.n_in), dtype=dtype), persistent=False)
        # Cholesky entries -> flat matrix: L.flatten() = l_vec @ scatter.  Diagonal first.
        rows = list(range(n))
        cols = list(range(n))
        ti = torch.tril_indices(n, n, offset=-1)
        rows += ti[0].tolist()
        cols += ti[1].tolist()
        self._tril_rows, self._tril_cols = rows, cols  # entry p of the Cholesky vector is L[row, col]
        scatter = np.zeros((P, n * n))
        scatter[np.arange(P), np.array(rows) * n + np.array(cols)] = 1.0
        self.register_buffer("_cholesky_scatter", torch.as_tensor(scatter, dtype=dtype), persistent=False)
        self.register_buffer("_cholesky_gather", torch.as_tensor(scatter.T.copy(), dtype=dtype), persistent=False)
        mask = np.zeros(P, dtype=bool)
        mask[:n] = True
        self.register_buffer("_diag_mask", torch.as_tensor(mask), persistent=False)
        # Actuation: tau = clip(a) @ action_to_torque, i.e. B clip(a); (m, n).
        self.register_buffer("action_to_torque", torch.as_tensor(np.asarray(system.actuation_matrix).T.copy(),
                                                                 dtype=dtype), persistent=False)
        self.to(dtype)

    @property
    def dtype(self) -> torch.dtype:
        return self.action_to_torque.dtype

    # -- parameters in the fast path's order ----------------------------------------------
    def lagrangian_params(self) -> list[Tensor]:
        """The L-net's then the V-net's parameters: the order the fast acceleration takes them in."""
        return [*self.l_net.parameters(), *self.v_net.parameters()]

    def step_params(self) -> list[Tensor]:
        """The parameters of one whole step: the L-net's and the V-net's (:meth:`lagrangian_params`),
        and a subclass's after them (the DLNN's dissipation)."""
        return self.lagrangian_params()

    def has_standard_networks(self) -> bool:
        """The standard softplus MLPs (the closed-form fast path's layout), not custom callables."""
        return self._standard_l_net and self._standard_v_net

    def _fast_layout(self) -> FastLayout:
        return FastLayout(self.n, self.n_p, self.n_r, len(self.hidden), self.diag_eps,
                          self._cholesky_scatter, self._cholesky_gather, self._diag_mask,
                          self._prismatic_idx, self._revolute_idx)

    # -- coordinates ----------------------------------------------------------------------
    def _split(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """(prismatic part, revolute part) of a joint-ordered (B, n) tensor."""
        if self._joints_sorted:  # split: one cheap backward node, no zero-filled slices
            return x.split([self.n_p, self.n_r], dim=-1)
        return x[..., self._prismatic_idx], x[..., self._revolute_idx]

    def net_input(self, q: Tensor) -> Tensor:
        """x(q) = [q_prismatic, cos q_revolute, sin q_revolute]  (B, n_p + 2 n_r)."""
        qp, qr = self._split(q)
        return torch.cat([qp, torch.cos(qr), torch.sin(qr)], dim=-1)

    def state_from_obs(self, obs: Tensor) -> tuple[Tensor, Tensor]:
        """Observation (B, obs_dim) -> (q, v), revolute angles by atan2 (the task's codec)."""
        return self.codec.decode(obs)

    def obs_from_state(self, q: Tensor, v: Tensor) -> Tensor:
        """(q, v) -> observation (the task's codec)."""
        return self.codec.encode(q, v)

    def torques(self, action: Tensor) -> Tensor:
        """Action in [-1, 1]^m (clipped) -> joint torques tau = B clip(a)  (B, n)."""
        return action.clamp(-1.0, 1.0) @ self.action_to_torque

    # -- the two networks -----------------------------------------------------------------
    def cholesky_factor(self, q: Tensor) -> Tensor:
        """L(q): lower triangular with positive diagonal, (B, n, n)."""
        if self._standard_l_net:
            out = self.l_net(self.net_input(q))
            l_vec = torch.where(self._diag_mask, F.softplus(out) + self.diag_eps, out)
            return (l_vec @ self._cholesky_scatter).unflatten(-1, (self.n, self.n))
        return self.l_net(q)

    def mass_matrix(self, q: Tensor) -> Tensor:
        """M(q) = L L^T, symmetric positive definite (B, n, n)."""
        L = self.cholesky_factor(q)
        return L @ L.transpose(-1, -2)

    def potential(self, q: Tensor) -> Tensor:
        """V(q), (B,)."""
        if self._standard_v_net:
            return self.v_net(self.net_input(q)).squeeze(-1)
        return self.v_net(q).reshape(q.shape[:-1])

    def potential_grad(self, q: Tensor) -> Tensor:
        """dV/dq (B, n) (the generalised gravity force G(q)).

        On the fast path in closed form, forward mode through the V-net in the n coordinate
        directions at once (a quantity for analysis; the fast acceleration computes dV/dq
        itself)."""
        if self.derivatives != "generic" and self._standard_v_net:
            return self._potential_grad_closed_form(q)
        return torch.stack(directional_derivatives(self.potential, q), dim=-1)

    def _input_jacobian(self, q: Tensor) -> Tensor:
        """dx/dq as (B, n, n_in): row k is the directional derivative of x along e_k."""
        qr = self._split(q)[1]
        B = q.shape[0]
        if self.n_r == 0:
            return self._input_jacobian_const.view(1, self.n, self.n_in).expand(B, -1, -1)
        trig = torch.cat([-torch.sin(qr), torch.cos(qr)], dim=-1)
        return torch.addmm(self._input_jacobian_const, trig, self._input_jacobian_trig).view(B, self.n, self.n_in)

    def _potential_grad_closed_form(self, q: Tensor) -> Tensor:
        h, h_dirs = self.net_input(q), self._input_jacobian(q)  # h_dirs: (B, n, width)
        layers = self.v_net.layers
        for lin in layers[:-1]:
            z = F.linear(h, lin.weight, lin.bias)
            z_dirs = h_dirs @ lin.weight.T
            h = F.softplus(z)
            h_dirs = torch.sigmoid(z).unsqueeze(-2) * z_dirs
        return (h_dirs @ layers[-1].weight.T).squeeze(-1)

    # -- dynamics -------------------------------------------------------------------------
    def acceleration(self, q: Tensor, v: Tensor, tau: Tensor) -> Tensor:
        """q'' = M^{-1}(tau - C v - dV/dq) for joint torques tau, all (B, n)."""
        if self.derivatives == "fast":
            return self._acceleration_fast(q, v, tau)
        if self.derivatives == "generic":
            return acceleration_generic(self.cholesky_factor, self.potential, q, v, tau)
        raise ValueError(f"derivatives must be one of {DERIVATIVES}, got {self.derivatives!r}")

    def _acceleration_fast(self, q: Tensor, v: Tensor, tau: Tensor) -> Tensor:
        if q.dim() != 2:  # any leading dimensions: flattened into one batch
            n = self.n
            out = self._acceleration_fast(q.reshape(-1, n), v.reshape(-1, n), tau.reshape(-1, n))
            return out.reshape(q.shape)
        if self.accelerator is not None:
            qdd = self.accelerator.acceleration(self, q, v, tau)
            if qdd is not None:
                return qdd
        return FastAcceleration.apply(self._fast_layout(), q, v, tau, *self.lagrangian_params())

    def step(self, q: Tensor, v: Tensor, tau: Tensor) -> tuple[Tensor, Tensor]:
        """One Ralston RK2 step over dt with torque held constant (the simulator's RK2, from
        :mod:`physmbrl.physics.integrators`); angles not wrapped."""
        return ralston_step(self.acceleration, q, v, tau, self.dt)

    def forward(self, obs: Tensor, action: Tensor) -> Tensor:
        """Next observation (B, obs_dim) from observation (B, obs_dim), action (B, m) in [-1, 1]."""
        if obs.dtype != self.dtype:
            obs = obs.to(self.dtype)
        if action.dtype != self.dtype:
            action = action.to(self.dtype)
        if obs.dim() != 2 and self.derivatives == "fast":  # any leading dimensions: one batch
            out = self.forward(obs.reshape(-1, obs.shape[-1]), action.reshape(-1, action.shape[-1]))
            return out.reshape(*obs.shape[:-1], out.shape[-1])
        if self.accelerator is not None and self.derivatives == "fast":
            out = self.accelerator.step(self, obs, action)
            if out is not None:
                return out
        q, v = self.state_from_obs(obs)
        q1, v1 = self.step(q, v, self.torques(action))
        return self.obs_from_state(q1, v1)
