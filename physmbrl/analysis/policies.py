"""Load the deterministic policy of any physmbrl run (MBRL or SAC) as a torch module.

:func:`load_policy` accepts a run directory or its ``checkpoint.pt``:

- MBRL runs (``physmbrl train``; checkpoint ``kind == "mbrl"``): the actor's tanh(mean), by
  :func:`physmbrl.agents.mbrl.load_policy`.
- SAC runs (``physmbrl sac``; checkpoint.pt names the SB3 directory ``dir``): SB3's actor
  with ``deterministic=True`` (the tanh of the Gaussian's mean), which is differentiable.
  SB3's ``model.zip`` holds pickled objects: load only runs you trust.

Both map observations (B, obs_dim) to actions (B, m) in [-1, 1] and are differentiable, as
:func:`physmbrl.analysis.lyapunov.finite_time_mle` needs.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from torch import nn


class SB3DeterministicPolicy(nn.Module):
    """obs -> SB3 SAC actor's deterministic action (float32 inside, returned as given dtype)."""

    def __init__(self, actor: nn.Module):
        super().__init__()
        self.actor = actor

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor(obs.float(), deterministic=True).to(obs.dtype)


def _run_dir(path: str | Path) -> Path:
    p = Path(path)
    return p.parent if p.is_file() else p


def run_method(path: str | Path) -> str:
    """'mbrl-lnn', 'mbrl-dnn', 'sac' or 'unknown', from the run's config.json (or checkpoint)."""
    d = _run_dir(path)
    cfg = {}
    if (d / "config.json").is_file():
        try:
            cfg = json.loads((d / "config.json").read_text())
        except (OSError, ValueError):
            cfg = {}
    alg = str(cfg.get("algorithm", cfg.get("method", "")))
    if "sac" in alg.lower():
        return "sac"
    if alg == "mbrl" or "model" in cfg:
        return f"mbrl-{cfg.get('model', 'lnn')}"
    return "unknown"


def load_policy(path: str | Path):
    """(system, policy, method) of a run directory or checkpoint file; clear errors otherwise."""
    d = _run_dir(path)
    ck_path = Path(path) if Path(path).is_file() else d / "checkpoint.pt"
    if not ck_path.is_file():
        raise FileNotFoundError(f"no checkpoint at {ck_path} (give a run directory or its checkpoint.pt)")
    ck = torch.load(ck_path, weights_only=True, map_location="cpu")
    if isinstance(ck, dict) and ck.get("kind") == "mbrl":
        from ..agents.mbrl import load_policy as mbrl_load_policy
        system, policy = mbrl_load_policy(ck_path)
        return system, policy, f"mbrl-{ck.get('config', {}).get('model', 'lnn')}"
    if isinstance(ck, dict) and "dir" in ck and (d / ck["dir"] / "model.zip").is_file():
        from stable_baselines3 import SAC

        from ..env import load_system
        cfg = json.loads((d / "config.json").read_text()) if (d / "config.json").is_file() else {}
        urdf = cfg.get("urdf") or cfg.get("system")
        if not urdf:
            raise ValueError(f"{d}: config.json does not name the URDF of this SAC run")
        system = load_system(urdf, dt=cfg.get("dt"))
        model = SAC.load(d / ck["dir"] / "model.zip", device="cpu")
        policy = SB3DeterministicPolicy(model.policy.actor).eval()
        return system, policy, "sac"
    raise ValueError(f"{ck_path} is neither an MBRL checkpoint (physmbrl train) nor a SAC one (physmbrl sac)")
