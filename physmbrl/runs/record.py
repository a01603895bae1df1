"""The run record: what a run directory holds a run *of* (one format for every agent).

Every agent describes its run with a :class:`RunRecord` and writes it with
:meth:`physmbrl.runs.directory.RunDir.write_record`; every reader (curves, report, load_policy,
``--resume``) gets it back with :func:`read_run_record`, so nobody guesses a run's method or
system from whichever keys its config.json happens to have.

``RUN_DIR/config.json`` (``record_format`` 1)::

    {"record_format": 1,
     "method": "sac",                    # "mbrl-lnn", "mbrl-dnn", "sac", ... (sweep's names)
     "system": "pendulum",               # the URDF's stem unless given
     "urdf": "urdf/pendulum.urdf",       # as the run was given it
     "seed": 0,
     "dtype": "float32",                 # floating-point type of the networks
     "physmbrl_version": "0.1.0",        # of the version that started the run
     "hyperparameters": {...},           # the agent's configuration (SACConfig / MBRLConfig)
     "argv": [...], "created": "2026-01-01T12:00:00",
     ...}                                # agent-specific facts (``extra``), e.g. SAC's "dt",
                                         # "episodes", "resumes"

Run directories written before may also carry, beside ``record_format`` 1, copies of the
hyperparameters under the previous version's keys (see :func:`_legacy_keys`); the reader drops
them, so they never show up in ``extra``.  Nothing writes them any more.

:func:`read_run_record` also reads the formats the previous version wrote (runs committed
under ``benchmarks/results`` have them):

- ``physmbrl train``: ``{"algorithm": "mbrl", <every MBRLConfig field, flat>, "physmbrl_version",
  "argv", "created"}``: method ``mbrl-<model>``, the flat fields are the hyperparameters;
- ``physmbrl sac``: ``{"method": "sac", "algorithm": "stable_baselines3.SAC", "urdf", "system",
  "seed", "sac": <SACConfig>, "dt", ...}``: ``"sac"`` is the hyperparameters, dtype float32
  (SB3's networks);
- anything else (e.g. a hand-written ``{"method": ..., "system": ..., "seed": ...}``): the keys
  it has, no hyperparameters.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from .. import __version__
from .directory import CONFIG

RECORD_FORMAT = 1
UNKNOWN = "unknown"
SB3_DTYPE = "float32"  # stable-baselines3 builds its SAC networks in float32


@dataclass
class RunRecord:
    """Identity and configuration of one run (the module docstring has the file format)."""

    method: str
    system: str = ""
    urdf: str = ""
    seed: int | None = None
    dtype: str = ""
    physmbrl_version: str = __version__
    hyperparameters: dict = field(default_factory=dict)
    argv: list | None = None       # None until written: RunDir.write_record stamps it
    created: str | None = None     # likewise
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        self.urdf = str(self.urdf) if self.urdf else ""
        if not self.system and self.urdf:
            # the sweep layout and the previous version both name a system by its URDF's stem
            self.system = Path(self.urdf).stem

    @classmethod
    def unknown(cls) -> "RunRecord":
        """The record of a directory without (a readable) config.json."""
        return cls(UNKNOWN, physmbrl_version="")

    def stamped(self) -> "RunRecord":
        """A copy with the command line, creation time and version filled in where missing."""
        return replace(self, argv=list(sys.argv) if self.argv is None else self.argv,
                       created=self.created or time.strftime("%Y-%m-%dT%H:%M:%S"),
                       physmbrl_version=self.physmbrl_version or __version__)

    # -- JSON -----------------------------------------------------------------------------
    def to_json(self) -> dict:
        own = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "extra"}
        own = {k: v for k, v in own.items() if v is not None or k == "seed"}
        return {**self.extra, **own, "record_format": RECORD_FORMAT}  # the record's own fields win over extras

    @classmethod
    def from_json(cls, d: dict) -> "RunRecord":
        """The record of a config.json's content, in the current or a previous format."""
        if not isinstance(d, dict):
            raise ValueError(f"a run record is a JSON object, got {type(d).__name__}")
        if "record_format" in d:
            return _from_current(cls, d)
        method, algorithm = str(d.get("method") or ""), str(d.get("algorithm") or "")
        if method == "sac" or "sac" in algorithm.lower():
            return _from_old_sac(cls, d)
        if algorithm == "mbrl" or "model" in d:
            return _from_old_mbrl(cls, d)
        return _from_other(cls, d)


def method_of(path) -> str:
    """The method a run directory's record names, or ``"unknown"``; never raises (an error
    message asks it what a directory holds)."""
    try:
        return read_run_record(path, missing_ok=True).method
    except Exception:  # noqa: BLE001 - an unreadable record: say what is certain
        return UNKNOWN


def sac_run_note(run_dir) -> str:
    """The one phrase for a SAC run met where an MBRL one was expected (a new ``train --out``,
    ``train --resume``): what it is and the command that continues it."""
    return f"a SAC run (physmbrl sac): continue it with physmbrl sac --resume {run_dir}"


def read_run_record(path, missing_ok: bool = False) -> RunRecord:
    """The :class:`RunRecord` of a run directory (or of the directory of a file in it, e.g.
    its checkpoint.pt), in any format written so far.

    A missing or unreadable config.json raises FileNotFoundError / ValueError, or with
    ``missing_ok`` gives :meth:`RunRecord.unknown` (method ``"unknown"``, no system, no seed).
    """
    p = Path(path)
    f = (p.parent if p.is_file() else p) / CONFIG
    try:
        return RunRecord.from_json(json.loads(f.read_text()))
    except FileNotFoundError:
        if missing_ok:
            return RunRecord.unknown()
        raise FileNotFoundError(f"{f}: no such file (not a physmbrl run directory)") from None
    except (OSError, ValueError) as err:
        if missing_ok:
            return RunRecord.unknown()
        raise ValueError(f"{f} is not a readable run record: {err}") from None


# -- compatibility with the previous version's config.json ------------------------------------
_META = ("physmbrl_version", "argv", "created")


def _legacy_keys(r: RunRecord) -> dict:
    """The copies of ``r``'s hyperparameters under the previous version's keys, which config.json
    files written before carry beside ``record_format`` 1: read, never written."""
    if r.method == "sac":
        return {"algorithm": "stable_baselines3.SAC", "sac": dict(r.hyperparameters)}
    if r.method.startswith("mbrl-"):
        return {"algorithm": "mbrl", **r.hyperparameters}
    return {}


def _meta(d: dict) -> dict:
    return {"physmbrl_version": str(d.get("physmbrl_version") or ""), "argv": d.get("argv"),
            "created": d.get("created")}


def _from_current(cls, d: dict) -> RunRecord:
    own = {f.name for f in fields(cls)} - {"extra"}
    kw = {k: d[k] for k in own if k in d}
    kw.setdefault("method", UNKNOWN)
    kw["hyperparameters"] = dict(d.get("hyperparameters") or {})
    kw["physmbrl_version"] = str(d.get("physmbrl_version") or "")
    rec = cls(**kw)
    legacy = _legacy_keys(rec)
    rec.extra = {k: v for k, v in d.items()
                 if k not in own and k != "record_format" and not (k in legacy and legacy[k] == v)}
    return rec


def _from_old_mbrl(cls, d: dict) -> RunRecord:
    hp = {k: v for k, v in d.items() if k not in _META and k != "algorithm"}
    model = d.get("model", "lnn")
    if isinstance(model, dict):  # a nested model configuration
        model = model.get("kind") or model.get("name") or model.get("model")
    return cls(f"mbrl-{model}", urdf=d.get("urdf") or "", seed=d.get("seed"), dtype=d.get("dtype") or "float64",
               hyperparameters=hp, **_meta(d))


def _from_old_sac(cls, d: dict) -> RunRecord:
    hp = dict(d["sac"]) if isinstance(d.get("sac"), dict) else {}
    seed = d["seed"] if d.get("seed") is not None else hp.get("seed")
    consumed = {"method", "algorithm", "sac", "urdf", "system", "seed", *_META}
    return cls("sac", system=d.get("system") or "", urdf=d.get("urdf") or d.get("system") or "", seed=seed,
               dtype=SB3_DTYPE, hyperparameters=hp, extra={k: v for k, v in d.items() if k not in consumed},
               **_meta(d))


def _from_other(cls, d: dict) -> RunRecord:
    consumed = {"method", "system", "urdf", "seed", "dtype", *_META}
    return cls(str(d.get("method") or UNKNOWN), system=d.get("system") or "", urdf=d.get("urdf") or "",
               seed=d.get("seed"), dtype=d.get("dtype") or "",
               extra={k: v for k, v in d.items() if k not in consumed}, **_meta(d))
