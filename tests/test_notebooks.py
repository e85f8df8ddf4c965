"""The notebooks run top to bottom through a real Jupyter kernel, at the reduced size
(``ILQG_RS_QUICK=1``), and are committed without outputs."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

NOTEBOOKS = Path(__file__).resolve().parent.parent / "notebooks"
NAMES = ["quickstart.ipynb", "parameter_study.ipynb"]

# jupyter_core warns (DeprecationWarning) about its directories unless this is set; warnings are
# errors in this suite. Set before nbclient imports jupyter_core.
os.environ.setdefault("JUPYTER_PLATFORM_DIRS", "1")


@pytest.mark.parametrize("name", NAMES)
def test_notebook_is_committed_without_outputs(name):
    document = json.loads((NOTEBOOKS / name).read_text(encoding="utf-8"))
    for cell in document["cells"]:
        if cell["cell_type"] == "code":
            assert cell["outputs"] == [] and cell["execution_count"] is None, cell["source"][:80]


@pytest.mark.parametrize("name", NAMES)
def test_notebook_executes_quickly(name, tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    pytest.importorskip("ipykernel")
    # The kernel inherits the environment: the reduced size, a scratch study directory, and
    # a non-interactive matplotlib.
    monkeypatch.setenv("ILQG_RS_QUICK", "1")
    monkeypatch.setenv("ILQG_RS_STUDY_DIR", str(tmp_path))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    notebook = nbformat.read(NOTEBOOKS / name, as_version=4)
    client = nbclient.NotebookClient(
        notebook,
        kernel_name="python3",
        timeout=240,
        resources={"metadata": {"path": str(tmp_path)}},
    )
    client.execute()
    errors = [
        output
        for cell in notebook.cells
        if cell.cell_type == "code"
        for output in cell.get("outputs", [])
        if output.get("output_type") == "error"
    ]
    assert not errors
