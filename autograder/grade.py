"""`grade LAB SUBMISSIONS`: grade a batch in parallel, sandboxed, checked outside the kernel.

The pipeline, per batch:
1. intake: one notebook per student (folders, flat files, Canvas names, zips), or a reason;
2. rebuild: each notebook is rebuilt on the source structure (answers from the student,
   every given and test cell from the source) and scanned for tampering;
3. execute: in worker processes (or on a Dask cluster), each in a fresh sandboxed kernel
   with a per-notebook time bound, a memory cap and an output cap; the reference notebook
   runs the same way with the same grading seed;
4. judge: in this process, a graded cell earns its points when it raised nothing and its
   records match the reference run's; tampering and subverted checks are flagged;
5. record: nbgrader's gradebook, the autograded notebooks and nbgrader's feedback HTML,
   plus grades.csv, summary.md and a figure.
Every finished student is saved under OUT/state/ as soon as it is judged, so a re-run
(after a crash, or with --student) only grades what is new or changed.
"""
from __future__ import annotations

import csv
import hashlib
import json
import logging
import os
import secrets
import shutil
import sys
import tempfile
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path

import nbformat

from autograder import intake, notebooks, trusted
from autograder.course import DATA, LABS, REPO, SOLUTIONS, UsageError, coursedir, nbgrader_config
from autograder.sandbox import UNSANDBOXED, Limits, Sandbox, require_bwrap

GRADER_VERSION = "3"
STATUSES = ("graded", "error", "timeout", "missing", "flagged")


# --- the job a worker runs (a plain function of plain data: also a Dask task) ----------

def _mpl_cache() -> Path:
    """A matplotlib font cache, built once per machine and copied into each sandbox."""
    import subprocess
    import matplotlib
    from autograder.course import cache_dir
    target = cache_dir("matplotlib") / matplotlib.__version__
    if not target.exists():
        build = Path(tempfile.mkdtemp(prefix="mpl-", dir=target.parent))
        subprocess.run([sys.executable, "-c", "import matplotlib.pyplot"], check=False,
                       env={**os.environ, "MPLCONFIGDIR": str(build), "MPLBACKEND": "Agg"},
                       capture_output=True)
        try:
            os.replace(build, target)
        except OSError:              # another worker finished first
            shutil.rmtree(build, ignore_errors=True)
    return target


class KernelPool:
    """One worker's kernels. While a notebook runs, the next sandboxed kernel starts (and
    imports the lab's heavy modules), so the next submission does not wait for it. Each
    kernel still serves one submission only, then dies with its sandbox."""

    IDLE = 300.0          # seconds a started kernel waits for a submission before it is discarded

    def __init__(self):
        import asyncio
        import multiprocessing.util
        import threading
        self.loop = asyncio.new_event_loop()
        threading.Thread(target=self.loop.run_forever, name="orl-kernels", daemon=True).start()
        self.spare = None                  # (job key, task -> (Kernel, root), idle timer)
        self.started = []                  # every kernel this worker started: none outlives it
        # A pool worker leaves through multiprocessing's exit path, a Dask worker through atexit.
        multiprocessing.util.Finalize(self, self.close, exitpriority=10)
        import atexit
        atexit.register(self.close)

    @staticmethod
    def key(job: dict) -> str:
        return json.dumps({k: job[k] for k in ("seed", "limits", "labs_dir", "data_dir", "sandboxed", "warm")},
                          sort_keys=True)

    def run(self, job: dict):
        import asyncio
        return asyncio.run_coroutine_threadsafe(self._run(job), self.loop).result()

    async def _start(self, job: dict):
        from autograder.execute import start_kernel
        root = Path(tempfile.mkdtemp(prefix="orl-grade-"))
        sandbox = Sandbox(scratch=root / "job", data_dir=Path(job["data_dir"]), labs_dir=Path(job["labs_dir"]),
                          seed=job["seed"], limits=Limits(**job["limits"]), sandboxed=job["sandboxed"])
        kernel = await start_kernel(sandbox, _mpl_cache(), tuple(job.get("warm", ())))
        from autograder.execute import alive
        self.started = [k for k in self.started if alive(k)] + [kernel]
        return kernel, root

    async def _run(self, job: dict):
        import asyncio
        from autograder.execute import run_in_kernel
        key = self.key(job)
        if self.spare and self.spare[0] == key:
            task, timer = self.spare[1], self.spare[2]
            timer.cancel()
        else:
            self._discard()
            task = asyncio.ensure_future(self._start(job))
        if job.get("ahead", True):                           # the next submission's kernel
            self.spare = (key, asyncio.ensure_future(self._start(job)),
                          self.loop.call_later(self.IDLE, self._discard))
        else:
            self.spare = None
        kernel, root = await task
        try:
            nb = nbformat.reads(job["notebook"], as_version=4)
            return await run_in_kernel(nb, kernel)
        finally:
            _release(kernel, root)

    def _discard(self) -> None:
        if self.spare:
            _, task, timer = self.spare
            self.spare = None
            timer.cancel()
            task.add_done_callback(lambda t: t.cancelled() or t.exception() or _release(*t.result()))

    def close(self) -> None:
        """Kill the kernel started ahead (at the worker's exit)."""
        if self.loop.is_closed():
            return
        import asyncio
        async def stop():
            if self.spare:
                task = self.spare[1]
                self._discard()
                try:
                    await asyncio.wait_for(asyncio.shield(task), 65)
                except Exception:
                    pass
        try:
            asyncio.run_coroutine_threadsafe(stop(), self.loop).result(70)
        except Exception:
            pass
        from autograder.execute import alive, close_kernel
        for kernel in self.started:
            if alive(kernel):
                close_kernel(kernel)
        self.started = []


def _release(kernel, root: Path) -> None:
    from autograder.execute import close_kernel
    close_kernel(kernel)
    shutil.rmtree(root, ignore_errors=True)


_POOL: KernelPool | None = None
_POOL_PID = 0


def run_job(job: dict) -> dict:
    """Execute one prepared notebook in a sandbox; returns the executed notebook and state."""
    global _POOL, _POOL_PID
    if _POOL is None or _POOL_PID != os.getpid():        # a forked worker starts its own
        _POOL, _POOL_PID = KernelPool(), os.getpid()
    ex = _POOL.run(job)
    return {"student": job["student"], "notebook": nbformat.writes(ex.notebook), "state": ex.state,
            "reason": ex.reason, "seconds": round(ex.seconds, 2), "audit": ex.audit,
            "records": ex.records, "cleared": ex.cleared}


def warm_modules(source: nbformat.NotebookNode) -> list[str]:
    """The heavy modules (execute.WARM_MODULES) the reference imports, directly or through the
    module level of a labkit module it imports: a kernel started ahead imports these."""
    import ast
    from autograder.execute import WARM_MODULES

    def imports(code: str) -> set[str]:
        try:
            tree = ast.parse(code)
        except SyntaxError:
            return set()
        found = set()
        for node in tree.body if isinstance(tree, ast.Module) else []:
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                found.add(node.module)
        return found

    names = set()
    for cell in source.cells:
        if cell.cell_type == "code":
            names |= imports(cell.source)
    for name in [n for n in names if n.startswith("labkit.")]:
        module = LABS / (name.replace(".", "/") + ".py")
        if module.exists():
            names |= imports(module.read_text())
    return [m for m in WARM_MODULES if any(n == m or n.startswith(m + ".") for n in names)]


# --- helpers --------------------------------------------------------------------------

def _points(source: nbformat.NotebookNode) -> dict[str, float]:
    return {m["grade_id"]: float(m["points"]) for m in (trusted.nbgrader_meta(c) for c in source.cells)
            if m.get("grade")}


def _atomic_json(path: Path, data) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1, ensure_ascii=False))
    os.replace(tmp, path)


def _seed(out: Path) -> int:
    """The batch's grading seed: drawn once, then kept so regrades are identical."""
    path = out / "seed.txt"
    if path.exists():
        return int(path.read_text().strip())
    seed = secrets.randbelow(2**31)
    path.write_text(f"{seed}\n")
    return seed


class Batch:
    """One lab's grading run into OUT."""

    def __init__(self, lab: str, out: Path, solutions: Path = SOLUTIONS, workers: int | None = None,
                 limits: Limits | None = None, dask: str | None = None, unsandboxed: bool = False,
                 data: Path = DATA):
        self.lab, self.out, self.solutions, self.data = lab, out, solutions, data
        src = solutions / lab / f"{lab}.ipynb"
        if not src.exists():
            raise UsageError(f"no solution notebook {src}: is {lab!r} a lab id? "
                             f"(labs: {', '.join(p.name for p in solutions.iterdir() if p.is_dir())})")
        if out.resolve().is_relative_to(solutions.resolve()):
            raise UsageError(f"--out {out} is inside {solutions}: choose a folder outside solutions/")
        self.source = nbformat.read(src, as_version=4)
        from autograder.build import render_release
        self.release = nbformat.reads(render_release(lab, solutions)[f"{lab}.ipynb"].decode(), as_version=4)
        self.points = _points(self.source)
        self.warm = warm_modules(self.source)
        # The term the release was built for (the build stamps it into every notebook).
        self.term = self.release.metadata.get(notebooks.COURSE_KEY, {}).get("term", "lecture")
        self.answer_ids = {m["grade_id"] for m in map(trusted.nbgrader_meta, self.source.cells)
                           if m.get("solution")}
        self.workers = workers or os.cpu_count() or 1
        self.limits = limits or Limits()
        self.dask = dask
        self.sandboxed = require_bwrap(unsandboxed)      # no sandbox, no grade (unless opted out)
        (out / "state").mkdir(parents=True, exist_ok=True)
        self.seed = _seed(out)
        self.fingerprint = hashlib.sha256(b"|".join([
            src.read_bytes(), GRADER_VERSION.encode(), str(self.seed).encode(),
            (data / "manifest.json").read_bytes() if (data / "manifest.json").exists() else b"",
            json.dumps(asdict(self.limits), sort_keys=True).encode(),
            b"sandboxed" if self.sandboxed else b"unsandboxed"])).hexdigest()

    def job(self, student: str, nb: nbformat.NotebookNode) -> dict:
        nb = trusted.add_tripwires(nb, self.seed)
        return {"student": student, "notebook": nbformat.writes(nb), "seed": self.seed,
                "limits": asdict(self.limits), "labs_dir": str(LABS), "data_dir": str(self.data),
                "sandboxed": self.sandboxed, "warm": self.warm}

    def cached_reference(self) -> dict | None:
        cache = self.out / "state" / "_reference.json"
        if cache.exists():
            data = json.loads(cache.read_text())
            if data.get("fingerprint") == self.fingerprint and "counts" in data:
                self.reference_counts = data["counts"]
                return data["records"]
        return None

    def reference_job(self) -> dict:
        built, _ = trusted.rebuild(self.source, self.source, self.release)
        return self.job("_reference", built)

    def accept_reference(self, result: dict) -> dict:
        """Records of the reference run, after checking it ran cleanly; cached per fingerprint."""
        executed = nbformat.reads(result["notebook"], as_version=4)
        failing = [(c.metadata.get("nbgrader", {}).get("grade_id"), o.get("ename"), o.get("evalue"))
                   for c in executed.cells for o in c.get("outputs", []) if o.get("output_type") == "error"
                   and not c.get("id", "").startswith(trusted.TRIPWIRE)]
        captured = result.get("records")
        if result["state"] != "ok" or failing or trusted.tripwire_flags(executed, captured):
            raise UsageError(f"the reference notebook solutions/{self.lab}/{self.lab}.ipynb does not run "
                             f"cleanly under the grader ({result['state']} {result['reason']} {failing[:2]}); "
                             "run `python -m autograder check` and fix the solution first")
        records = trusted.records_by_cell(executed, captured)
        self.reference_counts = trusted.record_counts(executed, captured)
        empty = [gid for gid in self.points if not records.get(gid)]
        if empty:
            raise UsageError(f"graded cells {empty} of {self.lab} record nothing: every graded cell must "
                             "call labkit.checks.record (see the README's convention)")
        _atomic_json(self.out / "state" / "_reference.json", {"fingerprint": self.fingerprint, "records": records,
                                                              "counts": self.reference_counts})
        return records

    def judge(self, sub: intake.Submission, result: dict | None, flags: list[str], reference) -> dict:
        """The row of one student, from a worker's result (or from an intake problem)."""
        row = {"student": sub.student, "slug": sub.slug, "status": "graded", "reason": "",
               "note": sub.note, "cells": {}, "flags": list(flags), "seconds": 0.0,
               "lms": sub.lms, "lms_id": sub.lms_id, "late": sub.late, "warning": sub.warning,
               "term_mismatch": bool(getattr(sub, "term_mismatch", ""))}
        if not self.sandboxed:
            row["note"] = "; ".join(filter(None, [UNSANDBOXED, sub.note]))
        if sub.path is None or sub.problem:
            row["status"] = "missing" if sub.path is None else "error"
            row["reason"] = sub.problem or "no notebook"
            return row
        executed = nbformat.reads(result["notebook"], as_version=4)
        captured = result.get("records")
        row["cells"], subverted = trusted.verdicts(executed, reference, self.points, captured)
        row["seconds"] = result["seconds"]
        row["flags"] += subverted + trusted.tripwire_flags(executed, captured)
        row["flags"] += trusted.channel_flags(executed, captured, result.get("cleared"),
                                              getattr(self, "reference_counts", {}))
        row["flags"] += [f"the sandbox refused: {line}" for line in result["audit"]]
        memory = [trusted.nbgrader_meta(c).get("grade_id") or f"cell {i}" for i, c in enumerate(executed.cells)
                  if any(o.get("ename") == "MemoryError" or (o.get("name") == "stderr" and
                         "MemoryError" in str(o.get("text", ""))) for o in c.get("outputs", []))]
        if result["state"] == "timeout":
            row["status"], row["reason"] = "timeout", result["reason"]
        elif result["state"] == "interrupted":    # graded: the stopped cell earned nothing
            row["reason"] = result["reason"] + "; the cells after it were graded"
        elif memory:
            row["status"] = "error"
            row["reason"] = (f"the memory cap of {self.limits.memory_mb} MB was hit in {memory[0]}; "
                             "the cells before it are graded")
        elif result["state"] in ("died", "output"):
            row["status"], row["reason"] = "error", result["reason"]
        if row["flags"]:
            row["status"] = "flagged"
            row["reason"] = "; ".join(dict.fromkeys(row["flags"]))[:500] + (
                f" [{result['reason']}]" if result["state"] != "ok" else "")
        row["notebook"] = result["notebook"]
        return row


def _key(batch: Batch, sub: intake.Submission) -> str:
    content = sub.path.read_bytes() if sub.path else b""
    return hashlib.sha256(batch.fingerprint.encode() + sub.student.encode() + sub.note.encode()
                          + sub.problem.encode() + sub.warning.encode() + sub.lms_id.encode()
                          + str(sub.late).encode() + content).hexdigest()


def grade_lab(lab: str, submissions: Path, out: Path, solutions: Path = SOLUTIONS, workers: int | None = None,
              timeout: float | None = None, memory_mb: int | None = None, dask: str | None = None,
              cell_timeout: float | None = None, students: list[str] | None = None, progress: bool = False, unsandboxed: bool = False,
              data: Path = DATA, start_ahead: bool = True) -> list[dict]:
    """Grade every submission of ``lab`` into ``out``; returns the grades.csv rows.

    ``start_ahead=False`` starts each kernel only when its submission comes (the benchmark
    measures what starting the next kernel during the current notebook buys).

    ``submissions`` and ``out`` may be relative: they are made absolute here, before anything
    (nbgrader's sqlite URL, the sandbox's bind mounts, worker processes) sees them."""
    submissions, out = Path(submissions).resolve(), Path(out).resolve()
    limits = Limits()
    if timeout:
        limits.timeout = float(timeout)
    if cell_timeout:
        limits.cell_timeout = float(cell_timeout)
    if memory_mb is not None:
        limits.memory_mb = int(memory_mb)
    out.mkdir(parents=True, exist_ok=True)
    batch = Batch(lab, out, solutions, workers, limits, dask, unsandboxed, data=data)
    subs = intake.collect(lab, submissions, out)
    if students:
        unknown = sorted(set(students) - {s.student for s in subs})
        if unknown:
            raise UsageError(f"--student {', '.join(unknown)}: not among the submissions in {submissions}")
    reference = batch.cached_reference()

    todo, rows = [], {}
    for sub in subs:
        if sub.path is not None and not sub.problem:
            sub.problem = (_linked_submission(sub.path, submissions if submissions.is_dir() else out / "unzipped")
                           or trusted.oversize(sub.path))
        state_file = out / "state" / f"{sub.slug}.json"
        key = _key(batch, sub)
        if state_file.exists() and not (students and sub.student in students):
            saved = json.loads(state_file.read_text())
            if saved.get("key") == key:
                rows[sub.student] = saved
                continue
        if sub.path is not None and not sub.problem:
            nb, problem = intake.read_notebook(sub.path, lab, batch.answer_ids)
            if not problem:
                problem = term_problem(nb, batch, sub.student)
                sub.term_mismatch = bool(problem)
            if problem:
                sub.problem = problem
            else:
                built, flags = trusted.rebuild(nb, batch.source, batch.release)
                flags += [f"suspicious code: {f}" for f in trusted.scan(nb, batch.source)]
                todo.append((sub, key, batch.job(sub.student, built), flags))
                continue
        row = batch.judge(sub, None, [], {})
        row["key"] = key
        _atomic_json(state_file, row)
        rows[sub.student] = row

    # The reference runs in the pool beside the first students; verdicts wait for it. Jobs
    # finish in any order: whatever finished before the reference waits, and is judged the
    # moment the reference arrives.
    if reference is None and todo:
        todo.insert(0, (None, None, batch.reference_job(), None))
    # The last `workers` jobs start no kernel ahead: no submission would be left to use it.
    for _, _, job, _ in todo[max(0, len(todo) - batch.workers) if start_ahead else 0:]:
        job["ahead"] = False
    waiting = []
    for sub, key, result, flags in _execute(batch, todo, progress):
        if sub is None:
            reference = batch.accept_reference(result)
        else:
            waiting.append((sub, key, result, flags))
        if reference is None:
            continue
        for wsub, wkey, wresult, wflags in waiting:
            row = batch.judge(wsub, wresult, wflags, reference)
            row["key"] = wkey
            _atomic_json(out / "state" / f"{wsub.slug}.json", row)
            rows[wsub.student] = row
        waiting = []
    unjudged = [s.student for s in subs if s.student not in rows]
    if unjudged:   # cannot happen unless a job vanished: say so rather than lose a grade
        raise RuntimeError(f"no verdict for {', '.join(unjudged)}: re-run the same command "
                           "(finished students are kept under OUT/state/)")

    ordered = [rows[s.student] for s in subs]
    from autograder.report import write_outputs
    return write_outputs(batch, ordered)


def _linked_submission(path: Path, root: Path) -> str:
    """Why a submission reached through a symbolic link is not graded ("" when it is not):
    a link can point at solutions/ or at another student's notebook."""
    rel = Path(os.path.abspath(path)).relative_to(os.path.abspath(root)) \
        if os.path.abspath(path).startswith(os.path.abspath(root) + os.sep) else None
    if rel is None:
        return f"{path.name} is outside the submissions folder: not graded"
    cur = Path(os.path.abspath(root))
    for part in rel.parts:
        cur = cur / part
        if cur.is_symlink():
            return (f"{rel.as_posix()} is a symbolic link (to {os.readlink(cur)}), not a notebook the student "
                    "uploaded: not graded; ask for the .ipynb file itself")
    return ""


def _execute(batch: Batch, todo: list, progress: bool):
    """Yield (submission, key, worker result, flags) as jobs finish, in any order."""
    if not todo:
        return
    from tqdm import tqdm
    # One step per student (the reference is not counted): tqdm's rate and ETA are then
    # seconds per student and the time left for this lab.
    bar = tqdm(total=sum(sub is not None for sub, *_ in todo), desc=f"grading {batch.lab}",
               unit="student", disable=not progress, file=sys.stderr, dynamic_ncols=True)
    if batch.dask:
        from distributed import Client, as_completed as dask_completed
        with Client(batch.dask) as client:
            futures = {client.submit(run_job, job, pure=False): (sub, key, flags)
                       for sub, key, job, flags in todo}
            for future in dask_completed(futures):
                sub, key, flags = futures[future]
                _tick(bar, sub)
                yield sub, key, _safe(future.result, sub), flags
    else:
        with ProcessPoolExecutor(max_workers=batch.workers,
                                 mp_context=_mp_context()) as pool:
            futures = {pool.submit(run_job, job): (sub, key, flags) for sub, key, job, flags in todo}
            for future in as_completed(futures):
                sub, key, flags = futures[future]
                _tick(bar, sub)
                yield sub, key, _safe(future.result, sub), flags
    bar.close()


def _tick(bar, sub) -> None:
    """Advance the progress bar by one finished student, naming it."""
    if sub is not None:
        bar.set_postfix_str(sub.student[:24], refresh=False)
        bar.update(1)


def term_problem(nb: nbformat.NotebookNode, batch: Batch, student: str) -> str:
    """Why a notebook made on another term's release cannot be graded by this batch, or "".

    Every release carries its term in the notebook metadata (autograder.build stamps it);
    another term's data and multiple-choice letters differ, so the right answers would score
    0 here. A notebook without the stamp (older than the stamping) is graded as it is."""
    theirs = nb.metadata.get(notebooks.COURSE_KEY, {}).get("term")
    if not theirs or theirs == batch.term:
        return ""
    return (f"term mismatch: made on the {theirs!r} release, but this run grades term {batch.term!r} "
            f"(the data and multiple-choice letters differ). To grade it: `python -m autograder build "
            f"--term {theirs}`, then `python -m autograder grade {batch.lab} SUBMISSIONS --out "
            f"grading/{batch.lab}-{theirs} --student '{student}'`, then `build --term {batch.term}` again")


def _mp_context():
    """fork on Linux (workers start with the grader's modules already imported), else spawn."""
    import multiprocessing
    return multiprocessing.get_context("fork" if sys.platform.startswith("linux") else "spawn")


def _safe(get, sub) -> dict:
    """A worker that itself failed gives an `error` row, never a lost batch."""
    try:
        return get()
    except Exception as err:
        return {"student": getattr(sub, "student", "_reference"), "notebook": nbformat.writes(nbformat.v4.new_notebook()),
                "state": "died", "reason": f"the grading worker failed: {type(err).__name__}: {err}"[:300],
                "seconds": 0.0, "audit": []}


# --- plain nbgrader, for comparison (faithfulness tests and the benchmark) --------------

def grade_with_nbgrader(lab: str, submissions: Path, out: Path, solutions: Path = SOLUTIONS) -> dict:
    """Serial `nbgrader autograde` of <student>/<lab>.ipynb files: {student: {grade_id: score}}."""
    from nbgrader.api import Gradebook
    from nbgrader.converters import Autograde, GenerateAssignment
    from sqlalchemy.exc import SAWarning
    from autograder.course import SOURCE_ONLY

    course = out / "nbgrader-course"
    shutil.rmtree(course, ignore_errors=True)
    (course / "source").mkdir(parents=True)
    shutil.copytree(solutions / lab, course / "source" / lab, ignore=shutil.ignore_patterns(*SOURCE_ONLY))
    cfg = nbgrader_config(course, course / "source", course / "release", course / "gradebook.db")
    for app in [GenerateAssignment(coursedir=coursedir(cfg, lab, "."), config=cfg)]:
        app.log.setLevel(logging.ERROR)
        app.force = True
        app.start()
    students = {p.stem: p for p in sorted(submissions.glob("*.ipynb"))}
    for student, path in students.items():
        target = course / "submitted" / student / lab / f"{lab}.ipynb"
        target.parent.mkdir(parents=True)
        shutil.copyfile(path, target)
        app = Autograde(coursedir=coursedir(cfg, lab, student), config=cfg)
        app.log.setLevel(logging.CRITICAL)
        app.force = True
        try:
            app.start()
        except Exception:
            pass
    warnings.filterwarnings("ignore", category=SAWarning)
    scores = {}
    with Gradebook(f"sqlite:///{course / 'gradebook.db'}") as gb:
        for student in students:
            try:
                nb = gb.find_submission_notebook(lab, lab, student)
                scores[student] = {g.name: g.score for g in nb.grades}
            except Exception:
                scores[student] = None
    return scores


FORMULA = ("=", "+", "-", "@", "\t", "\r")


def cell_text(value):
    """A CSV cell a spreadsheet will not run: text starting with = + - @ (or a tab / CR) is
    prefixed with ' (OWASP's CSV-injection advice). Numbers pass unchanged."""
    if isinstance(value, str) and value.startswith(FORMULA):
        return "'" + value
    return value


def write_csv(path: Path, rows: list[dict], cells: list[str]) -> None:
    """grades.csv: one row per student; ``rows`` as made by report.csv_row."""
    fields = ["student_id", "lms_id", "late", *cells, "total", "withheld", "max", "status", "reason"]
    with open(path, "w", newline="", encoding="utf-8") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields)
        writer.writeheader()
        writer.writerows({k: cell_text(v) for k, v in row.items()} for row in rows)
