"""The chapter 0 reference reproduces the lecture's claims and the demo behaves as the lecture says."""
import time

import numpy as np
import pytest

from conftest import load_reference
from labkit import bandit
from labkit.demos import StaticFallbackBox

LAB = "ch00_runaway_bandit"


@pytest.fixture(scope="module")
def ref():
    return load_reference(LAB)


def test_the_log_only_covers_the_middle_actions():
    env = bandit.RunawayBandit()
    log = bandit.collect_log(n=500, seed=3, env=env)
    assert set(log) == {"observations", "actions", "rewards", "next_observations", "terminals", "timeouts"}
    assert np.abs(env.actions[log["actions"]]).max() <= bandit.LOGGED_HALF_WIDTH + 1e-9
    assert log["terminals"].all() and not log["timeouts"].any() and not log["observations"].any()
    again = bandit.collect_log(n=500, seed=3, env=env)
    assert all(np.array_equal(log[k], again[k]) for k in log), "the same seed must give the same log"
    assert env.actions[np.argmax(env.true_reward)] == pytest.approx(0.15)
    assert env.true_reward.max() == pytest.approx(0.8) and env.true_reward[0] == pytest.approx(-0.2, abs=1e-3)
    assert env.step(0)[2] is True, "every episode is one step"


def test_the_model_matches_the_truth_under_the_hump_only(ref):
    q, truth, a = ref["q_hat"], ref["env"].true_reward, ref["env"].actions
    inside = (a >= ref["log_a"].min()) & (a <= ref["log_a"].max())
    assert np.abs(q - truth)[inside].max() < 0.2, "under the hump the fit is within the noise"
    assert np.abs(q - truth)[~inside].max() > 3.0, "off the hump it extrapolates wildly"


def test_naive_greedy_walks_off_the_edge_to_a_confident_fantasy(ref):
    log_a, a = ref["log_a"], ref["naive_action"]
    assert not (log_a.min() <= a <= log_a.max()), f"the naive action {a} should be outside the logged actions"
    assert ref["naive_estimate"] > 4 * ref["env"].true_reward.max(), "the model promises far more than any action pays"
    assert ref["naive_true"] < 0, "the naive action really pays less than nothing"
    assert ref["naive_regret"] == pytest.approx(1.0, abs=0.01)
    assert ref["naive_overestimate"] > 4.0


def test_the_conservative_action_earns_more_true_reward(ref):
    assert ref["in_support"][ref["cons_index"]]
    assert ref["cons_true"] > ref["naive_true"] + 0.9
    assert ref["cons_regret"] < 0.01, "the best in-support action is nearly optimal here"


def test_more_data_from_the_same_logger_does_not_fix_it(ref):
    sizes, actions, promises, truths = ref["more_data"].T
    assert list(sizes) == [50, 500, 5000, 50000]
    assert np.all(np.abs(actions) > bandit.LOGGED_HALF_WIDTH), "every naive action is off the data"
    assert np.all(promises > 5.0) and np.all(truths < 0)


def test_restricting_the_policy_wins_on_twenty_logs(ref):
    sweep = ref["sweep"]
    assert sweep.shape == (20, 4)
    assert sweep[:, 0].all(), "the naive policy leaves the data on every log"
    assert np.all(sweep[:, 3] > sweep[:, 2] + 0.9), "the conservative policy wins on every log"


def test_demo_buttons_train_and_redraw(ref):
    env, log = ref["env"], ref["log"]
    box = bandit.runaway_demo(env, log, fit=ref["fit_value_model"])
    assert isinstance(box, StaticFallbackBox)
    assert box.status.value == "Ready. The log only covers the middle actions."
    first_png = box.children[1].value
    seconds = []
    for _ in range(len(bandit.DEMO_PATH)):
        start = time.perf_counter()
        box.controls["naive"].click()
        seconds.append(time.perf_counter() - start)
    assert box.children[1].value != first_png, "the figure should redraw on click"
    state = box.state
    assert state["mode"] == "naive" and state["steps"]["naive"] == len(bandit.DEMO_PATH)
    assert state["greedy"] == ref["naive_index"], "the fully trained naive model is the lab's model"
    assert state["estimate"] == pytest.approx(ref["naive_estimate"], rel=1e-6)
    assert "outside the data" in box.status.value and "fully trained" in box.status.value
    naive_png = box.children[1].value
    for _ in range(len(bandit.DEMO_PATH)):
        start = time.perf_counter()
        box.controls["conservative"].click()
        seconds.append(time.perf_counter() - start)
    assert box.children[1].value not in (first_png, naive_png)
    assert state["mode"] == "conservative" and "inside the data" in box.status.value
    assert ref["in_support"][state["greedy"]] and state["true"] > ref["naive_true"] + 0.9
    box.controls["reset"].click()
    assert state["mode"] is None and state["greedy"] is None
    assert box.status.value.startswith("Ready.") and box.children[1].value == first_png
    # Click latency is measured by a benchmark, never asserted here (timings are not unit tests).
    print(f"slowest click {max(seconds):.3f} s")


def test_demo_naive_gets_worse_the_longer_it_trains(ref):
    models = bandit.demo_models(fit=ref["fit_value_model"])
    promises = [m.max() for m in models["naive"]]
    assert np.all(np.diff(promises) >= 0) and promises[-1] > 4 * promises[0]
    env = bandit.RunawayBandit()
    assert all(abs(env.actions[np.argmax(m)]) <= bandit.LOGGED_HALF_WIDTH for m in models["conservative"])


def test_demo_renders_a_static_png(ref):
    box = bandit.runaway_demo(fit=ref["fit_value_model"])
    bundle = box._repr_mimebundle_()[0]
    assert bundle["image/png"].startswith(b"\x89PNG")


def test_every_demo_png_is_drawn_for_a_hidpi_screen_at_its_css_size(ref):
    """The live image and the static fallback carry 2 pixels per CSS pixel, shown at the
    figure's CSS size (a 1x PNG stretched to the page's width was blurry, issue 16)."""
    from labkit import demos
    box = bandit.runaway_demo(fit=ref["fit_value_model"])
    image = box.children[1]
    css = int(image.layout.width.removesuffix("px"))
    assert demos.png_width(image.value) >= 2 * css, (demos.png_width(image.value), css)
    bundle, meta = box._repr_mimebundle_()
    assert meta["image/png"]["width"] * 2 == demos.png_width(bundle["image/png"])


def test_demo_renders_as_a_static_figure_without_a_kernel():
    """With no widget state saved (JupyterLab's default), nbconvert falls back to the PNG."""
    import nbformat
    from nbconvert import HTMLExporter

    from conftest import REPO, execute

    nb, _ = execute(REPO / "solutions" / LAB / f"{LAB}.ipynb", store_widget_state=False)
    demo = next(c for c in nb.cells if c.id == "demo")
    bundle = demo.outputs[0]["data"]
    assert "application/vnd.jupyter.widget-view+json" in bundle and "image/png" in bundle
    only_demo = nbformat.from_dict({**nb, "cells": [demo]})
    html, _ = HTMLExporter().from_notebook_node(only_demo)
    assert 'src="data:image/png;base64' in html, "the demo shows nothing without a kernel"
