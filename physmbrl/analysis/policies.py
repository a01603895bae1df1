"""The deterministic policy of any physmbrl run (MBRL or SAC): :func:`load_policy`.

It takes a run directory or its ``checkpoint.pt`` and returns a :class:`LoadedPolicy`, the
same shape for every method.  What the run is comes from its run record (config.json, read
by :func:`physmbrl.runrecord.read_run_record`), so the checkpoint is opened once, by the
loader of that method:

- MBRL runs (``physmbrl train``): the actor's tanh(mean), from
  :func:`physmbrl.agents.mbrl.load_run`; ``LoadedPolicy.loaded`` is that ``LoadedRun``
  (learned models, replay buffer), so an analysis needing them does not load them again.
- SAC runs (``physmbrl sac``; checkpoint.pt names the SB3 directory ``dir``): SB3's actor
  with ``deterministic=True`` (the tanh of the Gaussian's mean), which is differentiable;
  ``LoadedPolicy.loaded`` is SB3's SAC model.  SB3's ``model.zip`` holds pickled objects:
  load only runs you trust.

Both policies map observations (B, obs_dim) to actions (B, m) in [-1, 1] and are
differentiable, as :func:`physmbrl.analysis.finite_time.finite_time_mle` needs.

This lives in ``analysis`` rather than in an agent because it is the one place that knows
every agent; the agents know nothing of each other.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import torch
from torch import nn

from ..runlog import CHECKPOINT
from ..runrecord import RunRecord, read_run_record


class SB3DeterministicPolicy(nn.Module):
    """obs -> SB3 SAC actor's deterministic action (float32 inside, returned as given dtype)."""

    def __init__(self, actor: nn.Module):
        super().__init__()
        self.actor = actor

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs.float(), deterministic=True).to(obs.dtype)


@dataclass(frozen=True)
class LoadedPolicy:
    """A run's system, its deterministic policy and its record.

    Unpacks as ``system, policy, method = load_policy(...)``, the tuple the previous version
    returned, so existing callers keep working.
    """

    system: object                 # physmbrl.system.System
    policy: nn.Module              # obs (B, obs_dim) -> action (B, m), differentiable
    record: RunRecord
    loaded: object = None          # MBRL: the LoadedRun; SAC: SB3's SAC model

    @property
    def method(self) -> str:
        return self.record.method

    def __iter__(self):
        return iter((self.system, self.policy, self.method))


def _run_dir(path: str | Path) -> Path:
    p = Path(path)
    return p.parent if p.is_file() else p


def run_method(path: str | Path) -> str:
    """'mbrl-lnn', 'mbrl-dnn', 'sac' or 'unknown', from the run's record (kept for one
    release; use :func:`physmbrl.runrecord.read_run_record`)."""
    method = read_run_record(path, missing_ok=True).method
    return method if method == "sac" or method.startswith("mbrl-") else "unknown"


def load_policy(path: str | Path) -> LoadedPolicy:
    """The :class:`LoadedPolicy` of a run directory or checkpoint file; clear errors otherwise."""
    d = _run_dir(path)
    ck_path = Path(path) if Path(path).is_file() else d / CHECKPOINT
    if not ck_path.is_file():
        raise FileNotFoundError(f"no checkpoint at {ck_path} (give a run directory or its checkpoint.pt)")
    record = read_run_record(d, missing_ok=True)
    if record.method.startswith("mbrl-"):
        return _load_mbrl(ck_path, record)
    if record.method == "sac":
        return _load_sac(ck_path, record)
    # No record says what the run is (a checkpoint copied on its own, a foreign config.json):
    # the checkpoint does.  An MBRL one is then read twice, as load_run takes a path.
    ck = torch.load(ck_path, weights_only=True, map_location="cpu")
    if isinstance(ck, dict) and ck.get("kind") == "mbrl":
        cfg = ck.get("config", {})
        record = RunRecord(f"mbrl-{cfg.get('model', 'lnn')}", urdf=ck.get("urdf") or cfg.get("urdf", ""),
                           seed=cfg.get("seed"), dtype=cfg.get("dtype", ""), hyperparameters=dict(cfg),
                           physmbrl_version="")
        return _load_mbrl(ck_path, record)
    if isinstance(ck, dict) and "dir" in ck:
        return _load_sac(ck_path, record, ck)
    raise ValueError(f"{ck_path} is neither an MBRL checkpoint (physmbrl train) nor a SAC one (physmbrl sac)")


def _load_mbrl(ck_path: Path, record: RunRecord) -> LoadedPolicy:
    from ..agents.mbrl import load_run

    run = load_run(ck_path)
    return LoadedPolicy(run.system, run.policy, record, run)


def _load_sac(ck_path: Path, record: RunRecord, ck: dict | None = None) -> LoadedPolicy:
    from ..system import load_system

    d = ck_path.parent
    if ck is None:
        ck = torch.load(ck_path, weights_only=True, map_location="cpu")
    if not (isinstance(ck, dict) and "dir" in ck and (d / ck["dir"] / "model.zip").is_file()):
        raise ValueError(f"{ck_path} is neither an MBRL checkpoint (physmbrl train) nor a SAC one (physmbrl sac)")
    urdf = record.urdf or record.system
    if not urdf:
        raise ValueError(f"{d}: config.json does not name the URDF of this SAC run")
    from stable_baselines3 import SAC

    system = load_system(urdf, dt=record.extra.get("dt"))
    model = SAC.load(d / ck["dir"] / "model.zip", device="cpu")
    policy = SB3DeterministicPolicy(model.policy.actor).eval()
    if record.method != "sac":  # reached by sniffing the checkpoint: it is a SAC run
        record = replace(record, method="sac")
    return LoadedPolicy(system, policy, record, model)
