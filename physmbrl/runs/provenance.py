"""Provenance: the URDF a run was trained on.

A run records its URDF's path and sha256 (config.json and the checkpoint) and keeps a copy,
``RUN_DIR/system.urdf``; :func:`run_urdf` finds the file with that content when the original
changed or moved since.
"""

from __future__ import annotations

import os
from pathlib import Path

from ..errors import PhysmbrlError

URDF_COPY = "system.urdf"


def urdf_provenance(path: str | os.PathLike) -> dict:
    """What a run records of its URDF (in its checkpoint): the path, the text and its sha256."""
    text = Path(path).read_text()
    return {"urdf": str(path), "urdf_sha256": sha256_text(text), "urdf_text": text}


def has_run_urdf(path: str | os.PathLike, provenance: dict) -> bool:
    """Whether the file at ``path`` is the URDF a run recorded (``provenance``: its checkpoint or
    the dict of :func:`urdf_provenance`); runs from before provenance: whether the file exists."""
    path = Path(path)
    return path.is_file() and ("urdf_sha256" not in provenance
                               or sha256_text(path.read_text()) == provenance["urdf_sha256"])


def run_urdf(run_dir: str | os.PathLike | None, urdf: str, sha256: str | None = None,
             text: str | None = None) -> Path:
    """The URDF file a run must be loaded from: its original ``urdf`` if that still has the
    content the run was trained on (``sha256``), else the run's own copy (written from
    ``text`` if the copy is missing), with a warning.  Runs from before provenance was
    recorded (no ``sha256``) get their original path, unverified."""
    import warnings

    from ..physics.system import resolve_urdf

    orig = resolve_urdf(urdf) if urdf else Path("")
    if sha256 is None:
        return orig
    if orig.is_file() and sha256_text(orig.read_text()) == sha256:
        return orig
    copy = Path(run_dir) / URDF_COPY if run_dir is not None else None
    if copy is None or not copy.is_file() or sha256_text(copy.read_text()) != sha256:
        if text is None or sha256_text(text) != sha256:
            where = f"{run_dir}: " if run_dir is not None else ""
            raise PhysmbrlError(f"{where}no URDF matches the sha256 the run records: {urdf} changed or is missing "
                                f"since the run was trained, and the run holds no intact copy of it")
        why = "differs from" if orig.is_file() else "is missing; it held"
        own = (f"the run's copy {copy} was edited too" if copy is not None and copy.is_file()
               else f"the run's copy {copy} is missing too" if copy is not None else "there is no run directory")
        warnings.warn(f"{urdf} {why} the URDF this run was trained on, and {own}; using the URDF text "
                      f"stored in the run's checkpoint", RuntimeWarning, stacklevel=2)
        return _temporary_urdf(text)
    why = "differs from" if orig.is_file() else "is missing; it held"
    warnings.warn(f"{urdf} {why} the URDF this run was trained on; using the run's copy {copy}",
                  RuntimeWarning, stacklevel=2)
    return copy


_TEMP_DIRS: list[str] = []


def _temporary_urdf(text: str) -> Path:
    """``text`` as a URDF file for the loaders (which read files), in a temporary folder that
    is removed when the process exits (the loaded system keeps its path, so not sooner)."""
    import atexit
    import tempfile
    if not _TEMP_DIRS:
        atexit.register(_remove_temporary_urdfs)
    folder = tempfile.mkdtemp(prefix="physmbrl_urdf_")
    _TEMP_DIRS.append(folder)
    path = Path(folder) / URDF_COPY
    path.write_text(text)
    return path


def _remove_temporary_urdfs() -> None:
    import shutil
    while _TEMP_DIRS:
        shutil.rmtree(_TEMP_DIRS.pop(), ignore_errors=True)


def sha256_text(text: str) -> str:
    import hashlib
    return hashlib.sha256(text.encode()).hexdigest()
