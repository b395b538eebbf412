"""Every lab and every solution notebook, opened in JupyterLab in Chromium: run all,
no errors but the TODOs' NotImplementedError, every widget renders, and every demo
control (button, slider, dropdown) changes the figure or the status text.
Screenshots: artifacts/browser/<kind>-<lab>-*.png.
"""
from __future__ import annotations

import json
import time

import nbformat
import pytest

from autograder.course import REPO, all_labs

ARTIFACTS = REPO / "artifacts" / "browser"


def shot(page, name: str):
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / f"{name}.png"))

PANEL = ".jp-NotebookPanel:not(.lm-mod-hidden)"
PROMPTS = f"""() => [...document.querySelectorAll('{PANEL} .jp-CodeCell .jp-InputPrompt')]
                   .map(p => p.textContent.trim())"""


def open_notebook(page, server, rel: str) -> None:
    base, token, _ = server
    page.goto(f"{base}/lab/tree/{rel}?reset&token={token}")
    page.wait_for_selector(f"{PANEL} .jp-Notebook-ExecutionIndicator[data-status='idle']", timeout=120_000)


STARTED = f"""() => [...document.querySelectorAll('{PANEL} .jp-CodeCell .jp-InputPrompt')]
                   .some(p => p.textContent.trim() !== '[ ]:')"""


def run_all(page, n_code_cells: int, timeout: float = 240) -> float:
    """Run > Run All Cells, watched until every code cell has an execution count.

    A menu click can be lost while JupyterLab is still laying out the notebook (seen once in CI:
    no cell was ever queued); nothing ran if no prompt changed, so clicking again is safe."""
    for attempt in range(3):
        page.keyboard.press("Escape")                    # close a menu left open by a lost click
        page.click("div.lm-MenuBar-itemLabel:text-is('Run')")
        page.click("li.lm-Menu-item[data-command='runmenu:run-all']")
        queued = time.time() + 20
        while time.time() < queued and not page.evaluate(STARTED):
            time.sleep(0.2)
        if page.evaluate(STARTED):
            break
    start = time.time()
    while time.time() - start < timeout:
        prompts = page.evaluate(PROMPTS)
        if len(prompts) == n_code_cells and all(p[1:-2].isdigit() for p in prompts):
            return time.time() - start
        time.sleep(0.3)
    shot(page, "run-all-unfinished")
    raise AssertionError(f"run-all did not finish in {timeout} s (screenshot: artifacts/browser/"
                         f"run-all-unfinished.png); prompts: {page.evaluate(PROMPTS)}")


BUSY = f"""() => [...document.querySelectorAll('{PANEL} .jp-CodeCell .jp-InputPrompt')]
                .some(p => p.textContent.includes('*'))"""


ACTIVE_UNRUN = f"""() => {{ const p = document.querySelector('{PANEL} .jp-CodeCell.jp-mod-active .jp-InputPrompt');
                           return p !== null && p.textContent.trim() === '[ ]:'; }}"""


def run_cell_by_cell(page, n_cells: int, timeout: float = 300) -> float:
    """Run every cell in turn, as a student does with Ctrl+Enter (run-all stops at the first
    error, and a blank lab's first TODO raises): each cell runs after the previous one ended."""
    page.locator(f"{PANEL} .jp-Cell .jp-InputPrompt").first.click()
    page.keyboard.press("Escape")                      # command mode: j moves, Ctrl+Enter runs
    start = time.time()
    for i in range(n_cells):
        for attempt in range(3):
            page.keyboard.press("Control+Enter")
            time.sleep(0.05)
            while page.evaluate(BUSY):
                if time.time() - start > timeout:
                    raise AssertionError(f"cell {i} still running after {timeout} s")
                time.sleep(0.1)
            # A key press can be lost while JupyterLab is still settling the notebook (seen once
            # in CI: the first code cell kept "[ ]:" and every later one ran); nothing was queued
            # if the active code cell's prompt never changed, so pressing again is safe.
            if not page.evaluate(ACTIVE_UNRUN):
                break
            time.sleep(0.5)
            if not page.evaluate(ACTIVE_UNRUN):
                break
        page.keyboard.press("Escape")
        if i < n_cells - 1:
            page.keyboard.press("j")
    return time.time() - start


def error_texts(page) -> list[str]:
    return page.locator(f"{PANEL} .jp-OutputArea-output[data-mime-type='application/vnd.jupyter.stderr']"
                        ).all_inner_texts()


def demo_state(box) -> tuple:
    images = box.locator("img.widget-image")
    src = tuple(images.nth(i).get_attribute("src") for i in range(images.count()))
    labels = tuple(box.locator(".widget-label").all_inner_texts())
    return src, labels


def wait_for_change(box, before, what: str, timeout: float = 10) -> None:
    start = time.time()
    while time.time() - start < timeout:
        if demo_state(box) != before:
            return
        time.sleep(0.1)
    raise AssertionError(f"{what}: neither the figure nor the status text changed in {timeout} s")


def drive_demos(page, name: str) -> int:
    """Click / move every control of every demo; returns how many controls were driven."""
    boxes = page.locator(f"{PANEL} .jp-OutputArea-output .widget-vbox.orl-demo")   # the demos (labkit.demos.StaticFallbackBox)
    driven = 0
    for b in range(boxes.count()):
        box = boxes.nth(b)
        box.scroll_into_view_if_needed()
        shot(page, f"{name}-demo{b}-before")
        buttons = box.locator("button.widget-button")
        for i in range(buttons.count()):
            button = buttons.nth(i)
            if button.is_disabled():
                continue
            label = button.inner_text()
            # "Reset" only changes something after another control moved: press another first.
            if label.lower().startswith("reset") and buttons.count() > 1:
                other = buttons.nth(0 if i else 1)
                before = demo_state(box)
                other.click()
                wait_for_change(box, before, f"{name} demo {b}: button {other.inner_text()!r}")
            before = demo_state(box)
            button.click()
            wait_for_change(box, before, f"{name} demo {b}: button {label!r}")
            driven += 1
        sliders = box.locator(".widget-slider .noUi-handle, .widget-slider .slider-handle, .widget-slider [role='slider']")
        for i in range(sliders.count()):
            handle = sliders.nth(i)
            before = demo_state(box)
            handle.focus()
            for key in ("End", "Home"):       # one of the two ends differs from where it starts
                handle.press(key)
                time.sleep(0.3)
                if demo_state(box) != before:
                    break
            wait_for_change(box, before, f"{name} demo {b}: slider {i}")
            driven += 1
        selects = box.locator("select")
        for i in range(selects.count()):
            select = selects.nth(i)
            options = select.locator("option").all_inner_texts()
            current = select.input_value()
            target = next((o for o in select.locator("option").evaluate_all("os => os.map(o => o.value)")
                           if o != current), None)
            if target is None:
                continue
            before = demo_state(box)
            select.select_option(target)
            wait_for_change(box, before, f"{name} demo {b}: dropdown {options}")
            driven += 1
        shot(page, f"{name}-demo{b}-after")
        check_sharp_and_whole(page, box, f"{name} demo {b}")
    return driven


def check_sharp_and_whole(page, box, what: str) -> None:
    """The demo fits the window with its controls and status, its PNGs have at least one
    pixel per device pixel, and no label or button text is cut off."""
    box.scroll_into_view_if_needed()
    bb, view = box.bounding_box(), page.viewport_size
    assert bb["y"] >= 0 and bb["y"] + bb["height"] <= view["height"], (
        f"{what}: controls, figure and status ({bb['height']:.0f} px tall at y={bb['y']:.0f}) are not on "
        f"screen together in a {view['width']}x{view['height']} window")
    ratio = page.evaluate("window.devicePixelRatio")
    for img in box.locator("img.widget-image").all():
        natural, shown = img.evaluate("i => [i.naturalWidth, i.getBoundingClientRect().width]")
        assert natural >= shown * ratio - 1, (
            f"{what}: a PNG {natural} px wide is drawn {shown:.0f} CSS px wide at pixel ratio {ratio}: blurry")
    for element in box.locator(".widget-label, button.widget-button").all():
        scroll, client = element.evaluate("e => [e.scrollWidth, e.clientWidth]")
        assert scroll <= client + 1, f"{what}: {element.inner_text()!r} is cut off ({scroll} > {client} px)"


def n_code_cells(path) -> int:
    return sum(c.cell_type == "code" for c in nbformat.read(path, as_version=4).cells)


TIMES: dict = {}


@pytest.mark.parametrize("lab", all_labs())
def test_solution_runs_clean_and_every_demo_answers(page, server, lab):
    rel = f"solutions/{lab}/{lab}.ipynb"
    open_notebook(page, server, rel)
    seconds = run_all(page, n_code_cells(REPO / rel))
    shot(page, f"solution-{lab}-ran")
    errors = error_texts(page)
    assert errors == [], f"{lab} solution shows errors in the browser: {[e[:300] for e in errors]}"
    assert page.locator("text=Error displaying widget").count() == 0, f"{lab}: a widget failed to render"
    driven = drive_demos(page, f"solution-{lab}")
    gids = [c.get("metadata", {}).get("nbgrader", {}).get("grade_id") or ""
            for c in nbformat.read(REPO / rel, as_version=4).cells]
    widgets_in_file = sum(g == "demo" or g.startswith("demo_") for g in gids)
    if widgets_in_file:
        assert driven > 0, f"{lab} has a demo cell but no control could be driven"
    print(f"\n{lab}: solution ran in the browser in {seconds:.1f} s, {driven} demo controls driven")


@pytest.mark.parametrize("lab", all_labs())
def test_blank_lab_runs_with_only_not_implemented_errors(page, server, lab):
    rel = f"labs/{lab}/{lab}.ipynb"
    open_notebook(page, server, rel)
    run_cell_by_cell(page, len(nbformat.read(REPO / rel, as_version=4).cells))
    prompts = page.evaluate(PROMPTS)
    assert all(p[1:-2].isdigit() for p in prompts), f"{lab}: some cells did not run: {prompts}"
    shot(page, f"lab-{lab}-ran")
    errors = error_texts(page)
    assert errors, f"{lab}: a blank lab should show NotImplementedError somewhere"
    bad = [e[:300] for e in errors if "NotImplementedError" not in e]
    assert bad == [], f"{lab}: errors other than NotImplementedError in the blank lab: {bad}"
    assert page.locator("text=Error displaying widget").count() == 0
    drive_demos(page, f"lab-{lab}")      # demos built from given code work before any TODO


def _check_my_notebook(page) -> str:
    """Run the lab's last cell (the course's Check my notebook), press its button, return the report."""
    last = page.locator(f"{PANEL} .jp-CodeCell").last
    for attempt in range(3):                           # Run > Run Selected Cell, checked as run_all is
        last.locator(".jp-InputPrompt").click()
        page.keyboard.press("Escape")
        page.click("div.lm-MenuBar-itemLabel:text-is('Run')")
        page.click("li.lm-Menu-item[data-command='notebook:run-cell']")
        queued = time.time() + 20
        while time.time() < queued and last.locator(".jp-InputPrompt").inner_text().strip() == "[ ]:":
            time.sleep(0.2)
        if last.locator(".jp-InputPrompt").inner_text().strip() != "[ ]:":
            break
    button = page.locator(f"{PANEL} button.widget-button:has-text('Check my notebook')")
    try:
        button.wait_for(timeout=60_000)
    except Exception:
        shot(page, "check-no-button")
        last = page.locator(f"{PANEL} .jp-CodeCell").last
        raise AssertionError("the last cell shows no Check my notebook button (screenshot "
                             f"artifacts/browser/check-no-button.png): {last.inner_text()[-800:]}")
    scroll, client = button.evaluate("e => [e.scrollWidth, e.clientWidth]")
    assert scroll <= client + 1, f"the button's label is cut off ({scroll} > {client} px)"
    button.click()
    report = page.locator(f"{PANEL} .widget-output")
    deadline = time.time() + 300
    while time.time() < deadline:
        text = report.last.inner_text()
        if "Checking" not in text and ("visible check" in text or "not done" in text):
            return text
        time.sleep(0.5)
    raise AssertionError(f"Check my notebook gave no report in 300 s: {report.last.inner_text()[:500]}")


def test_the_student_jupyterlab_has_no_instructor_tools_and_no_false_validate(page, server):
    """The students' JupyterLab (`make lab`): nbgrader's Validate button ("Success! Your notebook
    passes all the tests", false while hidden checks exist), Formgrader, Create Assignment and
    the course list are switched off; the Assignment List stays."""
    lab = "ch02_ood_overestimation"
    open_notebook(page, server, f"labs/{lab}/{lab}.ipynb")
    config = json.loads(page.locator("#jupyter-config-data").text_content())
    disabled = set(config.get("disabledExtensions", []))
    for plugin in ("formgrader", "create-assignment", "course-list", "validate-assignment"):
        assert f"@jupyter/nbgrader:{plugin}" in disabled, (plugin, sorted(disabled))
    assert "@jupyter/nbgrader:assignment-list" not in disabled
    assert page.locator(".validate-button").count() == 0, "nbgrader's Validate button is on the student's toolbar"
    page.click("div.lm-MenuBar-itemLabel:text-is('Nbgrader')")
    items = page.locator(".lm-Menu:not(.lm-mod-hidden) li.lm-Menu-item").all_inner_texts()
    page.keyboard.press("Escape")
    shot(page, "student-nbgrader-menu")
    assert not any("Formgrader" in i or "Course" in i for i in items), items
    base, token, _ = server
    status = page.request.get(f"{base}/formgrader?token={token}").status
    assert status == 404, f"the Formgrader server extension answers students ({status})"


def right_letter(nb) -> str:
    """Question 1's right letter in this term: the lab's own options cell, the solution's key."""
    import re
    from labkit.term import Choices
    cells = {c.metadata.get("nbgrader", {}).get("grade_id"): c.source for c in nb.cells}
    namespace = {"Choices": Choices}
    exec(cells["q7_options"].replace("Q7.show()", ""), namespace)
    solution = nbformat.read(REPO / "solutions" / "ch02_ood_overestimation" / "ch02_ood_overestimation.ipynb", as_version=4)
    key = re.search(r"Q7\.letter\(\"([^\"]+)\"\)", next(c.source for c in solution.cells
                    if c.metadata.get("nbgrader", {}).get("grade_id") == "q7_answer")).group(1)
    return namespace["Q7"].letter(key)


def wrong_letter(nb) -> str:
    return next(letter for letter in "ABCD" if letter != right_letter(nb))


def test_check_my_notebook_is_honest_about_a_blank_a_wrong_letter_and_a_finished_lab(page, server):
    _, _, root = server
    lab = "ch02_ood_overestimation"
    open_notebook(page, server, f"labs/{lab}/{lab}.ipynb")
    text = _check_my_notebook(page)
    shot(page, "check-blank")
    assert "not done yet" in text and "passes all" not in text, text[:800]
    # A finished lab (the released notebook with the solution's answer cells), once with a
    # wrong letter for Question 1: "answered", never right or wrong before grading.
    released = nbformat.read(REPO / "labs" / lab / f"{lab}.ipynb", as_version=4)
    solution = nbformat.read(REPO / "solutions" / lab / f"{lab}.ipynb", as_version=4)
    answers = {c.metadata["nbgrader"]["grade_id"]: c.source for c in solution.cells
               if c.metadata.get("nbgrader", {}).get("solution")}
    (root / "finished").mkdir(exist_ok=True)
    for name, wrong in (("finished", False), ("wrong_letter", True)):
        book = nbformat.from_dict(released)
        for cell in book.cells:
            gid = cell.metadata.get("nbgrader", {}).get("grade_id")
            if gid in answers:
                cell.source = answers[gid]
            if wrong and gid == "q7_answer":
                cell.source = f"answer_bias_question = {wrong_letter(book)!r}"
        (root / name).mkdir(exist_ok=True)
        nbformat.write(book, root / name / f"{lab}.ipynb")
        open_notebook(page, server, f"{name}/{lab}.ipynb")
        text = _check_my_notebook(page)
        shot(page, f"check-{name}")
        assert "passes all" not in text and "all tests passed" not in text, text[:800]
        assert "hidden checks run when your notebook is graded" in text, text[:800]
        assert "FAIL" not in text and "visible checks passed" in text, text[:800]
        letter = wrong_letter(book) if wrong else right_letter(book)
        assert f"answered: {letter} (checked when your notebook is graded)" in text, text[:800]


def test_assignment_list_loads_without_error_fetching_courses(page, server):
    base, token, _ = server
    page.goto(f"{base}/lab?reset&token={token}")
    page.wait_for_selector("div.lm-MenuBar-itemLabel:text-is('Nbgrader')", timeout=120_000)
    page.click("div.lm-MenuBar-itemLabel:text-is('Nbgrader')")
    page.click("li.lm-Menu-item:has-text('Assignment List')")
    page.wait_for_selector("#course_list_default", timeout=60_000)
    deadline = time.time() + 60
    while "Loading" in page.inner_text("#course_list_default") and time.time() < deadline:
        time.sleep(0.3)
    shot(page, "assignment-list")
    text = page.inner_text("#course_list_default")
    assert "Error fetching courses" not in text and "Loading" not in text, text


OFFLINE_VIEW = """() => ({
  images: [...document.querySelectorAll('.jp-OutputArea-output img')]
            .map(i => [i.complete, i.naturalWidth, i.getBoundingClientRect().width]),
  math: [...document.querySelectorAll('math')].map(m => {
            const r = m.getBoundingClientRect(); return [r.width, r.height]; }),
  text: document.body.innerText,
})"""


def _offline_view(browser, url: str, name: str) -> tuple[dict, list[str]]:
    """The page opened with the network cut (only file: and data: load): what it shows."""
    context = browser.new_context(viewport={"width": 1280, "height": 800}, device_scale_factor=2)
    blocked = []
    context.route("**/*", lambda route: route.continue_() if route.request.url.startswith(("file:", "data:"))
                  else (blocked.append(route.request.url), route.abort())[1])
    page = context.new_page()
    page.goto(url, wait_until="load")
    page.wait_for_timeout(1500)                       # a renderer that would come, comes
    view = page.evaluate(OFFLINE_VIEW)
    for i, box in enumerate(page.locator(".jp-OutputArea-output img").all()[:2]):
        box.scroll_into_view_if_needed()
        shot(page, f"{name}-{i}")
    context.close()
    return view, blocked


def test_an_executed_lab_exported_to_html_shows_its_demo_and_math_offline(browser, server, tmp_path):
    """As `jupyter nbconvert --execute` leaves it (widget state saved), exported with
    `python -m labkit.static`: every picture loads and every formula is drawn with no network.
    nbconvert's own page of the same notebook, side by side, shows neither: the test can fail."""
    import subprocess
    import sys
    from nbclient import NotebookClient
    from nbconvert import HTMLExporter
    from labkit.static import NO_MATHJAX, math_spans
    lab = "ch00_runaway_bandit"
    nb = nbformat.read(REPO / "solutions" / lab / f"{lab}.ipynb", as_version=4)
    NotebookClient(nb, timeout=300, kernel_name="python3", store_widget_state=True,
                   resources={"metadata": {"path": str(REPO / "solutions" / lab)}}).execute()
    notebook = tmp_path / f"{lab}.ipynb"
    nbformat.write(nb, notebook)
    run = subprocess.run([sys.executable, "-m", "labkit.static", str(notebook)], capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0, run.stderr[-2000:]
    (tmp_path / "nbconvert.html").write_text(HTMLExporter().from_notebook_node(nb)[0], encoding="utf-8")
    demos = sum(1 for c in nb.cells if c.get("metadata", {}).get("nbgrader", {}).get("grade_id") == "demo")
    formulas = sum(len(math_spans(c.source)) for c in nb.cells if c.cell_type == "markdown")

    view, blocked = _offline_view(browser, notebook.with_suffix(".html").as_uri(), "static-offline")
    assert len(view["images"]) >= demos > 0, view["images"]
    assert all(done and natural > 0 and width > 0 for done, natural, width in view["images"]), view["images"]
    assert len(view["math"]) == formulas > 10, (len(view["math"]), formulas)
    assert all(w > 0 and h > 0 for w, h in view["math"]), "a formula is not drawn"
    assert "\\frac" not in view["text"] and "\\hat" not in view["text"], "TeX shows as text"

    assert not [url for url in blocked if "html-manager" in url or "mathjax" in url.lower()], blocked

    plain, wanted = _offline_view(browser, (tmp_path / "nbconvert.html").as_uri(), "static-nbconvert")
    assert len(plain["images"]) < len(view["images"]) and "\\hat" in plain["text"], \
        "nbconvert's own page reads offline too: the case under test is gone"
    assert [url for url in wanted if "html-manager" in url] and [url for url in wanted if "mathjax" in url], wanted

    # JupyterLab's File > Save and Export Notebook As > HTML in the students' JupyterLab
    import urllib.request
    base, token, _ = server
    page = urllib.request.urlopen(f"{base}/nbconvert/html/solutions/{lab}/{lab}.ipynb?download=false&token={token}",
                                  timeout=120).read().decode()
    assert page.count("<math ") > 10 and f'src="{NO_MATHJAX}"' in page, "the server's HTML export is not offline"
