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
# torch as it runs on an x86-64 without AVX2/AVX-512 (whatever this CPU has): the tests whose
# results depend on the CPU run once natively and once like this, so a result that holds
# only on the machine that made it is caught there
ANOTHER_CPU = {"ATEN_CPU_CAPABILITY": "default", "ONEDNN_MAX_CPU_ISA": "SSE41"}
os.environ.setdefault("MPLBACKEND", "Agg")
# Kernels and nbgrader's alembic live next to this interpreter, activated or not.
os.environ["PATH"] = str(Path(sys.executable).parent) + os.pathsep + os.environ.get("PATH", "")


def execute(path: Path, timeout: int = 120, store_widget_state: bool = True):
    """Run a notebook in a fresh kernel (errors allowed); returns (notebook, seconds)."""
    nb = nbformat.read(path, as_version=4)
    client = NotebookClient(nb, timeout=timeout, kernel_name="python3", allow_errors=True, iopub_timeout=timeout,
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


# --- grading a lab's reference, blank lab and mutants in one batch ----------------------

def mutate(lab: str, grade_id: str, old, new) -> nbformat.NotebookNode:
    """The lab's solution with one answer cell edited; ``old``/``new`` may be tuples of edits."""
    nb = nbformat.read(REPO / "solutions" / lab / f"{lab}.ipynb", as_version=4)
    cell = next(c for c in nb.cells if c.metadata.get("nbgrader", {}).get("grade_id") == grade_id)
    olds, news = (old, new) if isinstance(old, tuple) else ((old,), (new,))
    for o, n in zip(olds, news, strict=True):
        assert cell.source.count(o) == 1, f"mutant text not found once in {grade_id}: {o!r}"
        cell.source = cell.source.replace(o, n)
    return nb


# Every grading batch draws a fresh seed for the hidden checks' inputs: a failing test of a
# lab's grading module names its batch's seed (a report section) so the run can be replayed
# exactly with ORL_GRADING_SEED=<seed> python -m pytest tests/test_<lab>_grading.py.
REPLAY_ENV = "ORL_GRADING_SEED"
GRADING_SEEDS: dict[str, str] = {}
# The output folder of each lab's last grade_mutants batch (feedback/<student>.html, grades.csv).
GRADING_OUTS: dict[str, Path] = {}


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    outcome = yield
    report = outcome.get_result()
    # only for a test whose module grades its LAB with grade_mutants: the env replays that batch
    module = getattr(item, "module", None)
    lab = getattr(module, "LAB", None)
    if report.failed and lab in GRADING_SEEDS and getattr(module, "grade_mutants", None) is grade_mutants:
        seed = GRADING_SEEDS[lab]
        report.sections.append(("grading seed", f"{lab}: {seed} (replay: {REPLAY_ENV}={seed} "
                                                f"python -m pytest {item.path.relative_to(REPO)})"))


def grade_mutants(lab: str, mutants, tmp_path_factory, missing_student: bool = True) -> dict:
    """Grade, in one grade_lab run as a TA would, the reference (nbgrader layout), the blank
    lab (flat LMS layout), optionally a student with no notebook, and every mutant
    (student, todo, grade_id, old, new); returns grades.csv rows by student."""
    import csv
    import shutil
    from autograder.grade import grade_lab
    subs = tmp_path_factory.mktemp("submissions")
    (subs / "reference" / lab).mkdir(parents=True)
    shutil.copy(REPO / "solutions" / lab / f"{lab}.ipynb", subs / "reference" / lab / f"{lab}.ipynb")
    shutil.copy(REPO / "labs" / lab / f"{lab}.ipynb", subs / "blank.ipynb")
    if missing_student:
        (subs / "no_notebook").mkdir()
    for student, _, grade_id, old, new in mutants:
        (subs / student).mkdir()
        nbformat.write(mutate(lab, grade_id, old, new), subs / student / f"{lab}.ipynb")
    out = tmp_path_factory.mktemp("out")
    if os.environ.get(REPLAY_ENV):       # replay a red run's grading seed (see GRADING_SEEDS)
        (out / "seed.txt").write_text(os.environ[REPLAY_ENV].strip() + "\n")
    grade_lab(lab, subs, out)
    GRADING_SEEDS[lab] = (out / "seed.txt").read_text().strip()
    GRADING_OUTS[lab] = out
    with open(out / "grades.csv", encoding="utf-8") as fh:
        rows = {row["student_id"]: row for row in csv.DictReader(fh)}
    print("\n" + "\n".join(f"{s:34s} {r['total']:>5} / {r['max']}  {r['status']}" for s, r in rows.items()))
    return rows


def cells(row) -> dict:
    """The points of every graded cell in a grades.csv row."""
    return {k: float(v) for k, v in row.items() if k.startswith("q") and v != ""}


def assert_loses_its_todo_only(graded: dict, student: str, todo: str, downstream: dict) -> None:
    """A mistake in ``todo`` loses (at least) its hidden points, and nothing of TODOs that do
    not build on it (``downstream[todo]``: the TODOs whose code calls it, each a TODO prefix
    such as "q3" for all its cells, or one graded cell's grade_id such as "q3_visible")."""
    full = cells(graded["reference"])
    got = cells(graded[student])
    own = {c for c in full if c.split("_")[0] == todo}
    lost = {c for c in full if got[c] < full[c]}
    # Visible checks may miss a subtle mistake; the hidden ones must not.
    must_lose = {c for c in own if not c.endswith("_visible")}
    assert must_lose <= lost, f"{student} kept points it should lose: {sorted(must_lose - lost)}"
    allowed = own | {c for c in full if c.split("_")[0] in downstream[todo] or c in downstream[todo]}
    assert lost <= allowed, f"{student} lost points of unrelated TODOs: {sorted(lost - allowed)}"


def assert_loses_exactly(graded: dict, student: str, todo: str) -> None:
    """The total drops by exactly the points of ``todo``'s cells."""
    import json
    import pytest
    ref, got = graded["reference"], graded[student]
    own = sum(v for c, v in cells(ref).items() if c.split("_")[0] == todo)
    assert own > 0 and float(ref["total"]) - float(got["total"]) == pytest.approx(own), json.dumps(got)


# --- no sandboxed kernel outlives the suite ----------------------------------------------
# A grading run that loses track of a kernel (its sandbox's init reparented to pid 1, an idle
# kernel under it) costs a TA memory on every batch. The suite counts such orphans started
# during this run and fails if any is left when it ends.

def _stat(pid) -> tuple[str, int, int] | None:
    """(name, parent pid, start time) of a process, None once it is gone or a zombie."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()
    return None if fields[0] == "Z" else (text[text.index("(") + 1:text.rindex(")")], int(fields[1]), int(fields[19]))


def orphaned_sandbox_kernels(since: int) -> list[int]:
    """Kernels started after ``since`` whose only ancestors are bubblewrap processes (none of
    the grader's own processes is alive above them)."""
    found = []
    for proc in Path("/proc").glob("[0-9]*"):
        try:
            if b"ipykernel_launcher" not in (proc / "cmdline").read_bytes():
                continue
        except OSError:
            continue
        me = _stat(proc.name)
        if me is None or me[2] < since:
            continue
        parent, bwraps = me[1], 0
        while parent > 1 and (up := _stat(parent)) is not None and up[0] == "bwrap":
            parent, bwraps = up[1], bwraps + 1
        if bwraps and parent <= 1:
            found.append(int(proc.name))
    return found


def pytest_sessionfinish(session, exitstatus):
    me = _stat(os.getpid())
    if me is None or not Path("/proc").is_dir():
        return
    deadline = time.time() + 15          # a kernel killed in the last test may still be dying
    while (left := orphaned_sandbox_kernels(me[2])) and time.time() < deadline:
        time.sleep(0.5)
    if left:
        import signal
        reporter = session.config.pluginmanager.get_plugin("terminalreporter")
        if reporter:
            reporter.write_line(f"FAILED: {len(left)} sandboxed kernel(s) outlived the grading runs of this "
                                f"suite (pids {left}); killed now", red=True)
        for pid in left:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pass
        session.exitstatus = 1
