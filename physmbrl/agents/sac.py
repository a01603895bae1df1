"""Soft Actor-Critic baseline: stable-baselines3's SAC on a physmbrl environment.

The algorithm is SB3's (``stable_baselines3.SAC``); this module only fixes the paper's
experimental protocol around it, so that SAC runs line up with ``physmbrl train`` runs:

- Defaults are the original SAC paper's hyperparameters (Haarnoja et al. 2018, "Soft
  Actor-Critic Algorithms and Applications", Table 1), which the physmbrl paper says it used:
  two hidden layers of 256 units for actor and both critics, Adam with lr 3e-4, batch 256,
  replay 1e6, tau 0.005 (target update every step), gamma 0.99, one gradient step per
  environment step, automatic entropy tuning with target entropy -dim(A).
  ``learning_starts = 10_000`` environment steps of uniform random actions before the first
  update (the SAC paper's initial exploration for the MuJoCo tasks; here it also equals the
  model-based agent's K = 10 random episodes of 1000 steps). Every value is a field of
  :class:`SACConfig` and an option of ``physmbrl sac``.
- Evaluation: after every episode (1000 environment steps) the deterministic policy (the
  tanh of the Gaussian's mean) is run for ``eval_episodes`` episodes on a separate
  environment (seeded with ``seed + 10**6 + episode``) with SB3's ``evaluate_policy``; the
  mean return is ``eval_return``.
- Metrics go through :class:`physmbrl.runs.directory.RunDir` (metrics.csv + TensorBoard, step =
  env_steps): ``episode, env_steps, eval_return, eval_return_std, episode_return, wall_time``
  plus ``actor_loss, critic_loss, ent_coef`` (of the episode's last gradient step) and
  ``steps_per_s``.

``config.json`` is the run record (:mod:`physmbrl.runs.record`): method ``sac``, dtype
float32, the :class:`SACConfig` as hyperparameters, and ``dt``, ``episode_length``,
``episodes``, ``stable_baselines3_version`` and (after a resume) ``resumes``.

Checkpoints (every ``checkpoint_every`` episodes and at the end), in the run directory::

    sac_ckpt_<episode>/state.pt           the training state (:func:`training_state`): tensors and plain types
    sac_ckpt_<episode>/replay_buffer.npz  the replay buffer's filled rows (:func:`write_replay_buffer`)
    sac_ckpt_<episode>/policy.pt          the deterministic actor alone, weights only (below)
    checkpoint.pt                         {"episode", "env_steps", "wall_time", "metrics_rows",
                                           "dir"}: written last, atomically (RunDir.save_checkpoint)

A new checkpoint is written into a fresh ``sac_ckpt_<episode>`` directory, fsynced, and only
then made current by atomically replacing ``checkpoint.pt``; older directories are deleted
afterwards. A kill at any moment therefore leaves one complete, consistent checkpoint.
Nothing physmbrl reads is a pickle of objects: ``.pt`` files load with
``torch.load(..., weights_only=True)``, the ``.npz`` with ``np.load(..., allow_pickle=False)``.
(SB3's own ``SAC.save``/``save_replay_buffer`` formats pickle Python objects, so unpickling
them runs whatever code the file says; older physmbrl versions wrote them as
``model.zip``/``replay_buffer.pkl``. Such a run is refused by ``--resume`` -- retrain it --
and ``--export-policy`` reads only the tensors of its ``model.zip``'s ``policy.pth``, with
weights_only.)

``state.pt`` (:data:`STATE_FORMAT` 1)::

    {"format": "physmbrl-sac-state", "format_version": 1,
     "actor", "critic", "critic_target": state_dicts,
     "actor_optimizer", "critic_optimizer": Adam state_dicts,
     "ent_coef_optimizer": state_dict or None, "log_ent_coef": Tensor (1,) or None (fixed ent_coef),
     "counters": {"num_timesteps", "_n_updates", "_episode_num": int},
     "ep_info": {"r", "l", "t": Tensor},   # SB3's episode-info window (Monitor's returns)
     "last_obs": Tensor (1, obs_dim) float64, "last_episode_starts": Tensor (1,) bool,
     "env": {"q", "v": Tensor float64, "t": int, "np_random": PCG64 state (dict of ints),
             "monitor_rewards": Tensor float64},   # the training env, mid-stream
     "rng": {"python": {"version", "state": Tensor int64, "gauss"}, "numpy": {MT19937 state, key as
             Tensor int64}, "torch": Tensor uint8, "action_space": PCG64 state}}

SB3 still trains: a resume rebuilds the ``SAC`` object from ``config.json`` as a fresh run does
and loads these states into it (in place, so the optimisers keep acting on the model's
tensors), so a resumed run continues bit for bit as if it had not stopped.

``policy.pt`` (:data:`POLICY_FORMAT` 1, written by :func:`policy_payload`) is a dict of plain
types and tensors, enough to rebuild the deterministic actor as a plain torch module
(:class:`physmbrl.analysis.policies.SACPolicy`) without SB3::

    {"format": "physmbrl-sac-policy", "format_version": 1,
     "obs_dim": int, "action_dim": int,
     "hidden": [int, ...],            # widths of the hidden Linear layers (SACConfig.net_arch)
     "activation": "ReLU",            # torch.nn class after each hidden layer, default arguments
     "squash": "tanh",                # action = tanh(mu(latent(obs)))
     "action_low": Tensor (action_dim,) float32, "action_high": Tensor (action_dim,) float32,
                                      # then low + 0.5 (action + 1) (high - low), as SB3's predict
     "state_dict": {"latent_pi.<2i>.weight"/".bias": Tensor, "mu.weight": Tensor, "mu.bias": Tensor},
                                      # SB3's actor parameters under SB3's names (float32)
     "dtype": "float32", "episode": int, "env_steps": int,
     "stable_baselines3_version": str}

The module computes ``model.predict(obs, deterministic=True)`` bit for bit (same layers, same
float32 operations in the same order).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..runs.directory import CHECKPOINT, CONFIG, RunDir
from ..runs.record import SB3_DTYPE, RunRecord, read_run_record

CKPT_PREFIX = "sac_ckpt_"
POLICY_FILE = "policy.pt"
POLICY_KIND = "physmbrl-sac-policy"
POLICY_FORMAT = 1
# torch.nn activations a policy.pt may name (built with their default arguments)
POLICY_ACTIVATIONS = ("ReLU", "Tanh", "ELU", "LeakyReLU", "SiLU", "GELU", "Sigmoid", "Softplus", "Mish")


@dataclass
class SACConfig:
    """SAC hyperparameters (original SAC paper defaults) and the run protocol."""

    steps: int = 1_000_000              # total environment steps (the paper: 1.25 M to 10 M)
    seed: int = 0
    eval_episodes: int = 1              # deterministic evaluation episodes after each episode
    checkpoint_every: int = 10          # episodes between checkpoints (model + replay buffer)
    threads: int = 1                    # torch threads
    # SAC (Haarnoja et al. 2018, Table 1)
    learning_rate: float = 3e-4
    buffer_size: int = 1_000_000
    batch_size: int = 256
    tau: float = 0.005
    gamma: float = 0.99
    train_freq: int = 1
    gradient_steps: int = 1
    learning_starts: int = 10_000
    ent_coef: str = "auto"              # "auto" (learned, init 1.0), "auto_0.1", or a fixed float
    target_entropy: str = "auto"        # "auto" = -dim(A), or a float
    net_arch: list[int] = field(default_factory=lambda: [256, 256])
    device: str = "cpu"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def validate(self, episode_length: int | None = None) -> None:
        """Refuse a value SB3 would take and misuse (or fail on only once training runs), naming
        its command-line option; ``episode_length`` (default: the swing-up task's) must divide
        ``steps``.  Called before a run directory is made."""
        flag = lambda name: "--lr" if name == "learning_rate" else "--" + name.replace("_", "-")  # noqa: E731
        for name in ("steps", "eval_episodes", "checkpoint_every", "threads", "buffer_size", "batch_size",
                     "train_freq", "gradient_steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{flag(name)} must be at least 1, got {getattr(self, name)}")
        if self.learning_starts < 0:
            raise ValueError(f"--learning-starts must be non-negative, got {self.learning_starts}")
        if self.seed < 0:
            raise ValueError(f"--seed must be non-negative, got {self.seed}")
        if not self.learning_rate > 0:
            raise ValueError(f"--lr must be positive, got {self.learning_rate}")
        if not 0 < self.tau <= 1:
            raise ValueError(f"--tau must lie in (0, 1], got {self.tau}")
        if not 0 <= self.gamma <= 1:
            raise ValueError(f"--gamma must lie in [0, 1], got {self.gamma}")
        ent = str(self.ent_coef)
        init = ent[len("auto_"):] if ent.startswith("auto_") else (None if ent == "auto" else ent)
        try:
            ok = init is None or float(init) > 0
        except ValueError:
            ok = False
        if not ok:
            raise ValueError(f"--ent-coef must be 'auto', 'auto_<initial value>' or a fixed value, all positive, "
                             f"got {ent!r}")
        if str(self.target_entropy) != "auto":
            try:
                float(self.target_entropy)
            except ValueError:
                raise ValueError(f"--target-entropy must be 'auto' or a number, got {self.target_entropy!r}") from None
        if not self.net_arch or any(int(h) < 1 for h in self.net_arch):
            raise ValueError(f"--net-arch must be one or more layer sizes of at least 1, got {self.net_arch}")
        if episode_length is None:
            from ..tasks import SwingUpTask
            episode_length = SwingUpTask.episode_length
        if self.steps % episode_length:
            raise ValueError(f"--steps must be a multiple of the episode length {episode_length}, got {self.steps}")


def _fsync_tree(d: Path) -> None:
    for f in d.iterdir():
        with open(f, "rb") as fh:
            os.fsync(fh.fileno())
    fd = os.open(d, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def policy_payload(model, episode: int | None = None, env_steps: int | None = None) -> dict:
    """The content of ``policy.pt`` (module docstring) for an SB3 SAC ``model``: its actor's
    weights as tensors plus plain-type architecture facts. Raises ValueError for an actor this
    format cannot describe (gSDE, a feature extractor other than flattening, extra layers)."""
    import gymnasium as gym
    import stable_baselines3
    import torch
    from stable_baselines3.common.torch_layers import FlattenExtractor
    from torch import nn

    actor = model.policy.actor
    obs_space, act_space = actor.observation_space, actor.action_space
    if not (isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1
            and isinstance(act_space, gym.spaces.Box) and len(act_space.shape) == 1):
        raise ValueError("policy.pt describes SAC actors on 1-D Box observation and action spaces only")
    if getattr(actor, "use_sde", False) or not isinstance(actor.mu, nn.Linear):
        raise ValueError("policy.pt does not describe gSDE actors (use_sde=True)")
    if type(actor.features_extractor) is not FlattenExtractor:
        raise ValueError(f"policy.pt does not describe the feature extractor {type(actor.features_extractor).__name__}")
    layers = list(actor.latent_pi)
    hidden, activation, last = [], None, int(obs_space.shape[0])
    for i in range(0, len(layers), 2):
        lin, act = layers[i], layers[i + 1] if i + 1 < len(layers) else None
        name = type(act).__name__
        if not (type(lin) is nn.Linear and lin.bias is not None and lin.in_features == last
                and name in POLICY_ACTIVATIONS and repr(act) == repr(type(act)())
                and activation in (None, name)):
            raise ValueError(f"policy.pt does not describe this actor's hidden layers: {actor.latent_pi}")
        hidden.append(int(lin.out_features))
        activation, last = name, int(lin.out_features)
    state = {k: v.detach().to("cpu", torch.float32).clone() for k, v in actor.state_dict().items()
             if k.startswith(("latent_pi.", "mu."))}
    return {"format": POLICY_KIND, "format_version": POLICY_FORMAT,
            "obs_dim": int(obs_space.shape[0]), "action_dim": int(act_space.shape[0]),
            "hidden": hidden, "activation": activation or "ReLU", "squash": "tanh",
            "action_low": torch.as_tensor(act_space.low, dtype=torch.float32).clone(),
            "action_high": torch.as_tensor(act_space.high, dtype=torch.float32).clone(),
            "state_dict": state, "dtype": "float32",
            "episode": None if episode is None else int(episode),
            "env_steps": int(model.num_timesteps if env_steps is None else env_steps),
            "stable_baselines3_version": str(stable_baselines3.__version__)}


def write_policy(model, path: str | os.PathLike, episode: int | None = None,
                 env_steps: int | None = None) -> Path:
    """Write ``policy.pt`` (:func:`policy_payload`) atomically: a temporary file, fsynced, renamed."""
    import torch

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(policy_payload(model, episode, env_steps), tmp)
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)
    return path


def checkpoint_dir(run_dir: str | os.PathLike, ck: dict) -> Path:
    """The ``sac_ckpt_<episode>`` directory a SAC ``checkpoint.pt`` names; ValueError if the
    name is not one (a crafted ``"dir"`` must not point elsewhere)."""
    name = ck.get("dir") if isinstance(ck, dict) else None
    if not (isinstance(name, str) and name.startswith(CKPT_PREFIX) and Path(name).name == name
            and "/" not in name and "\\" not in name):
        raise ValueError(f"{Path(run_dir) / CHECKPOINT}: not a SAC checkpoint (its 'dir' is {name!r}, "
                         f"expected {CKPT_PREFIX}<episode>)")
    return Path(run_dir) / name


STATE_FILE = "state.pt"
BUFFER_FILE = "replay_buffer.npz"
STATE_KIND = "physmbrl-sac-state"
STATE_FORMAT = 1
OLD_SB3_FILES = ("model.zip", "replay_buffer.pkl")  # what physmbrl sac wrote before STATE_FORMAT 1
BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def _read_weights(path):
    """runs.checkpoint.read_checkpoint (weights only), without torch's warning about a raw pickle's
    protocol: the one-line refusal says all there is."""
    import warnings

    from ..runs.checkpoint import read_checkpoint

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*pickle protocol.*")
        return read_checkpoint(path)


def older_run_message(run_dir) -> str:
    return (f"{run_dir} was written by an older physmbrl (SB3 pickle files); it cannot be resumed safely; "
            f"retrain it")


def resume_files(run_dir: str | os.PathLike) -> tuple[dict, Path] | None:
    """The current checkpoint of a SAC run and its directory, checked to be in this module's
    format, or None if the run has no checkpoint.pt yet.  Raises PhysmbrlError (one line, nothing
    read beyond checkpoint.pt, nothing unpickled) for a run of an older physmbrl (SB3's pickle
    files) or a checkpoint whose files are missing."""
    from ..errors import PhysmbrlError

    d = Path(run_dir)
    if not (d / CHECKPOINT).is_file():
        return None
    ck = _read_weights(d / CHECKPOINT)
    ckd = checkpoint_dir(d, ck)
    if not (ckd / STATE_FILE).is_file() and any((ckd / f).exists() for f in OLD_SB3_FILES):
        raise PhysmbrlError(older_run_message(run_dir))
    for f in (STATE_FILE, BUFFER_FILE):
        if not (ckd / f).is_file():
            raise PhysmbrlError(f"{d / CHECKPOINT} names {ckd.name}, but {ckd / f} is missing; the run cannot "
                                f"be resumed")
    for k in ("episode", "wall_time", "metrics_rows"):
        if not isinstance(ck.get(k), (int, float)) or isinstance(ck.get(k), bool):
            raise PhysmbrlError(f"{d / CHECKPOINT}: not a SAC checkpoint (its {k!r} is {ck.get(k)!r})")
    return ck, ckd


def resume_config(run_dir: str | os.PathLike, steps: int | None = None, device: str | None = None):
    """(URDF, SACConfig) of the SAC run in ``run_dir``, to resume it: from its run record, with a
    larger ``steps`` budget or another (resolved) ``device`` where given.  Refuses in one line,
    before anything changes, what is not a SAC run of this physmbrl (no directory, no record,
    another method, no URDF named, SB3's pickles of an older physmbrl)."""
    from ..errors import PhysmbrlError

    d = Path(run_dir)
    if not d.is_dir():
        raise PhysmbrlError(f"--resume {run_dir}: no such run directory")
    if not (d / "config.json").exists():
        raise PhysmbrlError(f"--resume {run_dir}: no config.json there (not a run directory)")
    record = read_run_record(d)
    if record.method != "sac":
        raise PhysmbrlError(f"--resume {run_dir}: a {record.method!r} run, not a sac run")
    if not record.urdf:
        raise PhysmbrlError(f"--resume {run_dir}: its config.json does not name the URDF")
    resume_files(d)  # refuses a run of an older physmbrl (SB3 pickles) before anything changes
    cfg = SACConfig(**record.hyperparameters)
    if device is not None:
        cfg.device = device
    if steps is not None and steps != cfg.steps:  # an explicit --steps changes the budget
        cfg.steps = steps  # DONE goes only once the run's state has been read (SACRun)
    return record.urdf, cfg


def existing_run_message(out) -> str:
    """Why ``physmbrl sac --out OUT`` refuses a directory that already holds a run, and what
    to do instead: ``--resume`` only where that would work (a SAC run in this format)."""
    from ..errors import PhysmbrlError

    rec = read_run_record(out, missing_ok=True)
    if rec.method.startswith("mbrl-"):
        return (f"{out} already holds an MBRL run ({rec.method}, made by physmbrl train), not a sac run: "
                f"choose another --out (continue that run with physmbrl train --resume {out})")
    if rec.method != "sac":
        return f"{out} already holds a run that is not a sac run (method {rec.method!r}): choose another --out"
    try:
        resume_files(out)
    except (PhysmbrlError, ValueError) as err:
        return f"{out} already holds a sac run that cannot be resumed ({err}): choose another --out"
    return f"{out} already holds a run: continue it with --resume {out} or choose another --out"


def _gen_state(gen) -> dict:
    """A numpy Generator's bit-generator state (PCG64: a dict of str and int), as weights_only takes it."""
    return dict(gen.bit_generator.state)


def _rng_state(model, env) -> dict:
    import random

    import numpy as np
    import torch

    version, mt, gauss = random.getstate()
    npst = np.random.get_state(legacy=False)
    rng = {"python": {"version": int(version), "state": torch.tensor(mt, dtype=torch.int64), "gauss": gauss},
           "numpy": {"bit_generator": str(npst["bit_generator"]),
                     "key": torch.from_numpy(np.asarray(npst["state"]["key"], dtype=np.int64)),
                     "pos": int(npst["state"]["pos"]), "has_gauss": int(npst["has_gauss"]),
                     "gauss": float(npst["gauss"])},
           "torch": torch.get_rng_state(),
           "action_space": _gen_state(model.action_space.np_random)}
    if torch.device(model.device).type == "cuda":
        rng["torch_cuda"] = torch.cuda.get_rng_state_all()
    return rng


def _set_rng_state(model, rng: dict) -> None:
    import random

    import numpy as np
    import torch

    p = rng["python"]
    random.setstate((int(p["version"]), tuple(int(x) for x in p["state"].tolist()),
                     None if p["gauss"] is None else float(p["gauss"])))
    n = rng["numpy"]
    np.random.set_state({"bit_generator": str(n["bit_generator"]),
                         "state": {"key": n["key"].numpy().astype(np.uint32), "pos": int(n["pos"])},
                         "has_gauss": int(n["has_gauss"]), "gauss": float(n["gauss"])})
    torch.set_rng_state(rng["torch"])
    model.action_space.np_random.bit_generator.state = dict(rng["action_space"])
    if "torch_cuda" in rng:
        torch.cuda.set_rng_state_all(rng["torch_cuda"])


def training_state(model) -> dict:
    """The content of ``state.pt`` (module docstring) for an SB3 SAC ``model`` trained on a
    ``DummyVecEnv([Monitor(PhysmbrlEnv)])``: only tensors and plain types."""
    import numpy as np
    import torch

    def sd(x):
        return {k: (v.detach().cpu().clone() if isinstance(v, torch.Tensor) else v)
                for k, v in x.state_dict().items()}

    def opt(o):
        import copy
        return None if o is None else copy.deepcopy(o.state_dict())

    mon = model.env.envs[0]
    penv = mon.unwrapped
    q, v = penv.state
    ep = list(model.ep_info_buffer or [])
    return {"format": STATE_KIND, "format_version": STATE_FORMAT,
            "actor": sd(model.actor), "critic": sd(model.critic), "critic_target": sd(model.critic_target),
            "actor_optimizer": opt(model.actor.optimizer), "critic_optimizer": opt(model.critic.optimizer),
            "ent_coef_optimizer": opt(model.ent_coef_optimizer),
            "log_ent_coef": None if model.log_ent_coef is None else model.log_ent_coef.detach().cpu().clone(),
            "counters": {"num_timesteps": int(model.num_timesteps), "_n_updates": int(model._n_updates),
                         "_episode_num": int(model._episode_num)},
            "ep_info": {"r": torch.tensor([float(e["r"]) for e in ep], dtype=torch.float64),
                        "l": torch.tensor([int(e["l"]) for e in ep], dtype=torch.int64),
                        "t": torch.tensor([float(e["t"]) for e in ep], dtype=torch.float64)},
            "last_obs": torch.from_numpy(np.array(model._last_obs, dtype=np.float64)),
            "last_episode_starts": torch.from_numpy(np.array(model._last_episode_starts, dtype=bool)),
            "env": {"q": torch.from_numpy(q), "v": torch.from_numpy(v), "t": int(penv._t),
                    "np_random": _gen_state(penv.np_random),
                    "monitor_rewards": torch.tensor(mon.rewards, dtype=torch.float64)},
            "rng": _rng_state(model, model.env)}


def load_training_state(model, state, path) -> dict:
    """Put ``state`` (read from ``path``, weights only) into a freshly built ``model`` (and its
    training env) in place; returns the RNG states, to be set when the loop starts.  A state
    that does not fit the model raises PhysmbrlError in one line."""
    from collections import deque

    import torch

    from ..errors import PhysmbrlError

    if not (isinstance(state, dict) and state.get("format") == STATE_KIND):
        raise PhysmbrlError(f"{path}: not a physmbrl SAC training state (format {state.get('format')!r})"
                            if isinstance(state, dict) else f"{path}: not a physmbrl SAC training state")
    if state.get("format_version") != STATE_FORMAT:
        raise PhysmbrlError(f"{path}: SAC training state format_version {state.get('format_version')!r}; this "
                            f"physmbrl reads {STATE_FORMAT}")
    try:
        model.actor.load_state_dict(state["actor"])
        model.critic.load_state_dict(state["critic"])
        model.critic_target.load_state_dict(state["critic_target"])
        model.actor.optimizer.load_state_dict(state["actor_optimizer"])
        model.critic.optimizer.load_state_dict(state["critic_optimizer"])
        if (model.ent_coef_optimizer is None) != (state["ent_coef_optimizer"] is None):
            raise ValueError("the entropy coefficient is learned in one and fixed in the other (--ent-coef)")
        if model.ent_coef_optimizer is not None:
            lec = state["log_ent_coef"]
            if not (isinstance(lec, torch.Tensor) and lec.shape == model.log_ent_coef.shape):
                raise ValueError(f"log_ent_coef must be a tensor of shape {tuple(model.log_ent_coef.shape)}")
            with torch.no_grad():
                model.log_ent_coef.copy_(lec)
            model.ent_coef_optimizer.load_state_dict(state["ent_coef_optimizer"])
        c = state["counters"]
        model.num_timesteps, model._n_updates, model._episode_num = (
            _int(c["num_timesteps"]), _int(c["_n_updates"]), _int(c["_episode_num"]))
        e = state["ep_info"]
        model.ep_info_buffer = deque(({"r": float(r), "l": int(n), "t": float(t)} for r, n, t in
                                      zip(e["r"].tolist(), e["l"].tolist(), e["t"].tolist())),
                                     maxlen=model._stats_window_size)
        model.ep_success_buffer = deque(maxlen=model._stats_window_size)
        env = model.env
        obs = state["last_obs"].numpy()
        starts = state["last_episode_starts"].numpy()
        if obs.shape != (env.num_envs, *env.observation_space.shape) or starts.shape != (env.num_envs,):
            raise ValueError(f"last_obs has shape {obs.shape}, the environment's is "
                             f"{(env.num_envs, *env.observation_space.shape)}")
        env.reset()  # Monitor wants a reset before a step; the state is then overwritten
        mon, es = env.envs[0], state["env"]
        penv = mon.unwrapped
        penv.set_state(es["q"].numpy(), es["v"].numpy())
        penv._t = _int(es["t"])  # PhysmbrlEnv's step counter within the episode
        penv.np_random.bit_generator.state = dict(es["np_random"])
        mon.rewards = [float(r) for r in es["monitor_rewards"].tolist()]
        model._last_obs = obs.astype(env.observation_space.dtype).copy()
        model._last_episode_starts = starts.astype(bool).copy()
        rng = state["rng"]
        if not isinstance(rng, dict) or not {"python", "numpy", "torch", "action_space"} <= set(rng):
            raise ValueError("its rng entry lacks python, numpy, torch or action_space")
    except PhysmbrlError:
        raise
    except Exception as err:  # noqa: BLE001 - a crafted or foreign state: wrong keys, shapes, types
        msg = " ".join(str(err).split())[:300]
        raise PhysmbrlError(f"{path}: not a usable physmbrl SAC training state ({type(err).__name__}: {msg})") from None
    return rng


def _int(x) -> int:
    if isinstance(x, bool) or not isinstance(x, int) or x < 0:
        raise ValueError(f"expected a non-negative int, got {x!r}")
    return x


def write_replay_buffer(rb, path: str | os.PathLike) -> None:
    """The filled rows of an SB3 ``ReplayBuffer`` as an uncompressed .npz of plain arrays."""
    import numpy as np

    n = rb.buffer_size if rb.full else rb.pos
    arrays = {k: getattr(rb, k)[:n] for k in BUFFER_ARRAYS}
    with open(path, "wb") as fh:
        np.savez(fh, pos=np.int64(rb.pos), full=np.bool_(rb.full), **arrays)


def read_replay_buffer(rb, path: str | os.PathLike) -> None:
    """Fill an SB3 ``ReplayBuffer`` (built by a fresh model) from :func:`write_replay_buffer`'s
    file, read with ``allow_pickle=False``; PhysmbrlError (one line) if it does not fit."""
    import numpy as np

    from ..errors import PhysmbrlError

    try:
        with np.load(path, allow_pickle=False) as z:
            missing = sorted({"pos", "full", *BUFFER_ARRAYS} - set(z.files))
            if missing:
                raise ValueError(f"missing arrays {missing}")
            pos, full = z["pos"], z["full"]
            if pos.shape or full.shape or pos.dtype.kind not in "iu" or full.dtype != np.bool_:
                raise ValueError("pos and full must be an integer and a bool")
            pos, full = int(pos), bool(full)
            if not 0 <= pos < rb.buffer_size:
                raise ValueError(f"pos {pos} outside the buffer of {rb.buffer_size}")
            n = rb.buffer_size if full else pos
            data = {}
            for k in BUFFER_ARRAYS:
                a, dest = z[k], getattr(rb, k)
                if a.shape != (n, *dest.shape[1:]) or a.dtype != dest.dtype:
                    raise ValueError(f"{k} is {a.dtype} {a.shape}, the run's buffer wants {dest.dtype} "
                                     f"{(n, *dest.shape[1:])}")
                data[k] = a
    except Exception as err:  # noqa: BLE001 - pickled content refused, not a zip, wrong arrays
        msg = " ".join(str(err).split())[:300]
        raise PhysmbrlError(f"{path}: not a usable physmbrl SAC replay buffer ({type(err).__name__}: {msg}); "
                            f"it was read with allow_pickle=False") from None
    for k, a in data.items():
        getattr(rb, k)[:n] = a
    rb.pos, rb.full = pos, full


def _policy_state_from_sb3_zip(zip_path: Path) -> dict:
    """The actor's tensors from an SB3 ``model.zip``, reading only its ``policy.pth`` entry
    (a torch.save of tensors) with weights_only: the pickled ``data`` entry is never touched."""
    import io
    import zipfile

    import torch

    with zipfile.ZipFile(zip_path) as z:
        blob = z.read("policy.pth")
    sd = torch.load(io.BytesIO(blob), weights_only=True, map_location="cpu")
    if not isinstance(sd, dict):
        raise ValueError("its policy.pth is not a state_dict")
    return {k[len("actor."):]: v for k, v in sd.items() if isinstance(k, str) and k.startswith("actor.")}


def export_policy(run_dir: str | os.PathLike) -> tuple[Path, bool]:
    """Write ``policy.pt`` for a SAC run's current checkpoint, without unpickling anything.

    The actor's tensors come from the checkpoint's ``state.pt`` (weights only) or, for a run of
    an older physmbrl, from the ``policy.pth`` entry of its SB3 ``model.zip`` (a torch.save of
    tensors, read with weights_only; the zip's pickled ``data`` entry is never read). They are
    loaded into an actor rebuilt from the run's ``config.json``, which then writes policy.pt as
    a training run does. Returns (path, written); ``written`` is False when the checkpoint
    already had a policy.pt.
    """
    from ..errors import PhysmbrlError

    d = Path(run_dir)
    where = f"--export-policy {run_dir}"
    if not d.is_dir():
        raise PhysmbrlError(f"{where}: no such run directory")
    rec = read_run_record(d, missing_ok=True)
    if rec.method not in ("sac", "unknown"):
        raise PhysmbrlError(f"{where}: a {rec.method!r} run, not a sac run")
    if not (d / CHECKPOINT).is_file():
        raise PhysmbrlError(f"{where}: no checkpoint.pt there (not a SAC run directory)")
    try:
        ck = _read_weights(d / CHECKPOINT)
    except ValueError:  # weights_only refused a pickle payload, or a corrupt file
        raise PhysmbrlError(f"{where}: {d / CHECKPOINT} is not a readable checkpoint (it was not unpickled)") from None
    ckd = checkpoint_dir(d, ck)
    out = ckd / POLICY_FILE
    if out.is_file():
        return out, False
    if rec.method != "sac" or not rec.urdf:
        raise PhysmbrlError(f"{where}: its config.json does not describe a sac run (method and URDF), which "
                            f"policy.pt needs")
    try:
        if (ckd / STATE_FILE).is_file():
            src = ckd / STATE_FILE
            state = _read_weights(src)
            actor = state.get("actor") if isinstance(state, dict) else None
        elif (ckd / "model.zip").is_file():
            src = ckd / "model.zip"
            actor = _policy_state_from_sb3_zip(src)
        else:
            raise PhysmbrlError(f"{where}: {ckd} holds neither {STATE_FILE} nor model.zip")
        cfg = SACConfig(**rec.hyperparameters)
        runner = SACRun(rec.urdf, d, cfg, resume=True, progress=False)
        env, _ = runner._make_envs()
        model = runner._new_model(env)
        model.actor.load_state_dict(actor)
    except PhysmbrlError:
        raise
    except Exception as err:  # noqa: BLE001 - refused by weights_only, not a zip, tensors that do not fit
        msg = " ".join(str(err).split())[:300]
        raise PhysmbrlError(f"{where}: no policy in {src} that fits the run's config.json "
                            f"({type(err).__name__}: {msg}); nothing was unpickled") from None
    write_policy(model, out, episode=ck.get("episode"), env_steps=ck.get("env_steps"))
    return out, True


def _float_or_str(v: str):
    try:
        return float(v)
    except (TypeError, ValueError):
        return v


class SACRun:
    """One SAC run in a RunDir: ``SACRun(urdf, out, cfg).run()``; ``resume=True`` continues."""

    def __init__(self, urdf: str, out: str | os.PathLike, cfg: SACConfig, resume: bool = False,
                 progress: bool = True):
        cfg.validate()  # before the run directory exists: a refused option leaves nothing behind
        self.urdf = str(urdf)
        self.cfg = cfg
        self.rundir = RunDir(out)
        self.resume = resume
        self.progress = progress

    # -- environments ---------------------------------------------------------------
    def _make_envs(self):
        from stable_baselines3.common.monitor import Monitor
        from stable_baselines3.common.vec_env import DummyVecEnv

        from ..env import PhysmbrlEnv
        from ..physics.system import load_system
        from ..runs.provenance import run_urdf

        urdf = self.urdf
        if self.resume and (self.rundir.path / CONFIG).exists():  # the system the run was trained on
            rec = read_run_record(self.rundir.path)
            urdf = run_urdf(self.rundir.path, rec.urdf or self.urdf, rec.extra.get("urdf_sha256"))
        system = load_system(urdf)
        train_env = DummyVecEnv([lambda: Monitor(PhysmbrlEnv(system))])
        eval_env = Monitor(PhysmbrlEnv(system))
        self.episode_length = train_env.envs[0].unwrapped.task.episode_length
        self.system = system
        return train_env, eval_env

    def _new_model(self, env):
        from stable_baselines3 import SAC

        c = self.cfg
        return SAC("MlpPolicy", env, learning_rate=c.learning_rate, buffer_size=c.buffer_size,
                   learning_starts=c.learning_starts, batch_size=c.batch_size, tau=c.tau, gamma=c.gamma,
                   train_freq=c.train_freq, gradient_steps=c.gradient_steps,
                   ent_coef=_float_or_str(c.ent_coef), target_entropy=_float_or_str(c.target_entropy),
                   policy_kwargs={"net_arch": list(c.net_arch)}, seed=c.seed, device=c.device, verbose=0)

    # -- checkpoints ----------------------------------------------------------------
    def _save(self, model, episode: int, env_steps: int, wall: float) -> None:
        import torch

        d = self.rundir.path / f"{CKPT_PREFIX}{episode}"
        if d.exists():
            shutil.rmtree(d)
        d.mkdir()
        torch.save(training_state(model), d / STATE_FILE)
        write_replay_buffer(model.replay_buffer, d / BUFFER_FILE)
        write_policy(model, d / POLICY_FILE, episode=episode, env_steps=env_steps)
        _fsync_tree(d)
        self.rundir.save_checkpoint({"episode": episode, "env_steps": env_steps, "wall_time": wall,
                                     "metrics_rows": len(self.rundir.read_metrics()), "dir": d.name})
        self._clean(keep=d.name)

    def _clean(self, keep: str | None) -> None:
        for old in self.rundir.path.glob(CKPT_PREFIX + "*"):
            if old.name != keep:
                shutil.rmtree(old, ignore_errors=True)

    def _load(self, env):
        """The model of the run's checkpoint, rebuilt from the config and filled from state.pt
        and replay_buffer.npz (nothing unpickled), plus checkpoint.pt and the RNG states to set
        when training starts; (None, None, None) if the run has no checkpoint yet."""

        found = resume_files(self.rundir.path)
        if found is None:
            return None, None, None
        ck, d = found
        model = self._new_model(env)
        rng = load_training_state(model, _read_weights(d / STATE_FILE), d / STATE_FILE)
        read_replay_buffer(model.replay_buffer, d / BUFFER_FILE)
        self._clean(keep=d.name)
        self.rundir.truncate_metrics(int(ck["metrics_rows"]))
        return model, ck, rng

    def _budget_extended(self) -> bool:
        """A finished run whose checkpoint is short of ``cfg.steps`` (resumed with a larger --steps)."""
        try:
            ck = self.rundir.load_checkpoint()
        except ValueError:
            return True  # let _load refuse it, in one line
        return isinstance(ck, dict) and isinstance(ck.get("env_steps"), int) and ck["env_steps"] < self.cfg.steps

    # -- the loop -------------------------------------------------------------------
    def run(self) -> dict:
        """Train (or continue) the run, as the run directory's only writer (see RunDir.acquire)."""
        self.rundir.acquire()
        try:
            return self._run()
        finally:
            self.rundir.release()

    def _run(self) -> dict:
        import torch
        from stable_baselines3.common.evaluation import evaluate_policy
        from stable_baselines3.common.logger import Logger
        from tqdm import tqdm

        c = self.cfg
        torch.set_num_threads(max(1, int(c.threads)))
        if self.rundir.done and not (self.resume and self._budget_extended()):
            rows = self.rundir.read_metrics()
            return {"status": "done", "episodes": len(rows), "rows": rows}
        env, eval_env = self._make_envs()
        L = self.episode_length
        if c.steps % L:
            raise ValueError(f"--steps must be a multiple of the episode length {L}, got {c.steps}")
        n_episodes = c.steps // L
        model, ck, rng = self._load(env) if self.resume else (None, None, None)
        if model is None:
            if self.resume:
                # nothing to resume: start afresh, dropping rows of a run killed before its first checkpoint
                self.rundir.truncate_metrics(0)
                self._clean(keep=None)
            model = self._new_model(env)
            episode, wall0 = 0, 0.0
            self.rundir.truncate_metrics(0)
        else:
            episode, wall0 = int(ck["episode"]), float(ck["wall_time"])
            self.rundir.clear_done()  # a larger budget: unfinished again (only now that the state was read)
        if episode == 0 or not (self.rundir.path / CONFIG).exists():
            import stable_baselines3
            prov = self.rundir.store_urdf(self.system.path)
            self.rundir.write_record(RunRecord(
                "sac", urdf=self.urdf, seed=c.seed, dtype=SB3_DTYPE, hyperparameters=c.to_dict(),
                extra={"dt": self.system.dt, "episode_length": L, "episodes": n_episodes,
                       "stable_baselines3_version": stable_baselines3.__version__,
                       "urdf_sha256": prov["urdf_sha256"]}))
        else:  # keep the original record, note the resume (and a changed budget)
            old = read_run_record(self.rundir.path)
            old.hyperparameters["steps"], old.extra["episodes"] = c.steps, n_episodes
            old.extra.setdefault("resumes", []).append({"episode": episode, "argv": sys.argv,
                                                        "time": time.strftime("%Y-%m-%dT%H:%M:%S")})
            self.rundir.write_record(old)
        model.set_logger(Logger(folder=None, output_formats=[]))
        if rng is None:
            env.seed(c.seed + episode)
        else:  # last, so that nothing in building the run draws from them: the run goes on bit for bit
            try:
                _set_rng_state(model, rng)
            except Exception as err:  # noqa: BLE001 - a crafted RNG entry
                from ..errors import PhysmbrlError
                raise PhysmbrlError(f"{self.rundir.path}: the RNG states of its checkpoint are unusable "
                                    f"({type(err).__name__})") from None

        bar = tqdm(total=n_episodes, initial=episode, desc=f"sac {self.system.name} s{c.seed}",
                   unit="ep", disable=not self.progress, dynamic_ncols=True)
        t_start = time.perf_counter()
        last = {}
        try:
            while episode < n_episodes:
                t0 = time.perf_counter()
                model.learn(total_timesteps=L, reset_num_timesteps=False, log_interval=10**9,
                            progress_bar=False)
                train_s = time.perf_counter() - t0
                episode += 1
                eval_env.reset(seed=c.seed + 10**6 + episode)
                mean, std = evaluate_policy(model, eval_env, n_eval_episodes=c.eval_episodes,
                                            deterministic=True, warn=False)
                logs = model.logger.name_to_value
                ep_ret = float(model.ep_info_buffer[-1]["r"]) if model.ep_info_buffer else float("nan")
                last = {"episode": episode, "env_steps": int(model.num_timesteps), "eval_return": float(mean),
                        "eval_return_std": float(std), "episode_return": ep_ret,
                        "wall_time": wall0 + time.perf_counter() - t_start,
                        "actor_loss": float(logs.get("train/actor_loss", float("nan"))),
                        "critic_loss": float(logs.get("train/critic_loss", float("nan"))),
                        "ent_coef": float(logs.get("train/ent_coef", float("nan"))),
                        "steps_per_s": L / train_s}
                self.rundir.log(last)
                if episode % c.checkpoint_every == 0 or episode == n_episodes:
                    self._save(model, episode, int(model.num_timesteps), last["wall_time"])
                bar.set_postfix(eval=f"{mean:.1f}", train=f"{ep_ret:.1f}", sps=f"{L / train_s:.0f}")
                bar.update(1)
        finally:
            bar.close()
            self.rundir.close()
        self.rundir.mark_done()
        return {"status": "finished", "episodes": episode, "last": last}


def random_policy_return(urdf: str, episodes: int = 1, seed: int = 0) -> float:
    """Mean return of uniform random actions (the reference a learning run must beat)."""
    from ..env import PhysmbrlEnv

    env = PhysmbrlEnv(urdf)
    env.action_space.seed(seed)
    total = 0.0
    for k in range(episodes):
        env.reset(seed=seed + k)
        done = False
        while not done:
            _, r, term, trunc, _ = env.step(env.action_space.sample())
            total += r
            done = term or trunc
    return total / episodes
