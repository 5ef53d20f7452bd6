"""Tests of notebooks/: each runs top to bottom at its ``SMOKE=1`` size and is saved without outputs.

Executed with nbclient in a ``python3`` kernel of this interpreter (ipykernel, nbclient and nbformat
come with the test extra), on the CPU.
"""

import re
import sys
from pathlib import Path

import ipykernel  # noqa: F401  (the kernel; the test extra installs it)
import nbclient
import nbformat
import pytest
from jupyter_client.kernelspec import KernelSpecManager

NOTEBOOK_DIR = Path(__file__).resolve().parent.parent / "notebooks"
NOTEBOOKS = sorted(NOTEBOOK_DIR.glob("*.ipynb"))
#: What the final code cell of a notebook must print, a regular expression (a notebook not named:
#: any output at all). The quickstart's: the predictor's force MAE, a finite number.
FINAL_OUTPUT = {"quickstart.ipynb": r"Force MAE [^:]*: \d+\.\d+ N"}
#: Figures a notebook displays (a notebook not named: not checked).
FIGURES = {"quickstart.ipynb": 4}
#: Seconds one cell may run (the smoke-sized training cell compiles for a few minutes).
CELL_TIMEOUT_S = 600


def _text(cell) -> str:
    """Everything a code cell printed or displayed as text."""
    parts = []
    for output in cell.get("outputs", []):
        if output.output_type == "stream":
            parts.append(output.text)
        elif output.output_type in ("execute_result", "display_data"):
            parts.append(output.data.get("text/plain", ""))
    return "".join(parts)


def test_notebooks_exist():
    assert NOTEBOOKS, f"no notebook in {NOTEBOOK_DIR}"


def test_python3_kernel_is_this_interpreter():
    # jupyter_client runs a spec whose command is plain "python" with sys.executable; a user-level
    # "python3" spec naming another interpreter would run the notebooks without this environment.
    argv = KernelSpecManager().get_kernel_spec("python3").argv
    assert argv[0] in ("python", "python3", sys.executable), f"kernel python3 runs {argv}, not {sys.executable}"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_is_saved_without_outputs(path):
    notebook = nbformat.read(path, as_version=4)
    nbformat.validate(notebook)
    dirty = [i for i, cell in enumerate(notebook.cells)
             if cell.cell_type == "code" and (cell.outputs or cell.execution_count is not None)]
    assert not dirty, f"{path.name}: code cells {dirty} hold outputs or execution counts; clear them before saving"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.name)
def test_notebook_runs_at_smoke_size(path, tmp_path, monkeypatch):
    # The kernel inherits this process's environment: the tiniest sizes, the CPU, and a private
    # temporary directory so that what the notebook leaves behind can be seen.
    monkeypatch.setenv("SMOKE", "1")
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setenv("TMPDIR", str(scratch))
    notebook = nbformat.read(path, as_version=4)
    client = nbclient.NotebookClient(notebook, timeout=CELL_TIMEOUT_S, kernel_name="python3",
                                     resources={"metadata": {"path": str(path.parent)}})
    client.execute()  # raises CellExecutionError, naming the cell and its traceback, on any error

    code = [cell for cell in notebook.cells if cell.cell_type == "code"]
    final = _text(code[-1])
    expected = FINAL_OUTPUT.get(path.name, "")
    assert final and re.search(expected, final), f"{path.name}: the final cell printed {final!r}, expected {expected!r}"
    figures = sum("image/png" in output.get("data", {}) for cell in code for output in cell.outputs)
    assert figures == FIGURES.get(path.name, figures), f"{path.name} displayed {figures} figures"
    assert not list(scratch.iterdir()), f"{path.name} left {sorted(p.name for p in scratch.iterdir())} behind"
