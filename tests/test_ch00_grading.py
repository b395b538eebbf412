"""Grading ch00 with nbgrader: the reference scores full marks, the blank lab 0, and every
plausible wrong answer loses its TODO's points (plus those of TODOs that use it), nothing else.

All submissions are graded in one `grade_lab` run, the way a TA would.
"""

import pytest

from conftest import assert_loses_exactly, assert_loses_its_todo_only, cells, grade_mutants

LAB = "ch00_runaway_bandit"

# TODO -> the graded cells built on it. The visible checks run the lab's chain (q2's naive
# policy on q1's model, q3 scoring it, q4 restricting q2's greedy action and scoring it with q3)
# and q5 compares them all; each hidden check judges its own TODO on the student's own earlier
# results (is naive_index the argmax of YOUR q_hat?), so it loses only with its own TODO.
DOWNSTREAM = {"q1": {"q2_visible", "q3_visible", "q4_visible", "q5"}, "q2": {"q3_visible", "q4_visible", "q5"},
              "q3": {"q4_visible", "q5"}, "q4": {"q5"}, "q6": set()}

_GAPS = ("gaps = np.abs(np.asarray(actions, dtype=float)[:, None] - "
         "np.asarray(logged_actions, dtype=float)[None, :])")

# (student id, TODO, cell grade_id, text in the reference, the wrong version)
MUTANTS = [
    ("q1_no_bias", "q1", "q1_value_model", "np.arange(degree + 1)", "np.arange(1, degree + 1)"),
    ("q1_no_ridge", "q1", "q1_value_model",
     "gram = phi.T @ phi + ridge * np.eye(degree + 1)", "gram = phi.T @ phi"),
    ("q1_ridge_added_everywhere", "q1", "q1_value_model",
     "gram = phi.T @ phi + ridge * np.eye(degree + 1)", "gram = phi.T @ phi + ridge"),
    ("q1_bias_not_penalised", "q1", "q1_value_model",
     "gram = phi.T @ phi + ridge * np.eye(degree + 1)",
     "gram = phi.T @ phi + ridge * np.diag(np.r_[0.0, np.ones(degree)])"),
    ("q2_index_into_subset", "q2", "q2_greedy_action",
     "return int(np.argmax(np.where(allowed, q_values, -np.inf)))", "return int(np.argmax(q_values[allowed]))"),
    ("q2_masks_with_zero", "q2", "q2_greedy_action",
     "np.where(allowed, q_values, -np.inf)", "np.where(allowed, q_values, 0.0)"),
    ("q2_ignores_allowed", "q2", "q2_greedy_action",
     "return int(np.argmax(np.where(allowed, q_values, -np.inf)))", "return int(np.argmax(q_values))"),
    ("q2_naive_over_logged_only", "q2", "q2_greedy_action",
     "naive_index = greedy_action(q_hat)",
     'naive_index = int(log["actions"][greedy_action(q_hat[log["actions"]])])'),
    ("q3_regret_sign_flipped", "q3", "q3_score_action",
     "float(np.max(true_reward)) - true", "true - float(np.max(true_reward))"),
    ("q3_argmax_not_max", "q3", "q3_score_action",
     "float(np.max(true_reward)) - true", "float(np.argmax(true_reward)) - true"),
    ("q3_overestimate_from_model_max", "q3", "q3_score_action",
     "float(q_values[index]) - true", "float(np.max(q_values)) - true"),
    ("q3_naive_scored_with_swapped_arguments", "q3", "q3_score_action",
     "score_action(naive_index, q_hat, env.true_reward)", "score_action(naive_index, env.true_reward, q_hat)"),
    ("q4_no_abs", "q4", "q4_logged_support", _GAPS, _GAPS.replace("gaps = np.abs(", "gaps = (")),
    ("q4_distance_to_mean", "q4", "q4_logged_support", _GAPS,
     "gaps = np.abs(np.asarray(actions, dtype=float)[:, None] - np.mean(logged_actions))"),
    ("q4_range_not_nearest", "q4", "q4_logged_support",
     f"    {_GAPS}\n    return gaps.min(axis=1) <= tol",
     "    a = np.asarray(actions, dtype=float)\n"
     "    return (a >= np.min(logged_actions) - tol) & (a <= np.max(logged_actions) + tol)"),
    ("q4_conservative_ignores_support", "q4", "q4_logged_support",
     "cons_index = greedy_action(q_hat, in_support)", "cons_index = greedy_action(q_hat)"),
    ("q6_wrong_letter", "q6", "q6_answer", 'answer_offline_question = Q6.letter("max_unseen")', 'answer_offline_question = Q6.letter("too_little_data")'),
]


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    return grade_mutants(LAB, MUTANTS, tmp_path_factory, missing_student=False)


def test_reference_scores_full_marks(graded):
    row = graded["reference"]
    assert row["status"] == "graded", row
    assert float(row["total"]) == float(row["max"]) == 14.0, row


def test_blank_lab_scores_zero_without_crashing(graded):
    row = graded["blank"]
    assert row["status"] == "graded", row
    assert float(row["total"]) == 0.0 and all(v == 0 for v in cells(row).values()), row


@pytest.mark.parametrize("student,todo", [(m[0], m[1]) for m in MUTANTS])
def test_a_plausible_mistake_loses_its_todo_and_nothing_independent(graded, student, todo):
    assert_loses_its_todo_only(graded, student, todo, DOWNSTREAM)


def test_a_wrong_letter_loses_exactly_the_question(graded):
    assert_loses_exactly(graded, "q6_wrong_letter", "q6")


def test_a_conservative_policy_that_ignores_the_support_loses_the_showdown(graded):
    got = cells(graded["q4_conservative_ignores_support"])
    assert got["q5_showdown"] == 0 and got["q1_hidden"] > 0 and got["q2_hidden"] > 0, got


def test_hidden_checks_catch_what_visible_checks_miss(graded):
    """These wrong answers pass their TODO's visible checks and lose only hidden points there."""
    for student in ("q1_ridge_added_everywhere", "q3_overestimate_from_model_max"):
        todo = student[:2]
        got = cells(graded[student])
        visible = [c for c in got if c.startswith(todo) and c.endswith("visible")]
        assert visible and all(got[c] > 0 for c in visible), (student, got)
        hidden = [c for c in got if c.startswith(todo) and c.endswith("hidden")]
        assert hidden and all(got[c] == 0 for c in hidden), (student, got)
