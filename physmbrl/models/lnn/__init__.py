"""The Lagrangian network (LNN): a learned M(q) = L(q) L(q)^T and V(q), integrated by RK2.

The model-based agent calls this model ~1e4 times per learning episode at batch 64 for model
learning and backpropagates through ~1e3 imagined 16-step rollouts, so its cost is what the
paths below are built around.  The acceleration has two implementations of its math:

- the *fast path* (default for the standard MLPs): the two MLPs differentiated in closed
  form (softplus' = sigmoid; one forward-mode pass of the L-net along q', one reverse pass of
  each net; no Jacobian is formed), the acceleration one autograd node with a hand-derived
  adjoint, in pure torch (:mod:`.fast`).  A backend may install a faster equivalent, the same
  formulas in the same order (and the whole RK2 step as one node), as the model's
  :attr:`LNN.accelerator` (:func:`physmbrl.backends.accelerate`; the agent's backend does);

- the *generic path* (:mod:`.generic`): ``torch.func.jvp`` of any q -> L(q), q -> V(q), the
  textbook formulas literally; the path of user-supplied ``l_net`` / ``v_net``, and the test
  oracle of the fast path, with which it shares no formula.

:meth:`LNN.potential_grad` keeps its own closed-form dV/dq on the fast path: a quantity for
analysis (G(q) plots), not a form of the acceleration.

Modules: :mod:`.model` (the :class:`LNN` module and its :class:`~physmbrl.models.base.DynamicsModel`
interface), :mod:`.dissipative` (:class:`DLNN`: the LNN plus learned joint friction),
:mod:`.fast`, :mod:`.generic`.
"""

from .generic import acceleration_generic, directional_derivatives, mass_matrix_coriolis_generic
from .dissipative import DLNN
from .model import DEFAULT_DIAG_EPS, DERIVATIVES, LNN, SoftplusMLP

__all__ = ["LNN", "DLNN", "SoftplusMLP", "acceleration_generic", "mass_matrix_coriolis_generic",
           "directional_derivatives", "DERIVATIVES", "DEFAULT_DIAG_EPS"]
