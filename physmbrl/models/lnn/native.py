"""The native (C++) kernel of the LNN's fast path: its build and load, and its autograd nodes.

``lnn_native.cpp`` computes the same closed-form acceleration and hand-derived adjoint as
:mod:`.torch_kernel`, line for line, with the matrix products on BLAS (called directly on raw
pointers) and every elementwise and n x n step fused into plain loops over one workspace per
call: at the agent's batch of 64 the per-op overhead of the pure-torch version's hundreds of
small tensor ops, not the arithmetic, is its cost, and a kernel call dispatches no ATen op
but the allocations of the tensors it returns.  On top of the acceleration the kernel has the
whole observation-space RK2 step and a whole imagined rollout (the actor's tanh-Gaussian
sampling and the LNN step, T times), each with its adjoint, so that one model-learning batch
or one behaviour rollout is one call without an autograd graph per op.  The same rollout runs
with a ReLU-MLP dynamics model's step instead (the DNN's :meth:`~physmbrl.models.DNN.imagine`,
node :class:`NativeMLPImagination`): the extension and all its autograd nodes live here.
The DLNN's dissipation runs inside the step and rollout calls (its ``Config.dissipation``), and
whole chunks of model-learning and behaviour-learning batches are single calls
(``*_model_learning``, ``*_behaviour_learning``; the agent binds their arguments).

It is built with torch's extension builder (ninja and a C++ compiler) on first use into
``$PHYSMBRL_CACHE/torch_ext`` (default ``~/.cache/physmbrl/torch_ext``), keyed by the
bytes of the source and its headers (``native_kernel/*.h``, one concept each) and by the torch
and Python versions; later processes load the cached library.
Without a compiler, or with ``PHYSMBRL_NATIVE=0``, the LNN uses :mod:`.torch_kernel`.

The autograd nodes here take tensors and the kernel's ``Config``, never the LNN itself.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import sys
import warnings
from pathlib import Path

import torch

SOURCE = Path(__file__).with_name("lnn_native.cpp")
HEADER_DIR = "native_kernel"  # the kernel's headers, beside SOURCE (one concept each; SOURCE includes them)


def source_files(source: Path | None = None) -> dict[str, bytes]:
    """The kernel's files as {path relative to the source's directory: bytes}: the source, then
    its headers (``native_kernel/*.h``) sorted by name.  Together they are what is compiled, what
    is copied into the build directory, and what the build's key hashes."""
    source = SOURCE if source is None else source
    files = {source.name: source.read_bytes()}
    for h in sorted((source.parent / HEADER_DIR).glob("*.h")):
        files[f"{HEADER_DIR}/{h.name}"] = h.read_bytes()
    return files


def _files_digest(files: dict[str, bytes]) -> bytes:
    """The files' names and bytes, length-prefixed so that no two file sets hash alike."""
    out = b""
    for name, data in files.items():
        out += f"{len(name)}:{name}:{len(data)}:".encode() + data
    return out


_STATE: dict = {}


def cache_root() -> Path:
    env = os.environ.get("PHYSMBRL_CACHE")
    return (Path(env).expanduser() if env else Path.home() / ".cache" / "physmbrl") / "torch_ext"


def native_disabled() -> bool:
    return os.environ.get("PHYSMBRL_NATIVE", "1").strip().lower() in ("0", "false", "no", "off")


def build_error() -> str | None:
    """Why the kernel is unavailable (None if it loaded or was never tried)."""
    return _STATE.get("error")


def build_dir(files: dict[str, bytes] | None = None) -> Path:
    """Where this source, torch and Python build the kernel: ``cache_root()/physmbrl_lnn_<key>``.

    The source is compiled from a copy inside that directory: torch's build file names the
    source's path, so checkouts at different paths would otherwise rebuild in turn (~45 s each).
    The key includes where torch is installed: its build file also names torch's headers and
    libraries, so two environments (two virtualenvs with the same torch) sharing one directory
    would rebuild in turn too."""
    files = source_files() if files is None else files  # the caller's, if it has read them already
    key = hashlib.sha256(_files_digest(files) + torch.__version__.encode() + sys.version.encode()
                         + str(Path(torch.__file__).resolve().parent).encode()
                         + b"src-in-build-dir").hexdigest()[:12]
    return cache_root() / f"physmbrl_lnn_{key}"


def load_lnn_extension(required: bool = False):
    """The compiled module, or None (with one warning) if it cannot be built.

    ``required=True`` raises :class:`physmbrl.errors.CompilationError` instead.
    """
    from ...errors import CompilationError

    if "module" in _STATE:
        return _STATE["module"]
    if native_disabled():
        if required:
            raise CompilationError("the native LNN kernel is disabled by PHYSMBRL_NATIVE=0")
        return None
    if "error" in _STATE:
        if required:
            raise CompilationError(_STATE["error"])
        return None
    files = source_files()
    build = build_dir(files)
    name = build.name
    try:
        import ninja  # the PyPI wheel puts the binary next to the module, maybe not on PATH

        bin_dir = getattr(ninja, "BIN_DIR", None)
        if bin_dir and bin_dir not in os.environ.get("PATH", "").split(os.pathsep):
            os.environ["PATH"] = bin_dir + os.pathsep + os.environ.get("PATH", "")
    except ImportError:
        pass
    try:
        from torch.utils.cpp_extension import load

        build.mkdir(parents=True, exist_ok=True)
        with _exclusive(build / "physmbrl.lock"):
            _remove_stale_baton(build)
            for rel, data in files.items():  # the source and its headers, at the same relative paths
                copy = build / rel
                if not copy.is_file() or copy.read_bytes() != data:
                    copy.parent.mkdir(parents=True, exist_ok=True)
                    tmp = copy.with_name(copy.name + ".tmp")
                    tmp.write_bytes(data)
                    os.replace(tmp, copy)
            source = build / SOURCE.name
            if not any(build.glob("*.so")):
                print(f"physmbrl: building the native LNN kernel into {build} (once, ~30 s)",
                      file=sys.stderr, flush=True)
            mod = load(name=name, sources=[str(source)], extra_cflags=["-O3"], build_directory=str(build),
                       verbose=False)
    except Exception as e:  # no compiler / ninja / headers: fall back, say why once
        lines = str(e).strip().splitlines() or [""]
        first_error = next((ln.strip() for ln in lines if "error" in ln.lower() and "Error building" not in ln), lines[-1])
        msg = f"native LNN kernel unavailable ({type(e).__name__}: {first_error[:300]})"
        _STATE["error"] = msg
        if required:
            raise CompilationError(msg) from e
        warnings.warn(f"physmbrl: {msg}; using the pure-torch fast path (same results, slower). "
                      "Set PHYSMBRL_NATIVE=0 to silence.", RuntimeWarning, stacklevel=2)
        return None
    _STATE["module"] = mod
    return mod


@contextlib.contextmanager
def _exclusive(path: Path):
    """Hold an ``flock`` on ``path`` (blocking): one physmbrl process builds or loads the kernel
    at a time.  The kernel drops the lock when its holder dies, unlike torch's own ``lock`` file."""
    with open(path, "a") as fh:
        try:
            import fcntl
        except ImportError:  # Windows: no flock; torch's baton alone
            yield
            return
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def _remove_stale_baton(build: Path) -> None:
    """Delete torch's ``lock`` baton if one is left: while we hold :func:`_exclusive`, no other
    physmbrl process is building here, so a baton can only be the remains of a killed build
    (torch would wait on it forever)."""
    baton = build / "lock"
    if baton.exists() and os.name != "nt":
        baton.unlink(missing_ok=True)  # first: a warning turned into an error must not leave it
        warnings.warn(f"physmbrl: removed {baton}, left by a killed kernel build", RuntimeWarning, stacklevel=3)


def native_kernel(required: bool, n: int, prismatic_idx: list[int], revolute_idx: list[int], n_hidden: int,
                  diag_eps: float, tril_rows: list[int], tril_cols: list[int]):
    """(extension module, its ``Config`` for this LNN layout) or None if the kernel is unavailable.

    ``tril_rows[p], tril_cols[p]``: the entry L[row, col] of Cholesky entry p, diagonal first.
    """
    ext = load_lnn_extension(required=required)
    if ext is None:
        return None
    return ext, ext.Config(n, prismatic_idx, revolute_idx, n_hidden, diag_eps, tril_rows, tril_cols)


class NativeAcceleration(torch.autograd.Function):
    """q'' (B, n) of (q, v, tau) as one node of the kernel (``forward`` / ``backward``)."""

    @staticmethod
    def forward(ctx, ext, config, q, v, tau, *params):
        qdd, ctx.intermediates = ext.forward(config, q, v, tau, list(params))
        ctx.ext, ctx.config = ext, config
        ctx.save_for_backward(*params)  # version-checked: no in-place update before backward
        return qdd

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, qdd_bar):
        need = ctx.needs_input_grad
        grads = ctx.ext.backward(ctx.config, qdd_bar, ctx.intermediates, list(ctx.saved_tensors), any(need[5:]))
        del ctx.intermediates  # free the intermediates now, as autograd would
        q_bar, v_bar, tau_bar = grads[:3]
        return (None, None, q_bar if need[2] else None, v_bar if need[3] else None,
                tau_bar if need[4] else None, *grads[3:])


class NativeStep(torch.autograd.Function):
    """The LNN's whole observation-space step (atan2, torques, two accelerations, the Ralston
    combination, the trig observation) as one node of the kernel (``step_forward`` /
    ``step_backward``); ``action_to_torque`` (m, n): tau = clip(a, -1, 1) @ action_to_torque."""

    @staticmethod
    def forward(ctx, ext, config, action_to_torque, dt, obs, action, *params):
        out, ctx.intermediates = ext.step_forward(config, obs, action, action_to_torque, dt, list(params))
        ctx.ext, ctx.config, ctx.action_to_torque, ctx.dt = ext, config, action_to_torque, dt
        ctx.save_for_backward(*params)  # version-checked: no in-place update before backward
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, out_bar):
        need = ctx.needs_input_grad
        grads = ctx.ext.step_backward(ctx.config, out_bar, ctx.intermediates, ctx.action_to_torque, ctx.dt,
                                      list(ctx.saved_tensors), any(need[6:]))
        del ctx.intermediates  # free the intermediates now, as autograd would
        return (None, None, None, None, grads[0] if need[4] else None, grads[1] if need[5] else None, *grads[2:])


class NativeImagination(torch.autograd.Function):
    """A whole imagined rollout, T steps of ``a, logp = actor.sample(s, eps[t]); s = lnn(s, a)``,
    as one node of the kernel (``imagine_forward`` / ``imagine_backward``): states (T+1, B, obs)
    and log pi (T, B), differentiable with respect to the actor's parameters only.

    The actor is a ReLU MLP with outputs (mean, raw log std) and the agent's tanh-Gaussian
    sampling (log std clamped to [log_std_min, log_std_max]); the LNN is frozen (its parameters
    ``lnn_params`` get no gradient) and ``s0`` is data (no gradient).
    """

    @staticmethod
    def forward(ctx, ext, config, action_to_torque, dt, lnn_params, log_std_min, log_std_max, s0, eps,
                *actor_params):
        states, logp, ctx.intermediates = ext.imagine_forward(config, s0, eps, action_to_torque, dt,
                                                              list(actor_params), lnn_params,
                                                              log_std_min, log_std_max)
        ctx.ext, ctx.config, ctx.action_to_torque, ctx.dt = ext, config, action_to_torque, dt
        ctx.lnn_params, ctx.log_std_range = lnn_params, (log_std_min, log_std_max)
        ctx.save_for_backward(eps, *actor_params)
        return states, logp

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, states_bar, logp_bar):
        eps, *actor_params = ctx.saved_tensors
        grads = ctx.ext.imagine_backward(ctx.config, states_bar, logp_bar, ctx.intermediates, eps,
                                         ctx.action_to_torque, ctx.dt, actor_params, ctx.lnn_params,
                                         *ctx.log_std_range)
        del ctx.intermediates
        return (None,) * 9 + tuple(grads)


class NativeMLPImagination(torch.autograd.Function):
    """:class:`NativeImagination` for a ReLU-MLP dynamics model (the DNN): T steps of
    ``a, logp = actor.sample(s, eps[t]); s = net([s, clip(a, -1, 1) * action_scale])``, as one
    node of the kernel (``mlp_imagine_forward`` / ``mlp_imagine_backward``); differentiable with
    respect to the actor's parameters only (the model's ``model_params`` are frozen, ``s0`` is data).
    """

    @staticmethod
    def forward(ctx, ext, action_scale, model_params, log_std_min, log_std_max, s0, eps, *actor_params):
        states, logp, ctx.intermediates = ext.mlp_imagine_forward(s0, eps, action_scale, list(actor_params),
                                                                  model_params, log_std_min, log_std_max)
        ctx.ext, ctx.action_scale, ctx.model_params = ext, action_scale, model_params
        ctx.log_std_range = (log_std_min, log_std_max)
        ctx.save_for_backward(eps, *actor_params)
        return states, logp

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, states_bar, logp_bar):
        eps, *actor_params = ctx.saved_tensors
        grads = ctx.ext.mlp_imagine_backward(states_bar, logp_bar, ctx.intermediates, eps, ctx.action_scale,
                                             actor_params, ctx.model_params, *ctx.log_std_range)
        del ctx.intermediates
        return (None,) * 7 + tuple(grads)


@torch.no_grad()
def step_l1_loss_backward(ext, config, action_to_torque: torch.Tensor, dt: float, params: list[torch.Tensor],
                     obs: torch.Tensor, action: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean L1 loss of the next observation and its parameter gradients, written into the
    parameters' ``.grad`` in place: the step's forward and adjoint called directly, without an
    autograd graph, with autograd's conventions (d|e|/de = sign(e), 0 at 0).

    The same numbers as ``(lnn(obs, action) - target).abs().mean().backward()`` after zeroing
    the gradients; the V-net's output bias gets no gradient (dV/dq does not depend on it).
    """
    y, saved = ext.step_forward(config, obs, action, action_to_torque, dt, params)
    err = y - target
    loss = err.abs().mean()
    g = torch.sign(err).div_(err.numel())
    grads = ext.step_backward(config, g, saved, action_to_torque, dt, params, True)[2:]
    dst = [p.grad for p, gr in zip(params, grads) if gr is not None]
    src = [gr for gr in grads if gr is not None]
    try:
        torch._foreach_copy_(dst, src)
    except (TypeError, RuntimeError):  # a .grad that does not exist yet: create it this once
        for p, gr in zip(params, grads):
            if gr is not None:
                if p.grad is None:
                    p.grad = gr
                else:
                    p.grad.copy_(gr)
    return loss
