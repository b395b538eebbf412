"""Grading ch04 with nbgrader: the reference scores full marks, the blank lab 0, and every
plausible wrong answer loses its TODO's hidden points (and perhaps those of the cells built
on it), nothing of independent TODOs.

All submissions are graded in one `grade_lab` run, the way a TA would.
"""

import pytest

from conftest import assert_loses_exactly, assert_loses_its_todo_only, cells, grade_mutants

LAB = "ch04_policy_constraints"

# TODO -> the graded cells whose values come from it: the bisection (q3) calls the KL (q1)
# and the improvement step (q2), but only its visible checks run the student's (its hidden
# checks swap in the grader's); the leash table (q5) runs all three; the numeric question
# (q7) is answered with the KL.
# The two backups (q9) run the constrained target (q8).
DOWNSTREAM = {"q1": {"q3_visible", "q5", "q7"}, "q2": {"q3_visible", "q5"}, "q3": {"q5"}, "q4": set(),
              "q6": set(), "q7": set(), "q8": {"q9"}}

_KL_TERMS = "terms = np.where(p > 0, p * np.log(p / q), 0.0)"
_KL_SUM = "return np.sum(terms, axis=-1)"
_LOGITS = "logits = np.log(pi_beta) + q / lam"
_SHIFT = "logits = logits - logits.max(axis=-1, keepdims=True)"
_NORMALISE = "return weights / weights.sum(axis=-1, keepdims=True)"
_KL_AT = "return float(kl_divergence(kl_improvement(pi_beta, q, np.exp(log_lam)), pi_beta))"
_RATIO = "ratio = pi_beta / pi_beta.max(axis=-1, keepdims=True)"
_ALLOWED = "allowed = ratio >= threshold"
_BEST = "best = np.argmax(np.where(allowed, q, -np.inf), axis=-1)"
_NEXT = 's_next = np.asarray(batch["next_observations"])'
_MASKED_MAX = "best_next = np.where(allowed[s_next], q[s_next], -np.inf).max(axis=1)"
_DONE = "gamma * np.where(done, 0.0, best_next)"

# (student id, TODO, cell grade_id, text in the reference, the wrong version)
MUTANTS = [
    ("q1_kl_arguments_swapped", "q1", "q1_kl_divergence", _KL_TERMS,
     "terms = np.where(q > 0, q * np.log(q / p), 0.0)"),
    ("q1_kl_log_of_zero_is_nan", "q1", "q1_kl_divergence", _KL_TERMS, "terms = p * np.log(p / q)"),
    ("q1_kl_smooths_q_instead_of_inf", "q1", "q1_kl_divergence", _KL_TERMS,
     "terms = np.where(p > 0, p * np.log(p / (q + 1e-10)), 0.0)"),
    # right values, but numpy's divide/invalid warnings escape (the TODO says a warning fails)
    ("q1_kl_warns", "q1", "q1_kl_divergence", 'with np.errstate(divide="ignore", invalid="ignore"):', "if True:"),
    ("q1_kl_log_base_2", "q1", "q1_kl_divergence", _KL_TERMS,
     "terms = np.where(p > 0, p * np.log2(p / q), 0.0)"),
    ("q1_kl_sums_the_whole_table", "q1", "q1_kl_divergence", _KL_SUM, "return np.sum(terms)"),
    ("q2_no_pi_beta_weighting", "q2", "q2_kl_improvement", _LOGITS, "logits = q / lam + 0.0 * pi_beta"),
    ("q2_exp_lambda_times_q", "q2", "q2_kl_improvement", _LOGITS, "logits = np.log(pi_beta) + q * lam"),
    ("q2_unnormalised", "q2", "q2_kl_improvement", _NORMALISE, "return weights"),
    ("q2_no_max_subtraction", "q2", "q2_kl_improvement", _SHIFT, "logits = logits"),
    ("q2_subtracts_the_max_of_q", "q2", "q2_kl_improvement", _SHIFT,
     "logits = logits - (q / lam).max(axis=-1, keepdims=True)"),
    ("q2_normalised_over_states", "q2", "q2_kl_improvement", _NORMALISE,
     "return weights / weights.sum(axis=0, keepdims=True)"),
    ("q3_returns_the_end_that_breaks_the_leash", "q3", "q3_lambda_for_epsilon",
     "return float(np.exp(hi))", "return float(np.exp(lo))"),
    ("q3_keeps_the_wrong_half", "q3", "q3_lambda_for_epsilon",
     "            hi = mid\n        else:\n            lo = mid", "            lo = mid\n        else:\n            hi = mid"),
    ("q3_lam_hi_when_even_it_breaks_the_leash", "q3", "q3_lambda_for_epsilon",
     "        return np.inf", "        return float(lam_hi)"),
    ("q3_kl_reversed", "q3", "q3_lambda_for_epsilon", _KL_AT,
     "return float(kl_divergence(pi_beta, kl_improvement(pi_beta, q, np.exp(log_lam))))"),
    ("q4_threshold_on_raw_pi_beta", "q4", "q4_bcq_filtered_greedy", _ALLOWED, "allowed = pi_beta >= threshold"),
    ("q4_strict_threshold", "q4", "q4_bcq_filtered_greedy", _ALLOWED, "allowed = ratio > threshold"),
    ("q4_max_over_the_whole_table", "q4", "q4_bcq_filtered_greedy", _RATIO, "ratio = pi_beta / pi_beta.max()"),
    ("q4_no_filter", "q4", "q4_bcq_filtered_greedy", _BEST, "best = np.argmax(q, axis=-1)"),
    ("q4_ties_to_the_highest_index", "q4", "q4_bcq_filtered_greedy", _BEST,
     "best = q.shape[-1] - 1 - np.argmax(np.where(allowed, q, -np.inf)[..., ::-1], axis=-1)"),
    ("q8_naive_max_over_every_action", "q8", "q8_constrained_target", _MASKED_MAX,
     "best_next = q[s_next].max(axis=1)"),
    ("q8_mask_of_the_current_state", "q8", "q8_constrained_target", _MASKED_MAX,
     'best_next = np.where(allowed[np.asarray(batch["observations"])], q[s_next], -np.inf).max(axis=1)'),
    ("q8_bootstraps_from_the_current_state", "q8", "q8_constrained_target", _NEXT,
     's_next = np.asarray(batch["observations"])'),
    ("q8_ignores_terminals", "q8", "q8_constrained_target", _DONE, "gamma * best_next"),
    ("q8_masks_with_zero", "q8", "q8_constrained_target", _MASKED_MAX,
     "best_next = np.where(allowed[s_next], q[s_next], 0.0).max(axis=1)"),
    ("q8_mean_over_the_allowed_actions", "q8", "q8_constrained_target", _MASKED_MAX,
     "best_next = np.where(allowed[s_next], q[s_next], 0.0).sum(axis=1) / allowed[s_next].sum(axis=1)"),
    ("q6_wrong_letter", "q6", "q6_answer", 'answer_constraint = Q_CONSTRAINT.letter("restrict")',
     'answer_constraint = Q_CONSTRAINT.letter("penalise")'),
    ("q7_kl_of_the_mode", "q7", "q7_answer", "answer_greedy_kl = float(kl_divergence(greedy[0], pi_beta[0]))",
     "answer_greedy_kl = float(-np.log(pi_beta[0].max()))"),
]

_Q_CAST = "q, allowed = np.asarray(q, dtype=float), np.asarray(allowed, dtype=bool)"
_RETURN8 = 'return np.asarray(batch["rewards"], dtype=float) + gamma * np.where(done, 0.0, best_next)'

# Correct answers written differently: they score full marks (student id, TODO, cell, old, new).
HONEST = [
    # float32 is precision enough for which actions the target's max may use (q8's and q9's
    # tolerances are set to what float32 gives)
    ("ok_q8_float32_q_table", "q8", "q8_constrained_target", _Q_CAST,
     "q, allowed = np.asarray(q, dtype=np.float32), np.asarray(allowed, dtype=bool)"),
    ("ok_q8_all_float32", "q8", "q8_constrained_target", (_Q_CAST, _RETURN8),
     ("q, allowed = np.asarray(q, dtype=np.float32), np.asarray(allowed, dtype=bool)",
      'return (np.asarray(batch["rewards"], dtype=np.float32)\n'
      '            + np.float32(gamma) * np.where(done, np.float32(0.0), best_next)).astype(np.float32)')),
]


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    return grade_mutants(LAB, MUTANTS + HONEST, tmp_path_factory)


@pytest.mark.parametrize("student", [h[0] for h in HONEST])
def test_a_correct_answer_written_differently_scores_full_marks(graded, student):
    row = graded[student]
    assert row["status"] == "graded" and float(row["total"]) == float(row["max"]), row


def test_every_graded_cell_is_a_column(graded):
    row = graded["reference"]
    assert set(cells(row)) == {"q1_visible", "q1_hidden", "q2_visible", "q2_hidden", "q3_visible", "q3_hidden",
                               "q4_visible", "q4_hidden", "q5_leash_table", "q6_check", "q7_check",
                               "q8_visible", "q8_hidden", "q9_spiral"}, row


def test_reference_scores_full_marks(graded):
    row = graded["reference"]
    assert row["status"] == "graded", row
    assert float(row["total"]) == float(row["max"]) == 21, row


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


# (a tie-break mistake passes the visible case, which has no tie: see the hidden-checks test)
@pytest.mark.parametrize("student", [m[0] for m in MUTANTS if m[1] in ("q4", "q6", "q7")
                                     and m[0] != "q4_ties_to_the_highest_index"])
def test_a_wrong_answer_in_an_independent_todo_loses_exactly_its_points(graded, student):
    assert_loses_exactly(graded, student, student.split("_")[0])


def test_mistakes_in_the_building_blocks_break_the_leash_table(graded):
    """A wrong KL, improvement step or bisection cannot reproduce the measured leash table.
    (Smoothing q or normalising over states changes nothing there: the chapter's pi_beta has
    no zeros and the leash works one state at a time; a KL that only warns has right values.)"""
    harmless = {"q1_kl_smooths_q_instead_of_inf", "q1_kl_sums_the_whole_table", "q1_kl_warns", "q2_normalised_over_states",
                "q2_subtracts_the_max_of_q"}
    for student, todo, *_ in MUTANTS:
        if todo in ("q1", "q2", "q3") and student not in harmless:
            assert cells(graded[student])["q5_leash_table"] == 0, student


def test_a_naive_or_misplaced_leash_breaks_the_two_backups(graded):
    """The naive max, a mask of the wrong state and a bootstrap from the wrong state change
    the corridor's curves. (Ignoring terminals or masking with 0 changes nothing there: the
    dock's row is 0 and every logged value is >= 0; the hidden check's negative Q values and
    terminals catch them.)"""
    for student in ("q8_naive_max_over_every_action", "q8_mask_of_the_current_state",
                    "q8_bootstraps_from_the_current_state", "q8_mean_over_the_allowed_actions"):
        assert cells(graded[student])["q9_spiral"] == 0, student
    for student in ("q8_ignores_terminals", "q8_masks_with_zero"):
        got = cells(graded[student])
        assert got["q9_spiral"] == 2 and got["q8_hidden"] == 0, (student, got)


def test_hidden_checks_catch_what_visible_checks_miss(graded):
    """Shifting by the max of Q / lambda instead of the max log-weight passes every visible case
    and underflows to 0 / 0 when the best Q belongs to an action pi_beta never takes."""
    got = cells(graded["q2_subtracts_the_max_of_q"])
    assert got["q2_visible"] == 1 and got["q2_hidden"] == 0, got
    # Breaking ties towards the last allowed action: the hidden check has ties, the visible none.
    got = cells(graded["q4_ties_to_the_highest_index"])
    assert got["q4_visible"] == 1 and got["q4_hidden"] == 0, got
