"""The training loop, evaluation and the loaders of trained runs.

``train`` runs (or resumes) a run directory: K random episodes, then per learning episode
the agent's model and behaviour learning and one environment episode, a metrics row and an
atomic checkpoint; ``load_run`` rebuilds a trained run for evaluation and analysis.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ...runs.checkpoint import CHECKPOINT
from .agent import MBRLAgent, seed_for
from .config import CHECKPOINT_FORMAT, MBRLConfig
from .networks import Actor, Critic, DeterministicPolicy


def imagined_value_warning(row: dict, config: MBRLConfig, episode: int) -> str | None:
    """A warning when an episode's imagined returns exceed any true one, else None.

    The actor loss is minus the λ-returns summed over the horizon T (plus a small entropy
    term), so -actor_loss / T estimates the mean imagined return.  No true discounted return
    exceeds REWARD_MAX / (1 - γ) (100 at γ = 0.99).  Well above that, the actor is climbing the
    learned models' extrapolation, not the task: model exploitation.  It shows long before
    anything turns NaN, so no batch is skipped for it.
    """
    from ...tasks import REWARD_MAX

    loss = row.get("actor_loss")
    if not isinstance(loss, (int, float)) or not math.isfinite(loss) or config.gamma >= 1:
        return None
    bound = REWARD_MAX / (1.0 - config.gamma)
    imagined = -loss / config.horizon
    if imagined <= 2.0 * bound:
        return None
    return (f"physmbrl: episode {episode}: the imagined returns average {imagined:.3g}, above any true "
            f"return ({bound:g}: rewards <= {REWARD_MAX:g}, gamma {config.gamma:g}); the policy is exploiting "
            f"the learned models' errors (critic loss {row.get('critic_loss', float('nan')):.3g}, held-out "
            f"dynamics error {row.get('heldout_dynamics_error', float('nan')):.3g}). Early in training this is often "
            f"transient; a run in which it persists may not recover. Said once per run process.")


def rk2_miss_warning(row: dict, dt: float, episode: int, share: float = 0.01) -> str | None:
    """A warning when more than ``share`` of an exploration episode's transitions lie where an
    RK2 step at ``dt`` cannot follow the true dynamics (``rk2_miss_share``), else None.

    On the acrobot at dt = 0.01 s that is a link spinning at ~60 rad/s and faster.  A Lagrangian model
    integrates with RK2, so it cannot fit those transitions without learning wrong dynamics; they raise
    its held-out error while they are in the held-out set; imagined rollouts from them
    diverge.  A DNN is not bound by RK2 but has little data there."""
    miss, speed = row.get("rk2_miss_share"), row.get("max_speed")
    if not isinstance(miss, (int, float)) or not math.isfinite(miss) or miss <= share:
        return None
    return (f"physmbrl: episode {episode}: {100 * miss:.0f} % of the exploration episode's transitions (speeds up "
            f"to {speed:.3g}) lie where one RK2 step of the exact dynamics at dt = {dt:g} s cannot follow the "
            f"environment's RK4 step: an RK2 model (lnn, dlnn) cannot fit them without learning wrong dynamics, "
            f"and they raise the held-out dynamics error while they are in the held-out set. A policy that spins "
            f"the links is the usual cause; see rk2_miss_share and max_speed in metrics.csv. Said once per run "
            f"process.")


def skipped_batches_warning(row: dict, config: MBRLConfig, episode: int) -> str | None:
    """A warning when an episode skipped behaviour batches (a non-finite loss or gradient), else
    None.  Without ``--bounded-speeds`` it names that option: the usual cause is an imagined
    rollout that runs away from a fast replay state (docs/robustness.md), which the option
    stops by keeping imagined speeds within the replay's."""
    n = row.get("skipped_behaviour_batches")
    if not isinstance(n, (int, float)) or not math.isfinite(n) or n <= 0:
        return None
    msg = (f"physmbrl: episode {episode}: {n:.0f} of {config.behaviour_batches} behaviour batches were skipped "
           f"(a non-finite loss or gradient; critic loss {row.get('critic_loss', float('nan')):.3g}).")
    if not config.bounded_speeds:
        msg += (" An imagined rollout that runs away from a fast state in the replay is the usual cause; "
                "train --bounded-speeds keeps imagined speeds within the replay's (it is off by default: the "
                "paper's algorithm).")
    return msg + " Said once per run process."


def train(config: MBRLConfig | None, out: str | Path, resume: bool = False, progress: bool = True,
          stop_after: int | None = None, episodes: int | None = None, threads: int | None = None,
          system=None, device: str | None = None, resume_check=None) -> "MBRLAgent":
    """Run (or continue, with ``resume``) a training run in the run directory ``out``.

    With ``resume`` the configuration stored in the checkpoint is used (``config`` is ignored),
    except ``episodes``, ``threads`` and ``device`` (resolved: "cpu" or "cuda") when given; a
    changed device chooses the backend again as ``"auto"`` does (native on the CPU, torch on a
    GPU).  ``stop_after`` ends this call after that many learning episodes (tests use it as a 'kill').  ``system``: the system of a new run,
    already loaded from ``config.urdf`` at ``config.dt`` (else it is loaded here; loading it
    once warns once about what its URDF says that the simulator ignores).  ``resume_check``:
    called with the checkpoint a resume reads (once, as the run's writer) before anything
    changes; it raises to refuse the resume (``physmbrl train --resume`` checks its options).
    Torch's intra-op threads are set here, from the run's ``threads`` (a resume's is only
    known once its checkpoint is read).

    A new run refuses a directory that holds a run or a run's file names
    (:func:`~physmbrl.runs.directory.check_new_run_dir`) before writing anything.  Whatever happens,
    the lock is released and ``LOCK`` removed; a new run that fails (or is interrupted) before
    its first checkpoint removes what it wrote, so that it can simply be started again.
    """
    from ...runs.directory import RunDir, check_new_run_dir

    out = Path(out)
    if not resume:
        check_new_run_dir(out)
    created = not out.exists()
    run = RunDir(out).acquire()  # the only writer, until this call returns
    if not resume:
        try:
            check_new_run_dir(out, writer=True)  # again, as the only writer: nothing appeared in between
        except BaseException:
            run.release()
            raise
    try:
        return _train_locked(run, config, resume, progress, stop_after, episodes, threads, system, device,
                             resume_check)
    except BaseException:
        if not resume and not run.checkpoint_path.exists():
            _remove_unstarted(run)
        raise
    finally:
        run.release()
        if not resume and created and out.is_dir() and not any(out.iterdir()):
            out.rmdir()


def _remove_unstarted(run) -> None:
    """Remove the files a new run wrote before it failed ahead of its first checkpoint (it
    checked at the start that the directory held none of them)."""
    import shutil

    from ...runs.directory import RUN_FILES
    run.close()
    for name in RUN_FILES:
        f = run.path / name
        if f.is_dir():
            shutil.rmtree(f, ignore_errors=True)
        else:
            f.unlink(missing_ok=True)


def _diverged(agent, err, where: str, training: bool = True):
    """The one-line error of a simulation of the true system that became non-finite: the step,
    the episode and what to change (a smaller --dt), instead of the state arrays.  Not
    ``training`` (evaluating a trained run): its dt is the run's, so the advice is a new run."""
    from ...physics.sim import divergence_advice
    from ...errors import SimulationError

    env, dt = agent.env, agent.system.dt
    step = getattr(env, "_t", -1) + 1
    q = getattr(env, "_q", None)
    try:
        advice = divergence_advice(agent.system, q, dt, env.sim.integrator, env.sim.coulomb_smoothing)
    except Exception:  # noqa: BLE001 - advice from a state that is itself bad: the plain one
        advice = f"try a smaller --dt than {dt:g}"
    if not training:
        return SimulationError(f"{agent.system.name}: the simulation diverged (became non-finite) at step {step} "
                               f"of {where} at the run's dt = {dt:g} s: the policy drives the system where the "
                               f"integrator cannot follow it at this step; a run trained with a smaller "
                               f"`physmbrl train --dt` (e.g. {dt / 4:g}) avoids it")
    return SimulationError(f"{agent.system.name}: the simulation diverged (became non-finite) at step {step} of "
                           f"{where} at dt = {dt:g} s; {advice} (e.g. --dt {dt / 4:g}) or check the URDF's "
                           f"masses and inertias")


def _train_locked(run, config, resume, progress, stop_after, episodes, threads, system=None,
                  device=None, resume_check=None) -> "MBRLAgent":
    from tqdm import tqdm

    from ...errors import SimulationError
    from ...runs.provenance import run_urdf
    from ...runs.record import RunRecord
    from ...physics.system import load_system

    out = run.path
    if resume:
        ck = _read_checkpoint(run.checkpoint_path, resume=True)
        if resume_check is not None:
            resume_check(ck)
        config = MBRLConfig.from_dict(ck["config"])
        if episodes is not None:
            config.episodes = int(episodes)
        if threads is not None:
            config.threads = int(threads)
        if device is not None and device != config.device:  # where it runs is not what it is
            config.device, config.backend = device, "auto"
    torch.set_num_threads(int(config.threads))  # the one place a training run sets them
    if resume:
        # the system the run was trained on, even if its URDF file changed since
        system = load_system(run_urdf(out, ck.get("urdf", config.urdf), ck.get("urdf_sha256"), ck.get("urdf_text")),
                             dt=config.dt)
        agent = MBRLAgent(config, system=system)
        if "urdf_sha256" in ck:
            agent.urdf_provenance = {k: ck[k] for k in ("urdf", "urdf_sha256", "urdf_text")}
        agent.load_state_dict(ck)
        run.truncate_metrics(agent.episode)
        if agent.episode < config.episodes:  # extended beyond the budget it finished: not done while it trains
            run.clear_done()
    else:
        agent = MBRLAgent(config, system=system)
        if config.dt is None:  # the run records the time step it uses (the system's default)
            config.dt = float(agent.system.dt)
        prov = run.store_urdf(agent.system.path)
        run.write_record(RunRecord(f"mbrl-{config.model}", urdf=config.urdf, seed=config.seed,
                                   dtype=config.dtype, hyperparameters=config.to_dict(),
                                   extra={"urdf_sha256": prov["urdf_sha256"]}))
        t0 = time.perf_counter()
        try:
            returns = agent.collect_random()
        except SimulationError as err:
            k = agent.env_steps // config.episode_length + 1  # the random episodes stored so far, + 1
            raise _diverged(agent, err, f"random episode {k} of {config.random_episodes}") from None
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
    warned = warned_rk2 = warned_skip = False
    try:
        while agent.episode < config.episodes:
            inner.reset()
            try:
                row = agent.train_episode()
            except SimulationError as err:
                raise _diverged(agent, err, f"learning episode {agent.episode + 1}") from None
            run.log(row)
            run.save_checkpoint(agent.state_dict())
            bar.update(1)
            bar.set_postfix(ret=f"{row['episode_return']:.1f}", eval=f"{row['eval_return']:.1f}",
                            dyn=f"{row['dynamics_loss']:.2e}", rew=f"{row['reward_loss']:.2e}",
                            actor=f"{row['actor_loss']:.2f}", critic=f"{row['critic_loss']:.2f}",
                            skip=row["skipped_behaviour_batches"] + row["skipped_model_batches"])
            if not tty and progress:
                tqdm.write(" ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
            if not warned and (msg := imagined_value_warning(row, config, agent.episode)):
                tqdm.write(msg, file=sys.stderr)
                warned = True
            if not warned_rk2 and (msg := rk2_miss_warning(row, agent.system.dt, agent.episode)):
                tqdm.write(msg, file=sys.stderr)
                warned_rk2 = True
            if not warned_skip and (msg := skipped_batches_warning(row, config, agent.episode)):
                tqdm.write(msg, file=sys.stderr)
                warned_skip = True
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


def _load_checkpoint_file(path: str | Path) -> dict:
    p = Path(path)
    if p.is_dir():
        p = p / "checkpoint.pt"
    return _read_checkpoint(p)


def _read_checkpoint(p: Path, resume: bool = False) -> dict:
    """An MBRL checkpoint, checked: readable (weights_only, never unpickling code), written by
    ``physmbrl train`` and in the format this version reads; else one line saying which."""
    import zipfile

    prefix = f"--resume {p.parent}: " if resume else ""
    if not p.is_file():
        raise FileNotFoundError(f"--resume {p.parent}: no checkpoint {p} to resume from" if resume
                                else f"checkpoint not found: {p}")
    try:
        ck = torch.load(p, weights_only=True, map_location="cpu")
    except Exception as err:  # noqa: BLE001 - corrupt, truncated or foreign file
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        if not zipfile.is_zipfile(p):  # torch.save's format is a zip archive: this is another file
            first = f"not a torch checkpoint; give a run directory or its {CHECKPOINT}"
        elif "weights_only" in first or "Weights only load failed" in first:
            first = "it holds objects other than tensors and plain data"
        raise ValueError(f"{prefix}{p} is not a readable physmbrl checkpoint ({first})") from None
    return _checked(ck, p, prefix)


def _checked(ck, p: Path, prefix: str = "") -> dict:
    """``ck`` (read from ``p``) if it is an MBRL checkpoint in the format this version reads."""
    if not isinstance(ck, dict) or ck.get("kind") != "mbrl":
        from ...runs.record import UNKNOWN, method_of, sac_run_note
        method = method_of(p.parent)
        hint = (f" (it is {sac_run_note(p.parent)})" if method == "sac" else
                "" if method == UNKNOWN else f" (it is a {method} run)")
        raise ValueError(f"{prefix}{p} is not an MBRL checkpoint written by `physmbrl train`{hint}")
    if ck.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{p} has checkpoint format {ck.get('format')!r}; this physmbrl reads format "
                         f"{CHECKPOINT_FORMAT} (written by a different physmbrl version)")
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


def load_run(run_dir_or_checkpoint: str | Path, system=None, checkpoint: dict | None = None) -> LoadedRun:
    """Rebuild a run's networks and data from its checkpoint.

    ``.dynamics(obs, action)`` and ``.reward_model(next_obs)`` are the learned models,
    ``.actor`` the stochastic actor, ``.policy`` the deterministic policy, ``.replay`` the
    replay buffer as numpy arrays (oldest first; keys obs, action, reward, next_obs).
    ``checkpoint``: its contents where the caller read them already (checked here, not read
    again).
    """
    where = _checkpoint_path(run_dir_or_checkpoint)
    ck = _load_checkpoint_file(run_dir_or_checkpoint) if checkpoint is None else _checked(checkpoint, where)
    with _contents_checked(where):
        cfg = MBRLConfig.from_dict(ck["config"]).on_the_cpu()
        cfg.validate()
    if system is None:
        from ...runs.provenance import run_urdf
        from ...physics.system import load_system
        p = Path(run_dir_or_checkpoint)
        run_dir = p if p.is_dir() else p.parent
        urdf = ck.get("urdf", cfg.urdf)
        if "urdf_sha256" not in ck and not Path(urdf).is_file():  # runs from before provenance
            urdf = cfg.urdf
        system = load_system(run_urdf(run_dir, urdf, ck.get("urdf_sha256"), ck.get("urdf_text")), dt=cfg.dt)
    with _contents_checked(where):
        with torch.random.fork_rng(devices=[]):  # building the agent seeds torch; keep the caller's RNG
            agent = MBRLAgent(cfg, system=system)
        agent.load_state_dict(ck, networks_only=True)
        counters = {k: int(ck["counters"][k]) for k in ("episode", "env_steps")}
        counters = {**dict(ck["counters"]), **counters}
        for name in ("dynamics", "reward_model", "actor", "critic"):
            if not all(bool(torch.isfinite(t).all()) for t in getattr(agent, name).state_dict().values()):
                raise ValueError(f"its {name} holds non-finite weights")
    for mod in (agent.dynamics, agent.reward_model, agent.actor, agent.critic):
        mod.eval()
    to_np = lambda rb: {k: v.numpy() for k, v in rb.in_order().items()}  # noqa: E731
    return LoadedRun(cfg, agent.system, agent.task, agent.dynamics, agent.reward_model, agent.actor,
                     agent.critic, DeterministicPolicy(agent.actor), to_np(agent.replay), to_np(agent.heldout),
                     counters, agent)


def _checkpoint_path(run_dir_or_checkpoint) -> Path:
    p = Path(run_dir_or_checkpoint)
    return p / CHECKPOINT if p.is_dir() else p


class _contents_checked:
    """Turn what a checkpoint whose contents do not fit (a damaged or hand-edited file that
    torch still reads: a missing key, a wrong type or shape, an impossible value) raises while a
    run is rebuilt from it into one ValueError line naming the file.  Errors of the system
    (PhysmbrlError: the URDF) pass unchanged."""

    def __init__(self, path: Path):
        self.path = path

    def __enter__(self):
        return self

    def __exit__(self, kind, err, tb):
        from ...errors import PhysmbrlError
        if err is None or isinstance(err, PhysmbrlError) or not isinstance(
                err, (KeyError, TypeError, ValueError, RuntimeError, AttributeError, IndexError, OverflowError)):
            return False
        first = (str(err).strip().splitlines() or [type(err).__name__])[0]
        if isinstance(err, KeyError):
            first = f"no {err} entry"
        raise ValueError(f"{self.path}: the checkpoint's contents are not those of a `physmbrl train` run "
                         f"({first}); it cannot be used") from None


def evaluate(run: LoadedRun, episodes: int = 10, seed: int = 12345) -> list[float]:
    """Returns of the deterministic policy over ``episodes`` episodes (env seeds from ``seed``)."""
    from ...errors import SimulationError

    agent = run.agent
    returns = []
    for k in range(episodes):
        try:
            returns.append(agent.run_episode("eval", seed_for(seed, 3, k))[0])
        except SimulationError as err:
            raise _diverged(agent, err, f"evaluation episode {k + 1} of {episodes}", training=False) from None
        except FloatingPointError as err:  # finite weights whose outputs overflow
            raise ValueError(f"the policy cannot be evaluated: {err} of evaluation episode {k + 1}") from None
    return returns
