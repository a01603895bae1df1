"""The LNN's forward on the native kernel: what :func:`physmbrl.backends.accelerate` installs.

An LNN or DLNN is plain torch; its one hook for speed is its ``accelerator`` attribute (see
:class:`physmbrl.models.lnn.LNN`).  A :class:`LNNAccelerator` there runs the model's fast-path
acceleration, and its whole observation-space RK2 step (a DLNN's dissipation inside), as one
call of the kernel forward and one of its adjoint (:mod:`.nodes`), and it is the handle through
which the native backend's direct calls (:mod:`.dynamics`) reach the kernel.  The same numbers
as the model's own torch code (:mod:`physmbrl.models.lnn.fast`; the tests compare the two).
"""

from __future__ import annotations

from ...models.lnn import DLNN, LNN
from .nodes import LNNKernel, lnn_kernel

MAX_JOINTS = 16  # the kernel's per-sample n x n work arrays are sized for this


def applies(model) -> bool:
    """Whether the kernel has ``model``'s layout: an LNN or DLNN with the standard networks and
    at most :data:`MAX_JOINTS` joints (its dissipation is checked per step: :meth:`LNNAccelerator.step_handle`)."""
    return isinstance(model, LNN) and model.has_standard_networks() and model.n <= MAX_JOINTS


class LNNAccelerator:
    """The kernel's handle for one model (install one per model: the handle holds its layout).

    ``whole_step`` (True): the RK2 step as one kernel node; False: the step composed of the
    kernel's accelerations under autograd, a DLNN's dissipation torque in torch (the reference
    path the tests and ``benchmarks/bench_dlnn.py`` compare with; the same numbers).
    """

    def __init__(self, whole_step: bool = True):
        self.whole_step = whole_step
        self._handle: LNNKernel | None | bool = None  # built on first use; False: the kernel is unavailable

    def __getstate__(self):  # the handle is a pybind object: rebuilt lazily after a copy
        return {"whole_step": self.whole_step}

    def __setstate__(self, state):
        self.whole_step = state["whole_step"]
        self._handle = None

    def handle(self, model) -> LNNKernel | None:
        """The kernel's handle for ``model``'s layout, or None (the model is not on the CPU, or
        the kernel cannot be loaded in this process: the model's torch code runs)."""
        if not model.action_to_torque.is_cpu:
            return None  # the kernel is CPU-only
        if self._handle is None:
            self._handle = lnn_kernel(model, required=False) or False
        return self._handle or None

    def step_handle(self, model) -> LNNKernel | None:
        """The handle that runs the whole step, or None: ``whole_step`` off, a DLNN with a custom
        ``d_net`` (its dissipation is not the kernel's), or :meth:`handle` None."""
        if not self.whole_step or (isinstance(model, DLNN) and not model.has_standard_dissipation()):
            return None
        return self.handle(model)

    def acceleration(self, model, q, v, tau):
        """q'' (B, n) as one kernel node, or None where the kernel does not apply."""
        h = self.handle(model)
        return None if h is None else h.acceleration(q, v, tau, model.lagrangian_params())

    def step(self, model, obs, action):
        """The next observation (B, obs_dim) as one kernel node, or None where it does not apply."""
        h = self.step_handle(model) if obs.is_cpu else None
        return None if h is None else h.step(model.action_to_torque, model.dt, obs, action, model.step_params())
