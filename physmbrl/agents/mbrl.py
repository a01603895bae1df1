"""Model-based RL with imagined rollouts (the paper's Algorithm 1), in one file.

Read top to bottom: hyperparameters (:class:`MBRLConfig`), the replay buffer, the actor and
critic, the lambda-return, the two learning steps (model learning, behaviour learning), the
environment interaction, then the training loop with checkpoints, and the loaders used by
``eval`` and the analysis code (:func:`load_policy`, :func:`load_run`).

Algorithm 1 (Ramesh & Ravindran 2023)::

    K episodes of uniformly random actions fill the replay buffer
    for each episode:
        N1 times: sample transitions, fit dynamics and reward models (L1 losses)
        N2 times: sample states, imagine T steps with the actor and the learned models,
                  lambda-returns from a target critic, update actor and critic,
                  every 100 updates copy the critic into the target critic
        one environment episode with the stochastic policy -> replay buffer

The math is that of the paper's published code; the implementation is organised for speed
(see "Speed" below).  Differences, all documented and none changing an update:

* Replay indices are drawn with replacement (``torch.randint``), many batches at once; the
  paper's code draws each batch without replacement (``random.sample``).
* A batch whose loss or gradient norm is not finite is skipped and counted, for model batches
  too (the paper's code checks the gradients of behaviour batches only).
* A small held-out set: every ``heldout_every``-th environment transition goes to a separate
  buffer instead of the replay and is never trained on; the dynamics and reward errors on it
  are logged each episode (``heldout_every=0`` disables it and reproduces the paper's data).
* The actor's ``log pi`` uses ``-eps^2/2 - log sigma - log(2 pi)/2`` for the Gaussian part,
  identical in value and gradient to ``Normal(mu, sigma).log_prob(mu + sigma * eps)``.
* Imagined rewards, critic values and target values are evaluated once on all T * B states
  of the rollout, after the rollout (they do not influence it).

Gradient routing in behaviour learning.  One backward pass of ``critic_loss + actor_loss``
gives each network exactly the gradient of its own loss, because

* the critic loss is evaluated on *detached* imagined states (the paper backpropagates it with
  ``inputs=critic.parameters()``: same gradient for the critic, none for the actor);
* the actor loss depends on the critic only through the *target* critic, whose parameters,
  like the dynamics and reward models', do not require gradients during behaviour learning.

Speed.  At batch 64 the costs are per-op overhead and Python in the loop (model learning)
and float64 matrix products (behaviour learning: the 256-wide actor and critic), so: replay
buffers are preallocated torch tensors and indices for many batches are drawn at once; each
network's parameters live in one flat buffer (:class:`FlatParams`), so clipping and the
(fused) AdamW step are a few ops; the ReLU MLPs of model learning get closed-form L1
gradients; rewards and values of a whole rollout are evaluated in one call; the
lambda-return is one (T x T) matrix product; one backward pass per behaviour batch; losses
are gathered in preallocated tensors.  The finiteness check is one ``bool`` per batch (free
on a CPU, where there is no device to synchronise with).  With an LNN on its native kernel,
a whole imagined rollout (actor and LNN, with the actor's adjoint) and the LNN's L1 gradient
in model learning are direct kernel calls (:class:`_NativeImagination`,
:meth:`MBRLAgent._lnn_l1_backward`); ``MBRLAgent.direct_native = False`` gives the
step-by-step autograd versions they are tested against.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..models import DNN, make_dynamics_model, make_reward_model, mlp, observation_dim
from ..models.lnn import LNN
from ..models.mlp import is_relu_mlp, relu_mlp_l1_backward

DTYPES = {"float64": torch.float64, "float32": torch.float32}
CHECKPOINT_FORMAT = 1


# ----------------------------------------------------------------------------------------
# Hyperparameters
# ----------------------------------------------------------------------------------------
@dataclass
class MBRLConfig:
    """Every hyperparameter of MBRL; defaults are the paper's (Tables 2 and 3)."""

    urdf: str = ""
    """URDF file of the system (or the name of one of the paper's systems)."""
    model: str = "lnn"
    """Dynamics model: ``lnn`` (Lagrangian network) or ``dnn`` (plain MLP)."""
    episodes: int = 500
    """Learning episodes after the random ones (paper's code: 500)."""
    seed: int = 0
    """Seed of network initialisation, replay sampling, actor noise and environment resets."""
    random_episodes: int = 10
    """K: episodes of uniformly random actions that initialise the replay buffer."""
    replay_size: int = 100_000
    """Capacity of the replay buffer (transitions); the oldest are overwritten."""
    model_batches: int = 10_000
    """N1: model-learning batches per episode."""
    model_batch_size: int = 64
    """Transitions per model-learning batch."""
    behaviour_batches: int = 1_000
    """N2: behaviour-learning batches per episode."""
    behaviour_batch_size: int = 64
    """Start states per behaviour-learning batch."""
    horizon: int = 16
    """T: length of the imagined trajectories."""
    gamma: float = 0.99
    """Discount factor."""
    lam: float = 0.95
    """lambda of the lambda-return."""
    entropy_weight: float = 1e-4
    """eta: weight of -log pi in the actor loss."""
    grad_clip: float = 100.0
    """Gradient clipping norm (per network)."""
    lr: float = 3e-4
    """AdamW learning rate of every network."""
    weight_decay: float = 0.01
    """AdamW weight decay (PyTorch's default, used by the paper's code)."""
    target_update_every: int = 100
    """Copy the critic into the target critic every this many (applied) behaviour updates."""
    model_hidden: tuple[int, ...] = (64, 64)
    """Hidden sizes of the dynamics model (DNN; for LNN, of its L- and V-nets)."""
    reward_hidden: tuple[int, ...] = (64, 64)
    """Hidden sizes of the reward model."""
    actor_hidden: tuple[int, ...] = (256, 256)
    """Hidden sizes of the actor (output 2 * dim(a): mean and log std)."""
    critic_hidden: tuple[int, ...] = (256, 256)
    """Hidden sizes of the critic (output 1)."""
    log_std_min: float = -20.0
    """Lower clamp of the actor's log std (paper's code)."""
    log_std_max: float = 2.0
    """Upper clamp of the actor's log std (paper's code)."""
    episode_length: int = 1000
    """Environment steps per episode."""
    eval_episodes: int = 1
    """Deterministic-policy evaluation episodes after each learning episode (0: none)."""
    heldout_every: int = 50
    """Every this-many-th environment transition is held out (not trained on); 0: none."""
    heldout_size: int = 1000
    """Capacity of the held-out buffer (the newest held-out transitions are kept)."""
    dtype: str = "float64"
    """Floating-point type of networks and buffers: float64 (paper) or float32."""
    threads: int = 1
    """torch intra-op threads."""
    compile_model: bool = False
    """Run the LNN's forward through torch.compile instead of the native kernel (same math; a
    one-off compile of minutes; measured slower than the default native kernel: kept as an
    alternative, e.g. to compare). Ignored for the DNN."""

    def validate(self) -> None:
        from ..models import DYNAMICS_MODELS
        if self.model not in DYNAMICS_MODELS:
            raise ValueError(f"--model must be one of {', '.join(DYNAMICS_MODELS)}, got {self.model!r}")
        if self.dtype not in DTYPES:
            raise ValueError(f"--dtype must be one of {', '.join(DTYPES)}, got {self.dtype!r}")
        positive = ["replay_size", "model_batch_size", "behaviour_batch_size", "horizon", "episode_length",
                    "target_update_every", "threads", "heldout_size"]
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        for name in ["episodes", "random_episodes", "model_batches", "behaviour_batches", "eval_episodes",
                     "heldout_every"]:
            if getattr(self, name) < 0:
                raise ValueError(f"--{name.replace('_', '-')} must be non-negative, got {getattr(self, name)}")
        if self.random_episodes == 0:
            raise ValueError("--random-episodes must be at least 1 (the replay buffer must not be empty)")
        if not (0 <= self.gamma <= 1 and 0 <= self.lam <= 1):
            raise ValueError(f"--gamma and --lam must lie in [0, 1], got {self.gamma}, {self.lam}")
        if not (self.lr > 0 and self.grad_clip > 0):
            raise ValueError(f"--lr and --grad-clip must be positive, got {self.lr}, {self.grad_clip}")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for k, v in d.items():
            if isinstance(v, tuple):
                d[k] = list(v)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "MBRLConfig":
        names = {f.name: f for f in dataclasses.fields(cls)}
        kw = {}
        for k, v in d.items():
            if k in names:
                kw[k] = tuple(v) if isinstance(v, (list, tuple)) else v
        return cls(**kw)


# ----------------------------------------------------------------------------------------
# Replay buffer
# ----------------------------------------------------------------------------------------
class ReplayBuffer:
    """Preallocated ring buffer of transitions (obs, action, reward, next_obs) as torch tensors."""

    KEYS = ("obs", "action", "reward", "next_obs")

    def __init__(self, capacity: int, obs_dim: int, action_dim: int, dtype=torch.float64):
        self.capacity = int(capacity)
        self.obs = torch.zeros(self.capacity, obs_dim, dtype=dtype)
        self.action = torch.zeros(self.capacity, action_dim, dtype=dtype)
        self.reward = torch.zeros(self.capacity, dtype=dtype)
        self.next_obs = torch.zeros(self.capacity, obs_dim, dtype=dtype)
        self.ptr = 0  # next slot to write
        self.size = 0

    def __len__(self) -> int:
        return self.size

    def add(self, obs, action, reward, next_obs) -> None:
        """Add a batch of transitions (N, ...) (numpy or torch); overwrites the oldest when full."""
        data = [torch.as_tensor(np.asarray(x), dtype=self.obs.dtype) for x in (obs, action, reward, next_obs)]
        n = data[0].shape[0]
        if n == 0:
            return
        if n > self.capacity:  # only the newest `capacity` survive
            data = [x[-self.capacity:] for x in data]
            n = self.capacity
        idx = (self.ptr + torch.arange(n)) % self.capacity
        for key, x in zip(self.KEYS, data):
            getattr(self, key)[idx] = x.reshape(getattr(self, key)[idx].shape)
        self.ptr = (self.ptr + n) % self.capacity
        self.size = min(self.size + n, self.capacity)

    def sample_indices(self, n_batches: int, batch_size: int, generator: torch.Generator) -> torch.Tensor:
        """(n_batches, batch_size) uniform indices with replacement."""
        return torch.randint(self.size, (n_batches, batch_size), generator=generator)

    def in_order(self) -> dict[str, torch.Tensor]:
        """The stored transitions, oldest first."""
        if self.size < self.capacity:
            sl = slice(0, self.size)
            return {k: getattr(self, k)[sl] for k in self.KEYS}
        order = (self.ptr + torch.arange(self.capacity)) % self.capacity
        return {k: getattr(self, k)[order] for k in self.KEYS}

    def state_dict(self) -> dict:
        return {**{k: getattr(self, k)[: self.size].clone() for k in self.KEYS},
                "ptr": self.ptr, "size": self.size, "capacity": self.capacity}

    def load_state_dict(self, d: dict) -> None:
        if int(d["capacity"]) != self.capacity:
            raise ValueError(f"replay capacity in checkpoint {d['capacity']} != {self.capacity}")
        self.size, self.ptr = int(d["size"]), int(d["ptr"])
        for k in self.KEYS:
            getattr(self, k)[: self.size] = d[k]


# ----------------------------------------------------------------------------------------
# Actor and critic
# ----------------------------------------------------------------------------------------
LOG_SQRT_2PI = 0.5 * math.log(2 * math.pi)


class Actor(nn.Module):
    """tanh-squashed Gaussian policy: MLP -> (mean, log std), a = tanh(mean + std * eps)."""

    def __init__(self, obs_dim: int, action_dim: int, hidden=(256, 256), dtype=torch.float64,
                 log_std_min: float = -20.0, log_std_max: float = 2.0):
        super().__init__()
        self.action_dim = int(action_dim)
        self.net = mlp(obs_dim, hidden, 2 * action_dim, "relu", dtype)
        self.log_std_min, self.log_std_max = float(log_std_min), float(log_std_max)

    def sample(self, obs: torch.Tensor, eps: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Reparameterised action and its log-probability, given standard normal noise ``eps``."""
        mu, log_std = self.net(obs).split(self.action_dim, dim=-1)
        log_std = log_std.clamp(self.log_std_min, self.log_std_max)
        x = mu + log_std.exp() * eps
        a = torch.tanh(x)
        # log N(x; mu, std) = -eps^2/2 - log std - log sqrt(2 pi); tanh correction as the paper's code
        logp = (-0.5 * eps.square() - log_std - LOG_SQRT_2PI).sum(-1) \
            - torch.log(torch.clamp(1.0 - a.square(), min=1e-6)).sum(-1)
        return a, logp

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        """tanh(mean): the evaluation policy."""
        return torch.tanh(self.net(obs)[..., : self.action_dim])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.deterministic(obs)


class Critic(nn.Module):
    """State-value network V(s): MLP (256, 256, 1)."""

    def __init__(self, obs_dim: int, hidden=(256, 256), dtype=torch.float64):
        super().__init__()
        self.net = mlp(obs_dim, hidden, 1, "relu", dtype)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


class _NativeImagination(torch.autograd.Function):
    """:meth:`MBRLAgent.imagine` with an LNN as one node of the native kernel.

    The T actor samples and LNN steps of an imagined rollout, and their adjoint for the
    actor's weights, run in C++ (``lnn_native.cpp``: ``imagine_forward`` / ``imagine_backward``),
    the same expressions as :meth:`Actor.sample` and the LNN's fast path; behaviour learning
    keeps the LNN frozen, so no gradient flows to it (nor to s0, a replay state).
    """

    @staticmethod
    def forward(ctx, ext, cfg, lnn, actor, s0, eps, *actor_params):
        lnn_params = lnn.kernel_params()
        S, logp, ctx.saved = ext.imagine_forward(cfg, s0, eps, lnn._BT, lnn.dt, list(actor_params), lnn_params,
                                                 actor.log_std_min, actor.log_std_max)
        ctx.ext, ctx.cfg, ctx.lnn, ctx.actor, ctx.lnn_params = ext, cfg, lnn, actor, lnn_params
        ctx.save_for_backward(eps, *actor_params)
        return S, logp

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, gS, glogp):
        eps, *actor_params = ctx.saved_tensors
        grads = ctx.ext.imagine_backward(ctx.cfg, gS, glogp, ctx.saved, eps, ctx.lnn._BT, ctx.lnn.dt,
                                         actor_params, ctx.lnn_params, ctx.actor.log_std_min, ctx.actor.log_std_max)
        del ctx.saved
        return (None, None, None, None, None, None, *grads)


class DeterministicPolicy(nn.Module):
    """obs (B, obs_dim) -> tanh(mean) (B, m); differentiable (for da/ds by autograd)."""

    def __init__(self, actor: Actor):
        super().__init__()
        self.actor = actor

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.actor.deterministic(obs)


# ----------------------------------------------------------------------------------------
# lambda-return
# ----------------------------------------------------------------------------------------
def lambda_returns_recursive(rewards: torch.Tensor, next_values: torch.Tensor, gamma: float,
                             lam: float) -> torch.Tensor:
    """The paper's recursion, for reference and tests.

    ``rewards[t]`` is the reward of the step s_t -> s_{t+1} and ``next_values[t] = V'(s_{t+1})``,
    t = 0..T-1 (shape (T, ...)).  Returns V_lambda(s_t), t = 0..T-1::

        V_lambda(s_T) = V'(s_T)
        V_lambda(s_t) = r_t + gamma ((1 - lam) V'(s_{t+1}) + lam V_lambda(s_{t+1}))
    """
    T = rewards.shape[0]
    out = [None] * T
    nxt = next_values[T - 1]  # V_lambda(s_T)
    for t in reversed(range(T)):
        nxt = rewards[t] + gamma * ((1 - lam) * next_values[t] + lam * nxt)
        out[t] = nxt
    return torch.stack(out)


_LAMBDA_CACHE: dict = {}


def lambda_returns(rewards: torch.Tensor, next_values: torch.Tensor, gamma: float, lam: float) -> torch.Tensor:
    """Same as :func:`lambda_returns_recursive`, as one matrix product.

    Unrolling the recursion, V_lambda(s_t) = sum_{k>=t} (gamma lam)^(k-t) c_k with
    c_k = r_k + gamma (1 - lam) V'(s_{k+1}) for k < T-1 and c_{T-1} = r_{T-1} + gamma V'(s_T).
    """
    T = rewards.shape[0]
    key = (T, float(gamma), float(lam), rewards.dtype, rewards.device)
    if key not in _LAMBDA_CACHE:
        k = torch.arange(T, dtype=torch.float64)
        expo = k[None, :] - k[:, None]
        W = torch.where(expo >= 0, (gamma * lam) ** expo.clamp(min=0), torch.zeros(()))
        coef = torch.full((T,), gamma * (1 - lam), dtype=torch.float64)
        coef[-1] = gamma
        _LAMBDA_CACHE[key] = (W.to(rewards.dtype).to(rewards.device), coef.to(rewards.dtype).to(rewards.device))
    W, coef = _LAMBDA_CACHE[key]
    c = rewards + coef.reshape((T,) + (1,) * (rewards.dim() - 1)) * next_values
    return (W @ c.reshape(T, -1)).reshape(rewards.shape)


# ----------------------------------------------------------------------------------------
# Flat parameters: one buffer per network, so that clipping and AdamW are a few ops
# ----------------------------------------------------------------------------------------
class FlatParams:
    """Re-points a network's parameters into one contiguous buffer, and their gradients into another.

    The module keeps working as before (its parameters are views of ``param``); the optimiser
    sees one tensor per network, so clipping the network's gradient norm and the AdamW update
    cost a handful of ops instead of a few per parameter tensor.  The update is the same as
    AdamW / ``clip_grad_norm_`` over the separate tensors.  Gradients must be zeroed with
    :meth:`zero_grad` (never ``set_to_none``, which would detach the views).
    """

    def __init__(self, module: nn.Module, exclude: set[str] = frozenset()):
        # Parameters that never receive a gradient (``exclude``, e.g. the LNN's V-net output
        # bias: only dV/dq matters) stay outside: AdamW skips a parameter whose grad is None,
        # so they must not get a zero gradient (and weight decay) here.
        params = [p for name, p in module.named_parameters() if name not in exclude]
        self.excluded = sorted(exclude)
        n = sum(p.numel() for p in params)
        dtype = params[0].dtype
        self.param = nn.Parameter(torch.zeros(n, dtype=dtype))
        self.param.grad = torch.zeros(n, dtype=dtype)
        o = 0
        with torch.no_grad():
            for p in params:
                k = p.numel()
                self.param[o:o + k].copy_(p.reshape(-1))
                p.data = self.param.data[o:o + k].view_as(p)
                p.grad = self.param.grad[o:o + k].view_as(p)
                o += k
        self.module = module

    def zero_grad(self) -> None:
        self.param.grad.zero_()

    def clip_grad_norm_(self, max_norm: float) -> torch.Tensor:
        """As ``torch.nn.utils.clip_grad_norm_``: scale by min(1, max_norm / (norm + 1e-6))."""
        g = self.param.grad
        norm = torch.linalg.vector_norm(g)
        g.mul_(torch.clamp(max_norm / (norm + 1e-6), max=1.0))
        return norm


def lean_adamw_applies(opt: torch.optim.Optimizer) -> bool:
    """True if :func:`lean_adamw_step` may replace ``opt.step()``: a fused AdamW, one
    parameter per group, every group with the same hyperparameters, no amsgrad/maximize."""
    if not isinstance(opt, torch.optim.AdamW):
        return False
    keys = ("lr", "betas", "eps", "weight_decay", "amsgrad", "maximize", "fused")
    g0 = opt.param_groups[0]
    return (bool(g0.get("fused")) and not g0["amsgrad"] and not g0["maximize"]
            and all(len(g["params"]) == 1 and all(g[k] == g0[k] for k in keys) for g in opt.param_groups))


def lean_adamw_step(opt: torch.optim.AdamW) -> None:
    """Exactly ``opt.step()`` (the same fused kernel on the same state tensors) without the
    ~150 us of Python bookkeeping per call, which is ~7 % of an LNN model batch.  Falls back
    to ``opt.step()`` until the optimiser's state exists (its first step creates it)."""
    ps = [g["params"][0] for g in opt.param_groups]
    state = [opt.state.get(p) for p in ps]
    if not all(state):
        opt.step()
        return
    g0 = opt.param_groups[0]
    steps = [s["step"] for s in state]
    torch._foreach_add_(steps, 1)
    torch._fused_adamw_(ps, [p.grad for p in ps], [s["exp_avg"] for s in state], [s["exp_avg_sq"] for s in state],
                        [], steps, amsgrad=False, lr=g0["lr"], beta1=g0["betas"][0], beta2=g0["betas"][1],
                        weight_decay=g0["weight_decay"], eps=g0["eps"], maximize=False)


# ----------------------------------------------------------------------------------------
# The agent
# ----------------------------------------------------------------------------------------
def _seed_for(seed: int, kind: int, episode: int) -> int:
    """Independent, reproducible numpy/env seed per (run seed, purpose, episode)."""
    return int(np.random.SeedSequence([int(seed), int(kind), int(episode)]).generate_state(1)[0])


def _unused_parameters(module: nn.Module, inputs) -> set[str]:
    """Names of the parameters that receive no gradient from ``module(*inputs)`` (on a copy)."""
    probe = copy.deepcopy(module)
    with torch.enable_grad():
        probe(*inputs).square().sum().backward()
    return {name for name, p in probe.named_parameters() if p.grad is None}


def _params_finite(norm: torch.Tensor) -> bool:
    return bool(torch.isfinite(norm))


class MBRLAgent:
    """Networks, optimisers, replay and counters of one MBRL run, and its learning steps."""

    def __init__(self, config: MBRLConfig, system=None):
        from ..env import PhysmbrlEnv, load_system
        from ..perf import tune_malloc
        from ..tasks import SwingUpTask

        config.validate()
        tune_malloc()  # ~25 % off a behaviour batch on glibc (see physmbrl.perf)
        self.cfg = cfg = config
        self.dtype = DTYPES[cfg.dtype]
        self.system = system if system is not None else load_system(cfg.urdf)
        self.task = SwingUpTask(self.system, episode_length=cfg.episode_length)
        self.env = PhysmbrlEnv(self.system, task=self.task)
        self.obs_dim = observation_dim(self.system)
        self.action_dim = self.system.n_actuators
        if self.action_dim == 0:
            raise ValueError(f"{self.system.name}: the system has no actuated joint; nothing to learn")

        torch.manual_seed(cfg.seed)
        self.gen = torch.Generator().manual_seed(cfg.seed)
        dt = self.dtype
        self.dynamics = make_dynamics_model(cfg.model, self.system, hidden=cfg.model_hidden, dtype=dt,
                                            compile=cfg.compile_model)
        self.reward_model = make_reward_model(self.system, hidden=cfg.reward_hidden, dtype=dt)
        self.actor = Actor(self.obs_dim, self.action_dim, cfg.actor_hidden, dt, cfg.log_std_min, cfg.log_std_max)
        self.critic = Critic(self.obs_dim, cfg.critic_hidden, dt)
        self.critic_target = copy.deepcopy(self.critic)
        self.critic_target.requires_grad_(False)

        unused = {"dynamics": _unused_parameters(self.dynamics, self._probe_batch()),
                  "reward_model": set(), "actor": set(), "critic": set()}
        self.flat = {name: FlatParams(getattr(self, name), unused[name])
                     for name in ("dynamics", "reward_model", "actor", "critic")}
        opt = dict(lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)  # fused: ~3x cheaper step than foreach
        # One AdamW per learning step with one parameter (group) per network: the same update
        # as one AdamW per network over its separate tensors.
        self.model_opt = torch.optim.AdamW(
            [{"params": [self.flat[k].param]} for k in ("dynamics", "reward_model")], **opt)
        self.behaviour_opt = torch.optim.AdamW(
            [{"params": [self.flat[k].param]} for k in ("actor", "critic")], **opt)
        self._lean_opt = lean_adamw_applies(self.model_opt) and lean_adamw_applies(self.behaviour_opt)
        # Closed-form gradients for the ReLU MLPs of model learning (see relu_mlp_l1_backward).
        self.fast_dynamics = isinstance(self.dynamics, DNN) and is_relu_mlp(self.dynamics.net)
        self.fast_reward = is_relu_mlp(self.reward_model.net)

        self.replay = ReplayBuffer(cfg.replay_size, self.obs_dim, self.action_dim, dt)
        self.heldout = ReplayBuffer(cfg.heldout_size, self.obs_dim, self.action_dim, dt)
        self.episode = 0  # learning episodes completed
        self.env_steps = 0
        self.transitions_seen = 0  # counts every env transition (decides which are held out)
        self.critic_updates = 0  # applied behaviour updates (drives the target copy)
        self.skipped_model_total = 0
        self.skipped_behaviour_total = 0
        self.wall_time = 0.0  # seconds of training, summed over resumed sessions
        self.on_batches = None  # optional callback(n): n more batches done (progress bars)
        # The LNN's native kernel called directly for model batches and imagined rollouts
        # where possible (same math; False: through autograd step by step, for tests).
        self.direct_native = True

    def _probe_batch(self):
        """A few valid (obs, action) pairs, to find the dynamics parameters that get no gradient."""
        rng = np.random.default_rng(0)
        q = rng.uniform(-3, 3, (8, self.system.n))
        v = rng.uniform(-3, 3, (8, self.system.n))
        obs = torch.as_tensor(self.task.observation(q, v), dtype=self.dtype)
        act = torch.as_tensor(rng.uniform(-1, 1, (8, self.action_dim)), dtype=self.dtype)
        return obs, act

    # -- environment -------------------------------------------------------------------
    def _store(self, obs, act, rew, nxt) -> None:
        n = len(rew)
        pos = self.transitions_seen + np.arange(n)
        hold = (pos % self.cfg.heldout_every == self.cfg.heldout_every - 1) if self.cfg.heldout_every else np.zeros(n, bool)
        self.heldout.add(obs[hold], act[hold], rew[hold], nxt[hold])
        keep = ~hold
        self.replay.add(obs[keep], act[keep], rew[keep], nxt[keep])
        self.transitions_seen += n

    def run_episode(self, mode: str, episode_seed: int) -> tuple[float, dict]:
        """One environment episode.  mode: 'random' (uniform actions), 'explore' (stochastic
        actor, stored in the replay) or 'eval' (deterministic actor, not stored)."""
        env, L = self.env, self.cfg.episode_length
        obs, _ = env.reset(seed=episode_seed)
        m = self.action_dim
        O = np.empty((L, self.obs_dim))
        A = np.empty((L, m))
        R = np.empty(L)
        N = np.empty((L, self.obs_dim))
        rng = np.random.default_rng(episode_seed)
        if mode == "random":
            actions = rng.uniform(-1.0, 1.0, (L, m))
        elif mode == "explore":
            noise = torch.randn(L, m, generator=self.gen, dtype=self.dtype)
        with torch.no_grad():
            for t in range(L):
                if mode == "random":
                    a = actions[t]
                else:
                    o = torch.as_tensor(obs, dtype=self.dtype).unsqueeze(0)
                    if mode == "explore":
                        a = self.actor.sample(o, noise[t:t + 1])[0][0].numpy()
                    else:
                        a = self.actor.deterministic(o)[0].numpy()
                    if not np.isfinite(a).all():
                        raise FloatingPointError(f"the actor produced a non-finite action at step {t}")
                nobs, r, _, _, _ = env.step(a.astype(np.float64))
                O[t], A[t], R[t], N[t] = obs, a, r, nobs
                obs = nobs
        if mode != "eval":
            self._store(O, A, R, N)
            self.env_steps += L
        return float(R.sum()), {"obs": O, "action": A, "reward": R, "next_obs": N}

    def collect_random(self) -> list[float]:
        return [self.run_episode("random", _seed_for(self.cfg.seed, 0, k))[0]
                for k in range(self.cfg.random_episodes)]

    # -- model learning ----------------------------------------------------------------
    def model_step(self, o, a, r, o1):
        """One model batch: L1 dynamics loss + L1 reward loss, clip per network, AdamW."""
        fd, fr = self.flat["dynamics"], self.flat["reward_model"]
        if self.fast_dynamics:
            dyn_loss = relu_mlp_l1_backward(self.dynamics.net, self.dynamics.features(o, a), o1)
        elif (native := self._native_lnn()) is not None:
            dyn_loss = self._lnn_l1_backward(native, o, a, o1)
        else:
            fd.zero_grad()
            dyn_loss = (self.dynamics(o, a) - o1).abs().mean()
            dyn_loss.backward()
            dyn_loss = dyn_loss.detach()
        if self.fast_reward:
            rew_loss = relu_mlp_l1_backward(self.reward_model.net, o1, r.unsqueeze(-1))
        else:
            fr.zero_grad()
            rew_loss = (self.reward_model(o1) - r).abs().mean()
            rew_loss.backward()
            rew_loss = rew_loss.detach()
        n_dyn = fd.clip_grad_norm_(self.cfg.grad_clip)
        n_rew = fr.clip_grad_norm_(self.cfg.grad_clip)
        ok = _params_finite(n_dyn + n_rew + dyn_loss + rew_loss)  # skip a non-finite batch
        if ok:
            lean_adamw_step(self.model_opt) if self._lean_opt else self.model_opt.step()
        return dyn_loss, rew_loss, ok

    def _native_lnn(self):
        """The LNN's native handle if the agent may call the kernel directly, else None."""
        dyn = self.dynamics
        if not self.direct_native or not isinstance(dyn, LNN) or dyn.derivatives != "fast" or dyn.compile:
            return None
        return dyn._native_handle()

    @torch.no_grad()
    def _lnn_l1_backward(self, native, o, a, o1) -> torch.Tensor:
        """Mean L1 loss of the LNN's next observation and its weight gradients, written into
        their ``.grad``: the RK2 step forward and adjoint called directly (no autograd graph),
        with autograd's conventions (d|e|/de = sign(e), 0 at 0).  Same as
        ``(dynamics(o, a) - o1).abs().mean().backward()`` after zeroing the gradients."""
        ext, cfg = native
        lnn = self.dynamics
        prm = lnn.kernel_params()
        y, saved = ext.step_forward(cfg, o, a, lnn._BT, lnn.dt, prm)
        err = y - o1
        loss = err.abs().mean()
        g = torch.sign(err).div_(err.numel())
        grads = ext.step_backward(cfg, g, saved, lnn._BT, lnn.dt, prm, True)[2:]
        dst = [p.grad for p, gr in zip(prm, grads) if gr is not None]
        torch._foreach_copy_(dst, [gr for gr in grads if gr is not None])
        return loss

    def learn_model(self, n_batches: int | None = None, chunk: int = 500) -> dict:
        cfg = self.cfg
        N = cfg.model_batches if n_batches is None else n_batches
        self.dynamics.requires_grad_(True)
        self.reward_model.requires_grad_(True)
        losses = torch.zeros(max(N, 1), 2, dtype=self.dtype)
        skipped = 0
        rb = self.replay
        for start in range(0, N, chunk):
            k = min(chunk, N - start)
            idx = rb.sample_indices(k, cfg.model_batch_size, self.gen)
            O, A, R, O1 = rb.obs[idx], rb.action[idx], rb.reward[idx], rb.next_obs[idx]
            for i in range(k):
                dl, rl, ok = self.model_step(O[i], A[i], R[i], O1[i])
                losses[start + i, 0] = dl
                losses[start + i, 1] = rl
                skipped += not ok
            if self.on_batches:
                self.on_batches(k)
        self.skipped_model_total += skipped
        mean = losses[:N].mean(0) if N else torch.full((2,), float("nan"))
        return {"dynamics_loss": float(mean[0]), "reward_loss": float(mean[1]), "skipped_model_batches": skipped}

    # -- behaviour learning ------------------------------------------------------------
    def imagine(self, s0: torch.Tensor, eps: torch.Tensor):
        """Roll the actor and the learned dynamics for T = len(eps) steps from s0 (B, obs).

        Returns states (T+1, B, obs) and log pi (T, B), both differentiable w.r.t. the actor.
        With a frozen LNN on its native kernel the whole rollout is one node
        (:class:`_NativeImagination`); :meth:`imagine_reference` is the step-by-step loop.
        """
        native = self._native_imagination(s0)
        if native is not None:
            ext, cfg = native
            return _NativeImagination.apply(ext, cfg, self.dynamics, self.actor, s0, eps, *self.actor.net.parameters())
        return self.imagine_reference(s0, eps)

    def _native_imagination(self, s0):
        """The native handle if the rollout may be one kernel call: a frozen LNN (behaviour
        learning), a ReLU-MLP actor and a replay start state."""
        if (s0.requires_grad or not is_relu_mlp(self.actor.net)
                or any(p.requires_grad for p in self.dynamics.parameters())):
            return None
        return self._native_lnn()

    def imagine_reference(self, s0: torch.Tensor, eps: torch.Tensor):
        """:meth:`imagine` step by step under autograd (any dynamics model)."""
        states = [s0]
        logps = []
        s = s0
        for t in range(eps.shape[0]):
            a, logp = self.actor.sample(s, eps[t])
            s = self.dynamics(s, a)
            states.append(s)
            logps.append(logp)
        return torch.stack(states), torch.stack(logps)

    def behaviour_losses(self, s0: torch.Tensor, eps: torch.Tensor):
        """Critic and actor losses of one behaviour batch (the paper's equations)."""
        cfg = self.cfg
        S, logp = self.imagine(s0, eps)
        T, B = logp.shape
        flat_next = S[1:].reshape(T * B, -1)
        rewards = self.reward_model(flat_next).reshape(T, B)  # r_t = r(s_{t+1})
        next_values = self.critic_target(flat_next).reshape(T, B)  # V'(s_{t+1})
        v_lambda = lambda_returns(rewards, next_values, cfg.gamma, cfg.lam)
        values = self.critic(S[:-1].detach().reshape(T * B, -1)).reshape(T, B)
        critic_loss = 0.5 * (values - v_lambda.detach()).square().sum(0).mean()
        actor_loss = -(v_lambda - cfg.entropy_weight * logp).sum(0).mean()
        return critic_loss, actor_loss

    def behaviour_step(self, s0: torch.Tensor, eps: torch.Tensor):
        fa, fc = self.flat["actor"], self.flat["critic"]
        critic_loss, actor_loss = self.behaviour_losses(s0, eps)
        fa.zero_grad()
        fc.zero_grad()
        (critic_loss + actor_loss).backward()
        n_act = fa.clip_grad_norm_(self.cfg.grad_clip)
        n_cri = fc.clip_grad_norm_(self.cfg.grad_clip)
        ok = _params_finite(n_act + n_cri + actor_loss.detach() + critic_loss.detach())
        if ok:
            lean_adamw_step(self.behaviour_opt) if self._lean_opt else self.behaviour_opt.step()
            self.critic_updates += 1
            if self.critic_updates % self.cfg.target_update_every == 0:
                with torch.no_grad():
                    torch._foreach_copy_(list(self.critic_target.parameters()), list(self.critic.parameters()))
        return critic_loss.detach(), actor_loss.detach(), ok

    def learn_behaviour(self, n_batches: int | None = None, chunk: int = 100) -> dict:
        cfg = self.cfg
        N = cfg.behaviour_batches if n_batches is None else n_batches
        # Only the actor and critic learn here; no gradient is even computed for the others.
        self.dynamics.requires_grad_(False)
        self.reward_model.requires_grad_(False)
        losses = torch.zeros(max(N, 1), 2, dtype=self.dtype)
        ok_mask = torch.zeros(max(N, 1), dtype=torch.bool)
        skipped = 0
        B, T, m = cfg.behaviour_batch_size, cfg.horizon, self.action_dim
        try:
            for start in range(0, N, chunk):
                k = min(chunk, N - start)
                idx = self.replay.sample_indices(k, B, self.gen)
                S0 = self.replay.obs[idx]
                EPS = torch.randn(k, T, B, m, generator=self.gen, dtype=self.dtype)
                for i in range(k):
                    try:
                        cl, al, ok = self.behaviour_step(S0[i], EPS[i])
                    except (RuntimeError, FloatingPointError):  # e.g. a singular LNN mass matrix
                        cl = al = torch.tensor(float("nan"))
                        ok = False
                    losses[start + i, 0], losses[start + i, 1] = cl, al
                    ok_mask[start + i] = ok
                    skipped += not ok
                if self.on_batches:
                    self.on_batches(k)
        finally:
            self.dynamics.requires_grad_(True)
            self.reward_model.requires_grad_(True)
        self.skipped_behaviour_total += skipped
        good = losses[:N][ok_mask[:N]]
        mean = good.mean(0) if len(good) else torch.full((2,), float("nan"))
        return {"critic_loss": float(mean[0]), "actor_loss": float(mean[1]), "skipped_behaviour_batches": skipped}

    # -- evaluation of the models ------------------------------------------------------
    def _predict(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Next observations of many transitions.  A torch.compile'd model is fed fixed-size
        chunks (the last one padded) so that the growing held-out set does not trigger a
        recompilation, minutes each, after every episode."""
        if not getattr(self.dynamics, "compile", False):
            return self.dynamics(obs, action).detach()
        B, n = self.cfg.model_batch_size, len(obs)
        pad = (-n) % B
        if pad:
            obs = torch.cat([obs, obs[:1].expand(pad, -1)])
            action = torch.cat([action, action[:1].expand(pad, -1)])
        return torch.cat([self.dynamics(o, a).detach() for o, a in zip(obs.split(B), action.split(B))])[:n]

    def heldout_errors(self) -> dict:
        """Mean L1 errors of the dynamics and reward models on the held-out transitions."""
        if len(self.heldout) == 0:
            return {"heldout_dynamics_error": float("nan"), "heldout_reward_error": float("nan")}
        h, n = self.heldout, self.heldout.size
        with torch.enable_grad():  # the LNN differentiates internally, even when evaluated
            pred = self._predict(h.obs[:n], h.action[:n])
        with torch.no_grad():
            r = self.reward_model(h.next_obs[:n])
        return {"heldout_dynamics_error": float((pred - h.next_obs[:n]).abs().mean()),
                "heldout_reward_error": float((r - h.reward[:n]).abs().mean())}

    # -- one learning episode ----------------------------------------------------------
    def train_episode(self) -> dict:
        t0 = time.perf_counter()
        cfg = self.cfg
        m = self.learn_model()
        t1 = time.perf_counter()
        b = self.learn_behaviour()
        t2 = time.perf_counter()
        ep_return, _ = self.run_episode("explore", _seed_for(cfg.seed, 1, self.episode))
        evals = [self.run_episode("eval", _seed_for(cfg.seed, 2, self.episode * 1000 + k))[0]
                 for k in range(cfg.eval_episodes)]
        t3 = time.perf_counter()
        held = self.heldout_errors()
        self.episode += 1
        self.wall_time += time.perf_counter() - t0
        return {"episode": self.episode, "env_steps": self.env_steps,
                "eval_return": float(np.mean(evals)) if evals else float("nan"),
                "episode_return": ep_return, **m, **b, **held,
                "critic_updates": self.critic_updates,
                "model_time": t1 - t0, "behaviour_time": t2 - t1, "env_time": t3 - t2,
                "wall_time": self.wall_time}

    # -- checkpoints -------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "format": CHECKPOINT_FORMAT, "kind": "mbrl", "config": self.cfg.to_dict(),
            "urdf": str(self.system.path),
            "dynamics": self.dynamics.state_dict(), "reward_model": self.reward_model.state_dict(),
            "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "model_opt": self.model_opt.state_dict(), "behaviour_opt": self.behaviour_opt.state_dict(),
            "replay": self.replay.state_dict(), "heldout": self.heldout.state_dict(),
            "rng": {"torch_generator": self.gen.get_state(), "torch_global": torch.get_rng_state(),
                    "numpy_global": _numpy_global_state()},
            "counters": {"episode": self.episode, "env_steps": self.env_steps,
                         "transitions_seen": self.transitions_seen, "critic_updates": self.critic_updates,
                         "skipped_model_total": self.skipped_model_total,
                         "skipped_behaviour_total": self.skipped_behaviour_total,
                         "wall_time": self.wall_time},
        }

    def load_state_dict(self, ck: dict, networks_only: bool = False) -> None:
        self.dynamics.load_state_dict(ck["dynamics"])
        self.reward_model.load_state_dict(ck["reward_model"])
        self.actor.load_state_dict(ck["actor"])
        self.critic.load_state_dict(ck["critic"])
        self.critic_target.load_state_dict(ck["critic_target"])
        self.replay.load_state_dict(ck["replay"])
        self.heldout.load_state_dict(ck["heldout"])
        if networks_only:
            return
        self.model_opt.load_state_dict(ck["model_opt"])
        self.behaviour_opt.load_state_dict(ck["behaviour_opt"])
        self.gen.set_state(ck["rng"]["torch_generator"])
        torch.set_rng_state(ck["rng"]["torch_global"])
        _set_numpy_global_state(ck["rng"]["numpy_global"])
        c = ck["counters"]
        self.episode, self.env_steps = int(c["episode"]), int(c["env_steps"])
        self.transitions_seen, self.critic_updates = int(c["transitions_seen"]), int(c["critic_updates"])
        self.skipped_model_total = int(c["skipped_model_total"])
        self.skipped_behaviour_total = int(c["skipped_behaviour_total"])
        self.wall_time = float(c["wall_time"])


def _numpy_global_state() -> dict:
    """numpy's legacy global RNG state as plain lists (physmbrl does not use it; saved anyway)."""
    name, keys, pos, has_gauss, cached = np.random.get_state()
    return {"keys": torch.as_tensor(keys.astype(np.int64)), "pos": int(pos), "has_gauss": int(has_gauss),
            "cached": float(cached)}


def _set_numpy_global_state(d: dict) -> None:
    np.random.set_state(("MT19937", d["keys"].numpy().astype(np.uint32), d["pos"], d["has_gauss"], d["cached"]))


# ----------------------------------------------------------------------------------------
# Training loop
# ----------------------------------------------------------------------------------------
def train(config: MBRLConfig | None, out: str | Path, resume: bool = False, progress: bool = True,
          stop_after: int | None = None, episodes: int | None = None, threads: int | None = None) -> "MBRLAgent":
    """Run (or continue, with ``resume``) a training run in the run directory ``out``.

    With ``resume`` the configuration stored in the checkpoint is used (``config`` is ignored),
    except ``episodes`` and ``threads`` when given.  ``stop_after`` ends this call after that
    many learning episodes (tests use it as a 'kill').
    """
    from tqdm import tqdm

    from ..runlog import RunDir

    run = RunDir(out)
    if resume:
        ck = run.load_checkpoint()
        if ck is None:
            raise FileNotFoundError(f"--resume {out}: no checkpoint {run.checkpoint_path} to resume from")
        config = MBRLConfig.from_dict(ck["config"])
        if episodes is not None:
            config.episodes = int(episodes)
        if threads is not None:
            config.threads = int(threads)
        torch.set_num_threads(int(config.threads))
        agent = MBRLAgent(config)
        agent.load_state_dict(ck)
        run.truncate_metrics(agent.episode)
    else:
        torch.set_num_threads(int(config.threads))
        if run.checkpoint_path.exists() or (run.path / "metrics.csv").exists():
            raise FileExistsError(f"{out} already holds a run; continue it with --resume {out} "
                                  f"or choose another --out")
        agent = MBRLAgent(config)
        run.write_config({"algorithm": "mbrl", **config.to_dict()})
        t0 = time.perf_counter()
        returns = agent.collect_random()
        agent.wall_time += time.perf_counter() - t0
        run.save_checkpoint(agent.state_dict())
        if progress:
            tqdm.write(f"{config.random_episodes} random episodes: mean return {np.mean(returns):.1f}")

    import sys
    tty = sys.stderr.isatty()
    bar = tqdm(total=config.episodes, initial=agent.episode, desc=f"mbrl-{config.model} {agent.system.name}",
               unit="ep", disable=not progress, dynamic_ncols=True)
    # Inner bar over the N1 + N2 batches of the current episode (interactive terminals only).
    inner = tqdm(total=config.model_batches + config.behaviour_batches, desc="  batches", unit="batch",
                 leave=False, disable=not (progress and tty), dynamic_ncols=True)
    agent.on_batches = inner.update
    done_now = 0
    try:
        while agent.episode < config.episodes:
            inner.reset()
            row = agent.train_episode()
            run.log(row)
            run.save_checkpoint(agent.state_dict())
            bar.update(1)
            bar.set_postfix(ret=f"{row['episode_return']:.1f}", eval=f"{row['eval_return']:.1f}",
                            dyn=f"{row['dynamics_loss']:.2e}", rew=f"{row['reward_loss']:.2e}",
                            actor=f"{row['actor_loss']:.2f}", critic=f"{row['critic_loss']:.2f}",
                            skip=row["skipped_behaviour_batches"] + row["skipped_model_batches"])
            if not tty and progress:
                tqdm.write(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
            done_now += 1
            if stop_after is not None and done_now >= stop_after:
                break
        else:
            run.mark_done()
    finally:
        agent.on_batches = None
        inner.close()
        bar.close()
        run.close()
    return agent


# ----------------------------------------------------------------------------------------
# Loaders for eval and analysis
# ----------------------------------------------------------------------------------------
def _load_checkpoint_file(path: str | Path) -> dict:
    p = Path(path)
    if p.is_dir():
        p = p / "checkpoint.pt"
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint not found: {p}")
    try:
        ck = torch.load(p, weights_only=True, map_location="cpu")
    except Exception as err:  # noqa: BLE001 - corrupt or foreign file
        raise ValueError(f"{p} is not a readable physmbrl checkpoint: {err}") from None
    if not isinstance(ck, dict) or ck.get("kind") != "mbrl":
        raise ValueError(f"{p} is not an MBRL checkpoint (written by `physmbrl train`)")
    return ck


@dataclass
class LoadedRun:
    """A trained run, for evaluation and analysis (see :func:`load_run`)."""

    config: MBRLConfig
    system: object
    task: object
    dynamics: nn.Module
    reward_model: nn.Module
    actor: Actor
    critic: Critic
    policy: DeterministicPolicy
    replay: dict = field(default_factory=dict)
    heldout: dict = field(default_factory=dict)
    counters: dict = field(default_factory=dict)
    agent: "MBRLAgent | None" = None


def load_run(run_dir_or_checkpoint: str | Path, system=None) -> LoadedRun:
    """Rebuild a run's networks and data from its checkpoint.

    ``.dynamics(obs, action)`` and ``.reward_model(next_obs)`` are the learned models,
    ``.actor`` the stochastic actor, ``.policy`` the deterministic policy, ``.replay`` the
    replay buffer as numpy arrays (oldest first; keys obs, action, reward, next_obs).
    """
    ck = _load_checkpoint_file(run_dir_or_checkpoint)
    cfg = MBRLConfig.from_dict(ck["config"])
    if system is None:
        from ..env import load_system
        urdf = Path(ck.get("urdf", cfg.urdf))
        system = load_system(urdf if urdf.is_file() else cfg.urdf)
    with torch.random.fork_rng(devices=[]):  # building the agent seeds torch; keep the caller's RNG
        agent = MBRLAgent(cfg, system=system)
    agent.load_state_dict(ck, networks_only=True)
    for mod in (agent.dynamics, agent.reward_model, agent.actor, agent.critic):
        mod.eval()
    to_np = lambda rb: {k: v.numpy() for k, v in rb.in_order().items()}  # noqa: E731
    return LoadedRun(cfg, agent.system, agent.task, agent.dynamics, agent.reward_model, agent.actor,
                     agent.critic, DeterministicPolicy(agent.actor), to_np(agent.replay), to_np(agent.heldout),
                     dict(ck["counters"]), agent)


def load_policy(checkpoint_path: str | Path):
    """(system, policy): policy maps obs (B, obs_dim) -> deterministic action (B, m), differentiably."""
    run = load_run(checkpoint_path)
    return run.system, run.policy


def evaluate(run: LoadedRun, episodes: int = 10, seed: int = 12345) -> list[float]:
    """Returns of the deterministic policy over ``episodes`` episodes (env seeds from ``seed``)."""
    agent = run.agent
    return [agent.run_episode("eval", _seed_for(seed, 3, k))[0] for k in range(episodes)]
