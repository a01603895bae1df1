"""Execute one of the notebooks with some parameters set, and keep its figures and printed text.

    .venv/bin/python scripts/run_notebook.py notebooks/dissipation.ipynb OUT_DIR \\
        --set 'RUNS={"pendulum_damped": "runs/friction/pendulum_damped/mbrl-dlnn/seed0"}'

Each ``--set NAME=VALUE`` replaces the line ``NAME = ...`` of the notebook's parameters cell
(the code cell that starts with ``# Parameters``); an unknown NAME is an error.  The
notebook runs from the repository root (so relative run paths resolve there) and writes
``OUT_DIR/figure_<k>.png`` for every figure, in order, and ``OUT_DIR/output.txt`` with the
printed text and the parameters used, so that results can be committed without the
notebook's outputs (the notebooks are committed with their outputs (scripts/make_notebooks.py --execute)).
"""

from __future__ import annotations

import argparse
import base64
import re
import sys
from pathlib import Path

import nbformat
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parent.parent


def set_parameters(nb, assignments: list[str]) -> list[str]:
    """Apply NAME=VALUE assignments to the parameters cell; returns the cell's lines as run."""
    cell = next((c for c in nb.cells if c.cell_type == "code" and c.source.lstrip().startswith("# Parameters")), None)
    if cell is None:
        raise SystemExit("the notebook has no parameters cell (a code cell starting with '# Parameters')")
    lines = cell.source.splitlines()
    for a in assignments:
        name, sep, value = a.partition("=")
        name = name.strip()
        if not sep or not name.isidentifier():
            raise SystemExit(f"--set {a!r}: expected NAME=VALUE")
        hits = [i for i, ln in enumerate(lines) if re.match(rf"{name}\s*=", ln)]
        if not hits:
            raise SystemExit(f"--set {name}: the parameters cell has no {name} (it has: "
                             + ", ".join(m.group(1) for ln in lines if (m := re.match(r"(\w+)\s*=", ln))) + ")")
        lines[hits[0]] = f"{name} = {value.strip()}"
    cell.source = "\n".join(lines)
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("notebook", type=Path)
    ap.add_argument("out", type=Path, help="directory for figure_<k>.png and output.txt")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="a parameter (repeatable)")
    ap.add_argument("--timeout", type=int, default=3600, help="seconds per cell")
    args = ap.parse_args(argv)
    nb = nbformat.read(str(args.notebook), as_version=4)
    params = set_parameters(nb, args.set)
    NotebookClient(nb, timeout=args.timeout, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}}).execute()
    args.out.mkdir(parents=True, exist_ok=True)
    text, k = [f"# {args.notebook} executed by scripts/run_notebook.py with", *params, ""], 0
    for cell in nb.cells:
        for o in cell.get("outputs", []) if cell.cell_type == "code" else []:
            if o.output_type == "stream":
                text.append(o.text.rstrip("\n"))
            data = o.get("data", {})
            if "image/png" in data:
                k += 1
                (args.out / f"figure_{k}.png").write_bytes(base64.b64decode(data["image/png"]))
                text.append(f"[figure_{k}.png]")
            elif "text/plain" in data and o.output_type == "execute_result":
                text.append(data["text/plain"])
    (args.out / "output.txt").write_text("\n".join(text) + "\n")
    print(f"{k} figures and output.txt in {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
