"""gymnasium environments over a System and its SwingUpTask.

``PhysmbrlEnv`` is a plain ``gymnasium.Env``; ``PhysmbrlVectorEnv`` steps many copies at once
with the batched simulator (all copies share the fixed episode length, so they reset
together).  Observations, rewards and actions are those of :mod:`physmbrl.tasks` (see
README.md, Systems).

Importing this module registers every bundled system with gymnasium (:func:`gym_ids`), so
``gymnasium.make("physmbrl/Acrobot-v0")`` works after ``import physmbrl.env``, and
``gymnasium.make("physmbrl.env:physmbrl/Acrobot-v0")`` works with no import at all (gymnasium
>= 1.0 has no plugin entry points; a ``module:`` prefix is how it loads a registering module).
``render_mode="rgb_array"`` draws the links in 2-D (numpy only: no display, no GPU).
"""

from __future__ import annotations

import operator
from pathlib import Path

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import paper
from .errors import ShapeError
from .physics.sim import Simulator
from .physics.system import System, bundled_systems, load_system
from .tasks import SwingUpTask

BACKENDS = ("auto", "casadi", "pinocchio")
RESET_OPTIONS = ("q", "v")  # PhysmbrlEnv.reset(options=...): start from q (and v, default 0)
RENDER_MODES = ["rgb_array"]


class PhysmbrlEnv(gym.Env):
    """Swing-up of any URDF system.  ``info`` carries q, v, tau, the actuators' work and energy."""

    # render_fps is the system's: 1 / dt, set per instance (this is the class's default).
    metadata = {"render_modes": RENDER_MODES, "render_fps": 50}

    def __init__(self, system: System | str | Path, task: SwingUpTask | None = None,
                 integrator: str = "rk4", dt: float | None = None, render_mode: str | None = None):
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode must be None or one of {RENDER_MODES}, got {render_mode!r}")
        self.system = load_system(system)
        self.task = task or SwingUpTask(self.system)
        self.sim = Simulator(self.system, dt=dt, integrator=integrator)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.sim.dt}
        self._renderer = None
        s = self.system
        self.action_space = spaces.Box(-1.0, 1.0, (s.n_actuators,), dtype=np.float32)
        self.observation_space = spaces.Box(-np.inf, np.inf, (self.task.obs_dim,), dtype=np.float64)
        self._B = s.actuation_matrix
        self._q = self._v = None
        self._t = 0

    @property
    def state(self) -> tuple[np.ndarray, np.ndarray]:
        if self._q is None:
            raise RuntimeError("call reset() (or set_state()) before reading state")
        return self._q.copy(), self._v.copy()

    def set_state(self, q, v) -> np.ndarray:
        """Put the environment in state (q, v), each of shape (n,) and finite; returns the observation."""
        q, v = self._check_state(q, "q"), self._check_state(v, "v")
        self._q = self.system.wrap(q)
        self._v = v.copy()
        return self.task.observation(self._q, self._v)

    def _check_state(self, x, what: str) -> np.ndarray:
        s = self.system
        x = s.check_q(x, what, single=True)  # ShapeError unless (n,)
        if not np.isfinite(x).all():
            raise ValueError(f"{s.name}: {what} contains NaN or inf: {x}")
        return x

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        unknown = sorted(set(options or ()) - set(RESET_OPTIONS), key=str)
        if unknown:
            raise ValueError(f"{self.system.name}: unknown reset option(s) {unknown}; "
                             f"the options are {list(RESET_OPTIONS)}")
        if options and "v" in options and "q" not in options:
            raise ValueError(f"{self.system.name}: reset option 'v' needs 'q' (the state to start from)")
        if options and "q" in options:
            obs = self.set_state(options["q"], options.get("v", np.zeros(self.system.n)))
        else:
            self._q, self._v = self.task.initial_state(self.np_random)
            obs = self.task.observation(self._q, self._v)
        self._t = 0
        return obs, {}

    def step(self, action):
        if self._q is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=float)
        if a.shape != (self.system.n_actuators,):
            raise ShapeError(f"{self.system.name}: action must have shape ({self.system.n_actuators},) "
                             f"for actuators {[self.system.joints[i].name for i in self.system.actuated_idx]}, "
                             f"got {a.shape}")
        if not np.isfinite(a).all():
            raise ValueError(f"{self.system.name}: action contains NaN or inf: {a}")
        tau = self._B @ np.minimum(np.maximum(a, -1.0), 1.0)
        res = self.sim.step(self._q, self._v, tau)
        self._q, self._v = res.q, res.v
        self._t += 1
        obs, reward = self.task.observation_and_reward(res.q, res.v)
        truncated = self._t >= self.task.episode_length
        return obs, reward, False, truncated, {"tau": tau, "work": res.work}

    def render(self):
        """The current state drawn in 2-D (HxWx3 uint8) with ``render_mode="rgb_array"``; None
        (as gymnasium's environments do) when the environment was made without a render mode."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render mode; make the environment with "
                            "render_mode='rgb_array'")
            return None
        if self._q is None:
            raise RuntimeError("call reset() before render()")
        if self._renderer is None:
            self._renderer = FrameRenderer(self.system, cart_limit=self.task.cart_limit)
        return self._renderer.frame(self._q)


class PhysmbrlVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` copies stepped together by the batched simulator.

    All copies start and end their episodes together (fixed length, no terminal states),
    so they reset in the same step: the observation returned with ``truncations`` true is
    already the first of the next episode, and the last one is in ``infos["final_obs"]``.
    """

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP}

    def __init__(self, system: System | str | Path, num_envs: int, task: SwingUpTask | None = None,
                 integrator: str = "rk4", threads: int | None = None, backend: str = "auto"):
        self.num_envs = _check_num_envs(num_envs)  # before loading or compiling anything
        self.system = load_system(system)
        self.task = task or SwingUpTask(self.system)
        self.sim = Simulator(self.system, integrator=integrator, threads=threads)
        s = self.system
        self.single_action_space = spaces.Box(-1.0, 1.0, (s.n_actuators,), dtype=np.float32)
        self.single_observation_space = spaces.Box(-np.inf, np.inf, (self.task.obs_dim,), dtype=np.float64)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.backend = self._choose_backend(backend, integrator)
        self._t = 0
        self._q = self._v = None

    def _choose_backend(self, backend: str, integrator: str) -> str:
        """``casadi``: the compiled CasADi step (ten times faster at batch 1024, compiled once
        and cached on disk); ``pinocchio``: ``abaInParallel``; ``auto``: casadi when a C
        compiler (or a cached library) is available, else pinocchio."""
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        self._compiled = None
        if backend == "pinocchio":
            return backend
        from .errors import CompilerNotFoundError
        from .physics.symbolic import compile_step
        try:
            self._compiled = compile_step(self.system, integrator, compile=True)
        except CompilerNotFoundError:
            if backend == "casadi":
                raise
            return "pinocchio"
        return "casadi"

    def _step_states(self, a_clipped: np.ndarray, tau: np.ndarray):
        if self._compiled is None:
            return self.sim.step_batch(self._q, self._v, tau)
        n = self.system.n
        s_next = self._compiled.step(np.concatenate([self._q, self._v], axis=1), a_clipped)
        return self.sim.finish_batch(self._q, tau, s_next[:, :n].copy(), s_next[:, n:].copy())

    def _reset_all(self):
        qs, vs = zip(*(self.task.initial_state(self.np_random) for _ in range(self.num_envs)))
        self._q, self._v = np.array(qs), np.array(vs)
        self._t = 0
        return self.task.observation(self._q, self._v)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if options:
            raise ValueError(f"{self.system.name}: PhysmbrlVectorEnv.reset takes no options, "
                             f"got {sorted(options, key=str)}")
        if seed is not None:
            self._np_random, self._np_random_seed = gym.utils.seeding.np_random(seed)
        return self._reset_all(), {}

    def step(self, actions):
        if self._q is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(actions, dtype=float)
        shape = (self.num_envs, self.system.n_actuators)
        if a.shape != shape:
            raise ShapeError(f"{self.system.name}: actions must have shape {shape}, got {a.shape}")
        if not np.isfinite(a).all():  # as PhysmbrlEnv.step: not left to become a non-finite state
            bad = np.flatnonzero(~np.isfinite(a).all(1))
            raise ValueError(f"{self.system.name}: {len(bad)} action(s) of the batch contain NaN or inf "
                             f"(first index {bad[0]}: {a[bad[0]]})")
        a = np.clip(a, -1.0, 1.0)
        res = self._step_states(a, a @ self.system.actuation_matrix.T)
        self._q, self._v = res.q, res.v
        self._t += 1
        obs = self.task.observation(res.q, res.v)
        rewards = self.task.reward(res.q, res.v)
        done = self._t >= self.task.episode_length
        truncs = np.full(self.num_envs, done)
        infos = {"work": res.work}
        if done:
            infos["final_obs"] = obs
            obs = self._reset_all()
        return obs, rewards, np.zeros(self.num_envs, bool), truncs, infos


def _check_num_envs(num_envs) -> int:
    """``num_envs`` as an int >= 1, else ValueError."""
    try:
        n = operator.index(num_envs)  # an integer (int, numpy integer), not a float or a string
    except TypeError:
        n = None
    if n is None or n < 1:
        raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
    return n


# -- rendering -----------------------------------------------------------------------------
BACKGROUND = (255, 255, 255)
LINK_COLOUR = (204, 85, 0)     # every link (orange)
JOINT_COLOUR = (40, 40, 40)    # pivots and the cart
RAIL_COLOUR = (150, 150, 150)  # the cart's rail (the line z = 0)


class FrameRenderer:
    """Draws a system's links in the x-z plane (the paper's systems move in it: joints about +y,
    links along +z, carts along +x) as an RGB array, with numpy alone.

    The view is fixed (so frames of one episode line up): the chain's reach around the base,
    widened by the rail's usable length (``cart_limit``) for a system with a prismatic joint.
    """

    def __init__(self, system: System, width: int = 480, height: int = 360, cart_limit: float = 2.0):
        self.system, self.width, self.height = system, width, height
        pts = system.link_positions(np.zeros(system.n))[:, [0, 2]]
        reach = float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()) or 1.0
        self.has_cart = any(j.kind == "prismatic" for j in system.joints)
        half_w = reach + (cart_limit if self.has_cart else 0.0)
        margin = 1.1
        self.scale = min(width / (2 * half_w * margin), height / (2 * reach * margin))  # pixels per metre
        self.link_px = max(2.0, 0.04 * reach * self.scale)  # half-width of a link, pixels
        rows, cols = np.mgrid[0:height, 0:width]
        self._xy = np.stack([cols + 0.5, rows + 0.5], axis=-1)  # pixel centres

    def to_pixels(self, xz) -> np.ndarray:
        """World (x, z) in metres to pixel (column, row): the base at the centre, z up."""
        xz = np.asarray(xz, float)
        return np.stack([self.width / 2 + xz[..., 0] * self.scale,
                         self.height / 2 - xz[..., 1] * self.scale], axis=-1)

    def frame(self, q) -> np.ndarray:
        img = np.empty((self.height, self.width, 3), np.uint8)
        img[:] = BACKGROUND
        pts = self.to_pixels(self.system.link_positions(q)[:, [0, 2]])
        if self.has_cart:
            img[int(round(self.height / 2)) - 1:int(round(self.height / 2)) + 1, :] = RAIL_COLOUR
        for a, b in zip(pts[:-1], pts[1:]):
            self._segment(img, a, b, self.link_px, LINK_COLOUR)
        for j, p in zip(self.system.joints, pts):
            if j.kind == "prismatic":  # the cart, centred on the pole's pivot
                w, h = 2.5 * self.link_px * 2, 1.5 * self.link_px * 2
                self._box(img, p, w, h, JOINT_COLOUR)
            else:
                self._segment(img, p, p, 1.6 * self.link_px, JOINT_COLOUR)  # the pivot
        return img

    def _segment(self, img, a, b, r, colour):
        """Pixels within ``r`` of the segment a-b (a disc when a == b)."""
        lo = np.floor(np.minimum(a, b) - r).astype(int).clip(0, [self.width, self.height])
        hi = np.ceil(np.maximum(a, b) + r).astype(int).clip(0, [self.width, self.height])
        if (hi <= lo).any():
            return
        xy = self._xy[lo[1]:hi[1], lo[0]:hi[0]]
        d = b - a
        t = np.clip(((xy - a) @ d) / max(float(d @ d), 1e-12), 0.0, 1.0)
        near = np.linalg.norm(xy - (a + t[..., None] * d), axis=-1) <= r
        img[lo[1]:hi[1], lo[0]:hi[0]][near] = colour

    def _box(self, img, c, w, h, colour):
        c0, r0 = int(round(c[0] - w / 2)), int(round(c[1] - h / 2))
        img[max(r0, 0):max(r0 + int(round(h)), 0), max(c0, 0):max(c0 + int(round(w)), 0)] = colour


# -- the gymnasium registry ------------------------------------------------------------------
def gym_id(name: str) -> str:
    """The gymnasium id of a bundled system: ``physmbrl/Acrobot-v0``, ``physmbrl/PendulumDamped-v0``."""
    return f"physmbrl/{''.join(part.capitalize() for part in name.split('_'))}-v0"


def gym_ids() -> dict[str, str]:
    """Every bundled system's gymnasium id, mapped to the system's name (the paper's seven
    first, in its order, then the damped variants)."""
    names = [*paper.SYSTEMS, *(n for n in bundled_systems() if n not in paper.SYSTEMS)]
    return {gym_id(name): name for name in names}


def register_paper_envs() -> None:
    """Register every bundled system with gymnasium (idempotent; done on import)."""
    for env_id, name in gym_ids().items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="physmbrl.env:PhysmbrlEnv",
                         kwargs={"system": name}, max_episode_steps=None)


register_paper_envs()
