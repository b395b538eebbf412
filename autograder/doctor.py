"""`doctor`: is this installation able to run, check and grade the labs? Says what to fix."""
from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from importlib import metadata
from pathlib import Path

from autograder.course import DATA, REPO

FIX_INSTALL = "run `make setup` (or `pip install -r requirements.txt`) in the course repo"


def pinned(requirements: Path = REPO / "requirements.txt") -> dict[str, str]:
    pins = {}
    for line in requirements.read_text().splitlines():
        m = re.match(r"^([A-Za-z0-9_.-]+)==([^\s;#]+)", line.strip())
        if m:
            pins[m.group(1)] = m.group(2)
    return pins


def check_versions() -> list[str]:
    problems = []
    for name, want in pinned().items():
        try:
            have = metadata.version(name)
        except metadata.PackageNotFoundError:
            problems.append(f"{name} is not installed (want {want}): {FIX_INSTALL}")
            continue
        if have.split("+")[0] != want:
            problems.append(f"{name} is {have}, the course pins {want}: {FIX_INSTALL}")
    return problems


def check_extensions() -> list[str]:
    """The widgets manager and nbgrader's lab extension must be installed and enabled."""
    run = subprocess.run([sys.executable, "-m", "jupyter", "labextension", "list"],
                         capture_output=True, text=True, timeout=120)
    text = run.stdout + run.stderr
    problems = []
    text = re.sub(r"\x1b\[[0-9;]*m", "", text)            # colour codes
    for ext in ("@jupyter-widgets/jupyterlab-manager", "@jupyter/nbgrader"):
        line = next((l for l in text.splitlines() if l.strip().startswith(ext)), None)
        if line is None:
            problems.append(f"JupyterLab extension {ext} is missing: {FIX_INSTALL}")
        elif "enabled" not in line or "OK" not in line:
            problems.append(f"JupyterLab extension {ext} is not enabled ({line.strip()}): "
                            f"run `jupyter labextension enable {ext}`")
    return problems


def check_kernel() -> tuple[list[str], str]:
    """A python3 kernel starts and imports what the labs import."""
    import tempfile
    import nbformat
    from jupyter_client import KernelManager
    from nbclient import NotebookClient
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(
        "import numpy, matplotlib, torch, ipywidgets, labkit\nprint(torch.__version__)")])
    start = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory() as tmp:      # ipc: no plain-TCP warning
            km = KernelManager(kernel_name="python3", transport="ipc", ip=f"{tmp}/kernel")
            try:
                NotebookClient(nb, km=km, timeout=120).execute()
            finally:
                if km.has_kernel:
                    km.shutdown_kernel(now=True)
    except Exception as err:
        return [f"a python3 kernel could not run `import numpy, torch, labkit` ({type(err).__name__}: "
                f"{str(err).splitlines()[0] if str(err) else ''}): {FIX_INSTALL}, then "
                "`python -m ipykernel install --user`"], ""
    return [], f"kernel started and imported the labs' packages in {time.perf_counter() - start:.1f} s"


def check_data(data: Path = DATA) -> list[str]:
    from labkit.datasets import ARTEFACTS, sha256
    from labkit.term import current
    problems = []
    try:
        current(data)
    except ValueError as err:
        problems.append(str(err))
    manifest_path = data / "manifest.json"
    if not manifest_path.exists():
        return problems + [f"{manifest_path} is missing: run `python -m autograder data`"]
    manifest = json.loads(manifest_path.read_text())
    for name in sorted(ARTEFACTS):
        path = data / f"{name}.npz"
        entry = manifest.get(path.name)
        if not path.exists():
            problems.append(f"{path} is missing: run `python -m autograder data`")
        elif entry is None or entry.get("sha256") != sha256(path):
            problems.append(f"{path} does not match data/manifest.json (edited, or left from another "
                            "term): run `python -m autograder data`")
    return problems


def check_labs() -> list[str]:
    from autograder.check import run_checks
    from autograder.course import all_labs
    return run_checks(all_labs())


def grouped(problems: list[str], labs: list[str], show: int = 3) -> list[str]:
    """Problems of one kind (the same message once the file's path and lab are taken out) as one
    line with a count and a few of the files; the fix is said once, for every lab at a time
    when it is per lab. A list of 90 lines that all say "run build" hides the one that does not."""
    kinds: dict[str, list[str]] = {}
    for problem in problems:
        where, sep, what = problem.partition(": ")
        key = what if sep else problem
        for lab in sorted(labs, key=len, reverse=True):
            key = key.replace(f"solutions/{lab}", "solutions/<lab>").replace(f"build {lab}`", "build`") \
                     .replace(lab, "<lab>")
        kinds.setdefault(key, []).append(where if sep else problem)
    lines = []
    for key, places in kinds.items():
        if len(places) == 1:
            lines.append(next(p for p in problems if p.startswith(places[0])))
        else:
            more = f", and {len(places) - show} more" if len(places) > show else ""
            lines.append(f"{len(places)} files: {key} ({', '.join(places[:show])}{more})")
    return lines


def run_doctor(say=print) -> list[str]:
    """Run every check, printing `ok` or `FIX` lines; returns the problems."""
    import shutil
    problems: list[str] = []
    steps = [("python", lambda: ([] if sys.version_info >= (3, 10) else
                                 [f"Python {sys.version.split()[0]} is too old: use 3.10 or newer"], "")),
             ("pinned versions", lambda: (check_versions(), "")),
             ("JupyterLab extensions (widgets, nbgrader)", lambda: (check_extensions(), "")),
             ("kernel", check_kernel),
             ("data checksums and term", lambda: (check_data(), "")),
             ("labs in sync with solutions, no leaks", lambda: (check_labs(), ""))]
    for name, step in steps:
        found, detail = step()
        problems += found
        from autograder.course import all_labs
        say(f"ok   {name}" + (f": {detail}" if detail else "") if not found else
            "\n".join(f"FIX  {name}: {p}" for p in grouped(found, all_labs())))
    if not shutil.which("bwrap"):
        say("note grading sandbox: bubblewrap (bwrap) is not installed; grading still works with the "
            "in-kernel defences only (as root: `apt-get install bubblewrap`)")
    return problems
