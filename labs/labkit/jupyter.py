"""`python -m labkit.jupyter`: JupyterLab for students, on your own copy of the labs.

- **Your copy.** The first start copies every lab notebook from the release folder (`labs/`)
  into a work folder (default: `work/` beside `labs/`). A notebook already there is never
  overwritten, so your answers survive every restart and every new release; the release
  folder itself is never touched.
- **A student's JupyterLab.** The instructor's nbgrader tools (Formgrader, Create
  Assignment, the course list) are switched off, and so is nbgrader's Validate button, whose
  "Success! Your notebook passes all the tests" is not true while hidden checks exist: the
  last cell of every lab has the course's own **Check my notebook** button instead (the
  same report as `python -m labkit.validate`). No news pop-up.
- **Pages that open offline.** Exporting a notebook to HTML (the File menu, or
  `jupyter nbconvert --to html` in its terminal) writes math as MathML and each demo as its
  picture, as `python -m labkit.static` does.
- Headless where there is no display (it prints the address to open); `--allow-root` as root.

Other options go to `jupyter lab` unchanged (e.g. `--port=9000`).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

LABS = Path(__file__).resolve().parents[1]          # the release folder that holds labkit/
# The instructor's side of nbgrader, and its Validate (see the module docstring). The
# Assignment List (fetch and submit through an exchange) stays.
LAB_PLUGINS_OFF = ("@jupyter/nbgrader:formgrader", "@jupyter/nbgrader:create-assignment",
                   "@jupyter/nbgrader:course-list", "@jupyter/nbgrader:validate-assignment")
SERVER_EXTENSIONS_OFF = ("nbgrader.server_extensions.formgrader", "nbgrader.server_extensions.course_list",
                         "nbgrader.server_extensions.validate_assignment")
NEWS = ("@jupyterlab", "apputils-extension", "notification.jupyterlab-settings")


def lab_notebooks(labs: Path = LABS) -> list[Path]:
    """The released notebooks: labs/<lab>/<lab>.ipynb."""
    return sorted(p / f"{p.name}.ipynb" for p in labs.iterdir()
                  if p.is_dir() and (p / f"{p.name}.ipynb").exists())


def make_work(work: Path, labs: Path = LABS) -> list[str]:
    """Copy each lab notebook that is not in ``work`` yet; returns the ones copied."""
    copied = []
    for nb in lab_notebooks(labs):
        target = work / nb.parent.name / nb.name
        if not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(nb, target)
            copied.append(nb.parent.name)
    if (labs / "nbgrader_config.py").exists():          # the Assignment List's settings
        shutil.copy2(labs / "nbgrader_config.py", work / "nbgrader_config.py")
    return copied


def student_config(config_dir: Path) -> None:
    """Write the students' Jupyter configuration into ``config_dir`` (JUPYTER_CONFIG_DIR)."""
    (config_dir / "labconfig").mkdir(parents=True, exist_ok=True)
    (config_dir / "labconfig" / "page_config.json").write_text(
        json.dumps({"disabledExtensions": {name: True for name in LAB_PLUGINS_OFF}}, indent=1))
    # HTML exports (File > Save and Export Notebook As > HTML, and `jupyter nbconvert` in the
    # terminal) open offline: math as MathML, each demo as its picture (labkit/static.py)
    from labkit.static import exporter_config
    (config_dir / "jupyter_server_config.json").write_text(json.dumps(
        {"ServerApp": {"jpserver_extensions": {name: False for name in SERVER_EXTENSIONS_OFF}},
         **exporter_config()}, indent=1))
    (config_dir / "jupyter_nbconvert_config.json").write_text(json.dumps(exporter_config(), indent=1))
    news = config_dir / "lab" / "user-settings" / Path(*NEWS)
    if not news.exists():                                # the student's own settings win later
        news.parent.mkdir(parents=True, exist_ok=True)
        news.write_text(json.dumps({"fetchNews": "false"}))


def environment(work: Path, labs: Path = LABS, base: dict | None = None) -> dict:
    """The server's environment: the student config, labkit importable from the work copy."""
    env = {k: v for k, v in (os.environ if base is None else base).items()
           if k != "MPLBACKEND"}                         # Agg would hide every inline figure
    env["JUPYTER_CONFIG_DIR"] = str(work / ".jupyter")
    env["PYTHONPATH"] = os.pathsep.join([str(labs), *filter(None, [env.get("PYTHONPATH")])])
    return env


def lab_command(work: Path, extra: list[str]) -> list[str]:
    argv = [sys.executable, "-m", "jupyter", "lab", f"--ServerApp.root_dir={work}"]
    headless = not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) \
        and sys.platform.startswith("linux")
    if headless and "--no-browser" not in extra:
        argv.append("--no-browser")
    if hasattr(os, "geteuid") and os.geteuid() == 0 and "--allow-root" not in extra:
        argv.append("--allow-root")
    return argv + extra


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m labkit.jupyter", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=LABS.parent / "work",
                        help="your folder of lab notebooks (default: work/ beside labs/)")
    parser.add_argument("--dry-run", action="store_true", help="set up the work folder, print the command, stop")
    args, extra = parser.parse_known_args(argv)
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    copied = make_work(work, LABS)
    student_config(work / ".jupyter")
    print(f"labkit.jupyter: your notebooks are in {work}"
          + (f" (copied now: {', '.join(copied)})" if copied else " (kept as you left them)")
          + f"; the release in {LABS} is never changed", flush=True)
    command = lab_command(work, extra)
    if args.dry_run:
        print(" ".join(command))
        return 0
    os.chdir(work)                  # nbgrader reads work/nbgrader_config.py from here
    os.execvpe(command[0], command, environment(work, LABS))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
