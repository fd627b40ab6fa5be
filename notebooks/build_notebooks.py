"""Executes the notebooks of this folder from their jupytext percent sources (``0*.py``) through a Jupyter kernel.

    python notebooks/build_notebooks.py                 # execute all three at full size, save with outputs
    python notebooks/build_notebooks.py 03_tabular_vs_dqn
    EMS_NOTEBOOK_BUDGET=small python notebooks/build_notebooks.py --no-save   # smoke run, nothing written
    python notebooks/build_notebooks.py --build-only    # cells only, no outputs

The ``.py`` files are the sources: edit them (or pair them in Jupyter with jupytext) and run this to write
the ``.ipynb`` beside each, with outputs. The notebooks only import from the package (``ems``, ``envs``,
``agents``, ``experiments``) and plot. ``EMS_NOTEBOOK_BUDGET=small`` (set by ``tests/test_notebooks.py``)
shrinks seeds, episodes, the cycle and the DP grid so that each notebook runs in seconds; without it they
run at the sizes stated in their cells.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import jupytext
import nbformat

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
BUDGET_VAR = "EMS_NOTEBOOK_BUDGET"
NAMES = sorted(p.stem for p in HERE.glob("0*.py"))
KERNELSPEC = {"name": "python3", "display_name": "Python 3 (ipykernel)", "language": "python"}


def read_source(name: str):
    """The notebook ``name`` as its percent source states it, without outputs."""
    nb = jupytext.read(HERE / f"{name}.py", fmt="py:percent")
    for i, cell in enumerate(nb.cells):
        cell.id = f"cell-{i:02d}"  # stable ids: a rebuild changes only what changed
    nb.metadata = {"kernelspec": KERNELSPEC, "language_info": {"name": "python"}}
    return nb


def execute(nb, timeout: int | None = None):
    """Run every cell of ``nb`` in a fresh kernel of this interpreter, from the repository root (in place).

    The kernel is ``python3`` resolved to ``sys.executable`` (ipykernel's own spec), whatever kernelspecs
    the user has installed; it inherits this process's environment, and so ``EMS_NOTEBOOK_BUDGET``.
    """
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import AsyncKernelManager
    from nbclient import NotebookClient

    with tempfile.TemporaryDirectory() as empty:
        ksm = KernelSpecManager(kernel_dirs=[empty])  # no installed specs: python3 is this interpreter
        km = AsyncKernelManager(kernel_name="python3", kernel_spec_manager=ksm)
        NotebookClient(nb, km=km, timeout=timeout, kernel_name="python3",
                       resources={"metadata": {"path": str(ROOT)}}).execute()
    return nb


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("names", nargs="*", help=f"notebooks to build (default: all of {', '.join(NAMES)})")
    parser.add_argument("--build-only", action="store_true", help="write the cells without executing them")
    parser.add_argument("--no-save", action="store_true", help="execute without writing the notebooks")
    parser.add_argument("--timeout", type=int, default=None, help="seconds per cell (default: no limit)")
    args = parser.parse_args(argv)
    unknown = sorted(set(args.names) - set(NAMES))
    if unknown:
        parser.error(f"no notebook source {', '.join(unknown)} (have {', '.join(NAMES)})")
    budget = os.environ.get(BUDGET_VAR) or "full"
    for name in args.names or NAMES:
        nb = read_source(name)
        if not args.build_only:
            t0 = time.perf_counter()
            execute(nb, args.timeout)
            wall = time.perf_counter() - t0
            nb.metadata["ems"] = {"budget": budget, "wall_s": round(wall, 1)}
            print(f"{name}: executed at the {budget} budget in {wall:.1f} s", file=sys.stderr)
        if not args.no_save:
            nbformat.write(nb, HERE / f"{name}.ipynb")
    return 0


if __name__ == "__main__":
    sys.exit(main())
