"""The notebooks run top to bottom with their small budget (a cell that raises fails the test)."""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = ["mass_matrix.ipynb", "imagination.ipynb"]


def run_notebook(path: Path, tmp_path: Path, monkeypatch):
    nb = nbformat.read(str(path), as_version=4)
    params = nb.cells[1].source
    assert 'BUDGET = "small"' in params, "the first code cell is the parameter cell, small budget by default"
    monkeypatch.setenv("OMP_NUM_THREADS", "1")
    monkeypatch.setenv("MKL_NUM_THREADS", "1")
    monkeypatch.delenv("MPLBACKEND", raising=False)  # the kernel's inline backend keeps the figures
    client = NotebookClient(nb, timeout=300, kernel_name="python3",
                            resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError if any cell raises
    return nb


def outputs_text(nb) -> str:
    text = []
    for c in nb.cells:
        for o in c.get("outputs", []):
            text.append(o.get("text", ""))
            text.extend(str(v) for k, v in o.get("data", {}).items() if k.startswith("text/"))
    return "\n".join(text)


def images(nb) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells for o in c.get("outputs", []))


@pytest.mark.parametrize("name", NOTEBOOKS)
def test_committed_without_outputs(name):
    nb = nbformat.read(str(ROOT / "notebooks" / name), as_version=4)
    nbformat.validate(nb)
    assert all(not c.get("outputs") and c.get("execution_count") is None
               for c in nb.cells if c.cell_type == "code")
    assert sum(c.cell_type == "code" and "BUDGET =" in c.source for c in nb.cells) == 1


def test_mass_matrix_notebook(tmp_path, monkeypatch):
    nb = run_notebook(ROOT / "notebooks" / "mass_matrix.ipynb", tmp_path, monkeypatch)
    text = outputs_text(nb)
    for system in ("pendulum", "cartpole", "acrobot"):
        assert system in text
    assert "M frob" in text and "dV/dq0" in text and "c*" in text
    nbformat.write(nb, str(tmp_path / "mass_matrix.out.ipynb"))
    assert images(nb) >= 5  # pendulum slices, 2 heatmap figures, 2 slice figures


def test_imagination_notebook(tmp_path, monkeypatch):
    nb = run_notebook(ROOT / "notebooks" / "imagination.ipynb", tmp_path, monkeypatch)
    nbformat.write(nb, str(tmp_path / "imagination.out.ipynb"))
    text = outputs_text(nb)
    assert "LNN: after 16 steps" in text and "DNN: after 16 steps" in text
    assert "MeshCat.Viewer" in text and "srcdoc" in text  # the embedded replay
    assert images(nb) >= 3
