"""A run's metrics: ``metrics.csv`` (one row per episode) and ``tb/`` (the same scalars for
TensorBoard), written by :class:`MetricsWriter` and read as results by :func:`read_metrics_table`.

Metric names shared by all methods: ``episode``, ``env_steps``, ``eval_return``,
``episode_return``, ``wall_time``.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass
from pathlib import Path

from ..errors import PhysmbrlError

METRICS = "metrics.csv"
TENSORBOARD = "tb"


class MetricsWriter:
    """Appends episodes to a run directory's metrics.csv (columns fixed by the first row, each
    row fsynced) and, with ``tensorboard``, to its ``tb/`` event files (step = env_steps)."""

    def __init__(self, run_dir: str | os.PathLike, tensorboard: bool = True):
        self.path = Path(run_dir) / METRICS
        self._tb_dir = Path(run_dir) / TENSORBOARD
        self._tensorboard = tensorboard
        self._writer = None

    def log(self, metrics: dict) -> None:
        f = self.path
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
                self._writer = SummaryWriter(str(self._tb_dir))
            step = int(metrics.get("env_steps", metrics.get("episode", 0)))
            for k, v in metrics.items():
                if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v):
                    self._writer.add_scalar(k, v, step)
            self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


def read_metrics_rows(path: str | os.PathLike) -> list[dict]:
    """Every row of a metrics.csv as the writer sees it, unchecked (resume counts and rewrites
    them); [] when there is no file.  Results use :func:`read_metrics_table`."""
    f = Path(path)
    if not f.exists():
        return []
    with open(f, newline="") as fh:
        return [{k: _num(v) for k, v in row.items()} for row in csv.DictReader(fh)]


def truncate_metrics(path: str | os.PathLike, n_rows: int) -> None:
    """Keep the first n_rows rows of a metrics.csv, replacing it atomically."""
    f = Path(path)
    rows = read_metrics_rows(f)
    if len(rows) <= n_rows:
        return
    fields = _header(f)
    tmp = f.with_suffix(".tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields)
        w.writeheader()
        for row in rows[:n_rows]:
            w.writerow(row)
    os.replace(tmp, f)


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
    if v != v.strip():  # float() would take " 1": the writer never pads, so padding is damage
        return v
    try:
        x = float(v)
    except (TypeError, ValueError):
        return v
    return int(x) if x.is_integer() and "." not in v and "e" not in v.lower() else x
