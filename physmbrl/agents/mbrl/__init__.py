"""Model-based RL with imagined rollouts: the paper's Algorithm 1 (Ramesh & Ravindran 2023).

::

    K episodes of uniformly random actions fill the replay buffer
    for each episode:
        N1 times: sample transitions, fit dynamics and reward models (L1 losses)
        N2 times: sample states, imagine T steps with the actor and the learned models,
                  lambda-returns from a target critic, update actor and critic,
                  every 100 updates copy the critic into the target critic
        one environment episode with the stochastic policy -> replay buffer

One module per concept, read in this order:

- :mod:`.config`     every hyperparameter (:class:`MBRLConfig`, importable without torch)
- :mod:`.buffer`     the replay buffer
- :mod:`.networks`   actor, critic, lambda-return
- :mod:`.optim`      flat parameter buffers
- :mod:`.agent`      :class:`MBRLAgent`: the algorithm in plain torch (model learning, imagination,
  lambda-returns, actor and critic losses, target copy); its batches run on a backend
  (:mod:`physmbrl.backends`: ``"torch"`` or ``"native"``, the same numbers)
- :mod:`.interaction` episodes, buffer filling, held-out errors (the agent's base class)
- :mod:`.checkpoint` the agent's checkpoint state
- :mod:`.loop`       :func:`train` (run directories, resume), :func:`evaluate`, :func:`load_run`
- :mod:`.reference`  a paper-style implementation of the same updates (the tests' oracle)

The math is that of the paper's published code; differences, none changing an update:

* Replay indices are drawn with replacement (``torch.randint``), many batches at once; the
  paper's code draws each batch without replacement (``random.sample``).
* A batch whose loss or gradient norm is not finite is skipped and counted, for model batches
  too (the paper's code checks the gradients of behaviour batches only); the losses logged per
  episode are the mean over the applied batches.
* A small held-out set: every ``heldout_every``-th environment transition goes to a separate
  buffer instead of the replay and is never trained on; the dynamics and reward errors on it
  are logged each episode (``heldout_every=0`` disables it and reproduces the paper's data).
* The actor's ``log pi`` uses ``-eps^2/2 - log sigma - log(2 pi)/2`` for the Gaussian part,
  identical in value and gradient to ``Normal(mu, sigma).log_prob(mu + sigma * eps)``.
* Imagined rewards, critic values and target values are evaluated once on all T * B states
  of the rollout, after the rollout (they do not influence it).

Names are loaded lazily, so ``from physmbrl.agents.mbrl.config import MBRLConfig`` (and
``physmbrl train --help``) does not import torch.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "config": ["MBRLConfig", "DTYPE_NAMES", "CHECKPOINT_FORMAT"],
    "buffer": ["ReplayBuffer"],
    "networks": ["Actor", "Critic", "DeterministicPolicy", "lambda_returns", "lambda_returns_recursive"],
    "optim": ["FlatParams"],
    "agent": ["MBRLAgent"],
    "interaction": ["seed_for"],
    "loop": ["train", "evaluate", "load_run", "LoadedRun"],
    "reference": ["ReferenceMBRL"],
}
_WHERE = {name: module for module, names in _EXPORTS.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name: str):
    if name in _WHERE:
        return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return __all__
