"""`export`: every lab's grades.csv under a grading root, as one LMS-importable CSV."""
from __future__ import annotations

import csv
from pathlib import Path

from autograder.course import UsageError


def export_course(graded: Path, target: Path) -> Path:
    """Rows: student; columns: one total per lab, the course total and maximum, statuses."""
    labs = sorted(p.parent.name for p in graded.glob("*/grades.csv"))
    if not labs:
        raise UsageError(f"{graded} holds no <lab>/grades.csv: run `python -m autograder grade` first")
    table: dict[str, dict] = {}
    maxima = {}
    for lab in labs:
        with open(graded / lab / "grades.csv", encoding="utf-8") as fh:
            for row in csv.DictReader(fh):
                entry = table.setdefault(row["student_id"], {"student_id": row["student_id"]})
                entry[lab] = row["total"]
                entry[f"{lab} status"] = row["status"]
                maxima[lab] = float(row["max"])
    for entry in table.values():
        entry["total"] = sum(float(entry.get(lab) or 0) for lab in labs)
        entry["max"] = sum(maxima.values())
    target.parent.mkdir(parents=True, exist_ok=True)
    fields = ["student_id", *labs, "total", "max", *[f"{lab} status" for lab in labs]]
    with open(target, "w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        writer.writerows(sorted(table.values(), key=lambda r: r["student_id"]))
    return target
