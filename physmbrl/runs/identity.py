"""What run a directory holds: :func:`identify` gives its (system, method, seed) and options.

One rule for every reader (``sweep``, ``curves``, ``report``): the run record
(``config.json``, :func:`physmbrl.runs.record.read_run_record`) first; what it lacks comes
from the sweep layout, ``OUT/<system>/<method>/seed<k>/`` (:func:`sweep_path`), when the
directory sits at such a place: the grand-parent directory names the system, the parent the
method, ``seed<k>`` the seed.  A copy a sweep set aside at that place (:data:`SET_ASIDE`:
``seed<k>.incomplete-<time>``, ``seed<k>.done-<N>ep-<time>``) is at the same place, so it
is the same run.  A run's options are its departures from the paper's algorithm, as ``train``
flags (:func:`physmbrl.agents.mbrl.config.departures`), from its record: runs of one method
with other options are other curves.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

from .record import UNKNOWN, read_run_record

SEED_DIR = re.compile(r"seed(?P<seed>\d+)")  # the layout's run directory (a full match)
# the names a sweep gives a run directory it moves aside (physmbrl.experiments.grid._aside):
# seed<k>.incomplete-<time> (killed before its first checkpoint) and seed<k>.done-<N>ep-<time>
# (finished without a checkpoint, started over to a larger budget)
SET_ASIDE = re.compile(r"seed(?P<seed>\d+)\.(incomplete|done-(?P<episodes>\d+)ep)-")


@dataclass(frozen=True)
class RunId:
    """A run's identity.  ``known``: the record or the layout names its method (a directory
    with neither is no run a reader can place).  ``set_aside``: a copy a sweep moved aside.
    ``options``: an MBRL run's departures from the paper's algorithm as ``train`` flags
    (``"--bounded-speeds"``); ``""`` for the paper's algorithm, SAC and a run without a record."""

    system: str
    method: str
    seed: int | None
    set_aside: bool = False
    options: str = ""

    @property
    def known(self) -> bool:
        return self.method != UNKNOWN


def sweep_path(out: str | os.PathLike, system: str, method: str, seed: int) -> Path:
    """The run directory of (system, method, seed) in a sweep directory ``out``."""
    return Path(out) / system / method / f"seed{seed}"


def layout_place(d: str | os.PathLike, root: str | os.PathLike | None = None) -> RunId | None:
    """(system, method, seed) named by ``d``'s place in the sweep layout, or None when it is
    at none: its name is not ``seed<k>`` (or a set-aside copy's), or, with ``root``, its
    system and method directories are not below ``root``."""
    d = Path(d)
    m = SEED_DIR.fullmatch(d.name) or SET_ASIDE.match(d.name)
    if m is None:
        return None
    if root is not None:
        try:
            depth = len(d.relative_to(root).parts)
        except ValueError:
            return None
        if depth < 3:
            return None
    if not d.parent.parent.name:
        return None
    return RunId(d.parent.parent.name, d.parent.name, int(m.group("seed")), set_aside=m.re is SET_ASIDE)


def identify(d: str | os.PathLike, root: str | os.PathLike | None = None) -> RunId:
    """The run ``d`` holds: its record's system, method and seed, and from its sweep-layout
    place (:func:`layout_place`, below ``root`` when given) what the record lacks or a
    directory without a (readable) record.  Nothing else is guessed: a directory with neither
    is ``RunId("unknown", "unknown", None)``."""
    d = Path(d)
    rec = read_run_record(d, missing_ok=True)
    place = layout_place(d, root)
    system = rec.system or (place.system if place else UNKNOWN)
    method = rec.method if rec.method != UNKNOWN else (place.method if place else UNKNOWN)
    seed = _seed(rec.seed)
    if seed is None and place is not None:
        seed = place.seed
    options = ""
    if str(method).startswith("mbrl-") and rec.hyperparameters:
        from ..agents.mbrl.config import departures
        options = departures(rec.hyperparameters)
    return RunId(str(system), str(method), seed, set_aside=bool(SET_ASIDE.match(d.name)), options=options)


def _seed(x) -> int | None:
    try:
        return None if x is None or isinstance(x, bool) else int(x)
    except (TypeError, ValueError):
        return None
