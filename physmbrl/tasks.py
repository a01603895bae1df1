"""The paper's swing-up task, derived from a System's structure (README.md, Systems).

Every rule is general: the "poles" are the revolute links, the "cart" coordinates are the
prismatic joints.  Nothing here looks at a system's name, so any URDF gets the same task:
bring every revolute link to theta = 0 (upright in our URDFs), slowly, with the carts near
the origin.

Rewards are built from dm_control-style named terms, each in [0, 1]:

- upright        = mean over revolute links of (1 + cos theta_i) / 2
- small_velocity = (1 + min_i tolerance(thetadot_i, margin=20)) / 2
- centered       = prod over prismatic joints of (1 + tolerance(x, margin=2)) / 2 if |x| <= 2, else 0.1
- reward         = upright * small_velocity * centered

where theta_i are absolute link angles (sums of the relative joint angles from the root)
and tolerance is dm_control's with bounds (0, 0), a gaussian sigmoid and value 0.1 at the
margin, i.e. ``tolerance(x, m) = 0.1 ** ((x / m) ** 2)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import math

import numpy as np

from .physics.observation import ObservationCodec
from .physics.system import System

REWARD_MAX = 1.0  # every reward is a product of terms in [0, 1]: no return exceeds the episode length

LOG_VALUE_AT_MARGIN = np.log(0.1)


def tolerance(x, margin: float):
    """dm_control ``rewards.tolerance(x, bounds=(0, 0), margin, sigmoid='gaussian', value_at_margin=0.1)``."""
    x = np.asarray(x, dtype=float)
    return np.exp(LOG_VALUE_AT_MARGIN * (x / margin) ** 2)


@dataclass
class SwingUpTask:
    """Rewards, initial states, observations and episode length for one System.

    Parameters are those of the paper's published code (its text states only the 1000-step
    episode and the [0, 1000] return range); all may be changed.
    """

    system: System
    episode_length: int = 1000
    init_noise: float = 0.01
    velocity_margin: float = 20.0
    cart_margin: float = 2.0
    cart_limit: float = 2.0
    off_rail_value: float = 0.1

    def __post_init__(self):
        s = self.system
        self.codec = ObservationCodec(s)
        self.obs_dim = self.codec.obs_dim
        self._A = s.absolute_angle_matrix.T  # (n, n_rev)
        self._rev = s.revolute_idx
        self._pri = s.prismatic_idx
        self._has_links = len(self._rev) > 0
        self._has_cart = len(self._pri) > 0
        self._first_rev = self._rev[0] if self._has_links else None
        # For the single-state fast path (plain Python floats; numpy's per-call overhead
        # dominates at n <= 4): which joints sum into each link's absolute angle.
        A = s.absolute_angle_matrix
        self._chains = [tuple(int(k) for k in np.flatnonzero(row)) for row in A]
        self._pri_list = self.codec.prismatic
        self._vel_coef = LOG_VALUE_AT_MARGIN / self.velocity_margin**2
        self._cart_coef = LOG_VALUE_AT_MARGIN / self.cart_margin**2

    # -- initial state ----------------------------------------------------------------
    def initial_state(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Hanging down: first revolute joint at pi, all coordinates + init_noise*N(0,1), v = 0."""
        n = self.system.n
        q = self.init_noise * rng.standard_normal(n)
        if self._first_rev is not None:
            q[self._first_rev] += np.pi
        return self.system.wrap(q), np.zeros(n)

    # -- observation (physmbrl.physics.observation) ----------------------------------------------
    def observation(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """[prismatic positions, (cos q_i, sin q_i) per revolute joint, all velocities]."""
        return self.codec.encode(q, v)

    def state_from_observation(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Inverse of :meth:`observation` (angles by atan2, so wrapped to [-pi, pi])."""
        return self.codec.decode(obs)

    # -- reward terms -----------------------------------------------------------------
    def upright(self, q):
        if not self._has_links:
            return np.ones(q.shape[:-1])
        return np.mean((1.0 + np.cos(q @ self._A)) * 0.5, axis=-1)

    def small_velocity(self, v):
        if not self._has_links:
            return np.ones(v.shape[:-1])
        rates = v @ self._A
        return (1.0 + np.min(tolerance(rates, self.velocity_margin), axis=-1)) * 0.5

    def centered(self, q):
        if not self._has_cart:
            return np.ones(q.shape[:-1])
        x = q[..., self._pri]
        term = np.where(np.abs(x) <= self.cart_limit,
                        (1.0 + tolerance(x, self.cart_margin)) * 0.5, self.off_rail_value)
        return np.prod(term, axis=-1)

    def reward(self, q: np.ndarray, v: np.ndarray):
        """Reward of the state reached, for one state (n,) or a batch (..., n)."""
        r = self.upright(q) * self.small_velocity(v) * self.centered(q)
        return float(r) if np.ndim(r) == 0 else r

    def observation_and_reward(self, q: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, float]:
        """Fast path for one state (n,): the same numbers as observation() and reward()."""
        ql, vl = q.tolist(), v.tolist()
        obs = self.codec.encode_floats(ql, vl)
        reward = 1.0
        if self._chains:
            up, slowest = 0.0, 1.0
            for chain in self._chains:
                theta = thetadot = 0.0
                for k in chain:
                    theta += ql[k]
                    thetadot += vl[k]
                up += 1.0 + math.cos(theta)
                slowest = min(slowest, math.exp(self._vel_coef * thetadot * thetadot))
            reward = (up * 0.5 / len(self._chains)) * ((1.0 + slowest) * 0.5)
        for i in self._pri_list:
            x = ql[i]
            reward *= (1.0 + math.exp(self._cart_coef * x * x)) * 0.5 if abs(x) <= self.cart_limit \
                else self.off_rail_value
        return np.array(obs), reward
