"""The torch backend: the reference path, one plain-autograd step of the agent per batch.

Each batch is ``agent.model_step`` or ``agent.behaviour_step``, the paper's losses in plain
torch (autograd, ``AdamW.step()``); the LNN runs its own pure-torch fast path
(:mod:`physmbrl.models.lnn.fast`: no accelerator installed), so no compiled code runs at all.
The native backend computes the same numbers faster, and the tests compare it with this one.
"""

from __future__ import annotations

import torch

BEHAVIOUR_ERRORS = (RuntimeError, FloatingPointError)  # e.g. a singular LNN mass matrix: batch skipped


def one_batch(step, args, losses: torch.Tensor, ok: torch.Tensor, i: int, catch=()) -> None:
    """``step(*args) -> (loss_a, loss_b, applied)`` into row ``i`` of ``losses`` and ``ok``; an
    exception of ``catch`` counts as a skipped batch with NaN losses."""
    try:
        a, b, good = step(*args)
    except catch:
        a = b = torch.tensor(float("nan"))
        good = False
    losses[i, 0], losses[i, 1] = a, b
    ok[i] = good


def empty_results(k: int, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """(losses (k, 2), ok (k,)) to fill: zeros and False."""
    return torch.zeros(k, 2, dtype=dtype), torch.zeros(k, dtype=torch.bool)


class TorchBackend:
    """One ``agent.model_step`` / ``agent.behaviour_step`` per batch."""

    name = "torch"

    def __init__(self, agent):
        self.agent = agent
        from . import accelerate
        accelerate(agent.dynamics, "torch")  # an LNN's own torch code

    def model_learning(self):
        """``run(O, A, R, O1) -> (losses (k, 2), ok (k,))``: k model batches, one per row."""
        ag = self.agent

        def run(O, A, R, O1):
            losses, ok = empty_results(len(O), ag.dtype)
            for i in range(len(O)):
                one_batch(ag.model_step, (O[i], A[i], R[i], O1[i]), losses, ok, i)
            return losses, ok
        return run

    def behaviour_learning(self):
        """``run(S0 (k, B, obs), EPS (k, T, B, m)) -> (losses (k, 2), ok (k,))``."""
        ag = self.agent

        def run(S0, EPS):
            losses, ok = empty_results(len(S0), ag.dtype)
            for i in range(len(S0)):
                one_batch(ag.behaviour_step, (S0[i], EPS[i]), losses, ok, i, BEHAVIOUR_ERRORS)
            return losses, ok
        return run
