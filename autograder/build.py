"""`build`: solutions/<lab>/<lab>.pct.py -> solutions/<lab>/<lab>.ipynb -> labs/<lab>/.

The release is made by nbgrader's own GenerateAssignment in a scratch course (so the
build leaves no gradebook behind), then normalised so that building twice, or on
another machine, gives byte-identical files.
"""
from __future__ import annotations

import base64
import fnmatch
import hashlib
import json
import logging
import os
import shutil
import tempfile
from pathlib import Path

import nbgrader

import nbformat
from nbgrader.converters import GenerateAssignment

from autograder import notebooks
from autograder.course import DATA, IGNORE, LABS, SOLUTIONS, UsageError, cache_dir, coursedir, nbgrader_config


def solution_notebook(lab: str, solutions: Path = SOLUTIONS, data: Path = DATA):
    """The instructor notebook of ``lab``: its jupytext source, normalised, stamped with the
    term ``data/`` was generated for (so one term's labs differ from another's and the
    grader can tell which term a submission is from)."""
    from labkit.term import current
    nb = notebooks.read_source(notebooks.source_path(solutions / lab))
    nb.metadata[notebooks.COURSE_KEY] = {"term": current(data).name}
    return nb


def sync_source(lab: str, solutions: Path = SOLUTIONS, data: Path = DATA) -> bool:
    """Regenerate the instructor .ipynb from its jupytext source; True if it changed."""
    return notebooks.write(solution_notebook(lab, solutions, data), solutions / lab / f"{lab}.ipynb")


def _inputs(lab: str, solutions: Path) -> dict[str, bytes]:
    """What nbgrader reads to make the release of ``lab``: its files, the instructor
    notebook without its term stamp (the one metadata entry that differs between terms)."""
    files = {}
    for path in sorted(p for p in (solutions / lab).rglob("*") if p.is_file()):
        rel = path.relative_to(solutions / lab).as_posix()
        if any(fnmatch.fnmatch(part, pat) for part in rel.split("/") for pat in IGNORE):
            continue
        files[rel] = path.read_bytes()
    if f"{lab}.ipynb" in files:
        nb = json.loads(files[f"{lab}.ipynb"])
        nb.get("metadata", {}).pop(notebooks.COURSE_KEY, None)
        files[f"{lab}.ipynb"] = notebooks.dumps(nbformat.from_dict(nb)).encode("utf-8")
    return files


def _term_stamp(lab: str, solutions: Path) -> dict | None:
    path = solutions / lab / f"{lab}.ipynb"
    return json.loads(path.read_text()).get("metadata", {}).get(notebooks.COURSE_KEY) if path.exists() else None


def _release_key(lab: str, solutions: Path) -> str:
    """A hash of everything nbgrader reads to make the release, term stamp left out: the
    release of one term is the release of every term, stamped."""
    digest = hashlib.sha256(f"{lab}|{nbgrader.__version__}|{IGNORE}".encode())
    for rel, data in _inputs(lab, solutions).items():
        digest.update(rel.encode() + b"\0" + data + b"\0")
    return digest.hexdigest()


def render_release(lab: str, solutions: Path = SOLUTIONS) -> dict[str, bytes]:
    """The student release of ``lab`` as {relative path: bytes}, built by nbgrader and
    stamped with the term of the instructor notebook.

    Cached by the hash of its inputs (across terms): nbgrader's run costs seconds and is
    deterministic.
    """
    cached = cache_dir("release") / f"{_release_key(lab, solutions)}.json"
    if cached.exists():
        files = {k: base64.b64decode(v) for k, v in json.loads(cached.read_text()).items()}
    else:
        files, gradebook = _render_release(lab, solutions)
        for path, data in ((cached, json.dumps({k: base64.b64encode(v).decode() for k, v in files.items()}).encode()),
                           (cached.with_suffix(".gradebook.db"), gradebook)):
            tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
            tmp.write_bytes(data)
            os.replace(tmp, path)
    stamp = _term_stamp(lab, solutions)
    if stamp is not None and f"{lab}.ipynb" in files:
        nb = nbformat.reads(files[f"{lab}.ipynb"].decode("utf-8"), as_version=4)
        nb.metadata[notebooks.COURSE_KEY] = stamp
        files[f"{lab}.ipynb"] = notebooks.dumps(notebooks.normalise(nb)).encode("utf-8")
    return files


def release_gradebook(lab: str, solutions: Path = SOLUTIONS) -> Path:
    """The gradebook nbgrader filled while generating the release (cells, points, sources)."""
    path = cache_dir("release") / f"{_release_key(lab, solutions)}.gradebook.db"
    if not path.exists():
        path.with_suffix(".json").unlink(missing_ok=True)
        render_release(lab, solutions)
    return path


def _render_release(lab: str, solutions: Path) -> tuple[dict[str, bytes], bytes]:
    with tempfile.TemporaryDirectory(prefix="orl-build-") as tmp:
        tmp = Path(tmp)
        for rel, data in _inputs(lab, solutions).items():       # the term-neutral source
            (tmp / "source" / lab / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / "source" / lab / rel).write_bytes(data)
        cfg = nbgrader_config(tmp, tmp / "source", tmp / "release", tmp / "gradebook.db")
        app = GenerateAssignment(coursedir=coursedir(cfg, lab, "."), config=cfg)
        app.log.setLevel(logging.WARNING)
        app.force = True
        try:
            app.start()
        except Exception as err:  # nbgrader raises NbGraderException after logging
            raise UsageError(f"nbgrader could not generate {lab} from {solutions / lab}: {err}") from err
        out = tmp / "release" / lab
        files = {}
        for path in sorted(p for p in out.rglob("*") if p.is_file()):
            rel = path.relative_to(out).as_posix()
            if path.suffix == ".ipynb":
                nb = notebooks.normalise(nbformat.read(path, as_version=4))
                files[rel] = notebooks.dumps(nb).encode("utf-8")
            else:
                files[rel] = path.read_bytes()
        return files, (tmp / "gradebook.db").read_bytes()


def build_lab(lab: str, solutions: Path = SOLUTIONS, labs: Path = LABS, data: Path = DATA) -> list[str]:
    """Regenerate the instructor notebook and labs/<lab>/; returns the files that changed."""
    changed = [f"solutions/{lab}/{lab}.ipynb"] if sync_source(lab, solutions, data) else []
    files = render_release(lab, solutions)
    target = labs / lab
    for stale in sorted(p for p in target.rglob("*") if p.is_file()) if target.exists() else []:
        if stale.relative_to(target).as_posix() not in files:
            stale.unlink()
            changed.append(f"labs/{lab}/{stale.relative_to(target).as_posix()} (removed)")
    for rel, content in files.items():
        path = target / rel
        if not path.exists() or path.read_bytes() != content:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(content)
            changed.append(f"labs/{lab}/{rel}")
    for empty in sorted((p for p in target.rglob("*") if p.is_dir()), reverse=True):
        if not any(empty.iterdir()):
            shutil.rmtree(empty)
    return changed
