"""What a feedback page says about each check: its name, and which TODO a failure comes from.

Both are read from the lab's source notebook (the grader's side, never the student's):
- a check's name comes from its first comment line ("# Hidden checks for TODO 3 ...") as
  "TODO 3 — hidden checks", else from the heading above it;
- a check depends on the TODOs whose functions its code calls, directly or through the
  code of the TODO it checks (TODO 3's `overestimation` calls TODO 1's `naive_td_target`).
  When one of those failed its own checks, the hint says so instead of blaming the
  function under test. A hidden check that rebinds a TODO's function name at its top level
  (``naive_td_target = _graders_naive``: the grader's correct version swapped in while the
  TODO under test runs) does not depend on that TODO.
"""
from __future__ import annotations

import ast
import re
import textwrap

import nbformat

WIDTH = 100
_TODO = re.compile(r"^\s*#\s*(visible|hidden)\s+checks?\s+for\s+TODO\s+(\d+)", re.I | re.M)
_PREFIX = re.compile(r"^q(\d+)_")


def _meta(cell) -> dict:
    return cell.get("metadata", {}).get("nbgrader", {}) or {}


def _todo(grade_id: str) -> str | None:
    """The TODO number a grade_id belongs to by the course's convention (``q3_hidden`` -> "3")."""
    match = _PREFIX.match(grade_id or "")
    return match.group(1) if match else None


def titles(source: nbformat.NotebookNode) -> dict[str, str]:
    """{grade_id of a graded cell: a human name}, e.g. "TODO 3 — hidden checks"."""
    out, heading = {}, ""
    for cell in source.cells:
        if cell.cell_type == "markdown":
            for line in cell.source.splitlines():
                if line.startswith("#"):
                    heading = line.lstrip("#").strip()
            continue
        meta = _meta(cell)
        if not meta.get("grade"):
            continue
        match = _TODO.search(cell.source)
        if match:
            out[meta["grade_id"]] = f"TODO {match.group(2)} — {match.group(1).lower()} checks"
        else:   # e.g. q6_spiral under "TODO 5 — fitted Q-iteration": "TODO 5 — fitted ... (spiral)"
            words = _PREFIX.sub("", meta["grade_id"]).replace("_", " ")
            out[meta["grade_id"]] = f"{heading} ({words})" if heading else meta["grade_id"]
    return out


def _names(code: str) -> set[str]:
    """Every identifier ``code`` loads (a regex fallback for cells that are not plain Python)."""
    try:
        tree = ast.parse(code)
    except SyntaxError:
        return set(re.findall(r"\b[A-Za-z_]\w*\b", code))
    return {n.id for n in ast.walk(tree) if isinstance(n, ast.Name)}


def _defines(code: str) -> set[str]:
    try:
        tree = ast.parse(code)
    except SyntaxError:
        return set(re.findall(r"^def\s+(\w+)", code, flags=re.M))
    return {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}


def _swapped(code: str) -> set[str]:
    """Names a cell rebinds at its top level (``a, b = _graders_a, _graders_b``)."""
    try:
        tree = ast.parse(code)
    except SyntaxError:
        return set()
    out = set()
    for node in tree.body:
        targets = node.targets if isinstance(node, ast.Assign) else []
        for target in targets:
            elts = target.elts if isinstance(target, (ast.Tuple, ast.List)) else [target]
            out |= {e.id for e in elts if isinstance(e, ast.Name)}
    return out


def _function_uses(code: str) -> dict[str, set[str]]:
    """{function defined at the top level of ``code``: every identifier its body loads}."""
    try:
        tree = ast.parse(code)
    except SyntaxError:
        return {}
    return {node.name: {n.id for n in ast.walk(node) if isinstance(n, ast.Name)}
            for node in tree.body if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))}


def dependencies(source: nbformat.NotebookNode) -> dict[str, list[tuple[str, str]]]:
    """{graded grade_id: [(function, TODO number), ...]}: the other TODOs it builds on.

    Shapes: the function is one defined in another TODO's answer cell of ``source``; the
    list is ordered by TODO number, one entry per TODO. A function of a given cell is
    looked through: a check that calls ch03's given ``pi_beta_one_state`` depends on TODO 1's
    ``estimate_pi_beta``, which that helper calls."""
    owner: dict[str, str] = {}          # function -> answer grade_id
    uses: dict[str, set[str]] = {}      # answer grade_id -> functions it calls
    given: dict[str, set[str]] = {}     # function of a given cell -> names its body loads
    for cell in source.cells:
        meta = _meta(cell)
        if meta.get("solution") and cell.cell_type == "code":
            for name in _defines(cell.source):
                owner[name] = meta["grade_id"]
        elif cell.cell_type == "code" and not meta.get("grade"):
            given.update(_function_uses(cell.source))
    given = {fn: names for fn, names in given.items() if fn not in owner}
    for cell in source.cells:
        meta = _meta(cell)
        if meta.get("solution") and cell.cell_type == "code":
            uses[meta["grade_id"]] = {n for n in _names(cell.source) if n in owner or n in given}
    result = {}
    for cell in source.cells:
        meta = _meta(cell)
        if not meta.get("grade") or cell.cell_type != "code":
            continue
        todo = _todo(meta["grade_id"])
        swapped = _swapped(cell.source) & set(owner)     # the grader's versions, not the student's
        seen, stack, found = set(swapped), [n for n in _names(cell.source) if n in owner or n in given], {}
        while stack:
            fn = stack.pop()
            if fn in seen:
                continue
            seen.add(fn)
            if fn not in owner:           # a given helper: what it calls counts, not itself
                stack.extend(n for n in given[fn] if n in owner or n in given)
                continue
            dep_todo = _todo(owner[fn])
            if dep_todo and dep_todo != todo:
                found.setdefault(dep_todo, fn)
            stack.extend(uses.get(owner[fn], ()))
        result[meta["grade_id"]] = sorted(((fn, t) for t, fn in found.items()), key=lambda x: int(x[1]))
    return result


def blame(grade_id: str, verdicts: dict[str, dict], deps: dict[str, list[tuple[str, str]]]) -> str:
    """The sentence for a failed check whose TODOs it depends on failed their own checks, or ""."""
    failed = {t for gid, v in verdicts.items() if not v.get("passed") and (t := _todo(gid))}
    culprits = [(fn, t) for fn, t in deps.get(grade_id, []) if t in failed]
    if not culprits:
        return ""
    said = ", ".join(f"{fn} (TODO {t})" for fn, t in culprits)
    todos = " and ".join(f"TODO {t}" for _, t in culprits)
    verb = "which failed its own checks" if len(culprits) == 1 else "which failed their own checks"
    return f"this check depends on {said}, {verb}: fix {todos} first, then this check again."


def wrap(text: str, indent: str = "    ") -> str:
    """``text`` wrapped at WIDTH columns (feedback pages show output as preformatted text)."""
    return "\n".join(textwrap.fill(line, WIDTH, subsequent_indent=indent) if len(line) > WIDTH else line
                     for line in text.splitlines())
