"""How fast the agent learns, behind one object: the ``"torch"`` or the ``"native"`` backend.

The agent (:class:`physmbrl.agents.mbrl.agent.MBRLAgent`) holds the paper's algorithm in plain
torch and asks its backend, by name (``MBRLConfig.backend``), for the functions that run a chunk
of model-learning or behaviour-learning batches::

    backend = make_backend("native", agent)
    run = backend.model_learning()           # once per learn_model call
    losses, ok = run(O, A, R, O1)            # k batches: losses (k, 2), ok (k,)
    run = backend.behaviour_learning()       # once per learn_behaviour call
    losses, ok = run(S0, EPS)

- :mod:`.torch` (:class:`~.torch.TorchBackend`): the reference, one ``agent.model_step`` /
  ``agent.behaviour_step`` per batch, plain autograd, the LNN on its own pure-torch code.
- :mod:`.native` (:class:`~.native.NativeBackend`): the C++ kernel, the same numbers (the tests
  compare the two to 1e-12 in float64): closed-form gradients, whole rollouts as one autograd
  node, whole chunks of batches in one call.

The models are plain torch and know nothing of either.  A backend gives a model its fast
forward through :func:`accelerate` (the model's one hook, ``model.accelerator``): the agent's
backend does so for the agent's dynamics model, so every loaded run (analysis, evaluation,
imagination over thousands of starts) predicts on the kernel where it trained on it; call it
yourself on a model you build (``accelerate(LNN(system))``).

``"native"`` is the native backend where the kernel builds, else the torch backend with one
warning (:func:`resolve`); the agent records the one it uses in its config.  So a run trained on
the kernel loads and resumes where none builds (the same numbers, to rounding).  The kernel is
CPU-only: ``"auto"`` (the config's default) is ``"native"`` on the CPU and ``"torch"`` on a GPU,
and ``"native"`` on a GPU is refused (:mod:`physmbrl.devices`).
"""

from __future__ import annotations

BACKENDS = ("auto", "native", "torch")


def check_placement(name: str, device: str = "cpu") -> None:
    """Refuse, in one line, a backend name that does not exist or cannot run on ``device``
    (``"native"`` off the CPU), without building anything: commands call it before a run exists."""
    if name not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {name!r}")
    if device != "cpu" and name == "native":
        from ..errors import PhysmbrlError
        raise PhysmbrlError(f"--backend native runs on the CPU only (the C++ kernel); with --device {device} "
                            f"use --backend torch or auto, or train with --device cpu")


def resolve(name: str, device: str = "cpu") -> str:
    """The backend that runs for the name asked on ``device`` (``"cpu"`` or ``"cuda"``):
    ``"torch"``, or ``"native"`` where the kernel builds, else ``"torch"`` (the loader warns once
    why; ``PHYSMBRL_NATIVE=0`` silences it).  ``"auto"``: ``"native"`` on the CPU, ``"torch"``
    elsewhere; ``"native"`` off the CPU is refused (the kernel is CPU-only)."""
    check_placement(name, device)
    if device != "cpu":
        return "torch"
    if name == "torch":
        return name
    from .native.build import load_extension

    return "native" if load_extension() is not None else "torch"


def accelerate(model, backend: str = "native", required: bool = False):
    """Give ``model`` the fast forward of ``backend`` and return it: ``"native"`` installs the
    kernel's acceleration and step on an LNN or DLNN with the standard networks and at most 16
    joints (:class:`.native.accelerator.LNNAccelerator`; where the kernel does not build, nothing,
    after one warning, or with ``required`` :class:`~physmbrl.errors.CompilationError`);
    ``"torch"`` removes it (the model's own torch code).  The same numbers either way; a model
    without the hook (the DNN, whose fast paths are the backend's learning calls) is untouched."""
    if backend not in ("native", "torch"):  # "auto" chooses by device: a model has none to choose by
        raise ValueError(f"backend must be one of native, torch, got {backend!r}")
    if not hasattr(model, "accelerator"):
        return model
    model.accelerator = None
    if backend == "native":
        from .native.accelerator import LNNAccelerator, applies
        from .native.build import load_extension

        if applies(model) and load_extension(required=required) is not None:
            model.accelerator = LNNAccelerator()
    return model


def make_backend(name: str, agent):
    """The backend ``name`` (see :func:`resolve`) of ``agent``, on the agent's device."""
    name = resolve(name, agent.device.type)
    if name == "native":
        from .native import NativeBackend
        return NativeBackend(agent)
    from .torch import TorchBackend
    return TorchBackend(agent)
