"""A batch is judged completely whatever order its jobs finish in.

Before: a student whose notebook finished before the reference run stayed `waiting` and was
never judged (KeyError in grade_lab, no grades.csv), at random. Here one real batch is run,
every worker result is recorded, and the same results are then handed back to grade_lab in
forced orders (reference first, in the middle, last; a single student; a failing reference):
every order must give the recorded run's grades.csv, row for row.
"""
import csv
import shutil

import nbformat
import pytest

from autograder import grade
from autograder.course import UsageError
from autograder.grade import grade_lab
from conftest import LAB, REPO, mutate

SOLUTION = REPO / "solutions" / LAB / f"{LAB}.ipynb"
BLANK = REPO / "labs" / LAB / f"{LAB}.ipynb"
REF = "_reference"


def read(out):
    with open(out / "grades.csv", encoding="utf-8") as fh:
        return {r["student_id"]: r for r in csv.DictReader(fh)}


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """(submissions, {student or _reference: worker result}, grades.csv rows, seed file) of one
    real batch: a complete notebook, a blank one, and a wrong TODO 1."""
    subs = tmp_path_factory.mktemp("subs")
    shutil.copy(SOLUTION, subs / "complete.ipynb")
    shutil.copy(BLANK, subs / "blank.ipynb")
    nbformat.write(mutate(LAB, "q1_naive_td_target", "np.asarray(q_next, dtype=float).max(axis=1)",
                          "np.asarray(q_next, dtype=float).mean(axis=1)"), subs / "wrong_q1.ipynb")
    results = {}
    real = grade._execute

    def spy(batch, todo, progress):
        for sub, key, result, flags in real(batch, todo, progress):
            results[sub.student if sub else REF] = result
            yield sub, key, result, flags

    out = tmp_path_factory.mktemp("out")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(grade, "_execute", spy)
        grade_lab(LAB, subs, out, workers=2)
    assert set(results) == {REF, "complete", "blank", "wrong_q1"}
    rows = read(out)
    assert float(rows["complete"]["total"]) == float(rows["complete"]["max"]) > float(rows["wrong_q1"]["total"]) > 0
    return subs, results, rows, out / "seed.txt", out


def replay(results: dict, order: list[str]):
    """An _execute that finishes the batch's jobs in ``order`` (names; _reference included)."""
    def execute(batch, todo, progress):
        by_name = {(sub.student if sub else REF): (sub, key, flags) for sub, key, _, flags in todo}
        assert set(by_name) == set(order), (sorted(by_name), order)
        for name in order:
            sub, key, flags = by_name[name]
            yield sub, key, results[name], flags
    return execute


def regrade(recorded, tmp_path, order, students=None, results=None):
    subs, recorded_results, _, seed, _ = recorded
    if students is not None:           # a batch of only these students
        folder = tmp_path / "subset"
        folder.mkdir()
        for name in students:
            shutil.copy(subs / f"{name}.ipynb", folder / f"{name}.ipynb")
        subs = folder
    out = tmp_path / "out"
    out.mkdir()
    shutil.copy(seed, out / "seed.txt")       # the recorded run's grading seed
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(grade, "_execute", replay(results or recorded_results, order))
        grade_lab(LAB, subs, out, workers=2)
    return read(out)


@pytest.mark.parametrize("order", [
    [REF, "complete", "blank", "wrong_q1"],           # reference first
    ["wrong_q1", REF, "blank", "complete"],           # in the middle
    ["blank", "complete", "wrong_q1", REF],           # last: everyone waited
    ["complete", "wrong_q1", "blank", REF],
], ids=["reference-first", "reference-second", "reference-last", "reference-last-2"])
def test_every_completion_order_gives_the_same_grades(recorded, tmp_path, order):
    assert regrade(recorded, tmp_path, order) == recorded[2]


@pytest.mark.parametrize("student", ["blank", "complete"])
@pytest.mark.parametrize("reference_last", [True, False], ids=["reference-last", "reference-first"])
def test_a_single_student_batch_is_judged_in_either_order(recorded, tmp_path, student, reference_last):
    order = [student, REF] if reference_last else [REF, student]
    rows = regrade(recorded, tmp_path, order, students=[student])
    assert rows == {student: recorded[2][student]}


@pytest.mark.parametrize("order", [["blank", REF, "complete", "wrong_q1"], [REF, "blank", "complete", "wrong_q1"]])
def test_a_failing_reference_stops_the_batch_with_its_reason(recorded, tmp_path, order):
    results = dict(recorded[1])
    results[REF] = {**results[REF], "state": "died", "reason": "the kernel died"}
    with pytest.raises(UsageError, match="does not run cleanly"):
        regrade(recorded, tmp_path, order, results=results)


def test_a_single_blank_notebook_into_a_fresh_out_is_graded(tmp_path):
    """The issue's reproduction (5 crashes in 5 runs before), as a real run, no replay."""
    subs = tmp_path / "subs"
    subs.mkdir()
    shutil.copy(BLANK, subs / "blank.ipynb")
    grade_lab(LAB, subs, tmp_path / "out", workers=2)
    row = read(tmp_path / "out")["blank"]
    assert row["status"] == "graded" and float(row["total"]) == 0


def test_feedback_names_each_check_and_blames_the_todo_a_failure_comes_from(recorded):
    """wrong_q1 has TODO 1 wrong: TODO 3's visible check (the lecture's numbers, computed with the
    student's naive_td_target) fails through it and says so; TODO 3's hidden check, which runs
    overestimation with the grader's TD targets, passes."""
    import re
    page = (recorded[4] / "feedback" / "wrong_q1.html").read_text(encoding="utf-8")
    contents = re.findall(r'<li><a href="#([^"]+)">([^<]+)</a>', page)
    assert contents and not [t for _, t in contents if t == "Test cell"], contents
    assert ("q3_hidden", "TODO 3 — hidden checks") in contents, contents
    assert page.split("TODO 3 — hidden checks (q3_hidden)", 1)[1].split("[course grader]", 1)[0].startswith(": ✔ passed")
    hint = page.split("TODO 3 — visible checks (q3_visible)", 1)[1].split("[course grader]", 1)[0]
    assert "depends on naive_td_target (TODO 1), which failed its own checks" in " ".join(hint.split()), hint
    complete = (recorded[4] / "feedback" / "complete.html").read_text(encoding="utf-8")
    assert "depends on" not in complete
    assert all(len(line) <= 200 for line in re.findall(r"\[course grader\][^<]*", page)[0].splitlines())


def test_a_hidden_check_that_swaps_in_the_graders_version_blames_no_earlier_todo():
    """TODO 2's hidden check runs g with the grader's f (rebound at the cell's top level), so
    with TODO 1 and 2 both wrong its failure is TODO 2's own; the visible check, which runs g
    on the student's f, still points at TODO 1."""
    import nbformat
    from autograder import hints

    def cell(gid, src, solution=False, grade=False):
        return nbformat.v4.new_code_cell(src, metadata={"nbgrader": {
            "grade_id": gid, "solution": solution, "grade": grade, "locked": not solution}})
    nb = nbformat.v4.new_notebook(cells=[
        cell("q1_f", "def f(x):\n    return x + 1\n", solution=True),
        cell("q2_g", "def g(x):\n    return 2 * f(x)\n", solution=True),
        cell("q2_visible", "# Visible checks for TODO 2.\nassert g(1) == 4\n", grade=True),
        cell("q2_hidden", "# Hidden checks for TODO 2.\ndef _graders_f(x):\n    return x + 1\n"
                          "_theirs = {'f': globals().get('f')}\nf, = (_graders_f,)\n"
                          "try:\n    _out = g(3)\nfinally:\n    globals().update(_theirs)\n", grade=True),
    ])
    deps = hints.dependencies(nb)
    assert deps["q2_visible"] == [("f", "1")], deps
    assert deps["q2_hidden"] == [], deps
    both_wrong = {"q1_hidden": {"passed": False}, "q2_visible": {"passed": False}, "q2_hidden": {"passed": False}}
    assert hints.blame("q2_hidden", both_wrong, deps) == ""
    assert "depends on f (TODO 1)" in hints.blame("q2_visible", both_wrong, deps)


def test_a_check_that_calls_a_given_helper_depends_on_the_todo_the_helper_calls():
    """ch03's shape: a given cell defines h, which calls TODO 1's f; a check of TODO 2 that
    calls h (not f) still depends on TODO 1, and a given helper is never named as a TODO."""
    import nbformat
    from autograder import hints

    def cell(gid, src, solution=False, grade=False):
        return nbformat.v4.new_code_cell(src, metadata={"nbgrader": {
            "grade_id": gid, "solution": solution, "grade": grade, "locked": not solution}})
    given = nbformat.v4.new_code_cell("# Given.\ndef h(x):\n    return f(x)[0]\n\ndef plain(x):\n    return x\n",
                                      metadata={"nbgrader": {"grade_id": "given", "solution": False,
                                                             "grade": False, "locked": True}})
    nb = nbformat.v4.new_notebook(cells=[
        cell("q1_f", "def f(x):\n    return [x]\n", solution=True),
        given,
        cell("q2_g", "def g(x):\n    return 2 * x\n", solution=True),
        cell("q2_visible", "# Visible checks for TODO 2.\nassert g(h(1)) == 2\n", grade=True),
        cell("q2_hidden", "# Hidden checks for TODO 2.\nassert g(plain(1)) == 2\n", grade=True),
    ])
    deps = hints.dependencies(nb)
    assert deps["q2_visible"] == [("f", "1")], deps
    assert deps["q2_hidden"] == [], deps
