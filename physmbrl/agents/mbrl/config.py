"""Every hyperparameter of MBRL in one dataclass, importable without torch.

Defaults are the paper's (Tables 2 and 3; the values no table gives are those of the
paper's published code).  Each field carries its ``--help`` text, so that ``physmbrl train
--help`` is built from this class without importing torch.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from ...devices import DEVICES

DTYPE_NAMES = ("float64", "float32")
CHECKPOINT_FORMAT = 1


# The options that depart from the paper's algorithm, with the paper's values: a run whose
# config holds these values trains the paper's algorithm (docs/robustness.md).
PAPER_VALUES = {"followable_only": False, "critic_huber": 0.0, "bounded_returns": False, "bounded_speeds": False}


def departures(hyperparameters: dict) -> str:
    """The options of :data:`PAPER_VALUES` a run's recorded hyperparameters set otherwise, as
    command-line flags (``"--followable-only --critic-huber 1"``); ``""``: the paper's algorithm.
    A config from before an option existed lacks its key: the paper's value."""
    flags = []
    for name, paper in PAPER_VALUES.items():
        value = hyperparameters.get(name, paper)
        if value != paper:
            flag = "--" + name.replace("_", "-")
            flags.append(flag if isinstance(paper, bool) else f"{flag} {value:g}")
    return " ".join(flags)


def option(default, help: str):
    """A config field with its command-line help text."""
    return field(default=default, metadata={"help": help})


@dataclass
class MBRLConfig:
    """Every hyperparameter of MBRL; defaults are the paper's (Tables 2 and 3)."""

    urdf: str = option("", "URDF file of the system (or the name of one of the paper's systems).")
    model: str = option("lnn", "Dynamics model: lnn (Lagrangian network), dnn (plain MLP) or dlnn (Lagrangian "
                                   "network with learned joint friction).")
    episodes: int = option(500, "Learning episodes after the random ones (paper's code: 500).")
    seed: int = option(0, "Seed of network initialisation, replay sampling, actor noise and environment resets.")
    random_episodes: int = option(10, "K: episodes of uniformly random actions that initialise the replay buffer.")
    replay_size: int = option(100_000, "Capacity of the replay buffer (transitions); the oldest are overwritten.")
    model_batches: int = option(10_000, "N1: model-learning batches per episode.")
    model_batch_size: int = option(64, "Transitions per model-learning batch.")
    behaviour_batches: int = option(1_000, "N2: behaviour-learning batches per episode.")
    behaviour_batch_size: int = option(64, "Start states per behaviour-learning batch.")
    horizon: int = option(16, "T: length of the imagined trajectories.")
    gamma: float = option(0.99, "Discount factor.")
    lam: float = option(0.95, "lambda of the lambda-return.")
    entropy_weight: float = option(1e-4, "eta: weight of -log pi in the actor loss.")
    grad_clip: float = option(100.0, "Gradient clipping norm (per network).")
    lr: float = option(3e-4, "AdamW learning rate of every network.")
    weight_decay: float = option(0.01, "AdamW weight decay (PyTorch's default, used by the paper's code).")
    target_update_every: int = option(100, "Copy the critic into the target critic every this many (applied) "
                                           "behaviour updates.")
    model_hidden: tuple[int, ...] = option((64, 64), "Hidden sizes of the dynamics model (DNN; for LNN, of its "
                                                     "L- and V-nets).")
    reward_hidden: tuple[int, ...] = option((64, 64), "Hidden sizes of the reward model.")
    actor_hidden: tuple[int, ...] = option((256, 256), "Hidden sizes of the actor (output 2 * dim(a): mean and "
                                                       "log std).")
    critic_hidden: tuple[int, ...] = option((256, 256), "Hidden sizes of the critic (output 1).")
    log_std_min: float = option(-20.0, "Lower clamp of the actor's log std (paper's code).")
    log_std_max: float = option(2.0, "Upper clamp of the actor's log std (paper's code).")
    episode_length: int = option(1000, "Environment steps per episode.")
    dt: float | None = option(None, "Control time step [s] of the environment (and of the models' integration); "
                                    "None: the system's, its URDF's <physmbrl dt> else 0.01. A run records the "
                                    "step it used.")
    eval_episodes: int = option(1, "Deterministic-policy evaluation episodes after each learning episode (0: none).")
    heldout_every: int = option(50, "Every this-many-th environment transition is held out (not trained on); "
                                    "0: none.")
    heldout_size: int = option(1000, "Capacity of the held-out buffer (the newest held-out transitions are kept).")
    dtype: str = option("float32", "Floating-point type of networks and buffers: float32 (default: learns as well "
                                   "and is 1.4-2x faster, docs/results.md) or float64 (the arithmetic of the paper's code).")
    followable_only: bool = option(False, "Model learning and imagination draw only transitions that one RK2 "
                                          "step of the exact dynamics at dt can follow (a spinning link's "
                                          "are kept in the replay but never sampled); off in the paper's "
                                          "algorithm. See docs/robustness.md.")
    critic_huber: float = option(0.0, "The critic's loss: 0 is the paper's squared error; a positive DELTA makes it "
                                      "Huber with that threshold (squared within DELTA, linear beyond), so that a "
                                      "lambda-return the imagination blew up pulls the critic by at most DELTA per "
                                      "state. Off in the paper's algorithm. See docs/robustness.md.")
    bounded_returns: bool = option(False, "Imagined rewards are clamped to the range of the replay's rewards, and "
                                          "the target critic's values to that range over (1 - gamma), so that a "
                                          "lambda-return stays within what a real return can be: a rollout the "
                                          "learned model cannot follow, or one the actor steers to where the learned "
                                          "reward extrapolates, pulls the critic and the actor no further. Off in "
                                          "the paper's algorithm. See docs/robustness.md.")
    bounded_speeds: bool = option(False, "Imagined joint velocities are clamped, step by step, to the largest "
                                         "|velocity| of each joint in the replay (no gradient through a clamped "
                                         "one), so that an imagined rollout cannot run away to speeds no real "
                                         "transition has. Off in the paper's algorithm. See docs/robustness.md.")
    threads: int = option(1, "torch intra-op threads (2: each batch split over both cores of an idle "
                             "machine; 1 for sweeps).")
    backend: str = option("auto", "How the learning steps run: native (the C++ kernel, CPU only; where it "
                                  "cannot be built, torch with a warning), torch (plain torch, the reference) or "
                                  "auto (native on the CPU, torch on a GPU); the same numbers either way, to "
                                  "rounding. The run's config records the one used.")
    device: str = option("cpu", "Where the networks and the learning steps run: cpu (with the native kernel), "
                                "cuda (the torch backend on a GPU; refused where torch "
                                "sees none) or auto (cuda when torch sees a GPU). The environment steps on the CPU "
                                "either way. The run's config records the one used; --resume keeps it unless "
                                "given, and a changed device chooses the backend again as auto does.")


    def validate(self) -> None:
        from ...models import DYNAMICS_MODELS
        if self.model not in DYNAMICS_MODELS:
            raise ValueError(f"--model must be one of {', '.join(DYNAMICS_MODELS)}, got {self.model!r}")
        if self.dtype not in DTYPE_NAMES:
            raise ValueError(f"--dtype must be one of {', '.join(DTYPE_NAMES)}, got {self.dtype!r}")
        from ...backends import BACKENDS
        if self.backend not in BACKENDS:
            raise ValueError(f"--backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")
        if self.device not in DEVICES:
            raise ValueError(f"--device must be one of {', '.join(DEVICES)}, got {self.device!r}")
        positive = ["replay_size", "model_batch_size", "behaviour_batch_size", "horizon", "episode_length",
                    "target_update_every", "threads", "heldout_size"]
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        for name in ["episodes", "random_episodes", "model_batches", "behaviour_batches", "eval_episodes",
                     "heldout_every"]:
            if getattr(self, name) < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be non-negative, got {getattr(self, name)}")
        if self.heldout_every == 1:
            raise ValueError("--heldout-every 1 would hold out every transition and leave nothing to train on; "
                             "use 0 (hold out none) or at least 2")
        if self.random_episodes == 0:
            raise ValueError("--random-episodes must be at least 1 (the replay buffer must not be empty)")
        if self.dt is not None and not (isinstance(self.dt, (int, float)) and math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"--dt must be a positive finite number of seconds, got {self.dt}")
        if not (0 <= self.gamma <= 1 and 0 <= self.lam <= 1):
            raise ValueError(f"--gamma and --lam must lie in [0, 1], got {self.gamma}, {self.lam}")
        if not (self.lr > 0 and self.grad_clip > 0):
            raise ValueError(f"--lr and --grad-clip must be positive, got {self.lr}, {self.grad_clip}")
        for name in ["entropy_weight", "weight_decay", "critic_huber"]:
            if not getattr(self, name) >= 0:
                raise ValueError(f"--{name.replace('_', '-')} must be non-negative, got {getattr(self, name)}")
        if self.bounded_returns and not self.gamma < 1:
            raise ValueError("--bounded-returns bounds values by the rewards' range over (1 - gamma): it needs "
                             f"--gamma below 1, got {self.gamma}")
        if not math.isfinite(self.critic_huber):
            raise ValueError(f"--critic-huber must be a finite threshold (0: the squared loss), got {self.critic_huber}")
        if not self.log_std_min < self.log_std_max:
            raise ValueError(f"--log-std-min must be below --log-std-max, got {self.log_std_min} and "
                             f"{self.log_std_max}")
        for name in ["model_hidden", "reward_hidden", "actor_hidden", "critic_hidden"]:
            sizes = tuple(getattr(self, name))
            if not sizes or any(int(h) < 1 for h in sizes):
                raise ValueError(f"--{name.replace('_', '-')} must be one or more layer sizes of at least 1, "
                                 f"got {','.join(map(str, sizes)) or 'none'}")

    @classmethod
    def options(cls) -> list[tuple[str, object, str]]:
        """(name, default, help) of every field: what ``physmbrl train --help`` lists."""
        return [(f.name, f.default, f.metadata.get("help", "")) for f in dataclasses.fields(cls)]

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "MBRLConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        return cls(**{k: tuple(v) if isinstance(v, (list, tuple)) else v for k, v in d.items() if k in names})

    def on_the_cpu(self) -> "MBRLConfig":
        """This config, set to load the run on the CPU (evaluation, analysis, pretrained artifacts:
        numpy around them), whatever device trained it; a run trained elsewhere gets the backend
        that ``auto`` chooses on the CPU.  Returns itself."""
        if self.device != "cpu":
            self.device, self.backend = "cpu", "auto"
        return self

    def check_placement(self) -> None:
        """The refusals of :meth:`resolve_placement` (``cuda`` without a GPU, ``native`` on a GPU),
        with nothing resolved in place and no kernel built: a command's check before its run exists."""
        from ...backends import check_placement
        from ...devices import resolve_device

        check_placement(self.backend, resolve_device(self.device))

    def resolve_placement(self) -> None:
        """Resolve ``device`` (auto: cuda where torch sees a GPU) and then ``backend`` for it (auto:
        native on the CPU, torch on a GPU), in place: what the run records.  Refuses, in one line,
        ``cuda`` without a GPU and ``native`` on a GPU (:func:`physmbrl.devices.resolve_device`,
        :func:`physmbrl.backends.resolve`).  Idempotent: resolved values stay as they are."""
        from ...backends import resolve
        from ...devices import resolve_device

        self.device = resolve_device(self.device)
        self.backend = resolve(self.backend, self.device)
