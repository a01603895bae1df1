"""A run directory: configuration, per-episode metrics (CSV + TensorBoard), checkpoints.

Every training command (``train``, ``sac``) writes the same layout, so ``sweep``, ``curves``,
``analyze`` and ``report`` can read any run::

    RUN_DIR/
      config.json        the run record (physmbrl.runs.record): method, system, URDF, seed,
                         dtype, physmbrl version, hyperparameters, command line
      metrics.csv        one row per episode; columns fixed by the first row
      tb/                TensorBoard event files (same scalars as metrics.csv)
      checkpoint.pt      latest checkpoint, replaced atomically (never half-written)
      system.urdf        a copy of the URDF the run was trained on (its sha256 is in
                         config.json and the checkpoint); readers use it when the original
                         file changed or moved
      LOCK               present while a process writes the run, holding its PID; locked
                         (flock) for the writer's life, so a second writer is refused and a
                         killed writer's lock vanishes with it; removed on release
      DONE               present once the run finished its budget

Metric names shared by all methods: ``episode``, ``env_steps``, ``eval_return``,
``episode_return``, ``wall_time``.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from .. import __version__
from ..errors import PhysmbrlError

CONFIG = "config.json"
METRICS = "metrics.csv"
CHECKPOINT = "checkpoint.pt"
DONE = "DONE"
LOCK = "LOCK"
URDF_COPY = "system.urdf"


class RunInUseError(PhysmbrlError):
    """Another live process is writing the run directory."""


class RunDir:
    """Owns the files of one run.  Safe to reopen: resuming appends to metrics.csv."""

    def __init__(self, path: str | os.PathLike, tensorboard: bool = True):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self._tensorboard = tensorboard
        self._writer = None
        self._lock_fh = None

    # -- exclusive writer ---------------------------------------------------------
    def acquire(self) -> "RunDir":
        """Become the run's only writer until :meth:`release` (or this process ends).

        An advisory ``flock`` on ``LOCK``: the kernel drops it when the holder dies, so a
        run killed with SIGKILL never leaves a lock that blocks ``--resume``.  A second
        writer is refused with the holder's PID.  :meth:`release` removes ``LOCK``; a writer
        that locked a ``LOCK`` file just unlinked by its releasing holder sees that the
        file at the path is no longer the one it locked, and tries again on the new one.
        """
        if self._lock_fh is not None:
            return self
        lock = self.path / LOCK
        for _ in range(100):
            fh = open(lock, "a+")
            if not _try_lock(fh):
                fh.seek(0)
                holder = fh.read().strip() or "unknown"
                fh.close()
                raise RunInUseError(f"{self.path} is in use by another physmbrl process (PID {holder}); "
                                    f"wait for it to finish or stop it")
            if _same_file(fh, lock):
                break
            fh.close()  # locked a LOCK its holder removed on release: lock the current one
        else:
            raise RunInUseError(f"{self.path}: could not lock {LOCK} (it is being removed and re-created "
                                f"repeatedly by other processes)")
        fh.seek(0)
        fh.truncate()
        fh.write(f"{os.getpid()}\n")
        fh.flush()
        self._lock_fh = fh
        return self

    def release(self) -> None:
        """Stop being the writer: remove ``LOCK`` (while still holding it, so no other process
        locks it in between) and drop the lock.  Nothing is left behind by a finished or a
        failed run."""
        if self._lock_fh is not None:
            try:
                if _same_file(self._lock_fh, self.path / LOCK):
                    (self.path / LOCK).unlink()
            except OSError:
                pass  # the directory went away or is read-only: the lock is dropped all the same
            self._lock_fh.close()  # closing the file drops the flock
            self._lock_fh = None

    # -- the system the run is of -------------------------------------------------
    def store_urdf(self, urdf: str | os.PathLike) -> dict:
        """Copy the run's URDF into the run (``system.urdf``); returns the provenance to record:
        ``{"urdf": <path as given>, "urdf_sha256": ..., "urdf_text": ...}``."""
        text = Path(urdf).read_text()
        atomic_write_text(self.path / URDF_COPY, text)
        return {"urdf": str(urdf), "urdf_sha256": sha256_text(text), "urdf_text": text}

    # -- configuration ------------------------------------------------------------
    def write_config(self, config: dict) -> None:
        """Write a raw dict (plus version, command line, time) as config.json.  Agents use
        :meth:`write_record`; this stays for hand-made run directories (tests, tools)."""
        full = {"physmbrl_version": __version__, "argv": sys.argv, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
                **config}
        atomic_write_text(self.path / CONFIG, json.dumps(full, indent=2, sort_keys=True, default=str))

    def read_config(self) -> dict:
        """config.json as raw JSON; to learn what the run is, use physmbrl.runs.record.read_run_record."""
        return json.loads((self.path / CONFIG).read_text())

    def write_record(self, record):
        """Write config.json from a :class:`physmbrl.runs.record.RunRecord`: the one way every
        agent describes its run.  Missing argv, creation time and version are filled in;
        returns the record as written."""
        record = record.stamped()
        atomic_write_text(self.path / CONFIG, json.dumps(record.to_json(), indent=2, sort_keys=True, default=str))
        return record

    # -- metrics --------------------------------------------------------------------
    def log(self, metrics: dict) -> None:
        """Append one row (an episode) to metrics.csv and TensorBoard (step = env_steps)."""
        f = self.path / METRICS
        new = not f.exists() or f.stat().st_size == 0
        fields = list(metrics) if new else _header(f)
        with open(f, "a", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(metrics)
            fh.flush()
            os.fsync(fh.fileno())
        if self._tensorboard:
            if self._writer is None:
                from torch.utils.tensorboard import SummaryWriter
                self._writer = SummaryWriter(str(self.path / "tb"))
            step = int(metrics.get("env_steps", metrics.get("episode", 0)))
            for k, v in metrics.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                    self._writer.add_scalar(k, v, step)
            self._writer.flush()

    def read_metrics(self) -> list[dict]:
        """Every row of metrics.csv as the writer sees it, unchecked: counting and rewriting the
        file on resume need all of them.  Readers of results use :func:`read_metrics_table`,
        which leaves out truncated and non-finite rows and says how many."""
        f = self.path / METRICS
        if not f.exists():
            return []
        with open(f, newline="") as fh:
            return [{k: _num(v) for k, v in row.items()} for row in csv.DictReader(fh)]

    def truncate_metrics(self, n_rows: int) -> None:
        """Keep the first n_rows rows (used on resume: rows logged after the checkpoint go)."""
        rows = self.read_metrics()
        if len(rows) <= n_rows:
            return
        f = self.path / METRICS
        fields = _header(f)
        tmp = f.with_suffix(".tmp")
        with open(tmp, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=fields)
            w.writeheader()
            for row in rows[:n_rows]:
                w.writerow(row)
        os.replace(tmp, f)

    # -- checkpoints and completion -------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.path / CHECKPOINT

    def save_checkpoint(self, state: dict) -> None:
        """torch.save to a temporary file, fsync, then os.replace: a kill never leaves half a file."""
        import torch
        tmp = self.path / (CHECKPOINT + ".tmp")
        with open(tmp, "wb") as fh:
            torch.save(state, fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.checkpoint_path)

    def load_checkpoint(self):
        """The latest checkpoint (loaded with weights_only=True: no pickled code), or None."""
        if not self.checkpoint_path.exists():
            return None
        return read_checkpoint(self.checkpoint_path)

    def mark_done(self) -> None:
        atomic_write_text(self.path / DONE, time.strftime("%Y-%m-%dT%H:%M:%S") + "\n")

    def clear_done(self) -> None:
        """A finished run extended to a larger budget is unfinished again until it reaches it."""
        (self.path / DONE).unlink(missing_ok=True)

    @property
    def done(self) -> bool:
        return (self.path / DONE).exists()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


# The files a run directory's writer creates; a new run refuses a directory holding any of them.
RUN_FILES = (CHECKPOINT, CONFIG, METRICS, URDF_COPY, DONE, "tb", CHECKPOINT + ".tmp")


def check_new_run_dir(path: str | os.PathLike, option: str = "--out", writer: bool = False) -> None:
    """Refuse, before anything is written, a directory a new run must not write into: a file, a
    directory that holds a run (``--resume`` continues it), or one that holds a run's file names
    without a run (a user's ``metrics.csv``...), which a new run would append to or replace.
    Other files (and a ``LOCK`` left by an older physmbrl) are fine and stay untouched.
    ``writer``: the caller holds the directory's lock (the check of whether another process
    does is skipped)."""
    p = Path(path)
    if not p.exists():
        return
    if not p.is_dir():
        raise FileExistsError(f"{option} {p} is a file, not a run directory; choose an empty or new {option}")
    if not writer:
        _refuse_if_in_use(p)  # a run being written is named as such, with its writer's PID
    if (p / CHECKPOINT).exists():
        from .record import read_run_record
        try:
            method = read_run_record(p, missing_ok=True).method
        except Exception:  # noqa: BLE001 - an unreadable record: say what is certain
            method = "unknown"
        if method == "sac":
            raise FileExistsError(f"{p} already holds a SAC run (physmbrl sac): choose another {option} "
                                  f"(continue that run with physmbrl sac --resume {p})")
        raise FileExistsError(f"{p} already holds a run; continue it with --resume {p} or choose another {option}")
    if (p / CONFIG).exists():
        raise FileExistsError(f"{p} holds a run's {CONFIG} but no {CHECKPOINT} (a run stopped before its first "
                              f"checkpoint, or not a physmbrl train run): there is nothing to resume; remove it "
                              f"or choose an empty or new {option}")
    found = [name for name in RUN_FILES if (p / name).exists()]
    if found:
        raise FileExistsError(f"{p} holds files but no physmbrl run ({', '.join(found)} without a checkpoint or "
                              f"{CONFIG}); choose an empty or new {option}")


def _refuse_if_in_use(p: Path) -> None:
    """RunInUseError if a live process holds ``p/LOCK``; creates and changes nothing."""
    try:
        fh = open(p / LOCK)
    except OSError:
        return  # no LOCK (or unreadable): no writer to name
    with fh:
        if not _same_file(fh, p / LOCK):
            return
        if not _try_lock(fh):
            holder = fh.read().strip() or "unknown"
            raise RunInUseError(f"{p} is in use by another physmbrl process (PID {holder}); "
                                f"wait for it to finish or stop it")
    # closing the file dropped the lock just taken


def read_checkpoint(path: str | os.PathLike):
    """``torch.load(path, weights_only=True)`` (no pickled code runs), or one ValueError line
    when the file is truncated, garbage, or holds objects beyond tensors and plain data."""
    import torch
    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:  # noqa: BLE001 - a pickle payload, a truncated file, a foreign format
        raise ValueError(f"{path}: not a readable physmbrl checkpoint (torch.load(weights_only=True) "
                         f"refused it: {type(err).__name__}); it was not loaded") from None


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


def _same_file(fh, path: Path) -> bool:
    """Whether the open file ``fh`` is (still) the file at ``path``."""
    try:
        a, b = os.fstat(fh.fileno()), os.stat(path)
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _try_lock(fh) -> bool:
    try:
        import fcntl
    except ImportError:  # Windows
        import msvcrt
        try:
            fh.seek(0)
            msvcrt.locking(fh.fileno(), msvcrt.LK_NBLCK, 1)
            return True
        except OSError:
            return False
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        return True
    except BlockingIOError:
        return False


def atomic_write_text(path: Path, text: str) -> None:
    tmp = Path(str(path) + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


# -- reading metrics as results -------------------------------------------------------

REQUIRED_METRICS = ("env_steps", "eval_return")  # what curves, report and sweep read off each row


class MetricsError(PhysmbrlError, ValueError):
    """A metrics.csv that cannot be read as a run's metrics (no header with the required
    columns, not text, not CSV)."""


@dataclass
class MetricsTable:
    """A run's metrics.csv as results: its intact rows, and how many it left out.

    ``rows``: the rows with one field per header column, a number (or nothing) in every field,
    finite :data:`REQUIRED_METRICS`, and, for the last, the line ending the writer puts after
    every row (without it the row was cut short while being written).  Other columns may hold
    NaN (a SAC run's losses before its first update).  ``bad``: the data rows left out."""

    path: Path
    fields: list[str]
    rows: list[dict]
    bad: int = 0

    @property
    def total(self) -> int:
        """Data rows in the file, intact or not (the episodes the writer logged)."""
        return len(self.rows) + self.bad

    @property
    def warning(self) -> str | None:
        """One line for the rows left out, or None when there are none."""
        if not self.bad:
            return None
        return (f"{self.path}: {self.bad} of {self.total} evaluations unreadable (truncated or non-finite "
                f"rows), left out" + ("" if self.rows else "; none is left, so the run is not used"))


def read_metrics_table(path: str | os.PathLike, required: tuple[str, ...] = REQUIRED_METRICS) -> MetricsTable:
    """The metrics of a run directory (or of a metrics.csv file) as a :class:`MetricsTable`.

    The one reader of metrics for results (``curves``, ``report``, ``sweep``): a row cut short
    by a kill, or holding NaN/inf where a return or a step count belongs, is left out and
    counted, never read as a value.  A missing file or an empty one has no rows.  Raises
    :class:`MetricsError` (one line naming the file) when the header lacks a ``required``
    column or the file is not CSV text."""
    f = Path(path)
    if f.is_dir():
        f = f / METRICS
    if not f.exists():
        return MetricsTable(f, [], [])
    try:
        with open(f, newline="", encoding="utf-8") as fh:
            text = fh.read()
        lines = [r for r in csv.reader(io.StringIO(text)) if r]  # blank lines are no rows
    except UnicodeDecodeError:
        raise MetricsError(f"{f}: not a metrics file (not UTF-8 text)") from None
    except csv.Error as err:
        raise MetricsError(f"{f}: not a metrics file (unreadable CSV: {err})") from None
    if not lines:
        return MetricsTable(f, [], [])
    fields, data = lines[0], lines[1:]
    missing = [c for c in required if c not in fields]
    if missing:
        raise MetricsError(f"{f}: not a metrics file (its header has no {' or '.join(missing)} column)")
    if data and not text.endswith(("\n", "\r")):
        data, cut = data[:-1], 1  # the writer ends every row with a newline: this one was cut short
    else:
        cut = 0
    rows = []
    for values in data:
        row = _intact_row(fields, values, required)
        if row is None:
            cut += 1
        else:
            rows.append(row)
    return MetricsTable(f, fields, rows, cut)


def why_none_usable(warnings: list[str]) -> str:
    """The tail of the one error line when no run was usable: the reason the warnings give
    (``": <the one warning>"`` or ``": 3 runs left out, e.g. <the first>"``), or nothing."""
    if not warnings:
        return ""
    if len(warnings) == 1:
        return f": {warnings[0]}"
    return f": {len(warnings)} runs left out, e.g. {warnings[0]}"


def _intact_row(fields: list[str], values: list[str], required: tuple[str, ...]) -> dict | None:
    """The row as numbers, or None when it has another field count than the header, a field that
    is not a number, or a non-finite required value."""
    if len(values) != len(fields):
        return None
    row = {}
    for k, v in zip(fields, values):
        x = _num(v)
        if isinstance(x, str) and x.strip():  # text where the writer only writes numbers
            return None
        if k in required and not (isinstance(x, (int, float)) and math.isfinite(x)):
            return None
        row[k] = x
    return row


def _header(f: Path) -> list[str]:
    with open(f, newline="") as fh:
        return next(csv.reader(fh))


def _num(v: str):
    try:
        x = float(v)
    except (TypeError, ValueError):
        return v
    return int(x) if x.is_integer() and "." not in v and "e" not in v.lower() else x
