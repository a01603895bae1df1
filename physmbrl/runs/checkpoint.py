"""Reading a checkpoint file safely (weights only: a crafted file never runs code), and
writing one atomically."""

from __future__ import annotations

import os
from pathlib import Path

CHECKPOINT = "checkpoint.pt"


def write_checkpoint(path: str | os.PathLike, state: dict) -> None:
    """torch.save to a temporary file, fsync, then os.replace: a kill never leaves half a file."""
    import torch
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as fh:
        torch.save(state, fh)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def read_checkpoint(path: str | os.PathLike):
    """``torch.load(path, weights_only=True)`` (no pickled code runs), or one ValueError line
    when the file is truncated, garbage, or holds objects beyond tensors and plain data."""
    import torch
    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except Exception as err:  # noqa: BLE001 - a pickle payload, a truncated file, a foreign format
        raise ValueError(f"{path}: not a readable physmbrl checkpoint (torch.load(weights_only=True) "
                         f"refused it: {type(err).__name__}); it was not loaded") from None
