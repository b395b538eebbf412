"""Every solution notebook runs clean; every released lab fails only with NotImplementedError;
every demo, viewed without a kernel (nbconvert HTML, GitHub's viewer), is a static figure."""
import pytest

from autograder.course import all_labs
from conftest import REPO, errors, execute

WIDGET = "application/vnd.jupyter.widget-view+json"
_RUNS: dict = {}


def executed(kind: str, lab: str):
    """The notebook run once per session, with its widget state saved, as
    `jupyter nbconvert --execute` saves it."""
    if (kind, lab) not in _RUNS:
        _RUNS[kind, lab] = execute(REPO / kind / lab / f"{lab}.ipynb", store_widget_state=True)
    return _RUNS[kind, lab]


def saved_by_jupyterlab(nb):
    """The same notebook without widget state (JupyterLab's default on save): a kernel-less
    viewer has only the outputs' own fallbacks to show."""
    import nbformat
    return nbformat.from_dict({**nb, "metadata": {k: v for k, v in nb.metadata.items() if k != "widgets"}})


def is_demo_cell(cell) -> bool:
    """The course names the cells that build an interactive demo `demo` or `demo_<what>`."""
    gid = cell.get("metadata", {}).get("nbgrader", {}).get("grade_id") or ""
    return gid == "demo" or gid.startswith("demo_")


def widget_outputs(nb) -> list[tuple[str, dict]]:
    return [(cell.id, out["data"]) for cell in nb.cells if cell.cell_type == "code"
            for out in cell.outputs if WIDGET in out.get("data", {})]


@pytest.mark.parametrize("lab", all_labs())
def test_solution_runs_without_error(lab):
    nb, seconds = executed("solutions", lab)
    print(f"\n{lab}: solution notebook ran in {seconds:.1f} s")
    assert errors(nb) == []


@pytest.mark.parametrize("lab", all_labs())
def test_blank_lab_fails_only_with_not_implemented(lab):
    nb, _ = executed("labs", lab)
    found = errors(nb)
    assert found, "a blank lab should raise NotImplementedError somewhere"
    assert {name for _, name, _ in found} == {"NotImplementedError"}, found


@pytest.mark.parametrize("kind", ["solutions", "labs"])
@pytest.mark.parametrize("lab", all_labs())
def test_every_demo_has_a_static_figure_for_kernel_less_viewers(lab, kind):
    """Each widget output carries a PNG next to its widget view, and nbconvert's HTML shows it."""
    import nbformat
    from nbconvert import HTMLExporter
    nb, _ = executed(kind, lab)
    nb = saved_by_jupyterlab(nb)
    outputs = widget_outputs(nb)
    bare = [cell for cell, data in outputs if "image/png" not in data]
    assert bare == [], f"{kind}/{lab}: demo output(s) in cell(s) {bare} have no static PNG fallback"
    for cell_id, _ in outputs:
        cell = next(c for c in nb.cells if c.id == cell_id)
        html, _ = HTMLExporter().from_notebook_node(nbformat.from_dict({**nb, "cells": [cell]}))
        assert 'src="data:image/png;base64' in html, f"{kind}/{lab}: the demo in cell {cell_id} shows nothing " \
                                                "without a kernel"
    if kind == "solutions":
        demo_cells = [c.id for c in nb.cells if is_demo_cell(c)]
        shown = {cell for cell, _ in outputs}
        assert set(demo_cells) <= shown, f"{lab}: demo cell(s) {set(demo_cells) - shown} display no widget"


def formulas(nb) -> int:
    from labkit.static import math_spans
    return sum(len(math_spans(c.source)) for c in nb.cells if c.cell_type == "markdown")


@pytest.mark.parametrize("lab", all_labs())
def test_an_executed_lab_as_html_shows_every_demo_picture_and_its_math_offline(lab):
    """`jupyter nbconvert --execute` keeps the widget state, and then nbconvert's page draws
    each demo with the ipywidgets renderer from a CDN (offline: an empty box) instead of its
    PNG, and leaves the math to MathJax from a CDN. labkit.static's page needs neither."""
    import nbformat
    from nbconvert import HTMLExporter
    from traitlets.config import Config
    from labkit.static import NO_MATHJAX, exporter_config
    nb, _ = executed("solutions", lab)
    demos = [c for c in nb.cells if is_demo_cell(c) and c.cell_type == "code"]
    assert "widgets" in nb.metadata or not demos, f"{lab}: no widget state saved: the case under test is gone"
    nbconvert_page, _ = HTMLExporter().from_notebook_node(nb)
    page, _ = HTMLExporter(config=Config(exporter_config())).from_notebook_node(nb)
    for cell in demos:
        one = nbformat.from_dict({**nb, "cells": [cell]})
        plain, _ = HTMLExporter().from_notebook_node(one)
        offline, _ = HTMLExporter(config=Config(exporter_config())).from_notebook_node(one)
        assert 'src="data:image/png;base64' not in plain, f"{lab}: nbconvert now shows the PNG itself: simplify"
        assert 'src="data:image/png;base64' in offline, f"{lab}: the offline page shows no picture of demo {cell.id}"
    assert "@jupyter-widgets/html-manager" not in page and ("@jupyter-widgets/html-manager" in nbconvert_page
                                                            or not demos), \
        f"{lab}: the offline page still loads the widget renderer from the network"
    assert f'src="{NO_MATHJAX}"' in page and "mathjax/2" not in page.split("<body")[0], \
        f"{lab}: the offline page loads MathJax"
    n = formulas(nb)
    assert page.count("<math ") == n > 0, f"{lab}: {n} formulas in the Markdown, {page.count('<math ')} as MathML"
    assert "<ns0:" not in page, f"{lab}: MathML written with a namespace prefix, which browsers do not draw"
    body = page.split("<body", 1)[1]
    assert "\\frac" not in body and "\\hat" not in body and "\\mathbb" not in body, \
        f"{lab}: TeX left in the offline page"
