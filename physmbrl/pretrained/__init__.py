"""Pretrained models: small, weights-only artifacts of trained runs, shipped with the package.

An artifact is one ``NAME.pt`` file in this folder, written by :func:`export` (``physmbrl
export RUN_DIR``) and read with ``torch.load(weights_only=True)``, so it can never run code.
It holds the networks (dynamics, reward, actor, critic) and none of what only training needs
(no replay buffer, no optimiser state, no RNG state), plus what a user needs to trust it: the
run's config and URDF with the URDF's sha256, the run's ``metrics.csv`` and the average return
measured with the policy when it was exported.

Every command that takes a run accepts ``pretrained:NAME``: :func:`resolve_run` turns it into
an ordinary run directory in a cache folder (``$PHYSMBRL_CACHE``, default
``~/.cache/physmbrl``), made once per artifact. Its replay buffer and held-out set are filled
with fresh episodes of the policy (``STARTS_EPISODES`` of them, the stochastic actor, a fixed
seed), so that ``analyze`` and ``replay --episode`` have start states without the artifact
carrying training data.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

from ..errors import PhysmbrlError

ARTIFACT_FORMAT = 1
PREFIX = "pretrained:"
HERE = Path(__file__).resolve().parent
STARTS_EPISODES = 10  # policy episodes that fill a materialised run's replay buffer
STARTS_SEED = 777  # their seed (fixed: the same artifact always gives the same run directory)
EVAL_SEED = 12345  # the seed `physmbrl eval` uses by default


class ArtifactError(PhysmbrlError, ValueError):
    """A file that is not a readable physmbrl pretrained artifact, or an unknown name."""


@dataclass(frozen=True)
class ArtifactInfo:
    """What ``physmbrl pretrained`` lists about one artifact."""

    name: str
    path: Path
    system: str
    method: str
    env_steps: int
    episodes: int
    measured_return: float
    measured_episodes: int
    size_bytes: int


# -- writing ---------------------------------------------------------------------------
def export(run_dir: str | os.PathLike, out: str | os.PathLike, name: str | None = None,
           episodes: int = 10, seed: int = EVAL_SEED) -> dict:
    """Write the artifact of an MBRL run directory to ``out`` (a ``.pt`` file) and return it.

    The average return is measured here, with the deterministic policy over ``episodes``
    episodes from ``seed`` (the same episodes ``physmbrl eval RUN --episodes N`` runs)."""
    import torch

    from ..agents.mbrl import evaluate, load_run
    from ..runs import CONFIG, METRICS, read_checkpoint

    if is_reference(run_dir):  # it is one already: its file is what export would write
        raise ArtifactError(f"{run_dir} is already an artifact ({artifact_path(reference_name(run_dir))}): copy that file; "
                            "export takes a run directory of `physmbrl train`")
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"run directory not found: {run_dir}")
    if episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {episodes}")
    out = Path(out)
    if out.suffix != ".pt":
        raise ValueError(f"{out}: an artifact is a .pt file")
    if not out.parent.is_dir():
        raise FileNotFoundError(f"{out}: its folder {out.parent} does not exist")
    ck = read_checkpoint(run_dir / "checkpoint.pt")
    if not (isinstance(ck, dict) and ck.get("kind") == "mbrl"):
        raise ValueError(f"{run_dir}: only runs of `physmbrl train` (MBRL) can be exported")
    run = load_run(run_dir, checkpoint=ck)  # the checkpoint is read once
    returns = evaluate(run, episodes, seed)
    metrics = (run_dir / METRICS).read_text() if (run_dir / METRICS).is_file() else ""
    record = json.loads((run_dir / CONFIG).read_text()) if (run_dir / CONFIG).is_file() else {}
    art = {
        "physmbrl_artifact": ARTIFACT_FORMAT,
        "name": name or out.stem,
        "kind": "mbrl",
        "system": run.system.name,
        "method": f"mbrl-{run.config.model}",
        "config": ck["config"],
        "record_json": json.dumps(record, sort_keys=True),
        "urdf_text": ck["urdf_text"],
        "urdf_sha256": ck["urdf_sha256"],
        "networks": {k: ck[k] for k in ("dynamics", "reward_model", "actor", "critic")},
        "networks_sha256": "",
        "counters": {k: ck["counters"][k] for k in ("episode", "env_steps", "wall_time",
                                                    "skipped_model_total", "skipped_behaviour_total")},
        "metrics_csv": metrics,
        "measured": {"returns": [float(r) for r in returns], "episodes": int(episodes), "seed": int(seed),
                     "mean": float(sum(returns) / len(returns))},
    }
    art["networks_sha256"] = networks_digest(art["networks"])
    tmp = out.with_name(out.name + ".tmp")
    torch.save(art, tmp)
    os.replace(tmp, out)
    return art


# -- reading ---------------------------------------------------------------------------
def read_artifact(path: str | os.PathLike) -> dict:
    """An artifact, checked; one :class:`ArtifactError` line naming the problem otherwise."""
    import torch

    from ..runs.provenance import sha256_text

    p = Path(path)
    if not p.is_file():
        raise ArtifactError(f"pretrained artifact not found: {p}")
    if not zipfile.is_zipfile(p):
        raise ArtifactError(f"{p} is not a physmbrl pretrained artifact (not a torch file)")
    try:
        art = torch.load(p, weights_only=True, map_location="cpu")
    except Exception as err:  # noqa: BLE001 - truncated, corrupt or holding objects
        first = (str(err).strip().splitlines() or [type(err).__name__])[0][:200]
        raise ArtifactError(f"{p} is not a readable physmbrl pretrained artifact ({first})") from None
    if not isinstance(art, dict) or "physmbrl_artifact" not in art:
        raise ArtifactError(f"{p} is not a physmbrl pretrained artifact (a torch file of something else)")
    if art["physmbrl_artifact"] != ARTIFACT_FORMAT:
        raise ArtifactError(f"{p} has artifact format {art['physmbrl_artifact']!r}; this physmbrl reads "
                            f"format {ARTIFACT_FORMAT}")
    need = ("name", "kind", "system", "method", "config", "urdf_text", "urdf_sha256", "networks",
            "networks_sha256", "counters", "metrics_csv", "measured")
    missing = [k for k in need if k not in art]
    if missing:
        raise ArtifactError(f"{p}: a pretrained artifact without {', '.join(missing)}")
    if not isinstance(art["urdf_text"], str) or sha256_text(art["urdf_text"]) != art["urdf_sha256"]:
        raise ArtifactError(f"{p}: its URDF does not match the sha256 it records (the file was altered)")
    try:
        digest = networks_digest(art["networks"])
    except Exception:  # noqa: BLE001 - not a dict of state dicts of tensors
        digest = None
    if digest != art["networks_sha256"]:
        raise ArtifactError(f"{p}: its weights do not match the sha256 it records (the file was altered)")
    return art


def networks_digest(networks: dict) -> str:
    """sha256 over every tensor's name, dtype, shape and bytes: a flipped bit in a weight is caught."""
    import torch

    h = hashlib.sha256()
    for net in sorted(networks):
        for key, t in sorted(networks[net].items()):
            t = t.detach().cpu().contiguous()
            h.update(f"{net}.{key}:{t.dtype}:{tuple(t.shape)};".encode())
            h.update(t.view(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()



def artifact_paths() -> dict[str, Path]:
    """The shipped artifacts by name."""
    return {p.stem: p for p in sorted(HERE.glob("*.pt"))}


def info(path: str | os.PathLike) -> ArtifactInfo:
    art = read_artifact(path)
    c, m = art["counters"], art["measured"]
    return ArtifactInfo(art["name"], Path(path), art["system"], art["method"], int(c["env_steps"]),
                        int(c["episode"]), float(m["mean"]), int(m["episodes"]), Path(path).stat().st_size)


def available() -> list[ArtifactInfo]:
    return [info(p) for p in artifact_paths().values()]


def artifact_path(name: str) -> Path:
    paths = artifact_paths()
    if name not in paths:
        known = ", ".join(paths) or "none are installed"
        raise ArtifactError(f"no pretrained model named {name!r} (known: {known}; see `physmbrl pretrained`)")
    return paths[name]


# -- using -----------------------------------------------------------------------------
def is_reference(arg) -> bool:
    return isinstance(arg, str) and arg.startswith(PREFIX)


def reference_name(arg: str) -> str:
    """NAME of ``pretrained:NAME``."""
    return arg[len(PREFIX):]


def resolve_run(arg: str | os.PathLike) -> str | os.PathLike:
    """``pretrained:NAME`` -> the path of its run directory (made on first use); anything
    else unchanged.  Every command that takes a run calls this on its argument."""
    if not is_reference(arg):
        return arg
    return str(materialise(artifact_path(reference_name(arg))))


def cache_root() -> Path:
    return Path(os.environ.get("PHYSMBRL_CACHE") or Path.home() / ".cache" / "physmbrl") / "pretrained"


def materialise(path: str | os.PathLike, root: str | os.PathLike | None = None) -> Path:
    """The run directory of an artifact (``config.json``, ``system.urdf``, ``metrics.csv``,
    ``checkpoint.pt``, ``DONE``), made once under ``root`` and reused while the file is the same."""
    path = Path(path)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
    art = read_artifact(path)
    root = Path(root) if root is not None else cache_root()
    dest = root / f"{art['name']}-{digest}"
    if (dest / "DONE").is_file():
        return dest
    root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{art['name']}-", dir=root))
    try:
        _write_run(art, tmp, dest)
        try:
            os.replace(tmp, dest)
        except OSError:  # another process made it first
            if not (dest / "DONE").is_file():
                raise
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return dest


def _write_run(art: dict, d: Path, final: Path) -> None:
    """A run directory that ``load_run`` reads like any other: the networks, the counters, and
    a replay buffer and held-out set filled by the policy's own episodes.  Written into ``d``,
    recording the paths it will have once moved to ``final``."""
    import torch

    from ..agents.mbrl import MBRLAgent, MBRLConfig
    from ..agents.mbrl.config import CHECKPOINT_FORMAT
    from ..runs import CONFIG, DONE, METRICS, URDF_COPY, RunDir, atomic_write_text
    from ..physics.system import load_system
    from ..agents.mbrl.agent import seed_for

    (d / URDF_COPY).write_text(art["urdf_text"])
    record = json.loads(art.get("record_json") or "{}")
    record.setdefault("method", art["method"])
    record.update(urdf=str(final / URDF_COPY), urdf_sha256=art["urdf_sha256"])
    atomic_write_text(d / CONFIG, json.dumps(record, indent=2, sort_keys=True))
    (d / METRICS).write_text(art["metrics_csv"])
    cfg = MBRLConfig.from_dict({**art["config"], "urdf": str(d / URDF_COPY)}).on_the_cpu()  # a GPU-trained run's too
    system = load_system(d / URDF_COPY, dt=cfg.dt)
    with torch.random.fork_rng(devices=[]):
        agent = MBRLAgent(cfg, system=system)
        nets = art["networks"]
        agent.dynamics.load_state_dict(nets["dynamics"])
        agent.reward_model.load_state_dict(nets["reward_model"])
        agent.actor.load_state_dict(nets["actor"])
        agent.critic.load_state_dict(nets["critic"])
        agent.critic_target.load_state_dict(nets["critic"])
        agent.gen.manual_seed(STARTS_SEED)
        for k in range(STARTS_EPISODES):
            agent.run_episode("explore", seed_for(STARTS_SEED, 1, k))
        ck = agent.state_dict()
    c = art["counters"]
    ck["counters"].update(episode=int(c["episode"]), env_steps=int(c["env_steps"]), wall_time=float(c["wall_time"]),
                          skipped_model_total=int(c["skipped_model_total"]),
                          skipped_behaviour_total=int(c["skipped_behaviour_total"]))
    ck.update(urdf=str(final / URDF_COPY), urdf_sha256=art["urdf_sha256"], urdf_text=art["urdf_text"])
    assert ck["format"] == CHECKPOINT_FORMAT
    RunDir(d, tensorboard=False).save_checkpoint(ck)
    atomic_write_text(d / DONE, "pretrained\n")

