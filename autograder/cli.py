"""`python -m autograder COMMAND ...`: the course's command line."""
from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

from autograder.course import UsageError, resolve_labs


def cmd_build(args) -> int:
    from autograder.build import build_lab
    labs = resolve_labs(args.labs)
    start = step = time.perf_counter()
    beside: list = []   # the labs' builds, when they run beside the datasets' (see below)
    reported = threading.Semaphore(0)

    def took() -> str:   # the time of the step that just ended
        nonlocal step
        step, before = time.perf_counter(), step
        return f"({step - before:.1f} s)"

    def build_labs_beside() -> None:
        # A lab's notebooks need the term (data/term.json, written by now), not its datasets:
        # build them in a second process while this one trains ch08's denoiser (one thread).
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"))
        for k, lab in enumerate(labs, 1):
            future = pool.submit(build_lab, lab)
            future.add_done_callback(lambda f, k=k, lab=lab: report(f, k, lab))
            beside.append(future)
        pool.shutdown(wait=False)

    def report(future, k: int, lab: str) -> None:   # in the pool's thread: one whole line per write
        try:
            if not future.exception():
                sys.stdout.write(f"[{k}/{len(labs)}] {lab}: " + ("; ".join(future.result()) or "up to date")
                                 + f" ({time.perf_counter() - start:.1f} s since the start)\n")
                sys.stdout.flush()
        finally:
            reported.release()

    if args.term:
        from autograder.terms import set_term
        for line in set_term(args.term, retrain=args.retrain, log=print, then=build_labs_beside):
            print(line)
        print(f"data/ ready for term {args.term} {took()}")
    elif args.retrain:
        from autograder.terms import regenerate
        for line in regenerate(retrain=True, log=print):
            print(line)
        print(f"data/ retrained {took()}")
    if beside:
        for future in beside:
            future.result()     # a lab's error is raised here, as in the serial build
        for _ in beside:
            reported.acquire()  # every lab's line is out before the last one
    else:
        for k, lab in enumerate(labs, 1):
            print(f"[{k}/{len(labs)}] building {lab} ...", flush=True)
            changed = build_lab(lab)
            print(f"{lab}: " + ("; ".join(changed) if changed else "up to date") + f" {took()}")
    print(f"build: {len(labs)} lab(s) in {time.perf_counter() - start:.0f} s; next: "
          "`python -m autograder check`, then `python -m autograder bundle` for the students' zip")
    return 0


def cmd_check(args) -> int:
    from autograder.check import run_checks
    labs = resolve_labs(args.labs)
    problems = run_checks(labs)
    if args.answers:                    # the slow part (about 2 minutes on 2 cores): labkit answers no TODO
        from autograder import answers
        problems += answers.problems(labs)
    for problem in problems:
        print(f"FAIL {problem}")
    if problems:
        print(f"check: {len(problems)} problem(s); fix them, then run `python -m autograder build`.")
        return 1
    print("check: labs/ is in sync with solutions/, nothing secret leaked, metadata complete"
          + (", nothing shipped computes what a TODO must." if args.answers else
             " (`check --answers` also checks that nothing shipped computes what a TODO must)."))
    return 0


def _progress(args) -> bool:
    """A progress bar by default on a terminal; --no-progress (or a pipe, a log file) turns it off."""
    return not args.no_progress and sys.stderr.isatty()


def _report(lab: str, rows: list[dict], out: Path) -> None:
    """The batch's one-line result, then every row a person must act on."""
    counts: dict[str, int] = {}
    for row in rows:
        counts[row["status"]] = counts.get(row["status"], 0) + 1
    graded = counts.pop("graded", 0)
    others = "".join(f", {v} {k}" for k, v in sorted(counts.items()))
    print(f"{lab}: {graded} of {len(rows)} students graded{others}; see {out / 'grades.csv'}, "
          f"{out / 'summary.md'}, {out / 'feedback'}/")
    for row in rows:
        if "matches no known pattern" in row["reason"]:
            print(f"  warning: {row['student_id']}: {row['reason'].split('; ')[0]}")
    look = [r for r in rows if r["status"] in ("error", "timeout", "missing", "flagged")]
    if look:
        print(f"  needs a look: {', '.join(r['student_id'] + ' (' + r['status'] + ')' for r in look)}"
              f" (reasons in {out / 'summary.md'})")


def cmd_grade(args) -> int:
    from autograder.grade import grade_lab
    # Absolute from the start: nbgrader, the sandbox and worker processes never see a relative path.
    out = (Path(args.out) if args.out else Path("grading") / args.lab).resolve()
    rows = grade_lab(args.lab, Path(args.submissions).resolve(), out, workers=args.workers,
                     timeout=args.timeout, cell_timeout=args.cell_timeout, memory_mb=args.memory_mb,
                     dask=args.dask, students=args.student,
                     progress=_progress(args), unsandboxed=args.unsandboxed)
    _report(args.lab, rows, out)
    return 0


def _lab_source(folder: Path, lab: str) -> Path | None:
    """What grade-all grades for ``lab`` in SUBMISSIONS_ROOT: the folder ``<lab>/`` or the zip
    ``<lab>.zip`` (an LMS download of that lab), or None."""
    if (folder / lab).is_dir():
        return folder / lab
    if (folder / f"{lab}.zip").is_file():
        return folder / f"{lab}.zip"
    return None


def cmd_grade_all(args) -> int:
    from autograder.course import resolve_labs
    from autograder.grade import grade_lab
    root, out_root = Path(args.submissions).resolve(), Path(args.out).resolve()
    if not root.is_dir():
        raise UsageError(f"{args.submissions} is not a folder: expected one holding a folder or a .zip "
                         "per lab, named after the lab (e.g. ch02_ood_overestimation/ or "
                         "ch02_ood_overestimation.zip)")
    labs = resolve_labs([])
    found = [(lab, src) for lab in labs if (src := _lab_source(root, lab)) is not None]
    if not found:
        raise UsageError(f"{args.submissions} has no folder or .zip named after a lab: expected e.g. "
                         f"{labs[0]}/ or {labs[0]}.zip (labs: {', '.join(labs)})")
    for lab, src in found:
        rows = grade_lab(lab, src, out_root / lab, workers=args.workers, progress=_progress(args),
                         unsandboxed=args.unsandboxed)
        _report(lab, rows, out_root / lab)
    return 0


def cmd_export(args) -> int:
    from autograder.export import export_course
    info = export_course(Path(args.graded), Path(args.to), args.format)
    print(f"labs: {', '.join(f'{lab} ({folder})' for lab, folder in info['labs'].items())}")
    for path in info["paths"]:
        print(f"wrote {path}")
    if info["no_canvas_id"]:
        print(f"  warning: no Canvas user id for {', '.join(info['no_canvas_id'])} (not from a Canvas "
              "download): Canvas cannot match these rows; fill in their ID column")
    return 0


def cmd_clear_flag(args) -> int:
    from autograder.export import clear_flag
    path = clear_flag(Path(args.graded), args.lab, args.student, args.reason)
    print(f"{args.lab}: the flag of {args.student} is cleared ({args.reason}); rewrote {path}")
    return 0


def cmd_data(args) -> int:
    from autograder.terms import regenerate, set_term
    lines = (set_term(args.term, retrain=args.retrain, log=print) if args.term
             else regenerate(retrain=args.retrain, log=print))
    for line in lines:
        print(line)
    if args.term:
        print("data/ is now for term " + args.term + "; run `python -m autograder build` so labs/ match it.")
    return 0


def cmd_terms(args) -> int:
    from autograder.claims import CLAIMS, sweep
    if args.n < 1:
        raise UsageError("--n must be at least 1")
    trained = [c for c in CLAIMS if c.trained]
    print(f"{len(CLAIMS)} claims over {args.n} terms (2027-spring, 2027-fall, ...): "
          "as first drawn -> after build's redraws"
          + (f"; {len(trained)} need the term's trained denoiser: " + (
              "training it where it is not built yet (about a minute per term, then cached)" if args.train else
              "checked where it is built (`build --term`, or add --train to train the others)")
             if trained else ""))
    try:
        rows = sweep(args.n, train=args.train)
    except RuntimeError as err:
        raise UsageError(str(err)) from None
    for claim, raw, fixed, checked in rows:
        print(f"{claim.lab:22s} {raw:4d} -> {fixed:4d} / {checked}  {claim.text}")
    broken = [c for c, _, fixed, checked in rows if fixed < checked]
    partial = [(c, checked) for c, _, _, checked in rows if checked < args.n]
    print("terms check: every claim holds in every term after redraws" if not broken and not partial else
          f"terms check: {len(broken)} claim(s) fail in some term" if broken else
          f"terms check: every claim holds in every term where it was checked ({len(partial)} trained claim(s) "
          f"in {min(k for _, k in partial)} of {args.n} terms: the others have no trained denoiser yet; "
          "add --train to check them too)")
    return 1 if broken else 0


def cmd_bundle(args) -> int:
    from autograder.bundle import make_bundle
    path, info = make_bundle(Path(args.out) if args.out else None, args.term)
    print(f"wrote {path} ({info['bytes'] / 1e6:.2f} MB, {info['files']} files, term {info['term']}); "
          "scanned: no solution or hidden-test text inside")
    return 0


def cmd_new(args) -> int:
    from autograder.scaffold import new_lab
    path = new_lab(args.lab_id, args.title)
    print(f"wrote {path}\nnext: edit it, then `python -m autograder build {args.lab_id}` "
          f"and `python -m autograder check {args.lab_id}`")
    return 0


def cmd_doctor(args) -> int:
    from autograder.doctor import run_doctor
    problems = run_doctor(print)
    print(f"doctor: {len(problems)} problem(s)" if problems else "doctor: all good")
    return 1 if problems else 0


def _unsandboxed_option(p) -> None:
    """--unsandboxed: the explicit opt-out of the bubblewrap sandbox (issue 15)."""
    p.add_argument("--unsandboxed", action="store_true",
                   help="grade without the bubblewrap sandbox: NOT safe against hostile code; "
                        "every row and the summary say so")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m autograder", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("build", help="regenerate labs/ (and solution .ipynb) from solutions/")
    p.add_argument("labs", nargs="*", help="lab ids (default: all)")
    p.add_argument("--term", help="switch to this term first (e.g. 2027-spring, or 'lecture'): "
                                  "regenerates data/ with the term's parameters")
    p.add_argument("--retrain", action="store_true",
                   help="retrain trained artefacts (ch08's denoiser) even if built for this term already")
    p.set_defaults(func=cmd_build)
    p = sub.add_parser("check", help="fail if labs/ is stale, leaks a secret, metadata is missing, or "
                                     "(--answers) labkit / a given cell computes what a TODO must")
    p.add_argument("labs", nargs="*", help="lab ids (default: all)")
    p.add_argument("--answers", action="store_true",
                   help="also call labkit on every TODO's hidden-check inputs (autograder/answers.py; ~2 min)")
    p.set_defaults(func=cmd_check)
    p = sub.add_parser("grade", help="grade a batch of submissions: grades.csv, feedback/, summary.md")
    p.add_argument("lab")
    p.add_argument("submissions", help="a folder (<student>/<lab>/<lab>.ipynb, <student>.ipynb, nbgrader "
                                        "exchange, Canvas / Moodle / Blackboard downloads) or an LMS .zip")
    p.add_argument("--out", help="output folder (default: grading/LAB)")
    p.add_argument("--workers", type=int, help="worker processes (default: one per core)")
    p.add_argument("--timeout", type=float, help="seconds per notebook (default: 120)")
    p.add_argument("--cell-timeout", type=float, help="seconds per cell: a slower cell is stopped and the "
                                                      "notebook goes on (default: 60)")
    p.add_argument("--memory-mb", type=int, help="memory cap per kernel in MB (default: 4096; 0 = none)")
    p.add_argument("--dask", metavar="ADDRESS", help="run the jobs on this Dask scheduler")
    p.add_argument("--student", action="append", help="(re)grade only this student; repeatable")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (default: one on a terminal)")
    _unsandboxed_option(p)
    p.set_defaults(func=cmd_grade)
    p = sub.add_parser("grade-all", help="grade every lab that has a folder or a .zip in SUBMISSIONS_ROOT")
    p.add_argument("submissions", help="a folder holding <lab>/ or <lab>.zip per lab")
    p.add_argument("--out", default="grading", help="output root (default: grading)")
    p.add_argument("--workers", type=int)
    p.add_argument("--no-progress", action="store_true", help="no progress bar (default: one on a terminal)")
    _unsandboxed_option(p)
    p.set_defaults(func=cmd_grade_all)
    p = sub.add_parser("export", help="one course-wide CSV (student x lab totals) for the LMS")
    p.add_argument("graded", nargs="?", default="grading", help="the output root of grade/grade-all")
    p.add_argument("--to", default="grading/course_grades.csv")
    p.add_argument("--format", choices=["plain", "canvas"], default="plain",
                   help="canvas: also write Canvas's gradebook CSV (<to>_canvas.csv) beside the plain one")
    p.set_defaults(func=cmd_export)
    p = sub.add_parser("clear-flag", help="a person checked a flagged grade: let it stand (recorded)")
    p.add_argument("lab")
    p.add_argument("student", help="the student id as in grades.csv")
    p.add_argument("--reason", required=True, help="what you checked; written into grades.csv")
    p.add_argument("--graded", default="grading", help="the output root of grade/grade-all (default: grading)")
    p.set_defaults(func=cmd_clear_flag)
    p = sub.add_parser("data", help="regenerate data/ from its generators and update the manifest")
    p.add_argument("--term", help="regenerate for this term (e.g. 2027-spring, or 'lecture')")
    p.add_argument("--retrain", action="store_true",
                   help="retrain trained artefacts (ch08's denoiser) even if built for this term already")
    p.set_defaults(func=cmd_data)
    p = sub.add_parser("terms", help="check every lab's claims across terms (`terms check --n 50`)")
    p.add_argument("action", choices=["check"])
    p.add_argument("--n", type=int, default=50, help="how many terms to check (default: 50)")
    p.add_argument("--train", action="store_true",
                   help="train chapter 8's denoiser for every term that has none yet (about a minute each, "
                        "kept in the term's trained cache)")
    p.set_defaults(func=cmd_terms)
    p = sub.add_parser("bundle", help="the student bundle (zip): labs, data, labkit, README, "
                                      "requirements; nothing from solutions/")
    p.add_argument("--term", help="bundle this term's labs (built in a scratch copy; "
                                  "the repo is not touched)")
    p.add_argument("--out", help="the zip to write (default: ./offline-rl-labs-TERM.zip)")
    p.set_defaults(func=cmd_bundle)
    p = sub.add_parser("new", help="scaffold solutions/LAB_ID/LAB_ID.pct.py from the course template")
    p.add_argument("lab_id", help="chNN_short_name, e.g. ch10_model_based")
    p.add_argument("--title", help="the lab's title (default: from LAB_ID)")
    p.set_defaults(func=cmd_new)
    p = sub.add_parser("doctor", help="check this installation and say what to fix")
    p.set_defaults(func=cmd_doctor)
    sub.add_parser("benchmark", help="time serial nbgrader vs this grader vs bare execution "
                                     "(options: -n N, --workers N)")
    sub.add_parser("validate", help="a student's self-check of one notebook: runs it, reports every "
                                    "graded cell in plain words; non-zero if a visible check fails")
    sub.add_parser("widgets", help="time every demo's handlers, per lab (options: LAB ...)")
    sub.add_parser("sweep", help="catch rate of every mutant of a lab's grading test over many grading "
                                 "seeds (options: LAB ... --seeds N --mutant ID)")
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["benchmark"]:       # its options are its own
        from autograder.benchmark import main as benchmark
        return benchmark(argv[1:])
    if argv[:1] == ["validate"]:        # the student's self-check (ships in the bundle too)
        from labkit.validate import main as validate
        return validate(argv[1:])
    if argv[:1] == ["sweep"]:
        from autograder.sweep import main as sweep
        return sweep(argv[1:])
    if argv[:1] == ["widgets"]:
        from autograder.widget_benchmark import main as widgets
        return widgets(argv[1:])
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UsageError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
