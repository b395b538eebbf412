"""Shared helpers: paths, notebook execution, and in-process loading of reference code."""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import jupytext
import nbformat
import pytest
from nbclient import NotebookClient

REPO = Path(__file__).resolve().parents[1]
LAB = "ch02_ood_overestimation"
os.environ.setdefault("MPLBACKEND", "Agg")
# Kernels and nbgrader's alembic live next to this interpreter, activated or not.
os.environ["PATH"] = str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", "")


def execute(path: Path, timeout: int = 120, store_widget_state: bool = True):
    """Run a notebook in a fresh kernel (errors allowed); returns (notebook, seconds)."""
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3", allow_errors=True,
                            store_widget_state=store_widget_state,
                            resources={"metadata": {"path": str(path.parent)}})
    start = time.perf_counter()
    client.execute()
    return nb, time.perf_counter() - start


def errors(nb) -> list[tuple[str, str, str]]:
    """(cell id, exception name, message) for every error output."""
    return [(cell.id, out.ename, out.evalue) for cell in nb.cells if cell.cell_type == "code"
            for out in cell.outputs if out.output_type == "error"]


def load_reference(lab: str = LAB) -> dict:
    """Execute the solution's code cells in-process; returns its namespace."""
    nb = jupytext.read(REPO / "solutions" / lab / f"{lab}.pct.py", fmt="py:percent")
    ns: dict = {"__name__": f"reference_{lab}"}
    cwd = os.getcwd()
    os.chdir(REPO / "solutions" / lab)
    try:
        for cell in nb.cells:
            if cell.cell_type == "code":
                exec(compile(cell.source, f"<{lab}:{cell.get('id', '?')}>", "exec"), ns)
    finally:
        os.chdir(cwd)
        import matplotlib.pyplot as plt
        plt.close("all")
    return ns


@pytest.fixture(scope="session")
def reference():
    return load_reference()
