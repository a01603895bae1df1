"""Deprecated: the native LNN kernel's loader moved to :mod:`physmbrl.models.lnn.native`.

This module re-exports it for one release.
"""

import warnings

from .lnn.native import SOURCE, build_error, cache_root, load_lnn_extension, native_disabled

__all__ = ["SOURCE", "build_error", "cache_root", "load_lnn_extension", "native_disabled"]

warnings.warn("physmbrl.models.native is deprecated; import from physmbrl.models.lnn.native",
              DeprecationWarning, stacklevel=2)
