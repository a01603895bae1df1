"""Wall time of the test suite (the README's test command) in two checkouts, alternating.

Each round runs ``python -m pytest -q -n 2 --dist loadfile`` in checkout A, then in B (the next
round B first), with the same interpreter and ``PYTHONPATH=<checkout>``, and prints per checkout
the median wall time and the ratio B/A.  Caches (the native kernel, the CasADi steps) are warm
for both after the first round; run it on an otherwise idle machine.

    .venv/bin/python benchmarks/ab_suite_time.py /tmp/before . [--rounds 2]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path


def suite_seconds(checkout: Path) -> tuple[float, str]:
    env = {**os.environ, "PYTHONPATH": str(checkout), "OMP_NUM_THREADS": "1"}
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "pytest", "-q", "-n", "2", "--dist", "loadfile"], cwd=checkout,
                         env=env, capture_output=True, text=True)
    lines = out.stdout.strip().splitlines() or [""]
    failed = [ln for ln in lines if ln.startswith(("FAILED", "ERROR"))]
    return time.perf_counter() - t0, "; ".join([lines[-1], *failed])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()
    times = {"A": [], "B": []}
    for r in range(args.rounds):
        for side in ("A", "B") if r % 2 == 0 else ("B", "A"):
            s, summary = suite_seconds((args.a if side == "A" else args.b).resolve())
            times[side].append(s)
            print(f"round {r + 1} {side}: {s:.0f} s  ({summary})", flush=True)
    a, b = statistics.median(times["A"]), statistics.median(times["B"])
    print(f"A = {args.a}\nB = {args.b}\nmedian wall time: A {a:.0f} s, B {b:.0f} s, B/A {b / a:.3f}")


if __name__ == "__main__":
    main()
