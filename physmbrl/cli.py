"""The ``physmbrl`` command.  Each sub-command lives in ``physmbrl/commands/<name>.py``.

A command module defines ``register(subparsers)``, which adds its parser and sets
``func`` to a callable taking the parsed arguments and returning an exit code.  Modules
keep heavy imports (torch, casadi, meshcat) inside their ``run`` so that ``--help`` is fast.
Any :class:`~physmbrl.errors.PhysmbrlError` (or ValueError/OSError from bad input) ends
with one line on stderr and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .errors import PhysmbrlError

# Order is the order in `physmbrl --help`.
COMMAND_MODULES = [
    "simulate",
    "train",
    "eval",
    "sac",
    "sweep",
    "curves",
    "replay",
    "lyapunov",
    "analyze",
    "report",
    "export",
    "pretrained",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="physmbrl",
        description="Physics-informed model-based RL on rigid-body robots described by URDF files.")
    from . import __version__
    parser.add_argument("--version", action="version", version=f"physmbrl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        importlib.import_module(f"physmbrl.commands.{name}").register(sub)
    return parser


def _one_line_warning(message, category, filename, lineno, line=None) -> str:
    """Warnings as one line naming the command (Python's default adds a source line)."""
    return f"physmbrl: warning: {message}\n"


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    import warnings
    warnings.formatwarning = _one_line_warning
    try:
        return int(args.func(args) or 0)
    except (PhysmbrlError, ValueError, OSError) as err:
        print(f"physmbrl {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"physmbrl {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
