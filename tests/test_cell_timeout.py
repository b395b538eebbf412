"""A cell past its time bound is stopped and the notebook goes on: a slow or endless TODO
costs that TODO's cells (and the cells that use it), never the independent ones after it.
A kernel that ignores the interrupt is still stopped by the notebook's own bound."""
import csv

import nbformat
import pytest

from conftest import REPO, cells

LAB = "ch00_runaway_bandit"
SOLUTION = REPO / "solutions" / LAB / f"{LAB}.ipynb"
CELL_TIMEOUT, TIMEOUT = 5, 45
# ch00's dependency map (tests/test_ch00_grading.py): q4's function is used by q5 only
Q4_USERS = {"q4", "q5"}


def with_source(grade_id: str, source: str) -> nbformat.NotebookNode:
    nb = nbformat.read(SOLUTION, as_version=4)
    next(c for c in nb.cells if c.metadata.get("nbgrader", {}).get("grade_id") == grade_id).source = source
    return nb


def with_cell_after(grade_id: str, source: str) -> nbformat.NotebookNode:
    nb = nbformat.read(SOLUTION, as_version=4)
    at = next(i for i, c in enumerate(nb.cells) if c.metadata.get("nbgrader", {}).get("grade_id") == grade_id)
    nb.cells.insert(at + 1, nbformat.v4.new_code_cell(source))
    return nb


STUDENTS = {
    "reference": nbformat.read(SOLUTION, as_version=4),
    # TODO 4's function never returns: every cell that calls it is stopped after 5 s
    "endless_q4": with_source("q4_logged_support",
                              "def logged_support(actions, logged_actions, tau):\n"
                              "    while True:\n        pass\n"),
    # a cell of the student's own that sleeps: stopped, nothing graded is lost
    "sleepy_cell": with_cell_after("q1_hidden", "import time\ntime.sleep(10_000)"),
    # a kernel that ignores the interrupt: the notebook's bound ends it (status timeout)
    "deaf_loop": with_cell_after("q1_hidden", "import signal\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\n"
                                              "while True:\n    pass"),
}


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    from autograder.grade import grade_lab
    subs = tmp_path_factory.mktemp("subs")
    for name, nb in STUDENTS.items():
        (subs / name).mkdir()
        nbformat.write(nb, subs / name / f"{LAB}.ipynb")
    out = tmp_path_factory.mktemp("out")
    grade_lab(LAB, subs, out, timeout=TIMEOUT, cell_timeout=CELL_TIMEOUT)
    with open(out / "grades.csv", encoding="utf-8") as fh:
        return {r["student_id"]: r for r in csv.DictReader(fh)}


def test_an_endless_todo_costs_its_own_cells_and_their_users_only(graded):
    full, got = cells(graded["reference"]), cells(graded["endless_q4"])
    row = graded["endless_q4"]
    assert row["status"] == "graded", row
    lost = {c for c in full if got[c] < full[c]}
    assert lost and {c.split("_")[0] for c in lost} <= Q4_USERS, f"lost {sorted(lost)}"
    assert "q4_hidden" in lost and got["q6_check"] == full["q6_check"], "the question after it must still count"
    assert f"ran longer than {CELL_TIMEOUT} s and was stopped" in row["reason"] and "q4_visible" in row["reason"], row


def test_a_sleeping_cell_of_its_own_is_stopped_and_costs_nothing(graded):
    row = graded["sleepy_cell"]
    assert row["status"] == "graded" and row["total"] == row["max"], row
    assert "cell " in row["reason"] and "was stopped" in row["reason"], row


def test_a_kernel_that_ignores_the_interrupt_is_ended_by_the_notebook_bound(graded):
    row = graded["deaf_loop"]
    assert row["status"] == "timeout" and f"longer than {TIMEOUT:g} s" in row["reason"], row
    assert float(row["q1_hidden"]) == 2, "what ran before the loop still counts"
