"""Where things live, and nbgrader course directories that point at them."""
from __future__ import annotations

import os
import re
import sys
from pathlib import Path

from nbgrader.coursedir import CourseDirectory
from traitlets.config import Config

# nbgrader shells out to `alembic` (and kernels to python): find them next to this
# interpreter even when its venv is not activated.
_BIN = str(Path(sys.executable).parent)
if _BIN not in os.environ.get("PATH", "").split(os.pathsep):
    os.environ["PATH"] = _BIN + os.pathsep + os.environ.get("PATH", "")

REPO = Path(__file__).resolve().parents[1]
SOLUTIONS = REPO / "solutions"
LABS = REPO / "labs"
DATA = REPO / "data"
LAB_ID = re.compile(r"^ch\d\d_[a-z0-9_]+$")
# Files in solutions/<lab>/ that hold answers and must never reach a release.
SOURCE_ONLY = ["*.pct.py"]
IGNORE = [".ipynb_checkpoints", "*.pyc", "__pycache__", "feedback", *SOURCE_ONLY]


def cache_dir(kind: str) -> Path:
    """A per-user cache folder (``$XDG_CACHE_HOME`` or ~/.cache) for derived, rebuildable data."""
    root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "offline-rl-course" / kind
    root.mkdir(parents=True, exist_ok=True)
    return root


class UsageError(Exception):
    """A problem the user can fix; the CLI prints it without a traceback."""


def all_labs(solutions: Path = SOLUTIONS) -> list[str]:
    """Lab ids (chapter order) that have a source folder in solutions/."""
    return sorted(p.name for p in solutions.iterdir() if p.is_dir() and LAB_ID.match(p.name))


def resolve_labs(names, solutions: Path = SOLUTIONS) -> list[str]:
    known = all_labs(solutions)
    if not names:
        return known
    unknown = [n for n in names if n not in known]
    if unknown:
        raise UsageError(f"unknown lab(s) {', '.join(unknown)}; labs in {solutions}: {', '.join(known)}")
    return list(names)


def nbgrader_config(root: Path, source: Path, release: Path, db: Path) -> Config:
    """An nbgrader config for a course rooted at ``root`` with its gradebook at ``db``."""
    cfg = Config()
    cfg.CourseDirectory.root = str(root)
    cfg.CourseDirectory.course_id = "offline-rl"
    cfg.CourseDirectory.source_directory = str(source)
    cfg.CourseDirectory.release_directory = str(release)
    cfg.CourseDirectory.db_url = f"sqlite:///{db}"
    cfg.CourseDirectory.ignore = list(IGNORE)
    cfg.ClearSolutions.code_stub = {"python": "# YOUR CODE HERE\nraise NotImplementedError()"}
    return cfg


def coursedir(cfg: Config, lab: str, student: str = "*") -> CourseDirectory:
    cd = CourseDirectory(config=cfg)
    cd.assignment_id = lab
    cd.student_id = student
    return cd
