"""scripts/run_notebook.py's parameter setting (the execution itself is tests/release/test_notebooks.py's)."""

import importlib.util
from pathlib import Path

import nbformat
import pytest
from nbformat.v4 import new_code_cell, new_notebook

ROOT = Path(__file__).resolve().parents[2]
spec = importlib.util.spec_from_file_location("run_notebook", ROOT / "scripts" / "run_notebook.py")
run_notebook = importlib.util.module_from_spec(spec)
spec.loader.exec_module(run_notebook)


def notebook():
    return new_notebook(cells=[new_code_cell("x = 1"), new_code_cell("# Parameters\nAB = 2\nA = 1  # a\nB = {}"),
                               new_code_cell("A = 5")])


def test_set_replaces_exactly_the_named_line_of_the_parameters_cell():
    nb = notebook()
    run_notebook.set_parameters(nb, ['B={"x": "runs/a"}', "A = 3"])
    assert nb.cells[1].source == '# Parameters\nAB = 2\nA = 3\nB = {"x": "runs/a"}'  # not AB: a prefix
    assert nb.cells[0].source == "x = 1" and nb.cells[2].source == "A = 5"  # other cells untouched


def test_the_shipped_notebooks_have_a_parameters_cell():
    for name in ("mass_matrix", "imagination", "dissipation"):
        nb = nbformat.read(str(ROOT / "notebooks" / f"{name}.ipynb"), as_version=4)
        lines = run_notebook.set_parameters(nb, [])
        assert lines[0].startswith("# Parameters")


@pytest.mark.parametrize("bad, message", [("C=1", "has no C (it has: AB, A, B)"), ("A", "expected NAME=VALUE"),
                                          ("1x=2", "expected NAME=VALUE")])
def test_bad_assignments_are_refused_by_name(bad, message):
    with pytest.raises(SystemExit, match=message.replace("(", r"\(").replace(")", r"\)")):
        run_notebook.set_parameters(notebook(), [bad])
