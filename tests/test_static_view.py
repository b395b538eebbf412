"""labkit.static: a lab as one HTML page that opens offline (math as MathML, demos as pictures).
Pages of executed labs are tested in test_notebooks.py and, in a browser, in tests/browser."""
import json
import os
import subprocess
import sys
import time

import nbformat
import pytest

from conftest import REPO
from labkit import jupyter as student_lab
from labkit.static import WIDGET_ONLY, keep_pictures, markdown_with_mathml, math_spans, mathml


def test_math_spans_skip_code_escapes_lone_dollars_and_blank_lines():
    text = "a $x$ b `$y$` c \\$5 d $$\\frac12$$ e ```\n$z$\n``` f $p\n\nq g $lone"
    assert [(tex, display) for _, _, tex, display in math_spans(text)] == [("x", False), (r"\frac12", True)]


def test_math_spans_is_linear_on_hostile_text():
    start = time.perf_counter()
    math_spans("$" * 100_000 + "`" * 100_000 + "$x\n\n" * 20_000)
    assert time.perf_counter() - start < 5, "math_spans backtracks (quadratic) on repeated delimiters"


def test_mathml_is_one_markdown_inert_line_without_leftover_tex():
    markup = mathml(r"\arg\max_a \hat Q_{\text{a_b}} \Big\{ a \Big\}", display=False)
    assert markup.startswith("<math") and "\n" not in markup
    assert "\\" not in markup and "_" not in markup and ">{<" in markup and ">arg<" in markup


def test_a_formula_it_cannot_convert_stays_as_written():
    source = r"broken $\frac{$ and fine $x$"
    out = markdown_with_mathml(source)
    assert out.count("<math") == 1 and r"\frac{" in out


def test_every_formula_of_every_lab_converts_cleanly():
    from autograder.course import all_labs
    bad = []
    for lab in all_labs():
        nb = nbformat.read(REPO / "labs" / lab / f"{lab}.ipynb", as_version=4)
        for cell in nb.cells:
            if cell.cell_type != "markdown":
                continue
            for _, _, tex, display in math_spans(cell.source):
                markup = mathml(tex, display)
                if markup is None or "merror" in markup or "<mo />" in markup:
                    bad.append((lab, tex[:80]))
    assert bad == [], f"formulas latex2mathml draws wrong or not at all: {bad[:10]}"


def test_a_widget_without_a_picture_says_what_it_was():
    outputs = [{"output_type": "display_data", "data": {"application/vnd.jupyter.widget-view+json": {},
                                                         "text/plain": "VBox(children=(Button(...),))"}}]
    assert keep_pictures(outputs)[0]["data"] == {"text/plain": WIDGET_ONLY}


def test_the_readme_command_writes_the_page(tmp_path):
    """`python -m labkit.static work/<lab>/<lab>.ipynb`, as the README prints it, from the repo
    root (a blank copy in work/ when there is none; it is removed again)."""
    import re
    command = re.search(r"^(\.venv/bin/python -m labkit\.static work/\S+)$",
                        (REPO / "README.md").read_text(), re.M).group(1)
    notebook = REPO / command.split()[-1]
    made = not notebook.exists()
    if made:
        notebook.parent.mkdir(parents=True, exist_ok=True)
        notebook.write_bytes((REPO / "labs" / notebook.parent.name / notebook.name).read_bytes())
    page = notebook.with_suffix(".html")
    try:
        run = subprocess.run(command.split(), cwd=REPO, capture_output=True, text=True, timeout=300)
        assert run.returncode == 0, run.stderr[-2000:]
        assert f"wrote {page.relative_to(REPO)}" in run.stdout, run.stdout
        assert page.read_text().count("<math ") > 10
    finally:
        page.unlink(missing_ok=True)
        if made:
            notebook.unlink()
    missing = subprocess.run([sys.executable, "-m", "labkit.static", "work/nope.ipynb"], cwd=REPO,
                             capture_output=True, text=True, timeout=120)
    assert missing.returncode == 2 and "work/nope.ipynb: no such notebook" in missing.stderr


def test_nbconvert_in_the_students_environment_writes_the_offline_page(tmp_path):
    """`jupyter nbconvert --to html` in a terminal of the students' JupyterLab (its config
    directory and environment) writes the same page."""
    student_lab.student_config(tmp_path / ".jupyter")
    env = student_lab.environment(tmp_path, REPO / "labs")
    lab = "ch00_runaway_bandit"
    (tmp_path / f"{lab}.ipynb").write_bytes((REPO / "labs" / lab / f"{lab}.ipynb").read_bytes())
    run = subprocess.run([sys.executable, "-m", "jupyter", "nbconvert", "--to", "html", f"{lab}.ipynb"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    page = (tmp_path / f"{lab}.html").read_text()
    assert page.count("<math ") > 10 and "mathjax/2" not in page
    server = json.loads((tmp_path / ".jupyter" / "jupyter_server_config.json").read_text())
    assert server["HTMLExporter"]["preprocessors"] == ["labkit.static.OfflinePage"]


@pytest.mark.parametrize("tex", [r"\text{<script>alert(1)</script>}", r"\href{javascript:alert(1)}{x}",
                                 r"\style{color:red}{x}", r"\text{<img src=x onerror=alert(1)>}"])
def test_a_formula_that_would_carry_markup_or_a_link_is_left_as_text(tex):
    assert mathml(tex, display=False) is None
    assert "<script" not in markdown_with_mathml(f"see ${tex}$") .replace(f"${tex}$", "")
