"""Building and loading the native kernel (``kernel.cpp`` and its headers under ``csrc/``).

It is built with torch's extension builder (ninja and a C++ compiler) on first use into
``$PHYSMBRL_CACHE/torch_ext`` (default ``~/.cache/physmbrl/torch_ext``), keyed by the bytes of
the source and its headers (``csrc/*/*.h``, one concept each) and by the torch and Python
versions; later processes load the cached library.  Without a compiler, or with
``PHYSMBRL_NATIVE=0``, :func:`load_extension` returns None (with one warning) and the agent
takes the torch backend, the LNN its pure-torch kernel.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import sys
import warnings
from pathlib import Path

import torch

SOURCE = Path(__file__).with_name("kernel.cpp")
HEADER_DIR = "csrc"  # the kernel's headers, beside SOURCE, one folder per group (SOURCE includes them)


def source_files(source: Path | None = None) -> dict[str, bytes]:
    """The kernel's files as {path relative to the source's directory: bytes}: the source, then
    its headers (``csrc/*/*.h``) sorted by path.  Together they are what is compiled, what
    is copied into the build directory, and what the build's key hashes."""
    source = SOURCE if source is None else source
    files = {source.name: source.read_bytes()}
    root = source.parent
    for h in sorted((root / HEADER_DIR).glob("*/*.h")):
        files[h.relative_to(root).as_posix()] = h.read_bytes()
    return files


def _files_digest(files: dict[str, bytes]) -> bytes:
    """The files' names and bytes, length-prefixed so that no two file sets hash alike."""
    out = b""
    for name, data in files.items():
        out += f"{len(name)}:{name}:{len(data)}:".encode() + data
    return out


_STATE: dict = {}


def cache_root() -> Path:
    env = os.environ.get("PHYSMBRL_CACHE")
    return (Path(env).expanduser() if env else Path.home() / ".cache" / "physmbrl") / "torch_ext"


def native_disabled() -> bool:
    return os.environ.get("PHYSMBRL_NATIVE", "1").strip().lower() in ("0", "false", "no", "off")


def build_error() -> str | None:
    """Why the kernel is unavailable (None if it loaded or was never tried)."""
    return _STATE.get("error")


def build_dir(files: dict[str, bytes] | None = None) -> Path:
    """Where this source, torch and Python build the kernel: ``cache_root()/physmbrl_lnn_<key>``.

    The source is compiled from a copy inside that directory: torch's build file names the
    source's path, so checkouts at different paths would otherwise rebuild in turn (~45 s each).
    The key includes where torch is installed: its build file also names torch's headers and
    libraries, so two environments (two virtualenvs with the same torch) sharing one directory
    would rebuild in turn too."""
    files = source_files() if files is None else files  # the caller's, if it has read them already
    key = hashlib.sha256(_files_digest(files) + torch.__version__.encode() + sys.version.encode()
                         + str(Path(torch.__file__).resolve().parent).encode()
                         + b"src-in-build-dir").hexdigest()[:12]
    return cache_root() / f"physmbrl_lnn_{key}"


def load_extension(required: bool = False):
    """The compiled module, or None (with one warning) if it cannot be built.

    ``required=True`` raises :class:`physmbrl.errors.CompilationError` instead.
    """
    from ...errors import CompilationError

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
    files = source_files()
    build = build_dir(files)
    name = build.name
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
        with _exclusive(build / "physmbrl.lock"):
            _remove_stale_baton(build)
            for rel, data in files.items():  # the source and its headers, at the same relative paths
                copy = build / rel
                if not copy.is_file() or copy.read_bytes() != data:
                    copy.parent.mkdir(parents=True, exist_ok=True)
                    tmp = copy.with_name(copy.name + ".tmp")
                    tmp.write_bytes(data)
                    os.replace(tmp, copy)
            source = build / SOURCE.name
            if not any(build.glob("*.so")):
                print(f"physmbrl: building the native LNN kernel into {build} (once, ~30 s)",
                      file=sys.stderr, flush=True)
            mod = load(name=name, sources=[str(source)], extra_cflags=["-O3"], build_directory=str(build),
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


@contextlib.contextmanager
def _exclusive(path: Path):
    """Hold an ``flock`` on ``path`` (blocking): one physmbrl process builds or loads the kernel
    at a time.  The kernel drops the lock when its holder dies, unlike torch's own ``lock`` file."""
    with open(path, "a") as fh:
        try:
            import fcntl
        except ImportError:  # Windows: no flock; torch's baton alone
            yield
            return
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def _remove_stale_baton(build: Path) -> None:
    """Delete torch's ``lock`` baton if one is left: while we hold :func:`_exclusive`, no other
    physmbrl process is building here, so a baton can only be the remains of a killed build
    (torch would wait on it forever)."""
    baton = build / "lock"
    if baton.exists() and os.name != "nt":
        baton.unlink(missing_ok=True)  # first: a warning turned into an error must not leave it
        warnings.warn(f"physmbrl: removed {baton}, left by a killed kernel build", RuntimeWarning, stacklevel=3)


