"""Every solution notebook runs clean; every released lab fails only with NotImplementedError."""
import pytest

from autograder.course import all_labs
from conftest import REPO, errors, execute


@pytest.mark.parametrize("lab", all_labs())
def test_solution_runs_without_error(lab):
    nb, seconds = execute(REPO / "solutions" / lab / f"{lab}.ipynb")
    print(f"\n{lab}: solution notebook ran in {seconds:.1f} s")
    assert errors(nb) == []


@pytest.mark.parametrize("lab", all_labs())
def test_blank_lab_fails_only_with_not_implemented(lab):
    nb, _ = execute(REPO / "labs" / lab / f"{lab}.ipynb")
    found = errors(nb)
    assert found, "a blank lab should raise NotImplementedError somewhere"
    assert {name for _, name, _ in found} == {"NotImplementedError"}, found


def test_ch02_demo_renders_as_a_static_figure_without_a_kernel(tmp_path):
    """With no widget state saved (JupyterLab's default), nbconvert falls back to the PNG."""
    import nbformat
    from nbconvert import HTMLExporter

    lab = "ch02_ood_overestimation"
    nb, _ = execute(REPO / "solutions" / lab / f"{lab}.ipynb", store_widget_state=False)
    demo = next(c for c in nb.cells if c.id == "demo")
    bundle = demo.outputs[0]["data"]
    assert "application/vnd.jupyter.widget-view+json" in bundle and "image/png" in bundle
    only_demo = nbformat.from_dict({**nb, "cells": [demo]})
    html, _ = HTMLExporter().from_notebook_node(only_demo)
    assert "data:image/png;base64" in html, "the demo shows nothing without a kernel"
