"""`bundle`: the one archive students get — labs, the data they read, labkit, a README.

Built from the sources in a scratch copy (so ``--term`` never touches the repo), then
scanned: a bundle that holds any line of a solution or hidden test is not written.
"""
from __future__ import annotations

import io
import shutil
import tempfile
import zipfile
from pathlib import Path

from autograder.course import DATA, LABS, REPO, SOLUTIONS, UsageError, all_labs

# What a student's machine needs (the rest of requirements.txt is TA/instructor tooling).
STUDENT_PACKAGES = ("jupyterlab", "notebook", "ipykernel", "ipywidgets", "nbgrader", "numpy",
                    "matplotlib", "torch", "gymnasium", "latex2mathml")
ZIP_DATE = (1980, 1, 1, 0, 0, 0)

STUDENT_README = """# Offline Reinforcement Learning: code labs ({term})

One notebook per lecture chapter, in `labs/`. Fill in the cells marked `TODO`, run the
checks under them, and submit the notebook.

## Set up (once)

    python3 -m venv .venv
    . .venv/bin/activate            # Windows: .venv\\\\Scripts\\\\activate
    pip install -r requirements.txt
    python -m labkit.jupyter

`python -m labkit.jupyter` (every time you work) copies the notebooks from `labs/` into
`work/` the first time, never overwrites what you have there, and opens JupyterLab on
`work/`. Everything runs on a laptop CPU; no GPU is needed.

## Working on a lab

- Cells marked `# Given:` are provided; do not edit them. Each `TODO` cell says what to
  compute; replace `raise NotImplementedError()` with your code.
- The check cell under a TODO runs small *visible* checks. Passing them means your code is
  on the right track; *hidden* checks, on other inputs, run when your notebook is graded.
- Before you submit, save and press **Check my notebook** (the last cell of every lab), or
  run `python -m labkit.validate work/<lab>/<lab>.ipynb`: it runs your notebook from the
  top in a fresh kernel, as grading will, and lists every graded cell (exit status 1 if a
  visible check fails). Hidden checks run only when your notebook is graded.
- Submit `work/<lab>/<lab>.ipynb`.
- To keep a finished lab as one page that opens anywhere, offline (figures and math
  included): `python -m labkit.static work/<lab>/<lab>.ipynb` writes `work/<lab>/<lab>.html`.
  JupyterLab's File > Save and Export Notebook As > HTML does the same.
- Keep the notebook's name (`<lab>.ipynb`); do not delete or edit the check cells.

## What is here

- `labs/<lab>/<lab>.ipynb`: the notebooks. `labs/labkit/`: the support code they import
  (environments, datasets, checks, demos).
- `data/`: the offline datasets, with `manifest.json` (checksums) and the term they are for.
"""


def student_requirements(requirements: Path = REPO / "requirements.txt") -> str:
    lines = ["# The labs' dependencies, pinned as the course measured them (CPU-only torch)."]
    for raw in requirements.read_text().splitlines():
        name = raw.split("==")[0].strip().lower()
        if raw.startswith(("-", "--")) or name in STUDENT_PACKAGES:
            lines.append(raw)
    return "\n".join(lines + ["# labkit, the support package the notebooks import", "-e .", ""])


STUDENT_PYPROJECT = """[build-system]
requires = ["setuptools>=64"]
build-backend = "setuptools.build_meta"

[project]
name = "offline-rl-student-labs"
version = "0.1.0"
description = "The labs' support package (labkit)"
requires-python = ">=3.10"

[tool.setuptools]
package-dir = {"labkit" = "labs/labkit"}
packages = ["labkit"]
"""



def stage(workdir: Path, term: str | None) -> tuple[Path, str]:
    """Build labs/ and data/ for ``term`` inside ``workdir`` from the repo's sources."""
    from autograder.build import build_lab
    from autograder.terms import parse, set_term
    from labkit.term import current
    name = parse(term).name if term else current(DATA).name
    solutions, labs, data = workdir / "solutions", workdir / "labs", workdir / "data"
    for lab in all_labs():
        shutil.copytree(SOLUTIONS / lab, solutions / lab,
                        ignore=shutil.ignore_patterns("*.ipynb", "__pycache__", ".ipynb_checkpoints"))
    # start from the repo's data/: its trained artefacts are kept if they are this term's
    shutil.copytree(DATA, data, ignore=shutil.ignore_patterns("__pycache__"))
    set_term(name, data)
    for lab in all_labs():
        build_lab(lab, solutions, labs, data)
    shutil.copytree(LABS / "labkit", labs / "labkit",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    return workdir, name


def bundle_files(workdir: Path, term: str) -> dict[str, bytes]:
    files = {"README.md": STUDENT_README.format(term=term).encode(),
             "requirements.txt": student_requirements().encode(),
             "pyproject.toml": STUDENT_PYPROJECT.encode(),
             "nbgrader_config.py": (LABS / "nbgrader_config.py").read_bytes(),
             "labs/nbgrader_config.py": (LABS / "nbgrader_config.py").read_bytes()}
    for sub in ("labs", "data"):
        for path in sorted(p for p in (workdir / sub).rglob("*") if p.is_file()):
            files[path.relative_to(workdir).as_posix()] = path.read_bytes()
    return files


def course_secrets() -> dict[str, tuple[str, str]]:
    """Every distinctive solution and hidden-test line of every lab: {line: (kind, lab)}."""
    from autograder.build import solution_notebook
    from autograder.check import secret_lines
    secrets = {}
    for lab in all_labs():
        for line, kind in secret_lines(solution_notebook(lab)).items():
            secrets.setdefault(line, (kind, lab))
    return secrets


def scan_tree(root: Path) -> list[str]:
    """What in the unpacked bundle at ``root`` would reveal an answer."""
    from autograder.check import scan_for_secrets
    found = [f"{p.relative_to(root)}: an instructor file" for p in sorted(root.rglob("*"))
             if p.name.endswith((".pct.py", ".db")) or p.name == "solutions"]
    for path in sorted(p for p in root.rglob("*") if p.is_file()):
        text = path.read_bytes().decode("utf-8", errors="ignore")
        found += [f"{path.relative_to(root)}: holds {m!r}" for m in ("### REFERENCE", "_ref_") if m in text]
    return found + scan_for_secrets(course_secrets(), [root])


def leaks(files: dict[str, bytes]) -> list[str]:
    with tempfile.TemporaryDirectory(prefix="orl-bundle-scan-") as tmp:
        for rel, data in files.items():
            (Path(tmp) / rel).parent.mkdir(parents=True, exist_ok=True)
            (Path(tmp) / rel).write_bytes(data)
        return scan_tree(Path(tmp))


def make_bundle(out: Path | None = None, term: str | None = None) -> tuple[Path, dict]:
    with tempfile.TemporaryDirectory(prefix="orl-bundle-") as tmp:
        workdir, name = stage(Path(tmp), term)
        files = bundle_files(workdir, name)
    problems = leaks(files)
    if problems:
        raise UsageError("the bundle would reveal answers, so it was not written:\n  "
                         + "\n  ".join(problems[:20]))
    out = Path(out or Path.cwd() / f"offline-rl-labs-{name}.zip")
    root = f"offline-rl-labs-{name}"
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for rel in sorted(files):
            info = zipfile.ZipInfo(f"{root}/{rel}", date_time=ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, files[rel])
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(buf.getvalue())
    return out, {"bytes": out.stat().st_size, "files": len(files), "term": name}
