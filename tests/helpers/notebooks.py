"""Executing the analysis notebooks (``notebooks/*.ipynb``) as CI does: nbclient, a python3
kernel of this interpreter, on a given results dir."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import nbformat
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parents[2] / "notebooks"


def execute_notebook(
    name: str, results_dir: Path, monkeypatch, cache_dir: Path | None = None
) -> nbformat.NotebookNode:
    """``notebooks/<name>`` executed on ``results_dir`` (errors raise); returns the notebook with
    its outputs."""
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    # the kernel inherits this environment: the results dir, and this interpreter's python first
    monkeypatch.setenv("INMP_RESULTS_DIR", str(results_dir))
    monkeypatch.setenv("INMP_CACHE_DIR", str(cache_dir or results_dir / "cache"))
    monkeypatch.setenv("MPLBACKEND", "module://matplotlib_inline.backend_inline")
    monkeypatch.setenv(
        "PATH", f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
    )
    NotebookClient(
        nb,
        timeout=120,
        kernel_name="python3",
        allow_errors=False,
        resources={"metadata": {"path": str(NOTEBOOKS)}},
    ).execute()
    return nb


def notebook_outputs(nb) -> list:
    """Every output of the notebook's code cells, in order."""
    return [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
