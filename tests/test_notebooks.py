"""The notebooks in notebooks/ run from top to bottom without error, each in a fresh kernel.

They are committed without outputs (so no stale result is ever committed); this test
executes them on every test run with nbclient, with a per-cell timeout, and fails on the
first cell that raises. Their kernels use the Agg backend, so figures are built (and
their artists created) but not rendered to PNG. `python notebooks/run_all.py` writes the
rendered outputs for reading.

All notebooks together must stay well inside the CI budget (about 2 minutes on a quiet
2-core machine): one node count per notebook, few distinct scene structures.
"""

from __future__ import annotations

import ast
import importlib.util
import json
import os
import pathlib
import sys
import time

import nbformat
import pytest

NOTEBOOKS = pathlib.Path(__file__).resolve().parent.parent / "notebooks"
PATHS = sorted(NOTEBOOKS.glob("[0-9][0-9]_*.ipynb"))
CELL_TIMEOUT = 300  # seconds; a cell that hangs fails the test instead of stalling CI
KERNEL = "elasticurve-notebook-tests"
X64 = 'jax.config.update("jax_enable_x64", True)'
# The reprs of matplotlib objects, which a cell shows when its last line returns one.
MATPLOTLIB_REPRS = ("Text(", "[<matplotlib", "<matplotlib", "(<Figure", "<Figure", "<Axes", "[<Axes",
                    "(<Axes", "<mpl_toolkits", "[Text(", "<Line2D", "[<mpl_toolkits")
# Calls whose value is a matplotlib object (ax.set_title(...) returns a Text).
PLOTTING_CALLS = ("set_title", "set_xlabel", "set_ylabel", "set_zlabel", "suptitle", "legend", "plot",
                  "scatter", "text", "annotate", "colorbar", "imshow", "pcolormesh", "axhline", "axvline",
                  "savefig", "subplots", "figure")


def _run_all():
    spec = importlib.util.spec_from_file_location("notebooks_run_all", NOTEBOOKS / "run_all.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def kernel_name(tmp_path_factory):
    """A kernelspec for this very interpreter, with the Agg backend: the notebooks then run
    against the elasticurve under test, whatever other 'python3' kernels are installed."""
    root = tmp_path_factory.mktemp("jupyter")
    spec = root / "kernels" / KERNEL
    spec.mkdir(parents=True)
    (spec / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "elasticurve notebook tests",
        "language": "python",
        "env": {"MPLBACKEND": "Agg"},
    }))
    previous = os.environ.get("JUPYTER_PATH")
    os.environ["JUPYTER_PATH"] = str(root) + ("" if previous is None else os.pathsep + previous)
    yield KERNEL
    if previous is None:
        os.environ.pop("JUPYTER_PATH", None)
    else:
        os.environ["JUPYTER_PATH"] = previous


def test_all_seven_notebooks_are_there():
    names = [p.name[:2] for p in PATHS]
    assert names == ["01", "02", "03", "04", "05", "06", "07"], names


@pytest.mark.parametrize("path", PATHS, ids=lambda p: p.stem)
def test_committed_without_outputs(path):
    notebook = nbformat.read(path, as_version=4)
    nbformat.validate(notebook)
    for index, cell in enumerate(notebook.cells):
        if cell.cell_type == "code":
            assert cell.outputs == [] and cell.execution_count is None, (
                f"{path.name} cell {index} carries outputs: strip them with "
                f"`python notebooks/run_all.py --strip` before committing")


@pytest.mark.parametrize("path", PATHS, ids=lambda p: p.stem)
def test_no_cell_ends_on_a_bare_matplotlib_call(path):
    """A last line like `ax.set_title(...)` prints `Text(0.5, 1.0, ...)` under the picture;
    such cells end with `;` (or assign the value)."""
    notebook = nbformat.read(path, as_version=4)
    for index, cell in enumerate(notebook.cells):
        if cell.cell_type != "code" or cell.source.rstrip().endswith(";"):
            continue
        body = ast.parse(cell.source).body
        last = body[-1] if body else None
        if isinstance(last, ast.Expr) and isinstance(last.value, ast.Call):
            func = last.value.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            assert name not in PLOTTING_CALLS, f"{path.name} cell {index} ends on {name}(...) without ';'"


@pytest.mark.parametrize("path", PATHS, ids=lambda p: p.stem)
def test_first_code_cell_enables_float64(path):
    notebook = nbformat.read(path, as_version=4)
    first = next(cell for cell in notebook.cells if cell.cell_type == "code")
    assert X64 in first.source


@pytest.mark.parametrize("path", PATHS, ids=lambda p: p.stem)
def test_notebook_executes(path, kernel_name):
    run_all = _run_all()
    notebook = nbformat.read(path, as_version=4)
    start = time.perf_counter()
    run_all.execute(notebook, NOTEBOOKS, timeout=CELL_TIMEOUT, kernel_name=kernel_name)
    elapsed = time.perf_counter() - start
    print(f"{path.name}: {elapsed:.1f} s")
    # A solve that unexpectedly stops converging changes the numbers a notebook reports;
    # notebooks pass warn=False where non-convergence is part of the story.
    for index, cell in enumerate(notebook.cells):
        for output in cell.get("outputs", []):
            text = output.get("text", "") if output.get("output_type") == "stream" else ""
            assert "did not converge" not in text, f"{path.name} cell {index}: {text.strip()}"
            if output.get("output_type") == "execute_result":
                shown = "".join(output.get("data", {}).get("text/plain", ""))
                assert not shown.startswith(MATPLOTLIB_REPRS), f"{path.name} cell {index} shows {shown[:60]!r}"
