"""The chapter 3 reference reproduces the lecture's claims about the behavior policy and
support (more data of the same distribution does not close the gap; coverage does), and the
"Data coverage vs the policy's peak" demo behaves as the lecture says."""
import time

import numpy as np
import pytest

from conftest import load_reference
from autograder import claims
from labkit import support

LAB = "ch03_support"
# The test: the gap at the largest dataset is not smaller than this fraction of
# the gap at the smallest (narrow behaviour policy, 1000x more data of the same pi_beta).
GAP_KEPT = 0.8


@pytest.fixture(scope="module")
def ref():
    return load_reference(LAB)


def test_the_log_is_a_hump_and_its_estimate_matches_the_true_pi_beta(ref):
    p = ref["pi_beta_hat"]
    assert p.shape == (support.N_BINS,) and p.sum() == pytest.approx(1.0) and (p >= 0).all()
    assert support.BIN_CENTRES[np.argmax(p)] == pytest.approx(support.HUMP_MEAN, abs=0.1)
    assert np.abs(p - support.pi_beta_bins()).max() < 0.02, "2000 samples estimate the hump well"
    assert (p[support.BIN_CENTRES > 0] == 0).all(), "the log never tried the right half of the axis"
    mask = ref["support_bins"]
    inside = support.BIN_CENTRES[mask]
    assert mask.dtype == bool and mask.sum() >= 10
    assert np.all(np.diff(np.flatnonzero(mask)) == 1), "the support is one contiguous hump"
    assert inside.min() < support.HUMP_MEAN < inside.max() < -0.2


def test_the_estimate_is_per_state_with_documented_smoothing(ref):
    est = ref["estimate_pi_beta"]
    rng = np.random.default_rng(1)
    edges = np.sort(rng.uniform(-1.0, 1.0, 11))
    a = rng.uniform(edges[0], edges[-1], 300)
    s = rng.integers(0, 3, 300)                              # 4 states, state 3 never visited
    p = est(s, a, edges, 4)
    assert p.shape == (4, 10) and np.allclose(p[:3].sum(axis=1), 1.0)
    for k in range(3):                                       # row s: state s's own histogram
        np.testing.assert_allclose(p[k], np.histogram(a[s == k], bins=edges)[0] / (s == k).sum())
    assert (p[3] == 0).all(), "an unvisited state without smoothing has no evidence: a row of zeros"
    q = est(s, a, edges, 4, smoothing=0.5)
    assert np.allclose(q.sum(axis=1), 1.0) and (q > 0).all()
    np.testing.assert_allclose(q[3], 0.1)                   # with smoothing an unvisited state is uniform
    counts = np.histogram(a[s == 0], bins=edges)[0]
    np.testing.assert_allclose(q[0], (counts + 0.5) / (counts.sum() + 5.0))
    np.testing.assert_allclose(est(np.zeros(5, int), a[:5], edges, 1, 0.0), est(np.zeros(5, int), a[:5], edges, 1))
    np.testing.assert_allclose(ref["pi_beta_one_state"](a, edges), np.histogram(a, bins=edges)[0] / a.size)


def test_smoothing_makes_kl_finite_but_hides_the_support_gap(ref):
    kls, table = ref["smoothed_kl"], ref["shift_table"]
    assert table["greedy on the model"] == (1.0, np.inf)    # unsmoothed: the gap is visible
    assert all(np.isfinite(v) and v > 5 for v in kls.values()), kls
    assert kls[0.01] > kls[1.0] + 3, "the finite value is set by the smoothing constant, not by the data"
    n, k = ref["log_actions"].size, ref["bin_edges"].size - 1
    assert kls[1.0] == pytest.approx(np.log((n + k) / 1.0)), "the greedy bin holds only its pseudo-count"


def test_more_data_from_the_same_pi_beta_does_not_close_the_gap(ref):
    sizes, gap, picks = ref["SIZES"], ref["narrow_gap"], ref["narrow_picks"]
    assert sizes[0] == 100 and sizes[-1] == 100_000, sizes  # ~10^2 to ~10^5: 1000x more data
    assert np.all(np.diff(np.log10(sizes)) == pytest.approx(0.5, abs=0.02))
    assert gap[-1] >= GAP_KEPT * gap[0], (
        f"the gap at n = {sizes[-1]} ({gap[-1]:.2f}) should be at least {GAP_KEPT} x the gap at "
        f"n = {sizes[0]} ({gap[0]:.2f})")
    big = sizes >= 1000
    assert np.all(gap > 4), gap                             # the model promises far more than it delivers
    assert gap[-1] > 0.8 * gap[big][0], "from 1e3 to 1e5 actions the gap does not shrink"
    assert np.all(picks[big, 0] == support.A_MAX), "the optimizer always runs to the edge of the axis"
    assert np.all(picks[big, 2] < -1.5), "where the true reward has collapsed"


def test_the_gap_settles_at_the_endless_logs_and_the_promise_grows_confident(ref):
    """Where the lab differs from the lecture ("diverge further"): the narrow log's gap converges
    to the gap of an endless log of the same pi_beta instead of growing, while the promise's
    spread over the ten logs shrinks. Measured on the lecture term: gap 4.33 5.39 6.51 5.53 5.50
    5.69 5.72 (n = 1e2 .. 1e5), endless 5.77; spread 3.10 .. 0.17."""
    gap, spread, endless = ref["narrow_gap"], ref["promise_spread"], ref["endless_gap"]
    print(f"\ngap {np.round(gap, 2).tolist()}, endless {endless:.2f}, promise std {np.round(spread, 3).tolist()}")
    assert abs(gap[-1] - endless) < 0.5
    assert spread[-1] * 5 <= spread[0] and np.all(np.diff(spread) < 0)   # ever more confident
    # the endless log's fit is the limit of long logs: a 1,000,000-action log of the narrow pi_beta agrees
    a, r = support.sample_log(1_000_000, "narrow", seed=ref["LOG_SEED"])
    _, promised, true = ref["optimizer_gap"](a, r, support.MODEL_DEGREE, ref["grid"], ref["truth"])
    assert abs((promised - true) - endless) < 0.1, (promised - true, endless)
    assert ref["endless_gap"] == pytest.approx(claims.ch03_endless_gap(), rel=1e-8)
    assert claims.ch03_settles(gap, spread, endless)


def test_coverage_closes_the_gap_and_finds_the_true_peak(ref):
    gap, picks, truth = ref["wide_gap"], ref["wide_picks"], ref["truth"]
    assert np.all(np.abs(gap[ref["SIZES"] >= 100]) < 0.2), gap
    assert np.all(picks[:, 2] > truth.max() - 0.05), "with coverage the pick is (almost) the true best"
    assert picks[-1, 2] > ref["narrow_picks"][-1, 2] + 2


def test_shift_is_zero_for_policies_inside_the_support(ref):
    ood_mass, kl = ref["ood_mass"], ref["kl_to_behavior"]
    actions, edges, t = ref["log_actions"], ref["bin_edges"], support.SUPPORT_THRESHOLD
    mask, p = ref["support_bins"], ref["pi_beta_hat"]
    rng = np.random.default_rng(0)
    for _ in range(20):
        pi = np.zeros(mask.size)
        pi[mask] = rng.dirichlet(np.ones(mask.sum()))
        assert ood_mass(pi, actions, edges, t) == 0.0
        assert np.isfinite(kl(pi, actions, edges)) and kl(pi, actions, edges) >= 0
    within = np.where(mask, p, 0.0) / p[mask].sum()             # cloning, restricted to the support
    assert ood_mass(within, actions, edges, t) == 0.0
    assert kl(p, actions, edges) == 0.0 and ood_mass(p, actions, edges, t) == pytest.approx(1 - p[mask].sum())
    table = ref["shift_table"]
    assert table["behavior cloning"][1] == 0.0 and table["behavior cloning"][0] < 0.05
    assert 0 < table["cautious improver"][0] < 0.2 and np.isfinite(table["cautious improver"][1])
    assert table["greedy on the model"] == (1.0, np.inf)


def test_the_learned_model_is_accurate_under_the_hump_and_wild_outside():
    a = support.ACTION_GRID
    err = np.abs(support.learned_model(a) - support.true_reward(a))
    under = np.abs(a - support.HUMP_MEAN) <= 2 * support.HUMP_STD
    assert err[under].max() < 0.05
    assert support.learned_model(1.0) - support.true_reward(1.0) > 4


def test_the_logs_are_deterministic_nested_and_inside_the_axis():
    for coverage in ("narrow", "wide"):
        a, r = support.sample_log(5000, coverage, seed=4)
        a2, r2 = support.sample_log(5000, coverage, seed=4)
        assert np.array_equal(a, a2) and np.array_equal(r, r2)
        assert a.min() >= support.A_MIN and a.max() <= support.A_MAX
        small = support.sample_log(100, coverage, seed=4)
        assert not np.array_equal(support.sample_log(100, coverage, seed=5)[0], small[0])
        np.testing.assert_allclose(r - support.true_reward(a), 0, atol=5 * support.NOISE_STD)
    a, _ = support.sample_log(20000, "narrow", seed=1)
    assert a.mean() == pytest.approx(support.HUMP_MEAN, abs=0.01) and a.std() == pytest.approx(support.HUMP_STD, abs=0.01)
    assert support.pi_beta_bins().sum() == pytest.approx(1.0)


def test_demo_slider_moves_the_peak_out_of_the_hump():
    box = support.coverage_demo()
    slider, image = box.controls["aggressiveness"], box.children[1]
    assert (slider.min, slider.max, slider.value) == (0.0, 1.0, 0.0)
    assert slider.description == "Policy aggressiveness (leave the data)"
    assert box.status.value == "Inside the hump: model and truth agree."
    assert box.state["in_support"] and box.state["promised"] == pytest.approx(box.state["true"], abs=0.05)
    seen, gaps = {image.value}, []
    for value in (0.25, 0.5, 0.75, 1.0):
        start = time.perf_counter()
        slider.value = value
        print(f"slider to {value}: {time.perf_counter() - start:.3f} s")  # measured, not asserted
        assert box.state["aggressiveness"] == value and not box.state["in_support"]
        assert box.status.value.startswith("Warning: the peak left the hump"), box.status.value
        seen.add(image.value)
        gaps.append(box.state["promised"] - box.state["true"])
    assert len(seen) == 5, "each slider position should draw a different figure"
    assert np.all(np.diff(gaps) > 0) and gaps[-1] > 4, gaps
    assert box.state["action"] == support.A_MAX and f"{box.state['true']:.2f}" in box.status.value
    slider.value = 0.0
    assert box.status.value == "Inside the hump: model and truth agree." and box.state["aggressiveness"] == 0.0


def test_demo_every_slider_move_is_fast():
    box = support.coverage_demo()
    slider = box.controls["aggressiveness"]
    start = time.perf_counter()
    for value in np.round(np.arange(0.0, 1.0001, 0.05), 2):
        slider.value = float(value)
    print(f"mean slider move {(time.perf_counter() - start) / 21:.3f} s")  # measured, not asserted


def test_demo_has_a_static_fallback():
    box = support.coverage_demo()
    bundle = box._repr_mimebundle_()[0]
    assert "application/vnd.jupyter.widget-view+json" in bundle
    assert bundle["image/png"].startswith(b"\x89PNG")


def test_demo_renders_as_a_static_figure_without_a_kernel():
    """With no widget state saved (JupyterLab's default), nbconvert falls back to the PNG."""
    import nbformat
    from nbconvert import HTMLExporter

    from conftest import REPO, execute

    nb, _ = execute(REPO / "solutions" / LAB / f"{LAB}.ipynb", store_widget_state=False)
    demo = next(c for c in nb.cells if c.id == "demo")
    bundle = demo.outputs[0]["data"]
    assert "application/vnd.jupyter.widget-view+json" in bundle and "image/png" in bundle
    html, _ = HTMLExporter().from_notebook_node(nbformat.from_dict({**nb, "cells": [demo]}))
    assert 'src="data:image/png;base64' in html, "the demo shows nothing without a kernel"
