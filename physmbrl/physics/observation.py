"""The observation of a System's state: one layout, encoded and decoded in numpy and torch.

Layout (README.md, Systems), for minimal coordinates q, v (n each)::

    obs = [q_p for each prismatic joint,
           cos q_r, sin q_r for each revolute joint (interleaved per joint),
           v for every joint]                        obs_dim = n_p + 2 n_r + n

with the joints in the System's order within each group.  A revolute angle enters only
through its cosine and sine, so the observation is continuous across the wrap at +-pi and
:meth:`ObservationCodec.decode` recovers the angle by atan2, in [-pi, pi].

Code that maps states to observations or back (the task and so the environments, the
Lyapunov analysis, the trajectory check, the learned models) uses
:class:`ObservationCodec`, whose :attr:`~ObservationCodec.prismatic` and
:attr:`~ObservationCodec.revolute` are the layout.  The floating-point operations and
their order are part of the contract (a run repeated gives the same observations to the
last bit); numpy and torch agree to rounding (their cos, sin and atan2 may differ in the
last bit).
"""

from __future__ import annotations

import math

import numpy as np


def observation_dim(system) -> int:
    """n_p + 2 n_r + n: the length of a System's observation."""
    return len(system.prismatic_idx) + 2 * len(system.revolute_idx) + system.n


def _is_torch(x) -> bool:
    # A type check rather than isinstance(x, torch.Tensor): numpy-only callers (the
    # environment) do not pay for importing torch.
    return type(x).__module__.startswith("torch")


class ObservationCodec:
    """``encode(q, v) -> obs`` and ``decode(obs) -> (q, v)`` for one System's layout.

    Both take numpy arrays or torch tensors with any leading (batch) dimensions and return
    the same kind: numpy in float64 (as the environment), torch in the input's dtype and on
    its device, differentiable.  Attributes: ``n``, ``n_prismatic``, ``n_revolute``,
    ``obs_dim``; ``prismatic_idx``, ``revolute_idx`` (numpy int arrays) and ``prismatic``,
    ``revolute`` (lists of ints) - the joint indices of each group, in order.
    """

    def __init__(self, system):
        self.n = int(system.n)
        self.prismatic_idx = np.asarray(system.prismatic_idx, dtype=int)
        self.revolute_idx = np.asarray(system.revolute_idx, dtype=int)
        self.prismatic = [int(i) for i in self.prismatic_idx]
        self.revolute = [int(i) for i in self.revolute_idx]
        self.n_prismatic, self.n_revolute = len(self.prismatic), len(self.revolute)
        self.obs_dim = observation_dim(system)
        # Joint order -> [prismatic..., revolute...]; the identity for every paper system,
        # where torch slices by split (one cheap backward node) instead of gathering.
        order = np.concatenate([self.prismatic_idx, self.revolute_idx]).astype(int)
        self._sorted_order = bool(np.array_equal(order, np.arange(self.n)))
        self._inverse_order = np.argsort(order)
        self._torch_indices: dict = {}  # device -> (prismatic, revolute, inverse order) tensors

    def __repr__(self):
        return (f"ObservationCodec(n={self.n}, prismatic={self.prismatic}, revolute={self.revolute}, "
                f"obs_dim={self.obs_dim})")

    # -- numpy and torch ------------------------------------------------------------------
    def encode(self, q, v):
        """(q, v) (..., n) -> observation (..., obs_dim)."""
        if not isinstance(q, np.ndarray) and _is_torch(q):
            return self._encode_torch(q, v)
        rev = self.revolute_idx
        qr = q[..., rev]
        trig = np.stack([np.cos(qr), np.sin(qr)], axis=-1).reshape(q.shape[:-1] + (2 * len(rev),))
        return np.concatenate([q[..., self.prismatic_idx], trig, v], axis=-1)

    def decode(self, obs):
        """Observation (..., obs_dim) -> (q, v), revolute angles by atan2 (in [-pi, pi]).

        The (cos, sin) pairs need not be normalised (a learned model's prediction): atan2
        reads only their direction.  The numpy v is a view of ``obs``.
        """
        if not isinstance(obs, np.ndarray) and _is_torch(obs):
            return self._decode_torch(obs)
        n_p, n_r = self.n_prismatic, self.n_revolute
        q = np.empty(obs.shape[:-1] + (self.n,))
        q[..., self.prismatic_idx] = obs[..., :n_p]
        trig = obs[..., n_p:n_p + 2 * n_r].reshape(obs.shape[:-1] + (n_r, 2))
        q[..., self.revolute_idx] = np.arctan2(trig[..., 1], trig[..., 0])
        return q, obs[..., n_p + 2 * n_r:]

    def encode_floats(self, q: list[float], v: list[float]) -> list[float]:
        """:meth:`encode` of one state given as lists of Python floats, as a list.

        The environment's single-state path: at n <= 4 numpy's per-call overhead costs
        more than the arithmetic, so ``math`` on floats is several times faster.
        """
        obs = [q[i] for i in self.prismatic]
        for i in self.revolute:
            obs.append(math.cos(q[i]))
            obs.append(math.sin(q[i]))
        obs.extend(v)
        return obs

    # -- torch ----------------------------------------------------------------------------
    def torch_indices(self, device):
        """(prismatic, revolute, inverse order) as long tensors on ``device`` (cached)."""
        idx = self._torch_indices.get(device)
        if idx is None:
            import torch
            idx = tuple(torch.as_tensor(a, dtype=torch.long, device=device)
                        for a in (self.prismatic_idx, self.revolute_idx, self._inverse_order))
            self._torch_indices[device] = idx
        return idx

    def _encode_torch(self, q, v):
        import torch
        if self._sorted_order:
            qp, qr = q.split([self.n_prismatic, self.n_revolute], dim=-1)
        else:
            pri, rev, _ = self.torch_indices(q.device)
            qp, qr = q[..., pri], q[..., rev]
        trig = torch.stack([torch.cos(qr), torch.sin(qr)], dim=-1).flatten(-2)
        return torch.cat([qp, trig, v], dim=-1)

    def _decode_torch(self, obs):
        import torch
        xp, trig, v = obs.split([self.n_prismatic, 2 * self.n_revolute, self.n], dim=-1)
        c, s = trig.unflatten(-1, (self.n_revolute, 2)).unbind(-1)
        q = torch.cat([xp, torch.atan2(s, c)], dim=-1)  # [prismatic..., revolute...]
        if not self._sorted_order:
            q = q.index_select(-1, self.torch_indices(obs.device)[2])
        return q, v
