"""Build and load the native (C++) LNN kernel, once per source version, cached on disk.

The kernel (``lnn_native.cpp``) is an optional accelerator of the LNN's fast path: the
same closed-form acceleration and hand-derived adjoint, without the per-op overhead of
~300 small torch ops per call.  It is built with torch's extension builder (ninja and a
C++ compiler) on first use, about half a minute, into
``$PHYSMBRL_CACHE/torch_ext`` (default ``~/.cache/physmbrl/torch_ext``); later processes
load the cached library in milliseconds.  Without a compiler, or with
``PHYSMBRL_NATIVE=0``, the pure-torch fast path is used (same results, slower).
"""

from __future__ import annotations

import hashlib
import os
import sys
import warnings
from pathlib import Path

SOURCE = Path(__file__).with_name("lnn_native.cpp")
_STATE: dict = {}


def cache_root() -> Path:
    env = os.environ.get("PHYSMBRL_CACHE")
    return (Path(env).expanduser() if env else Path.home() / ".cache" / "physmbrl") / "torch_ext"


def native_disabled() -> bool:
    return os.environ.get("PHYSMBRL_NATIVE", "1").strip().lower() in ("0", "false", "no", "off")


def build_error() -> str | None:
    """Why the kernel is unavailable (None if it loaded or was never tried)."""
    return _STATE.get("error")


def load_lnn_extension(required: bool = False):
    """The compiled module, or None (with one warning) if it cannot be built.

    ``required=True`` raises :class:`physmbrl.errors.CompilationError` instead.
    """
    from ..errors import CompilationError

    if "module" in _STATE:
        return _STATE["module"]
    if native_disabled():
        if required:
            raise CompilationError("the native LNN kernel is disabled by PHYSMBRL_NATIVE=0")
        return None
    if "error" in _STATE:
        if required:
            raise CompilationError(_STATE["error"])
        return None
    import torch

    src = SOURCE.read_bytes()
    key = hashlib.sha256(src + torch.__version__.encode() + sys.version.encode()).hexdigest()[:12]
    name = f"physmbrl_lnn_{key}"
    build = cache_root() / name
    try:
        import ninja  # the PyPI wheel puts the binary next to the module, maybe not on PATH

        bin_dir = getattr(ninja, "BIN_DIR", None)
        if bin_dir and bin_dir not in os.environ.get("PATH", "").split(os.pathsep):
            os.environ["PATH"] = bin_dir + os.pathsep + os.environ.get("PATH", "")
    except ImportError:
        pass
    try:
        from torch.utils.cpp_extension import load

        build.mkdir(parents=True, exist_ok=True)
        if not any(build.glob("*.so")):
            print(f"physmbrl: building the native LNN kernel into {build} (once, ~30 s)",
                  file=sys.stderr, flush=True)
        mod = load(name=name, sources=[str(SOURCE)], extra_cflags=["-O3"], build_directory=str(build),
                   verbose=False)
    except Exception as e:  # no compiler / ninja / headers: fall back, say why once
        lines = str(e).strip().splitlines() or [""]
        first_error = next((ln.strip() for ln in lines if "error" in ln.lower() and "Error building" not in ln), lines[-1])
        msg = f"native LNN kernel unavailable ({type(e).__name__}: {first_error[:300]})"
        _STATE["error"] = msg
        if required:
            raise CompilationError(msg) from e
        warnings.warn(f"physmbrl: {msg}; using the pure-torch fast path (same results, slower). "
                      "Set PHYSMBRL_NATIVE=0 to silence.", RuntimeWarning, stacklevel=2)
        return None
    _STATE["module"] = mod
    return mod
