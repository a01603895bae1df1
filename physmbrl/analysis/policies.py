"""The deterministic policy of any physmbrl run (MBRL or SAC): :func:`load_policy`.

It takes a run directory or its ``checkpoint.pt`` and returns a :class:`LoadedPolicy`, the
same shape for every method.  What the run is comes from its run record (config.json, read
by :func:`physmbrl.runs.record.read_run_record`), so the checkpoint is opened once, by the
loader of that method:

- MBRL runs (``physmbrl train``): the actor's tanh(mean), from
  :func:`physmbrl.agents.mbrl.load_run`; ``LoadedPolicy.loaded`` is that ``LoadedRun``
  (learned models, replay buffer), so an analysis needing them does not load them again.
- SAC runs (``physmbrl sac``; checkpoint.pt names the checkpoint directory ``dir``): the
  deterministic actor (the tanh of the Gaussian's mean, then SB3's action rescaling) rebuilt
  as a plain torch module, :class:`SACPolicy`, from that directory's ``policy.pt`` (format in
  :mod:`physmbrl.agents.sac`), read with ``torch.load(..., weights_only=True)``; it computes
  SB3's ``model.predict(obs, deterministic=True)`` exactly and is differentiable.
  ``LoadedPolicy.loaded`` is a :class:`SACPolicyFile`, whose ``predict(obs, deterministic=True)``
  answers like SB3's.  SB3's ``model.zip`` holds pickled objects and is **never** opened here;
  a run without policy.pt (made by an older physmbrl sac) is refused with how to
  write it: ``physmbrl sac --export-policy RUN_DIR``, which reads only the actor's tensors
  from model.zip's ``policy.pth`` entry (weights_only) and never its pickled ``data``.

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

from ..runs.checkpoint import CHECKPOINT, read_checkpoint
from ..runs.record import RunRecord, read_run_record


class SACPolicy(nn.Module):
    """The deterministic SAC actor of a ``policy.pt`` as a plain torch module (no SB3 objects).

    obs (B, obs_dim) -> ``low + 0.5 (tanh(mu(latent_pi(obs))) + 1) (high - low)``: SB3's
    ``model.predict(obs, deterministic=True)``, float32 inside, returned in the input's dtype.
    """

    def __init__(self, obs_dim: int, action_dim: int, hidden: list[int], activation: str,
                 action_low: torch.Tensor, action_high: torch.Tensor):
        super().__init__()
        layers, last = [], obs_dim
        for h in hidden:
            layers += [nn.Linear(last, h), getattr(nn, activation)()]
            last = h
        self.latent_pi = nn.Sequential(*layers)   # SB3's names, so its state dict loads as is
        self.mu = nn.Linear(last, action_dim)
        self.register_buffer("action_low", action_low.to(torch.float32).clone())
        self.register_buffer("action_high", action_high.to(torch.float32).clone())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        x = obs.float().flatten(1)                # SB3: preprocess_obs (Box: .float()), FlattenExtractor
        a = torch.tanh(self.mu(self.latent_pi(x)))  # SquashedDiagGaussian's mode
        low, high = self.action_low, self.action_high
        a = low + (0.5 * (a + 1.0) * (high - low))  # BasePolicy.unscale_action, same operation order
        return a.to(obs.dtype)


@dataclass(frozen=True)
class SACPolicyFile:
    """A SAC run's ``policy.pt``: where it is, its facts (plain types) and the module.

    ``predict`` has SB3's signature and answers as ``model.predict(obs, deterministic=True)``
    does; the file holds no stochastic actor, so ``deterministic=False`` is refused."""

    path: Path
    info: dict                      # the file's non-tensor entries (format, dims, episode, ...)
    policy: SACPolicy

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = False):
        import numpy as np

        if not deterministic:
            raise ValueError(f"{self.path} holds the deterministic SAC policy only: call predict(..., deterministic=True)")
        obs = torch.as_tensor(np.asarray(observation))
        single = obs.dim() == 1
        with torch.no_grad():
            a = self.policy(obs.reshape(1, -1) if single else obs).float().numpy()
        return (a[0] if single else a), state


def _bad_policy(path: Path, why: str) -> ValueError:
    return ValueError(f"{path}: not a usable physmbrl SAC policy file ({why}); it was not loaded")


def read_sac_policy(path: str | Path) -> SACPolicyFile:
    """Read a ``policy.pt`` with ``torch.load(..., weights_only=True)`` and rebuild its module;
    a one-line ValueError for anything else (a pickle payload, a foreign or corrupt file)."""
    from ..agents.sac import POLICY_ACTIVATIONS, POLICY_FORMAT, POLICY_KIND

    path = Path(path)
    try:
        data = torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:  # noqa: BLE001 - a pickle payload, a truncated file, a foreign format
        raise _bad_policy(path, f"torch.load(weights_only=True) refused it: {type(err).__name__}") from None
    if not isinstance(data, dict) or data.get("format") != POLICY_KIND:
        raise _bad_policy(path, f"no 'format': {POLICY_KIND!r}")
    if data.get("format_version") != POLICY_FORMAT:
        raise _bad_policy(path, f"format_version {data.get('format_version')!r}, this physmbrl reads {POLICY_FORMAT}")
    obs_dim, act_dim, hidden = data.get("obs_dim"), data.get("action_dim"), data.get("hidden")
    activation, sd = data.get("activation"), data.get("state_dict")
    low, high = data.get("action_low"), data.get("action_high")

    def pos_int(x):
        return isinstance(x, int) and not isinstance(x, bool) and x > 0
    if not (pos_int(obs_dim) and pos_int(act_dim) and isinstance(hidden, list) and all(map(pos_int, hidden))):
        raise _bad_policy(path, "obs_dim, action_dim and hidden must be positive integers")
    if activation not in POLICY_ACTIVATIONS:
        raise _bad_policy(path, f"activation {activation!r} is not one of {', '.join(POLICY_ACTIVATIONS)}")
    if data.get("squash") != "tanh":
        raise _bad_policy(path, f"squash {data.get('squash')!r}, expected 'tanh'")
    for name, t in (("action_low", low), ("action_high", high)):
        if not (isinstance(t, torch.Tensor) and tuple(t.shape) == (act_dim,) and bool(torch.isfinite(t).all())):
            raise _bad_policy(path, f"{name} must be a finite tensor of shape ({act_dim},)")
    # The shapes are checked against the tensors the file holds before any module is built, so a
    # crafted header cannot make this allocate more than the file itself contains.
    want, last = {}, obs_dim
    for i, h in enumerate(hidden):
        want[f"latent_pi.{2 * i}.weight"], want[f"latent_pi.{2 * i}.bias"] = (h, last), (h,)
        last = h
    want["mu.weight"], want["mu.bias"] = (act_dim, last), (act_dim,)
    if not isinstance(sd, dict) or set(sd) != set(want):
        raise _bad_policy(path, f"state_dict keys {sorted(sd) if isinstance(sd, dict) else sd!r}, expected {sorted(want)}")
    for k, shape in want.items():
        t = sd[k]
        if not (isinstance(t, torch.Tensor) and t.is_floating_point() and tuple(t.shape) == shape):
            raise _bad_policy(path, f"state_dict[{k!r}] is not a float tensor of shape {shape}")
    policy = SACPolicy(obs_dim, act_dim, hidden, activation, low, high)
    policy.load_state_dict({k: v.to(torch.float32) for k, v in sd.items()}, strict=False)
    policy.eval()
    info = {k: v for k, v in data.items() if not isinstance(v, (torch.Tensor, dict))}
    return SACPolicyFile(path, info, policy)


@dataclass(frozen=True)
class LoadedPolicy:
    """A run's system, its deterministic policy and its record."""

    system: object                 # physmbrl.physics.system.System
    policy: nn.Module              # obs (B, obs_dim) -> action (B, m), differentiable
    record: RunRecord
    loaded: object = None          # MBRL: the LoadedRun; SAC: the SACPolicyFile (policy.pt)

    @property
    def method(self) -> str:
        return self.record.method


def _run_dir(path: str | Path) -> Path:
    p = Path(path)
    return p.parent if p.is_file() else p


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
    ck = read_checkpoint(ck_path)
    if isinstance(ck, dict) and ck.get("kind") == "mbrl":
        cfg = ck.get("config", {})
        record = RunRecord(f"mbrl-{cfg.get('model', 'lnn')}", urdf=ck.get("urdf") or cfg.get("urdf", ""),
                           seed=cfg.get("seed"), dtype=cfg.get("dtype", ""), hyperparameters=dict(cfg),
                           physmbrl_version="")
        return _load_mbrl(ck_path, record)
    if isinstance(ck, dict) and "dir" in ck:
        return _load_sac(ck_path, record, ck)
    raise ValueError(f"{ck_path} is neither an MBRL checkpoint (physmbrl train) nor a SAC one (physmbrl sac)")


def load_policy_for(path: str | Path, system) -> LoadedPolicy:
    """:func:`load_policy`, refused unless the run's system has the joints and actuators of
    ``system`` (the policy is to act on it): a :class:`~physmbrl.errors.ShapeError` naming both."""
    from ..errors import ShapeError

    loaded = load_policy(path)
    psys = loaded.system
    if (psys.n, psys.n_actuators) != (system.n, system.n_actuators):
        raise ShapeError(f"the checkpoint's system {psys.name} ({psys.n} joints, {psys.n_actuators} actuators) "
                         f"does not match {system.name} ({system.n}, {system.n_actuators})")
    return loaded


def _load_mbrl(ck_path: Path, record: RunRecord) -> LoadedPolicy:
    from ..agents.mbrl import load_run

    run = load_run(ck_path)
    return LoadedPolicy(run.system, run.policy, record, run)


def _load_sac(ck_path: Path, record: RunRecord, ck: dict | None = None) -> LoadedPolicy:
    from ..agents.sac import POLICY_FILE, checkpoint_dir
    from ..physics.system import load_system

    d = ck_path.parent
    if ck is None:
        ck = read_checkpoint(ck_path)
    if not (isinstance(ck, dict) and "dir" in ck):
        raise ValueError(f"{ck_path} is neither an MBRL checkpoint (physmbrl train) nor a SAC one (physmbrl sac)")
    ckd = checkpoint_dir(d, ck)
    pol = ckd / POLICY_FILE
    if not pol.is_file():
        if (ckd / "model.zip").is_file():
            raise ValueError(f"{d}: this SAC run has no {ckd.name}/{POLICY_FILE} (runs of an older physmbrl sac "
                             f"lack it) and its pickled model.zip is never loaded; write policy.pt from its "
                             f"weights with: physmbrl sac --export-policy {d}")
        raise ValueError(f"{ck_path}: a SAC checkpoint whose {ckd.name}/{POLICY_FILE} is missing")
    urdf = record.urdf or record.system
    if not urdf:
        raise ValueError(f"{d}: config.json does not name the URDF of this SAC run")
    pf = read_sac_policy(pol)
    from ..runs.provenance import run_urdf
    system = load_system(run_urdf(d, urdf, record.extra.get("urdf_sha256")), dt=record.extra.get("dt"))
    from ..tasks import SwingUpTask
    obs_dim = SwingUpTask(system).obs_dim
    if (pf.info["obs_dim"], pf.info["action_dim"]) != (obs_dim, system.n_actuators):
        raise ValueError(f"{pol}: a policy for {pf.info['obs_dim']} observations and {pf.info['action_dim']} "
                         f"actions, but {system.name} has {obs_dim} and {system.n_actuators}")
    if record.method != "sac":  # reached by sniffing the checkpoint: it is a SAC run
        record = replace(record, method="sac")
    return LoadedPolicy(system, pf.policy, record, pf)
