"""Joint friction: the URDF's ``<dynamics damping="d" friction="f"/>`` as a torque law.

Per joint i, with velocity v_i (rad/s or m/s),

    tau_friction_i(v) = -d_i v_i - f_i tanh(v_i / eps),

viscous damping plus Coulomb friction smoothed by ``eps`` (the *Coulomb smoothing*, a
velocity).  Why smoothed: exact stick-slip needs event detection or an implicit scheme, and
it is not differentiable at v = 0, while the variational equation of the Lyapunov analysis
and every Jacobian here need df/ds.  With ``eps`` small against the typical speed the
smoothed law is Coulomb friction except within |v| < a few eps, where it acts as a stiff
viscous term of coefficient f_i / eps: an explicit step stays stable only while
``dt * f_i / (eps * I_i)`` is of order one (I_i the joint's inertia), which is what bounds
``eps`` from below for a given dt.  Default :data:`DEFAULT_COULOMB_SMOOTHING` (0.01) suits
the shipped damped systems at their dt; every simulator, Jacobian and compiled step takes
its own ``coulomb_smoothing`` so a study can choose it per call.

The power the friction dissipates is ``P(v) = -tau_friction(v) . v = d v^2 + f v tanh(v/eps)
>= 0``.  The simulator integrates it with the stage velocities and weights of its own
Runge-Kutta step (it is the step of the augmented state (q, v, W_dissipated)), so the
balance ``E(t) - E(0) = W_actuators - W_dissipated`` holds to the integrator's order.

The functions take numpy arrays (any leading batch dimensions, joints last) or CasADi
expressions (n, 1): the math is written once for both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DEFAULT_COULOMB_SMOOTHING = 0.01
# The largest h * lam on the negative real axis for which an explicit step of v' = -lam v stays
# bounded: 2 for the two-stage schemes (RK2), 2.785 for classical RK4.
REAL_AXIS_STABILITY = {"rk2": 2.0, "rk4": 2.785}


def check_smoothing(eps) -> float:
    """A positive, finite Coulomb smoothing velocity, else ValueError naming it."""
    try:
        e = float(eps)
    except (TypeError, ValueError):
        raise ValueError(f"coulomb_smoothing must be a positive number, got {eps!r}") from None
    if not (np.isfinite(e) and e > 0):
        raise ValueError(f"coulomb_smoothing must be a positive, finite velocity, got {eps!r}")
    return e


@dataclass(frozen=True)
class JointFriction:
    """Viscous and (smoothed) Coulomb friction coefficients of every joint, physmbrl's joint order.

    ``damping`` d (n,) in N m s/rad (N s/m for prismatic joints); ``coulomb`` f (n,) in N m (N).
    """

    damping: np.ndarray
    coulomb: np.ndarray

    @property
    def any(self) -> bool:
        """True if any joint has damping or Coulomb friction (else the dynamics are the frictionless ones)."""
        return bool(np.any(self.damping != 0) or np.any(self.coulomb != 0))

    @property
    def has_coulomb(self) -> bool:
        return bool(np.any(self.coulomb != 0))

    def torque(self, v, eps: float = DEFAULT_COULOMB_SMOOTHING):
        """tau_friction(v) = -d v - f tanh(v / eps), numpy (..., n) or CasADi (n, 1)."""
        if _is_casadi(v):
            import casadi as ca

            d, f = ca.DM(self.damping), ca.DM(self.coulomb)
            return -(d * v) - f * ca.tanh(v / eps)
        out = -self.damping * v
        if self.has_coulomb:
            out = out - self.coulomb * np.tanh(v / eps)
        return out

    def torque_derivative(self, v, eps: float = DEFAULT_COULOMB_SMOOTHING) -> np.ndarray:
        """d tau_friction_i / d v_i (the Jacobian is diagonal): -d - (f / eps) (1 - tanh^2(v / eps))."""
        out = np.broadcast_to(-self.damping, np.shape(v)).astype(float)
        if self.has_coulomb:
            out = out - (self.coulomb / eps) * (1.0 - np.tanh(np.asarray(v) / eps) ** 2)
        return out

    def power(self, v, eps: float = DEFAULT_COULOMB_SMOOTHING):
        """Dissipated power P(v) = -tau_friction(v) . v >= 0, numpy (...,) over the joints."""
        return -np.einsum("...i,...i->...", self.torque(v, eps), v)

    def describe(self) -> str:
        return ", ".join(f"d={d:g} f={f:g}" for d, f in zip(self.damping, self.coulomb))

    def rates(self, inverse_mass_diagonal, eps: float = DEFAULT_COULOMB_SMOOTHING) -> np.ndarray:
        """Per joint, the rate [1/s] at which friction alone damps the joint's velocity near
        v = 0: (d_i + f_i / eps) (M^-1)_ii, the largest slope of -tau_friction_i times the
        joint's inverse inertia.  An explicit step is stable only while dt times it stays below
        :data:`REAL_AXIS_STABILITY` (an estimate: it ignores the coupling of the joints)."""
        return (self.damping + self.coulomb / eps) * np.asarray(inverse_mass_diagonal, dtype=float)


def _is_casadi(x) -> bool:
    return type(x).__module__.startswith("casadi")
