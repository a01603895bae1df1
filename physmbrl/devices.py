"""``--device auto|cpu|cuda``: where the torch side of training runs.

The default is ``cpu``: MBRL's compiled backend is CPU-only, and at the paper's small batches
(64 for MBRL, 256 for SAC) a GPU's per-call overhead weighs; ``benchmarks/gpu_device.py`` measures
it where a GPU is at hand.  ``auto`` takes a
CUDA GPU when torch sees one; ``cuda`` without one is refused in one line, before a run
directory is made.  Nothing in physmbrl requires a GPU.
"""

from __future__ import annotations

from .errors import PhysmbrlError

DEVICES = ("auto", "cpu", "cuda")


def resolve_device(name: str) -> str:
    """'cpu' or 'cuda' for ``name`` in :data:`DEVICES`."""
    import torch

    if name not in DEVICES:
        raise PhysmbrlError(f"--device must be one of {', '.join(DEVICES)}, got {name!r}")
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise PhysmbrlError("--device cuda: torch sees no CUDA GPU here (torch "
                            f"{torch.__version__}, CUDA build: {torch.version.cuda or 'none'}); use --device cpu")
    return name
