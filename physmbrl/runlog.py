"""A run directory: configuration, per-episode metrics (CSV + TensorBoard), checkpoints.

Every training command (``train``, ``sac``) writes the same layout, so ``sweep``, ``curves``,
``analyze`` and ``report`` can read any run::

    RUN_DIR/
      config.json        the run record (physmbrl.runrecord): method, system, URDF, seed,
                         dtype, physmbrl version, hyperparameters, command line
      metrics.csv        one row per episode; columns fixed by the first row
      tb/                TensorBoard event files (same scalars as metrics.csv)
      checkpoint.pt      latest checkpoint, replaced atomically (never half-written)
      DONE               present once the run finished its budget

Metric names shared by all methods: ``episode``, ``env_steps``, ``eval_return``,
``episode_return``, ``wall_time``.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
import time
from pathlib import Path

from . import __version__

CONFIG = "config.json"
METRICS = "metrics.csv"
CHECKPOINT = "checkpoint.pt"
DONE = "DONE"


class RunDir:
    """Owns the files of one run.  Safe to reopen: resuming appends to metrics.csv."""

    def __init__(self, path: str | os.PathLike, tensorboard: bool = True):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self._tensorboard = tensorboard
        self._writer = None

    # -- configuration ------------------------------------------------------------
    def write_config(self, config: dict) -> None:
        """Write a raw dict (plus version, command line, time) as config.json.  Agents use
        :meth:`write_record`; this stays for hand-made run directories (tests, tools)."""
        full = {"physmbrl_version": __version__, "argv": sys.argv, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
                **config}
        atomic_write_text(self.path / CONFIG, json.dumps(full, indent=2, sort_keys=True, default=str))

    def read_config(self) -> dict:
        """config.json as raw JSON; to learn what the run is, use physmbrl.runrecord.read_run_record."""
        return json.loads((self.path / CONFIG).read_text())

    def write_record(self, record):
        """Write config.json from a :class:`physmbrl.runrecord.RunRecord`: the one way every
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
        import torch
        if not self.checkpoint_path.exists():
            return None
        return torch.load(self.checkpoint_path, weights_only=True, map_location="cpu")

    def mark_done(self) -> None:
        atomic_write_text(self.path / DONE, time.strftime("%Y-%m-%dT%H:%M:%S") + "\n")

    @property
    def done(self) -> bool:
        return (self.path / DONE).exists()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def atomic_write_text(path: Path, text: str) -> None:
    tmp = Path(str(path) + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def _header(f: Path) -> list[str]:
    with open(f, newline="") as fh:
        return next(csv.reader(fh))


def _num(v: str):
    try:
        x = float(v)
    except (TypeError, ValueError):
        return v
    return int(x) if x.is_integer() and "." not in v and "e" not in v.lower() else x
