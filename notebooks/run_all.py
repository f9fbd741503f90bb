"""Execute the notebooks in place, so that they carry rendered outputs, or strip them.

    python notebooks/run_all.py                 # run every notebook, write outputs into it
    python notebooks/run_all.py 02 05           # only the notebooks whose names start so
    python notebooks/run_all.py --strip         # remove all outputs (what is committed)

The repository keeps the notebooks without outputs, so that no stale result is ever
committed; `tests/test_notebooks.py` executes them on every test run. Run this script
when you want to read the notebooks with their pictures, and `--strip` before committing.
Each notebook runs in a fresh kernel with its own directory as the working directory.
"""

from __future__ import annotations

import argparse
import pathlib
import resource
import sys
import time

import nbformat

HERE = pathlib.Path(__file__).resolve().parent


def notebook_paths(prefixes=()):
    """The numbered notebooks in this directory, in order, filtered by name prefixes."""
    paths = sorted(HERE.glob("[0-9][0-9]_*.ipynb"))
    if prefixes:
        paths = [p for p in paths if any(p.name.startswith(prefix) for prefix in prefixes)]
    return paths


def execute(notebook, workdir, timeout=600, kernel_name="python3", env=None):
    """Run every cell of `notebook` (an nbformat node, changed in place) in a fresh kernel.

    Raises nbclient's CellExecutionError on the first failing cell.
    """
    from nbclient import NotebookClient

    client = NotebookClient(notebook, timeout=timeout, kernel_name=kernel_name,
                            resources={"metadata": {"path": str(workdir)}})
    if env is None:
        client.execute()
    else:
        client.execute(env=env)
    return notebook


def strip(notebook):
    """Remove outputs, execution counts and execution timing metadata (in place)."""
    for cell in notebook.cells:
        if cell.cell_type == "code":
            cell.outputs = []
            cell.execution_count = None
        cell.metadata.pop("execution", None)
    return notebook


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("prefixes", nargs="*", help="notebook name prefixes, e.g. 02 05 (default: all)")
    parser.add_argument("--strip", action="store_true", help="only remove outputs, do not execute")
    parser.add_argument("--timeout", type=int, default=600, help="per-cell timeout in seconds")
    args = parser.parse_args(argv)
    paths = notebook_paths(args.prefixes)
    if not paths:
        print("no notebook matches", args.prefixes, file=sys.stderr)
        return 1
    for path in paths:
        notebook = nbformat.read(path, as_version=4)
        if args.strip:
            nbformat.write(strip(notebook), path)
            print(f"stripped {path.name}")
            continue
        start = time.perf_counter()
        cpu = resource.getrusage(resource.RUSAGE_CHILDREN)  # the kernel is a child process
        execute(notebook, path.parent, timeout=args.timeout)
        used = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu_time = (used.ru_utime - cpu.ru_utime) + (used.ru_stime - cpu.ru_stime)
        nbformat.write(notebook, path)
        wall = time.perf_counter() - start
        print(f"{path.name}: executed in {wall:.1f} s ({cpu_time:.1f} s CPU in the kernel)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
