"""The batch grader agrees with nbgrader on honest work, is deterministic, resumes after a
crash, regrades one student alone, and gives identical results on a Dask cluster."""
import csv
import shutil
import signal
import subprocess
import sys
import time

import nbformat
import pytest

from autograder.grade import grade_lab, grade_with_nbgrader
from conftest import LAB, REPO
from test_ch02_grading import MUTANTS, mutate

SOLUTION = REPO / "solutions" / LAB / f"{LAB}.ipynb"
BLANK = REPO / "labs" / LAB / f"{LAB}.ipynb"
HONEST = ["q1_mean_not_max", "q2_bootstraps_terminals", "q4_max_of_mean", "q5_ignores_in_sample", "q7_wrong_letter"]


@pytest.fixture(scope="module")
def honest_batch(tmp_path_factory):
    """Correct, partly wrong and blank submissions, as flat <student>.ipynb files."""
    folder = tmp_path_factory.mktemp("honest")
    shutil.copy(SOLUTION, folder / "correct.ipynb")
    shutil.copy(BLANK, folder / "blank.ipynb")
    for student, _, grade_id, old, new in MUTANTS:
        if student in HONEST:
            nbformat.write(mutate(grade_id, old, new), folder / f"{student}.ipynb")
    return folder


def read(out):
    with open(out / "grades.csv", encoding="utf-8") as fh:
        return {r["student_id"]: r for r in csv.DictReader(fh)}


def cells(row):
    return {k: float(v) for k, v in row.items() if k.startswith("q") and v != ""}


@pytest.fixture(scope="module")
def ours(honest_batch, tmp_path_factory):
    out = tmp_path_factory.mktemp("ours")
    grade_lab(LAB, honest_batch, out, workers=2)
    return out


def test_points_per_cell_equal_nbgrader_autograde(honest_batch, ours, tmp_path):
    theirs = grade_with_nbgrader(LAB, honest_batch, tmp_path)
    mine = read(ours)
    assert set(theirs) == set(mine)
    for student, scores in theirs.items():
        assert scores is not None, f"nbgrader could not grade {student}"
        assert cells(mine[student]) == {k: float(v) for k, v in scores.items()}, student


def test_regrading_is_deterministic_and_resumes_from_state(honest_batch, ours):
    before = {p.name: p.stat().st_mtime_ns for p in (ours / "state").glob("*.json")}
    first = read(ours)
    grade_lab(LAB, honest_batch, ours, workers=2)
    assert read(ours) == first
    after = {p.name: p.stat().st_mtime_ns for p in (ours / "state").glob("*.json")}
    assert after == before, "a re-run with the same inputs should reuse every saved grade"


def test_a_fresh_seed_gives_the_same_grades(honest_batch, ours, tmp_path):
    grade_lab(LAB, honest_batch, tmp_path, workers=2)
    assert (tmp_path / "seed.txt").read_text() != (ours / "seed.txt").read_text()
    assert {s: cells(r) for s, r in read(tmp_path).items()} == {s: cells(r) for s, r in read(ours).items()}


def test_student_option_regrades_only_that_student(honest_batch, tmp_path):
    grade_lab(LAB, honest_batch, tmp_path, workers=2)
    stamps = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "state").glob("*.json")}
    nbformat.write(nbformat.read(SOLUTION, as_version=4), honest_batch / "q7_wrong_letter.ipynb")
    try:
        grade_lab(LAB, honest_batch, tmp_path, workers=2, students=["q7_wrong_letter"])
        now = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "state").glob("*.json")}
        changed = {n for n in now if now[n] != stamps.get(n)}
        assert changed == {"q7_wrong_letter.json"}, changed
        row = read(tmp_path)["q7_wrong_letter"]
        assert float(row["total"]) == float(row["max"])
    finally:
        nbformat.write(mutate(*[m for m in MUTANTS if m[0] == "q7_wrong_letter"][0][2:]),
                       honest_batch / "q7_wrong_letter.ipynb")


def test_a_killed_grader_resumes_without_losing_or_duplicating(honest_batch, ours, tmp_path):
    cmd = [sys.executable, "-m", "autograder", "grade", LAB, str(honest_batch), "--out", str(tmp_path),
           "--workers", "1"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and len([p for p in (tmp_path / "state").glob("*.json")
                                          if not p.name.startswith("_")]) < 2:
        time.sleep(0.2)
    import os
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = {p.name: p.stat().st_mtime_ns for p in (tmp_path / "state").glob("*.json") if not p.name.startswith("_")}
    assert 2 <= len(done) < 7, f"the kill should land mid-batch, found {len(done)} finished"
    result = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-2000:]
    rows = read(tmp_path)
    assert sorted(rows) == sorted(read(ours)), "every student exactly once"
    assert {s: cells(r) for s, r in rows.items()} == {s: cells(r) for s, r in read(ours).items()}
    for name, stamp in done.items():
        assert (tmp_path / "state" / name).stat().st_mtime_ns == stamp, f"{name} was graded twice"


def test_dask_gives_the_same_grades_as_local(honest_batch, ours, tmp_path):
    distributed = pytest.importorskip("distributed")
    shutil.copy(ours / "seed.txt", tmp_path / "seed.txt")      # same grading seed as the local run
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        grade_lab(LAB, honest_batch, tmp_path, dask=cluster.scheduler_address)
    mine, local = read(tmp_path), read(ours)
    assert {s: (cells(r), r["status"]) for s, r in mine.items()} == {s: (cells(r), r["status"]) for s, r in local.items()}


def test_cli_says_what_to_do_on_bad_input(tmp_path):
    result = subprocess.run([sys.executable, "-m", "autograder", "grade", LAB, str(tmp_path / "nope")],
                            cwd=REPO, capture_output=True, text=True)
    assert result.returncode == 2 and "expected a folder of submissions or an LMS .zip" in result.stderr
    result = subprocess.run([sys.executable, "-m", "autograder", "grade", "ch99_nothing", str(tmp_path)],
                            cwd=REPO, capture_output=True, text=True)
    assert result.returncode == 2 and "is 'ch99_nothing' a lab id?" in result.stderr


def test_export_writes_one_course_csv(ours, tmp_path):
    root = tmp_path / "grading"
    shutil.copytree(ours, root / LAB)
    result = subprocess.run([sys.executable, "-m", "autograder", "export", str(root), "--to",
                             str(tmp_path / "course.csv")], cwd=REPO, capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    with open(tmp_path / "course.csv", encoding="utf-8") as fh:
        rows = {r["student_id"]: r for r in csv.DictReader(fh)}
    assert float(rows["correct"][LAB]) == float(rows["correct"]["max"]) and float(rows["blank"]["total"]) == 0
