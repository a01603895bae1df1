"""The dissipative Lagrangian network (DLNN): the LNN plus learned joint friction.

    q'' = M(q)^{-1} (tau - C(q, q') q' - dV/dq - D(q) q' - f * tanh(q' / eps))

- D(q) = L_D(q) L_D(q)^T, positive semi-definite for any weights: L_D is lower triangular
  from its own MLP on x(q) (softplus hidden layers; the strictly lower entries free, the
  diagonal sqrt(softplus(z + :data:`DIAGONAL_SHIFT`)), so that D_ii = softplus(.) + ... keeps a
  gradient of order one as D_ii -> 0, where L_D's own square would vanish twice).  Why a full,
  configuration-dependent D and not one coefficient per joint: viscous friction written in
  other coordinates than the joints' (on absolute link rates, between links) is a full,
  q-dependent matrix in joint space; per-joint constants are the special case D = diag(d),
  which ``dissipation="joint"`` offers alone.  The D-net's output layer starts at zero: an
  untrained DLNN has a small constant D = softplus(-3) I = 0.049 I.  (With PyTorch's default
  initialisation the q-dependent initial D was driven to ~1e-7 within 50 Adam steps of a
  pendulum fit and never recovered; zero-initialised, the same fit recovers d = 0.3 to 0.03 %.)
- Optional Coulomb terms (``coulomb=True``, the default): f_i = softplus(c_i + shift) >= 0
  per joint, smoothed as the simulator's law (:mod:`physmbrl.physics.friction`) with the same
  ``coulomb_smoothing``.

The dissipation enters as a torque, so the LNN's acceleration (the fast path's closed-form M,
C and dV/dq) is reused unchanged with tau + tau_dissipation, and its adjoint carries the
gradient back to the D-net through tau: each RK2 step is composed of accelerations under
autograd with the torch dissipation torque.  An accelerator (:attr:`LNN.accelerator
<physmbrl.models.lnn.model.LNN>`, installed by :func:`physmbrl.backends.accelerate`) may take
the whole step, dissipation included, with the parameters of :meth:`dissipation_params` after
the L-net's and V-net's (:meth:`step_params`); the same numbers (the tests compare the two),
so that a DLNN trains at about an LNN's speed.  The plain LNN is untouched: it is a different
class.
"""

from __future__ import annotations

from typing import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ...physics.friction import DEFAULT_COULOMB_SMOOTHING, check_smoothing
from .model import LNN, SoftplusMLP

DIAGONAL_SHIFT = -3.0  # D_ii = softplus(-3) = 0.049 at initialisation
JOINT_SHIFT = -3.0  # "joint" dissipation: d = softplus(-3) = 0.049 at initialisation
DISSIPATIONS = ("full", "joint")


class DLNN(LNN):
    """LNN with learned dissipation D(q) = L_D L_D^T (and per-joint Coulomb friction).

    Parameters (beyond :class:`LNN`'s)
    ----------
    dissipation : ``"full"`` (default: D(q) = L_D L_D^T from the D-net) or ``"joint"``
        (D = diag(softplus(d_raw)), one constant coefficient per joint).
    d_net : optional torch callable q (B, n) -> L_D (B, n, n), lower triangular (D = L_D L_D^T),
        replacing the standard D-net (e.g. the true damping, for tests).
    coulomb : learn per-joint Coulomb coefficients (default True).
    coulomb_smoothing : eps of f tanh(v / eps) (default: the simulator's).
    """

    def __init__(self, system, hidden: Sequence[int] = (64, 64), dtype: torch.dtype = torch.float64,
                 dissipation: str = "full", d_net: Callable[[Tensor], Tensor] | None = None,
                 coulomb: bool = True, coulomb_smoothing: float = DEFAULT_COULOMB_SMOOTHING, **kw):
        super().__init__(system, hidden=hidden, dtype=dtype, **kw)
        if dissipation not in DISSIPATIONS:
            raise ValueError(f"dissipation must be one of {DISSIPATIONS}, got {dissipation!r}")
        n = self.n
        self.dissipation = dissipation
        self.coulomb_smoothing = check_smoothing(coulomb_smoothing)
        self._standard_d_net = d_net is None
        if d_net is not None:
            self.d_net = d_net
        elif dissipation == "full":
            self.d_net = SoftplusMLP(self.n_in, self.hidden, n * (n + 1) // 2)
            with torch.no_grad():  # D starts constant (q-dependence is learned) and small
                self.d_net.layers[-1].weight.zero_()
                self.d_net.layers[-1].bias.zero_()
        else:
            self.d_raw = nn.Parameter(torch.full((n,), JOINT_SHIFT))
        self.coulomb_raw = nn.Parameter(torch.full((n,), DIAGONAL_SHIFT)) if coulomb else None
        self.to(dtype)

    # -- parameters in the whole step's order ---------------------------------------------------
    def dissipation_params(self) -> list[Tensor]:
        """D's parameters (the D-net's, or d_raw), then the Coulomb coefficients' (if any): the
        order a whole step takes them in, after :meth:`lagrangian_params`."""
        if not self._standard_d_net:
            raise ValueError("a custom d_net has no standard dissipation parameters")
        ps = list(self.d_net.parameters()) if self.dissipation == "full" else [self.d_raw]
        return ps + ([self.coulomb_raw] if self.coulomb_raw is not None else [])

    def step_params(self) -> list[Tensor]:
        if not self._standard_d_net:
            return self.lagrangian_params()
        return [*self.lagrangian_params(), *self.dissipation_params()]

    def has_standard_dissipation(self) -> bool:
        """The standard D-net or per-joint coefficients (a whole step may include them), not a
        custom ``d_net``."""
        return self._standard_d_net

    # -- dissipation -----------------------------------------------------------------------
    def dissipation_factor(self, q: Tensor) -> Tensor:
        """L_D(q) (B, n, n), lower triangular with a non-negative diagonal."""
        if not self._standard_d_net:
            return self.d_net(q)
        if self.dissipation == "joint":
            return torch.diag_embed(F.softplus(self.d_raw).sqrt().expand(q.shape[0], -1))
        out = self.d_net(self.net_input(q))
        l_vec = torch.where(self._diag_mask, F.softplus(out + DIAGONAL_SHIFT).sqrt(), out)
        return (l_vec @ self._cholesky_scatter).unflatten(-1, (self.n, self.n))

    def dissipation_matrix(self, q: Tensor) -> Tensor:
        """D(q) = L_D L_D^T, symmetric positive semi-definite (B, n, n)."""
        L = self.dissipation_factor(q)
        return L @ L.transpose(-1, -2)

    def coulomb_coefficients(self) -> Tensor | None:
        """f (n,) >= 0, or None without Coulomb terms."""
        return None if self.coulomb_raw is None else F.softplus(self.coulomb_raw)

    def dissipation_torque(self, q: Tensor, v: Tensor) -> Tensor:
        """-D(q) v - f tanh(v / eps)  (B, n)."""
        if self._standard_d_net and self.dissipation == "joint":
            tau = -F.softplus(self.d_raw) * v
        else:
            L = self.dissipation_factor(q)
            tau = -(L @ (L.transpose(-1, -2) @ v.unsqueeze(-1))).squeeze(-1)
        f = self.coulomb_coefficients()
        if f is not None:
            tau = tau - f * torch.tanh(v / self.coulomb_smoothing)
        return tau

    # -- dynamics ----------------------------------------------------------------------------
    def acceleration(self, q: Tensor, v: Tensor, tau: Tensor) -> Tensor:
        """q'' of the LNN at the torque tau + tau_dissipation(q, v)."""
        return super().acceleration(q, v, tau + self.dissipation_torque(q, v))
