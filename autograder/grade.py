"""`grade LAB SUBMISSIONS`: autograde a folder of notebooks with nbgrader into grades.csv.

A first, serial form: one scratch nbgrader course under OUT/course (gradebook,
submitted/, autograded/), rebuilt on every run, and one CSV row per student.
"""
from __future__ import annotations

import csv
import logging
import shutil
import warnings
from pathlib import Path

from nbgrader.api import Gradebook, MissingEntry
from sqlalchemy.exc import SAWarning
from nbgrader.converters import Autograde, GenerateAssignment

from autograder.course import SOLUTIONS, SOURCE_ONLY, UsageError, coursedir, nbgrader_config


def find_submissions(lab: str, folder: Path) -> dict[str, Path | None]:
    """{student id: notebook path or None} for the layouts TAs get.

    ``<student>/<lab>/<lab>.ipynb`` (nbgrader), ``<student>/<lab>.ipynb`` or
    ``<student>.ipynb``. A student folder without that notebook maps to None.
    """
    if not folder.is_dir():
        raise UsageError(f"{folder} is not a folder of submissions")
    found: dict[str, Path | None] = {}
    for entry in sorted(folder.iterdir()):
        if entry.name.startswith("."):
            continue
        if entry.is_file() and entry.suffix == ".ipynb":
            found[entry.stem] = entry
        elif entry.is_dir():
            candidates = [entry / lab / f"{lab}.ipynb", entry / f"{lab}.ipynb"]
            found[entry.name] = next((c for c in candidates if c.is_file()), None)
    if not found:
        raise UsageError(f"{folder} holds no submissions: expected <student>/{lab}/{lab}.ipynb, "
                         f"<student>/{lab}.ipynb or <student>.ipynb")
    return found


def _run(app) -> None:
    app.log.setLevel(logging.ERROR)
    app.force = True
    app.start()


def grade_lab(lab: str, submissions: Path, out: Path, solutions: Path = SOLUTIONS) -> list[dict]:
    """Grade every submission of ``lab``; writes OUT/grades.csv and returns its rows."""
    if not (solutions / lab / f"{lab}.ipynb").exists():
        raise UsageError(f"no solution notebook solutions/{lab}/{lab}.ipynb: is {lab!r} a lab id?")
    students = find_submissions(lab, submissions)
    course = out / "course"
    shutil.rmtree(course, ignore_errors=True)
    (course / "source").mkdir(parents=True)
    shutil.copytree(solutions / lab, course / "source" / lab, ignore=shutil.ignore_patterns(*SOURCE_ONLY))
    cfg = nbgrader_config(course, course / "source", course / "release", course / "gradebook.db")
    _run(GenerateAssignment(coursedir=coursedir(cfg, lab, "."), config=cfg))

    status = {}
    for student, notebook in students.items():
        if notebook is None:
            status[student] = ("missing", f"no {lab}.ipynb in the submission")
            continue
        target = course / "submitted" / student / lab / f"{lab}.ipynb"
        target.parent.mkdir(parents=True)
        shutil.copyfile(notebook, target)
        try:
            _run(Autograde(coursedir=coursedir(cfg, lab, student), config=cfg))
            status[student] = ("graded", "")
        except Exception as err:  # nbgrader logs and raises on unreadable notebooks
            status[student] = ("error", f"nbgrader could not grade it: {str(err)[:120]}")

    rows = []
    warnings.filterwarnings("ignore", category=SAWarning)  # nbgrader's own session noise
    with Gradebook(f"sqlite:///{course / 'gradebook.db'}") as gb:
        cells = [c.name for c in gb.find_notebook(lab, lab).grade_cells]
        max_total = sum(c.max_score for c in gb.find_notebook(lab, lab).grade_cells)
        for student, (state, reason) in status.items():
            row = {"student_id": student, **{c: "" for c in cells}, "total": 0.0,
                   "max": max_total, "status": state, "reason": reason}
            if state == "graded":
                try:
                    nb = gb.find_submission_notebook(lab, lab, student)
                    for grade in nb.grades:
                        row[grade.name] = grade.score
                    row["total"] = nb.score
                    if any(g.score is None for g in nb.grades):
                        row["status"], row["reason"] = "error", "some cells could not be scored"
                except MissingEntry:
                    row["status"], row["reason"] = "error", "nbgrader stored no grades"
            rows.append(row)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "grades.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=["student_id", *cells, "total", "max", "status", "reason"])
        writer.writeheader()
        writer.writerows(rows)
    return rows
