"""notebooks/fit_userstudy.ipynb runs from top to bottom (at 64 x 64, with a small iteration budget)."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def test_userstudy_notebook_runs(monkeypatch):
    monkeypatch.setenv("AFHFIT_ROOT", str(ROOT))
    monkeypatch.setenv("AFHFIT_NOTEBOOK_SIZE", "64")
    monkeypatch.setenv("AFHFIT_NOTEBOOK_FIT", "max_steps = 4\nlevels = 2\npixels = 256")
    notebook = nbformat.read(ROOT / "notebooks" / "fit_userstudy.ipynb", as_version=4)
    NotebookClient(notebook, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(ROOT / "notebooks")}}).execute()
    outputs = [output for cell in notebook.cells if cell.cell_type == "code" for output in cell.get("outputs", [])]
    assert not [output for output in outputs if output.get("output_type") == "error"]
    images = [output for output in outputs if "image/png" in output.get("data", {})]
    assert len(images) >= 3  # references, comparison, convergence
    text = "".join(output.get("text", "") for output in outputs)
    assert "heldout mean" in text and "preset.json" in text
