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
- Metrics go through :class:`physmbrl.runlog.RunDir` (metrics.csv + TensorBoard, step =
  env_steps): ``episode, env_steps, eval_return, eval_return_std, episode_return, wall_time``
  plus ``actor_loss, critic_loss, ent_coef`` (of the episode's last gradient step) and
  ``steps_per_s``.

``config.json`` is the run record (:mod:`physmbrl.runrecord`): method ``sac``, dtype
float32, the :class:`SACConfig` as hyperparameters, and ``dt``, ``episode_length``,
``episodes``, ``stable_baselines3_version`` and (after a resume) ``resumes``.

Checkpoints (every ``checkpoint_every`` episodes and at the end), in the run directory::

    sac_ckpt_<episode>/model.zip          SB3 ``SAC.save`` (policy, critics, optimisers, counters)
    sac_ckpt_<episode>/replay_buffer.pkl  SB3 ``save_replay_buffer``
    sac_ckpt_<episode>/policy.pt          the deterministic actor alone, weights only (below)
    checkpoint.pt                         {"episode", "env_steps", "wall_time", "metrics_rows",
                                           "dir"}: written last, atomically (RunDir.save_checkpoint)

A new checkpoint is written into a fresh ``sac_ckpt_<episode>`` directory, fsynced, and only
then made current by atomically replacing ``checkpoint.pt``; older directories are deleted
afterwards. A kill at any moment therefore leaves one complete, consistent checkpoint.
SB3's ``.zip`` and the replay-buffer file contain **pickled** Python objects (SB3's own format
for SAC): unpickling them runs whatever code the file says. Only ``physmbrl sac --resume`` (and
the explicit ``physmbrl sac --export-policy``) open them: resume only runs you made.
``checkpoint.pt`` and ``policy.pt`` load with ``torch.load(..., weights_only=True)``, and every
analysis reader (report, lyapunov, :func:`physmbrl.analysis.policies.load_policy`) uses only
those two files.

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

Resuming restores the networks, optimisers, entropy coefficient, step counters and the
replay buffer; the environment restarts at an episode boundary (checkpoints are only taken
there) and the random generators are re-seeded with ``seed + episode``, so a resumed run
is a valid continuation but not bitwise identical to an uninterrupted one (SB3 does not save
its RNG states).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..runlog import CHECKPOINT, CONFIG, RunDir
from ..runrecord import SB3_DTYPE, RunRecord, read_run_record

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


def export_policy(run_dir: str | os.PathLike) -> tuple[Path, bool]:
    """Write ``policy.pt`` next to the ``model.zip`` of a SAC run's current checkpoint.

    This **unpickles** the run's ``model.zip`` (``SAC.load``): call it only on runs you trust.
    Returns (path, written); ``written`` is False when the checkpoint already had a policy.pt
    (nothing is then unpickled).
    """
    from stable_baselines3 import SAC

    from ..errors import PhysmbrlError

    d = Path(run_dir)
    if not d.is_dir():
        raise PhysmbrlError(f"--export-policy {run_dir}: no such run directory")
    rec = read_run_record(d, missing_ok=True)
    if rec.method not in ("sac", "unknown"):
        raise PhysmbrlError(f"--export-policy {run_dir}: a {rec.method!r} run, not a sac run")
    try:
        ck = RunDir(d, tensorboard=False).load_checkpoint() if (d / CHECKPOINT).is_file() else None
    except Exception as err:  # noqa: BLE001 - weights_only refused a pickle payload, or a corrupt file
        raise PhysmbrlError(f"--export-policy {run_dir}: {d / CHECKPOINT} is not a readable checkpoint "
                            f"({type(err).__name__})") from None
    if not isinstance(ck, dict):
        raise PhysmbrlError(f"--export-policy {run_dir}: no checkpoint.pt there (not a SAC run directory)")
    ckd = checkpoint_dir(d, ck)
    out = ckd / POLICY_FILE
    if out.is_file():
        return out, False
    if not (ckd / "model.zip").is_file():
        raise PhysmbrlError(f"--export-policy {run_dir}: {ckd / 'model.zip'} is missing")
    model = SAC.load(ckd / "model.zip", device="cpu")  # unpickles: the user asked for it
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

        from ..env import PhysmbrlEnv, load_system
        from ..runlog import run_urdf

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
        d = self.rundir.path / f"{CKPT_PREFIX}{episode}"
        if d.exists():
            shutil.rmtree(d)
        d.mkdir()
        model.save(d / "model.zip")
        model.save_replay_buffer(d / "replay_buffer.pkl")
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
        from stable_baselines3 import SAC

        ck = self.rundir.load_checkpoint()
        if ck is None:
            return None, None
        d = checkpoint_dir(self.rundir.path, ck)
        # unpickles model.zip and replay_buffer.pkl (SB3's formats): resume only runs you made
        model = SAC.load(d / "model.zip", env=env, device=self.cfg.device)
        model.load_replay_buffer(d / "replay_buffer.pkl")
        self._clean(keep=d.name)
        self.rundir.truncate_metrics(int(ck["metrics_rows"]))
        return model, ck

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
        if self.rundir.done:
            rows = self.rundir.read_metrics()
            return {"status": "done", "episodes": len(rows), "rows": rows}
        env, eval_env = self._make_envs()
        L = self.episode_length
        if c.steps % L:
            raise ValueError(f"--steps must be a multiple of the episode length {L}, got {c.steps}")
        n_episodes = c.steps // L
        model, ck = self._load(env) if self.resume else (None, None)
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
            model._last_obs = None  # restart at an episode boundary on the new env
            model.set_random_seed(c.seed + episode)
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
        env.seed(c.seed + episode)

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
