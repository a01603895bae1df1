"""A run directory's layout and its one writer: :class:`RunDir`, the ``LOCK`` protocol, and
:func:`check_new_run_dir` (what a new run refuses to write into).

Every training command (``train``, ``sac``) writes the same layout (see :mod:`physmbrl.runs`),
so ``sweep``, ``curves``, ``analyze`` and ``report`` can read any run.  The parts of a run
have their own modules: the record (config.json, :mod:`.record`), metrics
(:mod:`.metrics`), checkpoints (:mod:`.checkpoint`) and the URDF's provenance
(:mod:`.provenance`); this module names every file of the layout (``CHECKPOINT``,
``METRICS`` and ``URDF_COPY`` are defined by those modules and named here too).
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

from .. import __version__
from ..errors import PhysmbrlError
from .checkpoint import CHECKPOINT, read_checkpoint, write_checkpoint
from .metrics import METRICS, TENSORBOARD, MetricsWriter, read_metrics_rows, truncate_metrics
from .provenance import URDF_COPY, urdf_provenance

CONFIG = "config.json"
DONE = "DONE"
LOCK = "LOCK"


class RunInUseError(PhysmbrlError):
    """Another live process is writing the run directory."""


class RunDir:
    """Owns the files of one run.  Safe to reopen: resuming appends to metrics.csv."""

    def __init__(self, path: str | os.PathLike, tensorboard: bool = True):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self._metrics = MetricsWriter(self.path, tensorboard)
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
        prov = urdf_provenance(urdf)
        atomic_write_text(self.path / URDF_COPY, prov["urdf_text"])
        return prov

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

    # -- metrics (physmbrl.runs.metrics) ---------------------------------------------
    def log(self, metrics: dict) -> None:
        """Append one row (an episode) to metrics.csv and TensorBoard (step = env_steps)."""
        self._metrics.log(metrics)

    def read_metrics(self) -> list[dict]:
        """Every row of metrics.csv as the writer sees it, unchecked: counting and rewriting the
        file on resume need all of them.  Readers of results use
        :func:`physmbrl.runs.metrics.read_metrics_table`, which leaves out truncated and
        non-finite rows and says how many."""
        return read_metrics_rows(self.path / METRICS)

    def truncate_metrics(self, n_rows: int) -> None:
        """Keep the first n_rows rows (used on resume: rows logged after the checkpoint go)."""
        truncate_metrics(self.path / METRICS, n_rows)

    # -- checkpoints and completion -------------------------------------------------
    @property
    def checkpoint_path(self) -> Path:
        return self.path / CHECKPOINT

    def save_checkpoint(self, state: dict) -> None:
        """Written atomically (:func:`physmbrl.runs.checkpoint.write_checkpoint`)."""
        write_checkpoint(self.checkpoint_path, state)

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
        self._metrics.close()


# The files a run directory's writer creates; a new run refuses a directory holding any of them.
RUN_FILES = (CHECKPOINT, CONFIG, METRICS, URDF_COPY, DONE, TENSORBOARD, CHECKPOINT + ".tmp")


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
        from .record import method_of, sac_run_note
        if method_of(p) == "sac":
            raise FileExistsError(f"{p} already holds {sac_run_note(p)}, or choose another {option}")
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
    """Write ``text`` to a temporary file beside ``path``, then replace ``path`` with it."""
    tmp = Path(str(path) + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
