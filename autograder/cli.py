"""`python -m autograder COMMAND ...`: the course's command line."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from autograder.course import UsageError, resolve_labs


def cmd_build(args) -> int:
    from autograder.build import build_lab
    for lab in resolve_labs(args.labs):
        changed = build_lab(lab)
        print(f"{lab}: " + ("; ".join(changed) if changed else "up to date"))
    return 0


def cmd_check(args) -> int:
    from autograder.check import run_checks
    problems = run_checks(resolve_labs(args.labs))
    for problem in problems:
        print(f"FAIL {problem}")
    if problems:
        print(f"check: {len(problems)} problem(s); fix them, then run `python -m autograder build`.")
        return 1
    print("check: labs/ is in sync with solutions/, nothing secret leaked, metadata complete.")
    return 0


def cmd_grade(args) -> int:
    from autograder.grade import grade_lab
    out = Path(args.out) if args.out else Path.cwd() / "grading" / args.lab
    result = grade_lab(args.lab, Path(args.submissions), out)
    print(f"graded {len(result)} submission(s) of {args.lab}: {out / 'grades.csv'}")
    return 0


def cmd_data(args) -> int:
    from labkit.datasets import data_dir, sha256, write_all
    directory = data_dir()
    before = {p.name: sha256(p) for p in directory.glob("*.npz")}
    manifest = write_all(directory)
    for name, entry in manifest.items():
        state = "unchanged" if before.get(name) == entry["sha256"] else "changed"
        print(f"{name}: {entry['sha256'][:16]}… {state}")
    return 0


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m autograder", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("build", help="regenerate labs/ (and solution .ipynb) from solutions/")
    p.add_argument("labs", nargs="*", help="lab ids (default: all)")
    p.set_defaults(func=cmd_build)
    p = sub.add_parser("check", help="fail if labs/ is stale, leaks a secret, or metadata is missing")
    p.add_argument("labs", nargs="*", help="lab ids (default: all)")
    p.set_defaults(func=cmd_check)
    p = sub.add_parser("grade", help="grade a folder of submissions into grades.csv")
    p.add_argument("lab")
    p.add_argument("submissions", help="folder: <student>/<lab>/<lab>.ipynb, <student>/<lab>.ipynb "
                                        "or <student>.ipynb")
    p.add_argument("--out", help="output folder (default: ./grading/LAB)")
    p.set_defaults(func=cmd_grade)
    p = sub.add_parser("data", help="regenerate data/ from its generators and update the manifest")
    p.set_defaults(func=cmd_data)
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except UsageError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
