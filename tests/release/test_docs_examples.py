"""Every ```python block of README.md and docs/*.md runs as written.

The docs promise runnable examples; this keeps that promise honest. A block preceded by a
``<!-- no-test -->`` line (it needs a trained run or a display) is skipped, and says so.
Each block runs in a fresh subprocess from a scratch directory, so blocks cannot lean on each
other's state or write into the checkout.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
FILES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
SKIP_MARK = "<!-- no-test -->"
FENCE = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.S | re.M)


def python_blocks(text: str) -> list[tuple[int, str, bool]]:
    """(line number, code, skipped) for each ```python block; skipped when the last non-blank
    line before the fence is the no-test marker."""
    out = []
    for m in FENCE.finditer(text):
        line = text.count("\n", 0, m.start()) + 1
        before = [ln for ln in text[: m.start()].splitlines() if ln.strip()]
        skipped = bool(before) and before[-1].strip() == SKIP_MARK
        out.append((line, m.group(1), skipped))
    return out


CASES = [(f, line, code, skipped) for f in FILES if f.exists()
         for line, code, skipped in python_blocks(f.read_text(encoding="utf-8"))]


def test_the_docs_have_runnable_examples():
    assert any(not skipped for *_, skipped in CASES), "no runnable ```python block found in the docs"


def test_block_extraction_and_the_skip_marker():
    text = "a\n```python\nx = 1\n```\n\n<!-- no-test -->\n```python\nraise SystemExit(1)\n```\n```bash\nls\n```\n"
    blocks = python_blocks(text)
    assert [(line, code, skipped) for line, code, skipped in blocks] == [
        (2, "x = 1\n", False), (7, "raise SystemExit(1)\n", True)]


@pytest.mark.parametrize("path,line,code,skipped", CASES,
                         ids=[f"{c[0].relative_to(ROOT)}:{c[1]}" for c in CASES])
def test_python_block_runs(path, line, code, skipped, tmp_path):
    if skipped:
        pytest.skip(f"{path.name}:{line} is marked {SKIP_MARK} (needs a trained run or a display)")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
               OMP_NUM_THREADS="1", MPLBACKEND="Agg")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, f"{path.name}:{line} failed:\n{r.stderr[-3000:]}"


# -- every physmbrl command line of the docs parses ------------------------------------------------
SHELL_FENCE = re.compile(r"^```(?:bash|sh|console)[ \t]*\n(.*?)^```[ \t]*$", re.S | re.M)


def physmbrl_command_lines(text: str) -> list[tuple[int, list[str]]]:
    """(line number, arguments) of each ``physmbrl ...`` command in the shell blocks: backslash
    continuations joined, comments and environment assignments before it dropped."""
    import shlex

    out = []
    for m in SHELL_FENCE.finditer(text):
        first = text.count("\n", 0, m.start()) + 2
        joined, start = "", None
        for k, raw in enumerate(m.group(1).splitlines()):
            start = first + k if not joined else start
            joined += raw.rstrip().removesuffix("\\") + " "
            if raw.rstrip().endswith("\\"):
                continue
            lex = shlex.shlex(joined, posix=True, punctuation_chars=";&|")
            lex.whitespace_split, lex.commenters = True, "#"
            words, parts = [], []
            for tok in lex:  # commands split at ; && || | &
                if set(tok) <= set(";&|"):
                    parts.append(words)
                    words = []
                else:
                    words.append(tok)
            for words in [*parts, words]:
                while words and re.fullmatch(r"[A-Z_][A-Z0-9_]*=\S*", words[0]):
                    words = words[1:]
                if words and Path(words[0]).name == "physmbrl" and len(words) > 1:
                    out.append((start, words[1:]))
            joined = ""
    return out


COMMAND_CASES = [(f, line, argv) for f in FILES if f.exists()
                 for line, argv in physmbrl_command_lines(f.read_text(encoding="utf-8"))]


def test_the_docs_show_physmbrl_commands():
    """The scan finds the docs' commands (a broken scan would make the test below vacuous)."""
    names = {argv[0] for _, _, argv in COMMAND_CASES}
    assert {"simulate", "train", "eval", "replay", "sweep", "report", "curves"} <= names, names
    assert len(COMMAND_CASES) >= 30


@pytest.mark.parametrize("path,line,argv", COMMAND_CASES,
                         ids=[f"{f.relative_to(ROOT)}:{line}" for f, line, _ in COMMAND_CASES])
def test_every_command_line_in_the_docs_parses(path, line, argv):
    """Each ``physmbrl ...`` line of README.md and docs/*.md is accepted by the real parser: no
    renamed or removed option, no missing argument (what the commands compute is tested
    elsewhere; many of these take hours)."""
    from physmbrl.cli import build_parser

    try:
        build_parser().parse_args(argv)
    except SystemExit as exit_:
        pytest.fail(f"{path.relative_to(ROOT)}:{line}: `physmbrl {' '.join(argv)}` does not parse "
                    f"(exit {exit_.code})")
