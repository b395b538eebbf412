"""From whatever a TA downloaded to one candidate notebook per student, with reasons.

Accepted: nbgrader's ``<student>/<lab>/<lab>.ipynb``, ``<student>/<anything>.ipynb``,
a flat folder of ``<student>.ipynb`` files, Canvas downloads
(``name_userid_submissionid_file.ipynb``, parsed with nbgrader's FileNameCollectorPlugin,
as ``nbgrader zip_collect`` does), and a .zip of any of these.
"""
from __future__ import annotations

import re
import shutil
import unicodedata
import zipfile
from dataclasses import dataclass
from pathlib import Path

import nbformat
from nbgrader.plugins import FileNameCollectorPlugin

from autograder.course import UsageError

CANVAS = r"^(?P<student_id>[^_]+)_(?:late_|LATE_)?(?P<userid>\d+)_(?P<submission>\d+)_(?P<file_id>.+)$"


@dataclass
class Submission:
    student: str              # as the LMS / folder names them (spaces, accents kept)
    path: Path | None         # the notebook to grade; None when there is none
    note: str = ""            # what the TA should know (renamed copy, choice among several)
    problem: str = ""         # why it cannot be graded (status error)

    @property
    def slug(self) -> str:
        """A filesystem-safe, collision-resistant folder name for nbgrader's layout."""
        ascii_ = unicodedata.normalize("NFKD", self.student).encode("ascii", "ignore").decode()
        base = re.sub(r"[^A-Za-z0-9_.-]+", "_", ascii_).strip("._") or "student"
        if base == self.student:
            return base
        import hashlib
        return f"{base}-{hashlib.sha1(self.student.encode()).hexdigest()[:6]}"


def unpack(source: Path, workdir: Path) -> Path:
    """A folder to read submissions from: ``source`` itself, or a zip unpacked into workdir."""
    if source.is_dir():
        return source
    if source.is_file() and zipfile.is_zipfile(source):
        target = workdir / "unzipped"
        shutil.rmtree(target, ignore_errors=True)
        with zipfile.ZipFile(source) as zf:
            for info in zf.infolist():
                name = Path(info.filename)
                if info.is_dir() or name.is_absolute() or ".." in name.parts or "__MACOSX" in name.parts:
                    continue
                dest = target / name
                dest.parent.mkdir(parents=True, exist_ok=True)
                dest.write_bytes(zf.read(info))
                import os
                import time
                stamp = time.mktime(info.date_time + (0, 0, -1))
                os.utime(dest, (stamp, stamp))
        return target
    raise UsageError(f"{source}: expected a folder of submissions or an LMS .zip, found neither")


def _canvas_student(name: str) -> str | None:
    plugin = FileNameCollectorPlugin(named_regexp=CANVAS)
    info = plugin.collect(name)
    return info["student_id"] if info else None


def _looks_like(lab: str, path: Path) -> int:
    """0: exactly <lab>.ipynb, 1: a renamed copy of it, 2: some other notebook."""
    stem = path.stem
    if stem == lab:
        return 0
    cleaned = re.sub(r"(\s*\(\d+\)|-Copy\d*|_copy\d*| copy\d*)+$", "", stem, flags=re.I)
    return 1 if cleaned == lab or lab in stem else 2


def _choose(lab: str, student: str, candidates: list[Path], root: Path) -> Submission:
    """The newest candidate, preferring the exact lab name at equal modification time."""
    ranked = sorted(candidates, key=lambda p: (-p.stat().st_mtime, _looks_like(lab, p), p.name))
    chosen = ranked[0]
    notes = []
    rel = chosen.relative_to(root).as_posix()
    if _looks_like(lab, chosen) > 0:
        notes.append(f"graded {rel!r}, a renamed copy of {lab}.ipynb")
    if len(ranked) > 1:
        others = ", ".join(repr(p.relative_to(root).as_posix()) for p in ranked[1:])
        notes.append(f"{len(ranked)} notebooks: graded the newest, {rel!r}; ignored {others}")
    return Submission(student, chosen, "; ".join(notes))


def collect(lab: str, source: Path, workdir: Path) -> list[Submission]:
    """Every student found in ``source``, each with one notebook (or a reason)."""
    root = unpack(source, workdir)
    groups: dict[str, list[Path]] = {}
    empty: list[str] = []
    for entry in sorted(root.iterdir()):
        if entry.name.startswith(".") or entry.name == "__MACOSX":
            continue
        if entry.is_dir():
            notebooks = [p for p in entry.rglob("*.ipynb") if ".ipynb_checkpoints" not in p.parts]
            if notebooks:
                groups.setdefault(entry.name, []).extend(notebooks)
            else:
                empty.append(entry.name)
        elif entry.suffix.lower() == ".ipynb":
            student = _canvas_student(entry.name) or entry.stem
            groups.setdefault(student, []).append(entry)
    if not groups and not empty:
        raise UsageError(f"{source} holds no submissions: expected <student>/{lab}/{lab}.ipynb, "
                         f"<student>.ipynb or Canvas downloads (name_userid_subid_file.ipynb)")
    found = [_choose(lab, s, paths, root) for s, paths in groups.items()]
    found += [Submission(s, None, problem=f"no notebook in the submission folder {s!r}") for s in empty]
    return sorted(found, key=lambda s: s.student)


def read_notebook(path: Path, lab: str, answer_ids: set[str]) -> tuple[nbformat.NotebookNode | None, str]:
    """(notebook, "") or (None, why it cannot be graded), saying what the student should do.

    ``answer_ids``: the grade_ids of the lab's answer cells; a notebook holding fewer than
    half of them is taken for another lab (labs share generic ids such as "setup").
    """
    raw = path.read_bytes()
    if not raw.strip():
        return None, f"{path.name} is empty (0 bytes): upload the saved notebook again"
    if raw.lstrip()[:1] != b"{":
        kind = "a PDF" if raw.startswith(b"%PDF") else "not a notebook"
        return None, f"{path.name} is {kind}, renamed .ipynb: upload the .ipynb file from JupyterLab"
    try:
        version = nbformat.reader.reads(raw.decode("utf-8"))
    except Exception as err:
        return None, f"{path.name} is not valid notebook JSON ({type(err).__name__}): re-save it in JupyterLab"
    if version.get("nbformat", 0) < 4:
        return None, (f"{path.name} is an nbformat {version.get('nbformat')} notebook: open and save it in "
                      "a current JupyterLab (nbformat 4)")
    try:
        nb = nbformat.from_dict(version)
        nbformat.validate(nb, relax_add_props=True)
    except Exception as err:
        return None, f"{path.name} is not a valid notebook ({type(err).__name__}): re-save it in JupyterLab"
    ids = {c.get("metadata", {}).get("nbgrader", {}).get("grade_id") for c in nb.cells}
    if 2 * len(ids & answer_ids) < len(answer_ids):
        return None, f"{path.name} has none of the cells of {lab}: is it the notebook of another lab?"
    return nb, ""
