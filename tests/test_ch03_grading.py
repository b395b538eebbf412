"""Grading ch03 with nbgrader: the reference scores full marks, the blank lab 0, and every
plausible wrong answer loses its TODO's hidden points (and perhaps those of the cells built
on it), nothing of independent TODOs.

All submissions are graded in one `grade_lab` run, the way a TA would.
"""

import pytest

from conftest import assert_loses_exactly, assert_loses_its_todo_only, cells, grade_mutants

LAB = "ch03_support"

# TODO -> the graded cells whose values come from it: q2 and q3 call q1 and q3 calls q2, but
# only their visible checks run the student's earlier TODOs (the hidden checks of TODOs 2 and 3
# swap in the grader's estimate_pi_beta and in_support); the "more data" experiment q5 runs q4.
DOWNSTREAM = {"q1": {"q2_visible", "q3_visible"}, "q2": {"q3_visible"}, "q3": set(), "q4": {"q5"},
              "q6": set()}

_HISTOGRAM = ("    counts = np.stack([np.histogram(actions[states == s], bins=bin_edges)[0]\n"
              "                       for s in range(n_states)]).astype(float)")
_SMOOTH = "    counts = counts + smoothing"
_TOTALS = "totals = counts.sum(axis=1, keepdims=True)"
_NORMALISE = "return np.divide(counts, totals, out=np.zeros_like(counts), where=totals > 0)"
_KL_BODY = ("    used = pi > 0                                                      # 0 log 0 = 0\n"
            "    if np.any(pi_beta_hat[used] == 0):                                 # acts where the log never did\n"
            "        return float(np.inf)\n"
            "    return float(np.sum(pi[used] * np.log(pi[used] / pi_beta_hat[used])))")
_OOD = "return float(pi[~in_support(actions, bin_edges, threshold)].sum())"

# (student id, TODO, cell grade_id, text in the reference, the wrong version); a mutant that
# changes two places gives tuples of texts and wrong versions.
MUTANTS = [
    ("q1_counts_not_normalised", "q1", "q1_estimate_pi_beta", _NORMALISE, "return counts"),
    ("q1_peak_normalised", "q1", "q1_estimate_pi_beta", _TOTALS, "totals = counts.max(axis=1, keepdims=True)"),
    ("q1_density_not_mass", "q1", "q1_estimate_pi_beta", _NORMALISE, _NORMALISE + " / np.diff(bin_edges)"),
    ("q1_assumes_even_bins", "q1", "q1_estimate_pi_beta", _HISTOGRAM,
     "    edges = np.asarray(bin_edges, dtype=float)\n"
     "    k = ((actions - edges[0]) // (edges[1] - edges[0])).astype(int)\n"
     "    k = np.clip(k, 0, len(edges) - 2)\n"
     "    counts = np.stack([np.bincount(k[states == s], minlength=len(edges) - 1)\n"
     "                       for s in range(n_states)]).astype(float)"),
    ("q1_ignores_smoothing", "q1", "q1_estimate_pi_beta", _SMOOTH, "    counts = counts"),
    ("q1_smoothing_after_normalising", "q1", "q1_estimate_pi_beta", (_SMOOTH, _NORMALISE),
     ("    counts = counts", _NORMALISE + " + smoothing")),
    ("q1_normalised_over_all_states", "q1", "q1_estimate_pi_beta", _TOTALS, "totals = counts.sum(keepdims=True)"),
    ("q1_normalised_over_states_axis", "q1", "q1_estimate_pi_beta", _TOTALS,
     "totals = counts.sum(axis=0, keepdims=True)"),
    ("q1_unvisited_state_is_nan", "q1", "q1_estimate_pi_beta", _NORMALISE, "return counts / totals"),
    ("q1_unvisited_state_is_uniform", "q1", "q1_estimate_pi_beta", _NORMALISE,
     "return np.where(totals > 0, counts / np.maximum(totals, 1e-300), 1.0 / counts.shape[1])"),
    ("q2_strict_threshold", "q2", "q2_in_support",
     "pi_beta_one_state(actions, bin_edges) >= threshold", "pi_beta_one_state(actions, bin_edges) > threshold"),
    ("q2_threshold_on_counts", "q2", "q2_in_support",
     "return pi_beta_one_state(actions, bin_edges) >= threshold",
     "return np.histogram(actions, bins=bin_edges)[0] >= threshold"),
    ("q3_weighs_by_pi_beta", "q3", "q3_shift", _OOD,
     "return float(pi_beta_one_state(actions, bin_edges)[~in_support(actions, bin_edges, threshold)].sum())"),
    ("q3_support_on_the_smoothed_estimate", "q3", "q3_shift", _OOD,
     "return float(pi[estimate_pi_beta(np.zeros(len(actions), dtype=int), actions, bin_edges, 1, "
     "smoothing=1.0)[0] < threshold].sum())"),
    ("q3_in_support_mass", "q3", "q3_shift", _OOD,
     "return float(pi[in_support(actions, bin_edges, threshold)].sum())"),
    ("q3_ood_at_threshold", "q3", "q3_shift", _OOD,
     "return float(pi[pi_beta_one_state(actions, bin_edges) <= threshold].sum())"),
    ("q3_kl_log_of_zero", "q3", "q3_shift", _KL_BODY,
     "    return float(np.sum(pi * np.log(pi / pi_beta_hat)))"),
    # the decisions of TODO 3's zero bins: a bin the log never tried is skipped (the KL turns
    # finite, as smoothing makes it), or any never-tried bin makes it infinite, used or not
    ("q3_kl_skips_never_logged", "q3", "q3_shift", _KL_BODY,
     "    both = (pi > 0) & (pi_beta_hat > 0)\n"
     "    return float(np.sum(pi[both] * np.log(pi[both] / pi_beta_hat[both])))"),
    ("q3_kl_inf_where_any_bin_unlogged", "q3", "q3_shift", _KL_BODY,
     "    used = pi > 0\n"
     "    if np.any(pi_beta_hat == 0):\n"
     "        return float(np.inf)\n"
     "    return float(np.sum(pi[used] * np.log(pi[used] / pi_beta_hat[used])))"),
    # a probability that is small but positive is not zero: a sliver of the policy on a bin the
    # log never tried still makes the KL infinite
    ("q3_kl_small_mass_is_zero", "q3", "q3_shift", _KL_BODY,
     "    used = pi > 1e-3\n"
     "    if np.any(pi_beta_hat[used] == 0):\n"
     "        return float(np.inf)\n"
     "    return float(np.sum(pi[used] * np.log(pi[used] / pi_beta_hat[used])))"),
    ("q3_kl_reversed", "q3", "q3_shift", _KL_BODY,
     "    seen = pi_beta_hat > 0\n"
     "    return float(np.sum(pi_beta_hat[seen] * np.log(pi_beta_hat[seen] / pi[seen])))"),
    ("q4_true_best_not_true_there", "q4", "q4_optimizer_gap",
     "float(model[i]), float(true_on_grid[i])", "float(model[i]), float(np.max(true_on_grid))"),
    ("q4_coefficients_reversed", "q4", "q4_optimizer_gap",
     "model = np.polyval(coef, np.asarray(grid, dtype=float))",
     "model = np.asarray(grid, dtype=float)[:, None] ** np.arange(degree + 1) @ coef"),
    ("q4_optimizer_stays_in_data", "q4", "q4_optimizer_gap",
     "i = int(np.argmax(model))",
     "inside = (np.asarray(grid) >= np.min(actions)) & (np.asarray(grid) <= np.max(actions))\n"
     "    i = int(np.flatnonzero(inside)[np.argmax(model[inside])])"),
    ("q6_wrong_letter", "q6", "q6_answer", 'answer_more_data = Q6.letter("same_coverage")', 'answer_more_data = Q6.letter("too_few")'),
]


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    return grade_mutants(LAB, MUTANTS, tmp_path_factory)


def test_every_graded_cell_is_a_column(graded):
    row = graded["reference"]
    assert set(cells(row)) == {"q1_visible", "q1_hidden", "q2_visible", "q2_hidden", "q3_visible",
                               "q3_hidden", "q4_visible", "q4_hidden", "q5_more_data", "q6_check"}, row


def test_reference_scores_full_marks(graded):
    row = graded["reference"]
    assert row["status"] == "graded", row
    assert float(row["total"]) == float(row["max"]) == 15, row


def test_blank_lab_scores_zero_without_crashing(graded):
    row = graded["blank"]
    assert row["status"] == "graded", row
    assert float(row["total"]) == 0.0 and all(v == 0 for v in cells(row).values()), row


def test_a_missing_notebook_is_reported_not_zeroed_silently(graded):
    assert graded["no_notebook"]["status"] == "missing"


@pytest.mark.parametrize("student,todo", [(m[0], m[1]) for m in MUTANTS])
def test_a_plausible_mistake_loses_its_todo_and_nothing_independent(graded, student, todo):
    assert graded[student]["status"] == "graded", graded[student]
    assert_loses_its_todo_only(graded, student, todo, DOWNSTREAM)


# Per-state mistakes in TODO 1 that the one-state helper (S = 1, no smoothing) never
# exercises cost TODO 1 only: they do not cascade into TODOs 2 and 3.
@pytest.mark.parametrize("student", ["q1_ignores_smoothing", "q1_normalised_over_all_states",
                                     "q3_weighs_by_pi_beta", "q3_kl_log_of_zero", "q6_wrong_letter"])
def test_a_wrong_answer_in_an_independent_todo_loses_exactly_its_points(graded, student):
    todo = student.split("_")[0]
    assert_loses_exactly(graded, student, todo)


def test_hidden_checks_catch_what_visible_checks_miss(graded):
    """These wrong answers pass every visible check and lose only hidden points."""
    for student in ("q1_assumes_even_bins", "q3_ood_at_threshold"):
        got = cells(graded[student])
        visible = [c for c in got if c.startswith(student[:2]) and c.endswith("visible")]
        assert visible and all(got[c] > 0 for c in visible), (student, got)
        hidden = [c for c in got if c.startswith(student[:2]) and c.endswith("hidden")]
        assert hidden and all(got[c] == 0 for c in hidden), (student, got)


def test_the_more_data_cell_catches_a_broken_model(graded):
    """A model evaluated with its coefficients in the wrong order breaks the experiment too."""
    assert cells(graded["q4_coefficients_reversed"])["q5_more_data"] == 0
    assert cells(graded["q4_optimizer_stays_in_data"])["q5_more_data"] == 0
