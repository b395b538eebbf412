"""`sweep LAB --seeds N`: does every known mistake fail its hidden checks at every grading seed?

The mutants are the lab's grading test's own list (``MUTANTS`` in
tests/test_<chNN>_grading.py: student id, TODO, answer cell, reference text, wrong text). For
each mutant the solution notebook with that one edit runs once in a fresh kernel, up to the last
cell its TODO owns; then, for each grading seed, the TODO's own graded cells (every graded cell
of the TODO but its visible check) run again with that seed. A mutant is *caught* at a seed when
one of them fails. The solution runs the same way on every graded cell and must never fail:
a hidden check that fails the reference at some seed is flaky.

The cells run with their reference part, as plain nbgrader runs them (the in-kernel check);
the course grader compares the same values outside the kernel with the same tolerances.
"""
from __future__ import annotations

import argparse
import copy
import importlib
import math
import os
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import nbformat
import numpy as np

from autograder.course import REPO, UsageError, resolve_labs

SEED_ENV = "ORL_GRADING_SEED"


def grading_test(lab: str):
    """The grading test module of ``lab`` (its MUTANTS list): tests/test_<chNN>_grading.py, or
    the grading test whose LAB is ``lab`` (every chapter now has its test_<chNN>_grading.py)."""
    tests = REPO / "tests"
    if str(tests) not in sys.path:
        sys.path.insert(0, str(tests))
    names = [f"test_{lab.split('_')[0]}_grading"] + sorted(p.stem for p in tests.glob("test_*grading.py"))
    for name in dict.fromkeys(names):
        if not (tests / f"{name}.py").exists():
            continue
        module = importlib.import_module(name)
        if getattr(module, "LAB", None) == lab and hasattr(module, "MUTANTS"):
            return module
    raise ValueError(f"no grading test with LAB = {lab!r} and a MUTANTS list in {tests}")


def own_cells(nb, todo: str | None) -> list[int]:
    """Indices of the graded cells a mistake in ``todo`` must fail (all graded cells if None)."""
    out = []
    for i, cell in enumerate(nb.cells):
        meta = cell.get("metadata", {}).get("nbgrader", {})
        gid = meta.get("grade_id", "")
        if cell.cell_type == "code" and meta.get("grade") and not gid.endswith("_visible") \
                and (todo is None or gid.split("_")[0] == todo):
            out.append(i)
    return out


@contextmanager
def _kernel(km):
    """A kernel manager whose kernel is shut down at the end (nbclient leaves a passed-in one running)."""
    try:
        yield km
    finally:
        if km.has_kernel:
            km.shutdown_kernel(now=True)


def catch_count(nb, folder: Path, todo: str | None, seeds: list[int], timeout: int = 300) -> int:
    """At how many of ``seeds`` one of ``todo``'s own graded cells fails in ``nb``."""
    import tempfile
    from jupyter_client import KernelManager
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError
    cells = own_cells(nb, todo)
    if not cells:
        raise ValueError(f"no graded cell belongs to TODO {todo!r}: check the mutant's TODO")
    caught = 0
    with tempfile.TemporaryDirectory() as tmp, _kernel(KernelManager(kernel_name="python3", transport="ipc",
                                                                     ip=f"{tmp}/kernel")) as km:
        # iopub_timeout: on a loaded machine nbclient's 4 s default drops late outputs
        client = NotebookClient(nb, km=km, timeout=timeout, allow_errors=True, iopub_timeout=timeout,
                                resources={"metadata": {"path": str(folder)}})
        with client.setup_kernel():
            for index, cell in enumerate(nb.cells[:cells[-1] + 1]):
                if cell.cell_type == "code":
                    client.execute_cell(cell, index)
            client.allow_errors = False     # from here a failure is the cell's reply, not an output
            # nbclient stores each cell it runs at its index in the notebook: the re-runs and the
            # seed setter run as copies in one extra slot, so the cells themselves stay as written.
            originals = [copy.deepcopy(nb.cells[index]) for index in cells]
            nb.cells.append(nbformat.v4.new_code_cell(""))
            slot = len(nb.cells) - 1
            for seed in seeds:
                client.execute_cell(nbformat.v4.new_code_cell(
                    f"import os as _os\n_os.environ[{SEED_ENV!r}] = '{seed}'"), slot)
                hit = False
                for original in originals:
                    try:
                        client.execute_cell(copy.deepcopy(original), slot)
                    except CellExecutionError:
                        hit = True
                caught += hit
            nb.cells.pop()
    return caught


def sweep_lab(lab: str, n_seeds: int, sweep_seed: int, only: list[str] | None = None,
              mutants=None, log=print) -> bool:
    """Log a line per mutant (and the reference); True when every mutant is caught at every
    seed and the reference passes at every seed."""
    module = grading_test(lab)
    from conftest import mutate        # the grading tests' own way of making a mutant
    seeds = [int(s) for s in np.random.default_rng(sweep_seed).integers(0, 2**31, size=n_seeds)]
    mutants = module.MUTANTS if mutants is None else mutants
    if only:
        unknown = sorted(set(only) - {m[0] for m in mutants})
        if unknown:
            raise ValueError(f"{lab} has no mutant {', '.join(unknown)} ({module.__file__}: "
                         f"{', '.join(m[0] for m in mutants)})")
        mutants = [m for m in mutants if m[0] in only]
    folder = REPO / "solutions" / lab
    log(f"{lab}: {len(mutants)} mutants x {n_seeds} grading seeds (drawn from --sweep-seed {sweep_seed})")
    start = time.perf_counter()
    reference = nbformat.read(folder / f"{lab}.ipynb", as_version=4)
    false_alarms = catch_count(reference, folder, None, seeds)
    ok = false_alarms == 0
    log(f"  {'reference':40s} {'':4s} passes at {n_seeds - false_alarms}/{n_seeds} seeds"
        + ("" if ok else "  <- a hidden check fails the solution: flaky"))
    for student, todo, grade_id, old, new in mutants:
        caught = catch_count(mutate(lab, grade_id, old, new), folder, todo, seeds)
        ok = ok and caught == n_seeds
        log(f"  {student:40s} {todo:4s} caught at {caught}/{n_seeds} seeds ({math.floor(1000 * caught / n_seeds) / 10:g}%)"
            + ("" if caught == n_seeds else "  <- missed at some seeds"))
    log(f"{lab}: {'every mutant caught at every seed' if ok else 'NOT every mutant caught'} "
        f"({time.perf_counter() - start:.0f} s)")
    return ok


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m autograder sweep", description=__doc__.split("\n\n")[0])
    parser.add_argument("labs", nargs="+", help="lab ids (e.g. ch04_policy_constraints)")
    parser.add_argument("--seeds", type=int, default=200, help="grading seeds per mutant (default 200)")
    parser.add_argument("--sweep-seed", type=int, default=0, help="where the grading seeds are drawn from")
    parser.add_argument("--mutant", action="append", help="only this mutant (student id); repeatable")
    args = parser.parse_args(argv)
    if args.seeds < 1:
        parser.error("--seeds must be at least 1")
    os.environ.setdefault("MPLBACKEND", "Agg")
    # Kernels live next to this interpreter, activated or not.
    os.environ["PATH"] = str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", "")
    ok = True
    try:
        labs = resolve_labs(args.labs)
    except UsageError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    broken = False
    for lab in labs:        # one lab's problem does not stop the others
        try:
            ok = sweep_lab(lab, args.seeds, args.sweep_seed, args.mutant) and ok
        except (ValueError, UsageError) as err:
            print(f"error: {err}", file=sys.stderr)
            broken = True
    return 2 if broken else 0 if ok else 1
