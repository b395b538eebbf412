"""build is deterministic and check catches stale labs, leaks and missing metadata."""
import os
import shutil
import subprocess
import sys

import pytest

from autograder.build import build_lab
from autograder.check import run_checks
from autograder.course import all_labs
from conftest import ANOTHER_CPU, LAB, REPO


@pytest.fixture
def course(tmp_path):
    """A throwaway copy of solutions/, labs/ and data/ (labs/labkit included)."""
    for name in ("solutions", "labs", "data"):
        shutil.copytree(REPO / name, tmp_path / name, ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


def checks(course):
    return run_checks(all_labs(course / "solutions"), course / "solutions", course / "labs", course / "data")


def test_check_passes_on_the_repo():
    # the labkit-answers part (`check --answers`, 2 minutes) runs once, in tests/test_labkit_answers.py
    result = subprocess.run([sys.executable, "-m", "autograder", "check"], cwd=REPO,
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def test_build_twice_is_byte_identical_and_matches_the_commit(course):
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run([*git, "init", "-q"], cwd=course, check=True)
    subprocess.run([*git, "add", "-A"], cwd=course, check=True)
    subprocess.run([*git, "commit", "-qm", "snapshot"], cwd=course, check=True)
    for _ in range(2):
        assert build_lab(LAB, course / "solutions", course / "labs") == [], "build changed committed files"
    status = subprocess.run(["git", "status", "--porcelain"], cwd=course, capture_output=True, text=True)
    assert status.stdout == "", f"build left the tree dirty:\n{status.stdout}"


def test_check_fails_on_a_leaked_solution_line(course):
    lab_nb = course / "labs" / LAB / f"{LAB}.ipynb"
    text = lab_nb.read_text()
    leaked = "masked = np.where(support, np.asarray(q_next, dtype=float), -np.inf)"
    assert leaked in (course / "solutions" / LAB / f"{LAB}.pct.py").read_text()
    (course / "labs" / "labkit" / "cheat.py").write_text(f"    {leaked}  # copied\n")
    problems = checks(course)
    assert any("labs/labkit/cheat.py" in p and "leaks a solution line" in p for p in problems), problems
    assert lab_nb.read_text() == text


def test_check_fails_on_a_leaked_hidden_test_in_data(course):
    (course / "data" / "notes.txt").write_text(
        'expect_close(answer_next_gap, 0.95 * 11 - 0.95 * 5, "answer_next_gap: the gap is 0.95 x (11 - 5)", atol=1e-6)\n')
    assert any("notes.txt" in p and "hidden test" in p for p in checks(course))


def test_check_fails_on_a_stale_lab(course):
    src = course / "solutions" / LAB / f"{LAB}.pct.py"
    src.write_text(src.read_text().replace("GAMMA, RIDGE, N_ITERS, N_FEATURES = 0.9, 0.1, 25, 32",
                                           "GAMMA, RIDGE, N_ITERS, N_FEATURES = 0.9, 0.1, 30, 32"))
    problems = checks(course)
    assert any(f"solutions/{LAB}/{LAB}.ipynb: stale" in p for p in problems), problems
    build_lab(LAB, course / "solutions", course / "labs")
    assert checks(course) == []


def test_check_fails_on_a_hand_edited_lab(course):
    lab_nb = course / "labs" / LAB / f"{LAB}.ipynb"
    lab_nb.write_text(lab_nb.read_text().replace("Chapter 2", "Chapter Two"))
    assert any(f"labs/{LAB}/{LAB}.ipynb: out of sync" in p for p in checks(course))


def test_check_fails_on_missing_metadata(course):
    src = course / "solutions" / LAB / f"{LAB}.pct.py"
    src.write_text(src.read_text().replace(
        '"grade_id": "q4_hidden", "locked": true, "points": 2,', '"grade_id": "q4_hidden", "locked": true,'))
    problems = checks(course)
    assert any("q4_hidden" in p and "points > 0" in p for p in problems), problems


def test_check_enforces_the_grading_convention(course):
    src = course / "solutions" / LAB / f"{LAB}.pct.py"
    text = src.read_text()
    # a hidden probe that compares in the kernel, and a graded cell that records nothing
    text = text.replace('record("q3_hidden/batch"', 'expect_close(_out, _out, "x")\nrecord("q3_hidden/batch"', 1)
    text = text.replace('record("q8", expect_float(answer_next_gap, "answer_next_gap"), atol=1e-6,\n'
                        '       hint="not quite: compare the naive and the honest target after the extrapolation")',
                        'expect_float(answer_next_gap, "answer_next_gap")')
    src.write_text(text)
    problems = checks(course)
    assert any("q3_hidden" in p and "probe part" in p for p in problems), problems
    assert any("q8_check" in p and "record(" in p for p in problems), problems


def test_build_term_lecture_on_a_clean_clone_changes_nothing_on_another_cpu(tmp_path):
    """The instructor guide's `python -m autograder build --term lecture`, run as printed from
    the root of a clean copy of the repo, with torch acting as a CPU without AVX2/AVX-512:
    the shipped checkpoint is kept (never retrained), so not a tracked file changes."""
    files = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, text=True,
                           check=True).stdout.split("\0")
    for rel in filter(None, files):
        if (REPO / rel).is_file():
            (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(REPO / rel, tmp_path / rel)
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t"]
    for args in (["init", "-q"], ["add", "-A"], ["commit", "-qm", "clean clone"]):
        subprocess.run([*git, *args], cwd=tmp_path, check=True)
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{tmp_path / 'labs'}",
           **ANOTHER_CPU}
    run = subprocess.run([sys.executable, "-m", "autograder", "build", "--term", "lecture"], cwd=tmp_path,
                         env=env, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "ch08_denoiser: kept" in run.stdout and "training" not in run.stdout, run.stdout
    # a talkative build: each step with its time, then what to run next
    n = len(all_labs())
    assert f"[{n}/{n}] {all_labs()[-1]}: " in run.stdout and "data/ ready for term lecture (" in run.stdout, run.stdout
    assert "next: `python -m autograder check`" in run.stdout.splitlines()[-1], run.stdout
    status = subprocess.run(["git", "status", "--porcelain"], cwd=tmp_path, capture_output=True, text=True)
    assert status.stdout == "", f"`build --term lecture` left the clean clone dirty:\n{status.stdout}"


def test_a_new_terms_release_is_the_cached_release_stamped(tmp_path, monkeypatch):
    """nbgrader's release of a lab does not depend on the term (only the notebook's term
    stamp does): a term's build reuses the release rendered for another, stamped with its own."""
    import json
    from autograder import build
    build.render_release(LAB)                         # the lecture's release, cached
    solutions = tmp_path / "solutions"
    shutil.copytree(REPO / "solutions" / LAB, solutions / LAB)
    source = solutions / LAB / f"{LAB}.ipynb"
    nb = json.loads(source.read_text())
    nb["metadata"]["offline_rl"] = {"term": "2027-spring"}
    source.write_text(json.dumps(nb))

    def no_nbgrader(*args):
        raise AssertionError("nbgrader rendered again: the release cache missed")
    monkeypatch.setattr(build, "_render_release", no_nbgrader)
    files = build.render_release(LAB, solutions)
    ours = json.loads(files[f"{LAB}.ipynb"])
    shipped = json.loads((REPO / "labs" / LAB / f"{LAB}.ipynb").read_text())
    assert ours["metadata"]["offline_rl"] == {"term": "2027-spring"}
    assert shipped["metadata"]["offline_rl"] == {"term": "lecture"}
    ours["metadata"]["offline_rl"] = shipped["metadata"]["offline_rl"]
    assert ours == shipped, "apart from the stamp the release is the lecture's"
