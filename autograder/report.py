"""What a grading run leaves for the TA: nbgrader's gradebook and feedback, grades.csv,
summary.md, summary.png and grading.json (the marker `export` looks for). Everything is
rebuilt from OUT/state/ (and OUT/clearances.json, the flags a person cleared) on every run."""
from __future__ import annotations

import datetime
import json
import copy
import logging
import re
import shutil
import statistics
import sys
import warnings
from pathlib import Path

import nbformat

from autograder import hints, trusted
from autograder.course import coursedir, nbgrader_config
from labkit.checks import RECORD_MIME
from labkit.static import NO_MATHJAX, markdown_with_mathml


MARKER = "grading.json"
# Rows a person must act on before the grade stands (besides a name warning or a term mismatch).
ACTION = ("error", "timeout", "missing", "flagged")
# --- feedback hygiene (issue 15): no secret, no payload ---------------------------------

SAFE_MIME = ("text/plain", "image/png", "image/jpeg")   # what a student's output may show


def _secret_lines(batch) -> list[str]:
    """Text only the grader knows: every line of a hidden-test block of the source (with
    its reference part), long enough to be specific, and the grading seed."""
    lines = set()
    for cell in batch.source.cells:
        inside = False
        for line in cell.source.splitlines():
            stripped = line.strip()
            if stripped.startswith(trusted.HIDDEN_BEGIN):
                inside = True
                continue
            if stripped.startswith(trusted.HIDDEN_END):
                inside = False
            elif inside and len(stripped) >= 12:
                lines.add(stripped)
    return sorted(lines) + ([str(batch.seed)] if len(str(batch.seed)) >= 4 else [])


def _leaks(text: str, secrets: list[str]) -> bool:
    return any(s in text for s in secrets)


def _clean_output(output, secrets: list[str]):
    """The output as the feedback may show it, or None: rich HTML/JS/SVG/widgets reduced to
    their plain-text and image parts; anything quoting a hidden test or the seed removed."""
    output = copy.deepcopy(output)
    if isinstance(output.get("data"), dict):
        output["data"] = {k: v for k, v in output["data"].items() if k in SAFE_MIME}
        if not output["data"]:
            return None
        output["metadata"] = {}
    text = _output_text(output)
    if len(text) > FEEDBACK_OUTPUT_CHARS or _leaks(text, secrets):
        return nbformat.v4.new_output("stream", name="stdout", text="[course grader] output not shown in "
                                      "feedback (too long, or it quoted the grader's hidden checks)\n")
    return output


FEEDBACK_OUTPUT_CHARS = 200_000
_ANSI = re.compile(r"\x1b\[[0-9;]*m")


def _output_text(output) -> str:
    """All the text an output would show (stream, error with traceback, plain data),
    colour codes removed so that a quoted source line reads as it does in the source."""
    parts = [output.get("text", ""), output.get("ename", ""), output.get("evalue", ""),
             *(output.get("traceback") or [])]
    plain = (output.get("data") or {}).get("text/plain", "")     # images are not text
    parts.append(plain if isinstance(plain, str) else "".join(map(str, plain)) if isinstance(plain, list) else "")
    text = "\n".join(p if isinstance(p, str) else "".join(map(str, p)) for p in parts)
    return _ANSI.sub("", text[:FEEDBACK_OUTPUT_CHARS + 1])


def _escape_markdown_cell(cell) -> None:
    """A student's Markdown is shown as text: raw HTML (a <script>, an <img onerror>) in it
    would run in the feedback page."""
    cell.source = cell.source.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    cell.pop("attachments", None)


def _feedback_notebook(row: dict, batch) -> nbformat.NotebookNode:
    """The executed notebook a student may see: no hidden test text, no reference value."""
    nb = nbformat.reads(row["notebook"], as_version=4)
    titles, deps = hints.titles(batch.source), hints.dependencies(batch.source)
    nb.cells = [c for c in nb.cells if not c.get("id", "").startswith(trusted.TRIPWIRE)]
    release = {c.id: c for c in batch.release.cells}
    secrets = _secret_lines(batch)
    for cell in nb.cells:
        if cell.cell_type == "markdown" and not (cell.id in release and
                                                 not trusted.nbgrader_meta(cell).get("solution")):
            _escape_markdown_cell(cell)      # the student wrote it
        elif cell.cell_type == "markdown":   # the release's text: its math as MathML, read offline
            cell.source = markdown_with_mathml(release[cell.id].source)
        if cell.cell_type != "code":
            continue
        cell.outputs = [o for o in cell.get("outputs", [])
                        if not (isinstance(o.get("data"), dict) and RECORD_MIME in o["data"])]
        cell.outputs = [c for c in (_clean_output(o, secrets) for o in cell.outputs) if c is not None]
        meta = trusted.nbgrader_meta(cell)
        gid = meta.get("grade_id")
        verdict = row["cells"].get(gid)
        if cell.id in release and meta.get("locked") and not meta.get("grade"):
            cell.outputs = []   # given code: its figures are the same for everyone (and slow to render)
        if cell.id in release and (meta.get("grade") or meta.get("locked")):
            hidden = trusted.HIDDEN_BEGIN in cell.source
            cell.source = release[cell.id].source
            if hidden:   # its traceback would quote the hidden lines: say it in words instead
                cell.outputs = []
        if verdict:
            message = verdict["message"] if not _leaks(verdict["message"], secrets) else "(message not shown)"
            text = ("✔ passed" if verdict["passed"] else f"✘ failed: {message}")
            if not verdict["passed"]:
                blame = hints.blame(gid, row["cells"], deps)
                text += f"\n{blame}" if blame else ""
            title = titles.get(gid, gid)
            cell.outputs.append(nbformat.v4.new_output(
                "stream", name="stdout", text=hints.wrap(f"[course grader] {title} ({gid}): {text}") + "\n"))
    return nb


def _feedback_exporter():
    """nbconvert's HTML exporter minus its BeautifulSoup pass, which re-parses the whole page
    (pure-Python html.parser) only to add image alt texts and tabindex attributes: two thirds
    of a feedback page's export time. The alt texts are added with one regex instead."""
    import re
    from nbconvert.exporters import HTMLExporter, html as nbconvert_html

    class _Page(str):
        def __new__(cls, markup, features=None):
            return super().__new__(cls, _add_alt_texts(markup))

        def select(self, _selector):
            return []

    class FeedbackHTMLExporter(HTMLExporter):
        def from_notebook_node(self, nb, resources=None, **kw):
            parser, nbconvert_html.BeautifulSoup = nbconvert_html.BeautifulSoup, _Page
            try:
                return super().from_notebook_node(nb, resources, **kw)
            finally:
                nbconvert_html.BeautifulSoup = parser

    return FeedbackHTMLExporter


def _add_alt_texts(markup: str) -> str:
    """Every <img> without an alt attribute before its '>' gets one, in one linear pass (the
    regex `<img(?![^>]*\\balt=)` it replaces was quadratic on '<img ' repeated with no '>')."""
    import bisect
    alts = [m.start() for m in re.finditer(r"\balt=", markup)]
    out, pos, close = [], 0, -1
    while True:
        at = markup.find("<img", pos)
        if at < 0:
            break
        if close < at:                  # the next '>' after this tag (monotone: linear overall)
            close = markup.find(">", at)
            close = len(markup) if close < 0 else close
        k = bisect.bisect_left(alts, at)
        has_alt = k < len(alts) and alts[k] < close
        out += [markup[pos:at], "<img" if has_alt else '<img alt="a figure from the notebook"']
        pos = at + 4
    out.append(markup[pos:])
    return "".join(out)


def _feedback_for(course: str, lab: str, slugs: list[str]) -> None:
    """nbgrader's GenerateFeedback, one student at a time (a process-pool task)."""
    from nbgrader.converters import GenerateFeedback
    from sqlalchemy.exc import SAWarning
    warnings.filterwarnings("ignore", category=SAWarning)
    course = Path(course)
    cfg = nbgrader_config(course, course / "source", course / "release", course / "gradebook.db")
    cfg.GenerateFeedback.exporter_class = _feedback_exporter()
    for slug in slugs:
        fb = GenerateFeedback(coursedir=coursedir(cfg, lab, slug), config=cfg)
        fb.log.setLevel(logging.ERROR)
        fb.force = True
        fb.start()


def _gradebook_and_feedback(batch, rows: list[dict]) -> None:
    from nbgrader.api import Gradebook
    from autograder.build import release_gradebook
    from sqlalchemy.exc import SAWarning
    from autograder.course import SOURCE_ONLY

    warnings.filterwarnings("ignore", category=SAWarning)   # nbgrader's own session noise
    lab, out = batch.lab, batch.out
    course = out / "course"
    shutil.rmtree(course, ignore_errors=True)
    (course / "source").mkdir(parents=True)
    shutil.copytree(batch.solutions / lab, course / "source" / lab,
                    ignore=shutil.ignore_patterns(*SOURCE_ONLY))
    cfg = nbgrader_config(course, course / "source", course / "release", course / "gradebook.db")
    # nbgrader's own gradebook of the release (GenerateAssignment ran when it was built)
    shutil.copyfile(release_gradebook(lab, batch.solutions), course / "gradebook.db")
    graded = [r for r in rows if r.get("notebook")]
    with Gradebook(f"sqlite:///{course / 'gradebook.db'}") as gb:
        for row in graded:
            gb.update_or_create_student(row["slug"], first_name=row["student"])
            gb.update_or_create_submission(lab, row["slug"])
            for name, verdict in row["cells"].items():
                grade = gb.find_grade(name, lab, lab, row["slug"])
                grade.auto_score = verdict["score"]
            target = course / "autograded" / row["slug"] / lab / f"{lab}.ipynb"
            target.parent.mkdir(parents=True, exist_ok=True)
            nbformat.write(_feedback_notebook(row, batch), target)
        gb.db.commit()
    slugs = [r["slug"] for r in graded]
    if len(slugs) <= 4 or batch.workers <= 1:
        _feedback_for(str(course), lab, slugs)
    else:   # nbconvert's HTML export is ~0.6 s a notebook: spread it over the workers
        from concurrent.futures import ProcessPoolExecutor
        chunks = [slugs[i::batch.workers] for i in range(batch.workers)]
        from autograder.grade import _mp_context
        with ProcessPoolExecutor(batch.workers, mp_context=_mp_context()) as pool:
            list(pool.map(_feedback_for, [str(course)] * len(chunks), [lab] * len(chunks), chunks))
    target = out / "feedback"
    shutil.rmtree(target, ignore_errors=True)
    target.mkdir()
    titles = hints.titles(batch.source)
    for row in graded:
        html = course / "feedback" / row["slug"] / lab / f"{lab}.html"
        if html.exists():
            page = _without_mathjax(_name_checks(html.read_text(encoding="utf-8"), titles))
            (target / f"{row['slug']}.html").write_text(page, encoding="utf-8")


_MATHJAX_TAG = re.compile(r'<script src="https://[^"<>]*/mathjax/[^"<>]*">')


def _without_mathjax(page: str) -> str:
    """nbgrader's feedback template loads MathJax from a CDN whatever the exporter says; the
    math is MathML already (_feedback_notebook), so the page's one such tag loads nothing."""
    return _MATHJAX_TAG.sub(f'<script src="{NO_MATHJAX}">', page, count=1)


def _name_checks(page: str, titles: dict[str, str]) -> str:
    """nbgrader's contents list calls every check "Test cell": name each by its heading, and
    let long output lines wrap instead of running off the page."""
    import html as html_
    page = re.sub(r'<a href="#([^"]+)">Test cell</a>',
                  lambda m: f'<a href="#{m.group(1)}">{html_.escape(titles.get(m.group(1), m.group(1)))}</a>', page)
    return page.replace("</head>", "<style>.output_area pre, .jp-OutputArea pre "
                                   "{white-space: pre-wrap; word-break: break-word;}</style>\n</head>", 1)


def needs_action(row: dict) -> str:
    """Why a person must look at this row before its grade stands, or "" (notes are not)."""
    if row.get("term_mismatch"):
        return "term mismatch"
    if row["status"] in ACTION:
        return row["status"]
    if row.get("warning"):
        return "unparsed name"
    return ""


def _md(text: str) -> str:
    """Text from a submission (a name, a reason quoting a file name) as one Markdown table
    cell: no newline (a forged row), no pipe, no HTML, no link or code syntax."""
    text = re.sub(r"[\r\n\t]+", " ", str(text))
    for ch in "\\`[]<>|":     # (emphasis marks are harmless: a name like doe_jane stays readable)
        text = text.replace(ch, "\\" + ch)
    return text[:600]


def _summary(batch, rows: list[dict], csv_rows: list[dict], cells: list[str]) -> None:
    out, lab = batch.out, batch.lab
    counts = {s: sum(r["status"] == s for r in csv_rows) for s in ("graded", "flagged", "error", "timeout", "missing")}
    # Statistics are of graded rows only: an error or a missing notebook is not a score of 0.
    scored = [float(r["total"]) for r in csv_rows if r["status"] == "graded"]
    max_total = sum(batch.points.values())
    ran = [r for r in rows if r["cells"]]
    rates = {c: (sum(r["cells"].get(c, {}).get("passed", False) for r in ran) / len(ran)) if ran else 0.0
             for c in cells}
    others = ", ".join(f"{v} {k}" for k, v in counts.items() if k != "graded" and v)
    lines = [f"# Grading summary: {lab}", "",
             f"{len(rows)} students: {counts['graded']} graded" + (f", {others}" if others else "")
             + f"; term {batch.term}; grading seed {batch.seed}; maximum {max_total:g} points.", "",
             *_sandbox_stamp(batch),
             "| status | students |", "|---|---|", *[f"| {k} | {v} |" for k, v in counts.items()], ""]
    if scored:
        lines += [f"Scores of the {len(scored)} graded students: mean {statistics.mean(scored):.2f}, "
                  f"median {statistics.median(scored):.2f}, min {min(scored):g}, max {max(scored):g}"
                  + (f" (not counted: {others})." if others else "."), ""]
    else:
        lines += ["No graded students yet: no score statistics.", ""]
    lines += ["| check | passed |", "|---|---|", *[f"| {c} | {100 * rates[c]:.0f}% |" for c in cells], ""]
    # A cleared flag is graded now (its csv status): judge each row by what grades.csv says.
    current = [{**r, "status": c["status"]} for r, c in zip(rows, csv_rows)]
    attention = [(r, c, needs_action(r)) for r, c in zip(current, csv_rows) if needs_action(r)]
    if attention:
        lines += ["## Needs a look", "", "| student | why | status | reason |", "|---|---|---|---|"]
        lines += [f"| {_md(r['student'])} | {why} | {c['status']} | {_md(c['reason'])} |" for r, c, why in attention]
        lines += [""]
    warned = [r for r in rows if r.get("warning")]
    if warned:
        lines += ["## Warning: file names that match no pattern", "",
                  *[f"- {_md(r['student'])}: {_md(r['warning'])}" for r in warned], ""]
    noted = [r for r in current if r.get("note") and not needs_action(r)]
    if noted:
        lines += ["## Notes (graded; nothing to do)", "", *[f"- {_md(r['student'])}: {_md(r['note'])}" for r in noted], ""]
    (out / "summary.md").write_text("\n".join(lines).rstrip("\n") + "\n", encoding="utf-8")

    from matplotlib.figure import Figure
    from matplotlib.ticker import MaxNLocator
    fig = Figure(figsize=(9, 3.2))
    ax1, ax2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    ax1.hist(scored, bins=min(20, max(5, int(max_total) + 1)), range=(0, max_total), color="#1b9e9e")
    ax1.set(xlabel="total points", ylabel="students", title=f"{lab}: {len(scored)} graded")
    ax1.yaxis.set_major_locator(MaxNLocator(integer=True))    # students come in whole numbers
    ax2.barh(cells, [100 * rates[c] for c in cells], color="#e8743b")
    ax2.set(xlabel="% of notebooks passing", xlim=(0, 100), title="per-check pass rate")
    ax2.invert_yaxis()
    ax2.tick_params(axis="y", labelsize=7)
    fig.tight_layout()
    fig.savefig(out / "summary.png", dpi=90, metadata={"Software": None})


def clearances(out: Path) -> dict:
    """{student: {"reason", "key", "at"}}: flags a person cleared (``clear-flag``)."""
    path = out / "clearances.json"
    return json.loads(path.read_text(encoding="utf-8")) if path.exists() else {}


def csv_row(row: dict, cells: list[str], max_total: float, cleared: dict | None, lab: str) -> dict:
    """One grades.csv row. A flagged row scores 0 (its points are kept in ``withheld``) until a
    person clears the flag for this very submission (``cleared["key"] == row["key"]``)."""
    points = {c: (row["cells"][c]["score"] if c in row["cells"] else "") for c in cells}
    earned = sum(v for v in points.values() if v != "")
    reason = row["reason"] or ""
    if row.get("warning"):
        reason = "; ".join(x for x in (row["warning"], reason) if x)
    if row.get("note"):
        reason = "; ".join(x for x in (reason, row["note"]) if x)
    entry = {"student_id": row["student"], "lms_id": row.get("lms_id", ""),
             "late": "late" if row.get("late") else "", **points, "total": earned, "withheld": "",
             "max": max_total, "status": row["status"], "reason": reason}
    if row["status"] == "flagged":
        if cleared and cleared.get("key") == row.get("key"):
            entry["status"] = "graded"
            entry["reason"] = f"flag cleared by a person ({cleared['reason']}, {cleared['at']}); was: {reason}"
        else:
            entry["total"], entry["withheld"] = 0.0, earned
            entry["reason"] = (f"{reason} [{earned:g} points withheld until a person runs "
                               f"`python -m autograder clear-flag {lab} '{row['student']}' --reason ...`]")
    return entry
def _sandbox_stamp(batch) -> list[str]:
    """The summary's warning when the batch ran without the sandbox (--unsandboxed)."""
    from autograder.sandbox import UNSANDBOXED
    return [] if getattr(batch, "sandboxed", True) else [f"**{UNSANDBOXED}** (graded with --unsandboxed)", ""]


def write_outputs(batch, rows: list[dict]) -> list[dict]:
    """Every output of OUT from the judged rows; returns the grades.csv rows."""
    from autograder.grade import GRADER_VERSION, write_csv
    cells = [c for c in batch.points]
    max_total = sum(batch.points.values())
    cleared = clearances(batch.out)
    csv_rows = [csv_row(row, cells, max_total, cleared.get(row["student"]), batch.lab) for row in rows]
    write_csv(batch.out / "grades.csv", csv_rows, cells)
    _gradebook_and_feedback(batch, rows)
    _summary(batch, rows, csv_rows, cells)
    # The marker `export` and `clear-flag` look for: only folders the grader wrote count.
    marker = {"lab": batch.lab, "term": batch.term, "max": max_total, "grader_version": GRADER_VERSION,
              "students": len(rows), "written": datetime.datetime.now(datetime.timezone.utc).isoformat(
                  timespec="seconds")}
    (batch.out / MARKER).write_text(json.dumps(marker, indent=1) + "\n", encoding="utf-8")
    return csv_rows

