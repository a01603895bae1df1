"""Deprecated location of :mod:`physmbrl.agents.mbrl.reference` (kept for one release)."""

import warnings

from .mbrl.reference import ReferenceMBRL  # noqa: F401

warnings.warn("physmbrl.agents.mbrl_reference is deprecated; import physmbrl.agents.mbrl.reference",
              DeprecationWarning, stacklevel=2)
