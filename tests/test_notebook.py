"""The tutorial notebook runs top to bottom in quick mode, every assertion in it holding."""

from pathlib import Path

import nbformat
import pytest

import notebook_run

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_tutorial_executes_in_quick_mode_without_error():
    """Run in a thread from the suite's start (tests/notebook_run.py); waited for here."""
    nb = nbformat.read(ROOT / "tutorial.ipynb", as_version=4)
    assert nb.cells[1].metadata.get("tags") == ["parameters"]
    assert 'QUICK = os.environ.get("MSE2C_QUICK") == "1"' in nb.cells[1].source
    nb = notebook_run.result()             # raises CellExecutionError on any error
    outputs = [o for cell in nb.cells if cell.cell_type == "code" for o in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert "quick mode" in text and "checks, worst error" in text


def test_committed_notebook_has_no_errors_warnings_or_timestamps():
    nb = nbformat.read(ROOT / "tutorial.ipynb", as_version=4)
    code = [cell for cell in nb.cells if cell.cell_type == "code"]
    assert code and all(cell.outputs for cell in code if cell.source.strip())  # a full run
    for i, cell in enumerate(nb.cells):
        assert "execution" not in cell.metadata, f"cell {i} stores execution timestamps"
    outputs = [o for cell in code for o in cell.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    assert not [o for o in outputs if o.output_type == "stream" and o.name == "stderr"]
