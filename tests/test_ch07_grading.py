"""Grading ch07 with nbgrader: the reference scores full marks, the blank lab 0, and every
plausible wrong answer loses its TODO's hidden points (plus those of the cells built on it),
nothing of independent TODOs.

All submissions are graded in one `grade_lab` run, the way a TA would.
"""

import pytest

from conftest import assert_loses_exactly, assert_loses_its_todo_only, cells, grade_mutants

LAB = "ch07_showcase"

# TODO -> the graded cells whose values come from it. TODO 5 (compare_policies) calls TODOs
# 1-4, but its hidden checks swap in the grader's versions of them, so each TODO is graded on
# its own: what depends on TODOs 1-4 is only what runs the student's whole pipeline, TODO 5's
# visible check (the toy), the ten-log assertion q6 and the numeric question q8 (both run
# the student's compare_policies).
DOWNSTREAM = {"q1": {"q5_visible", "q6", "q8"}, "q2": {"q5_visible", "q6", "q8"}, "q3": {"q5_visible", "q6", "q8"},
              "q4": {"q5_visible", "q6", "q8"}, "q5": {"q6", "q8"}, "q7": set(), "q8": set()}

_TARGET = 'r = np.asarray(log["rewards"], dtype=float)'
_GRAM = "phi.T @ phi + ridge * np.eye(phi.shape[1])"
_SUPPORT = 'covered[log["observations"], log["actions"]] = True'
_ARGMAX = "return np.argmax(np.where(covered, q_hat, -np.inf), axis=1)"
_VALUE = "return float(np.sum(context_probs * reward_table[rows, np.asarray(policy)]))"

# (student id, TODO, cell grade_id, text in the reference, the wrong version); a mutant that
# changes two places gives tuples of texts and wrong versions.
MUTANTS = [
    # TODO 1: the value model
    ("q1_ips_target", "q1", "q1_fit_value_model", _TARGET,
     'r = np.asarray(log["rewards"] / log["action_probs"], dtype=float)'),
    ("q1_centred_target", "q1", "q1_fit_value_model", _TARGET,
     'r = np.asarray(log["rewards"], dtype=float) - np.mean(log["rewards"])'),
    ("q1_no_ridge", "q1", "q1_fit_value_model", _GRAM, "phi.T @ phi"),
    ("q1_ridge_times_n", "q1", "q1_fit_value_model", _GRAM, "phi.T @ phi + ridge * len(r) * np.eye(phi.shape[1])"),
    # derivations of the gradient that lose the factor 2 of one of L's two terms
    ("q1_ridge_doubled", "q1", "q1_fit_value_model", _GRAM, "phi.T @ phi + 2 * ridge * np.eye(phi.shape[1])"),
    ("q1_ridge_halved", "q1", "q1_fit_value_model", _GRAM, "phi.T @ phi + ridge / 2 * np.eye(phi.shape[1])"),
    # a penalty that is right at lambda = 1 only: the visible check's lambda = 2 sees it too
    ("q1_ridge_squared", "q1", "q1_fit_value_model", _GRAM, "phi.T @ phi + ridge ** 2 * np.eye(phi.shape[1])"),
    ("q1_ridge_sqrt", "q1", "q1_fit_value_model", _GRAM, "phi.T @ phi + np.sqrt(ridge) * np.eye(phi.shape[1])"),
    ("q1_ridge_sign", "q1", "q1_fit_value_model", _GRAM, "phi.T @ phi - ridge * np.eye(phi.shape[1])"),
    ("q1_first_weight_not_penalised", "q1", "q1_fit_value_model", _GRAM,
     "phi.T @ phi + ridge * np.diag(np.r_[0.0, np.ones(phi.shape[1] - 1)])"),
    ("q1_table_transposed", "q1", "q1_fit_value_model", 'indexing="ij"', 'indexing="xy"'),
    # TODO 2: the greedy policy
    ("q2_argmax_over_contexts", "q2", "q2_greedy_policy", "axis=1", "axis=0"),
    ("q2_values_not_actions", "q2", "q2_greedy_policy", "np.argmax(np.asarray(q_hat), axis=1)",
     "np.max(np.asarray(q_hat), axis=1)"),
    # TODO 3: the support-constrained policy
    ("q3_support_pooled_over_contexts", "q3", "q3_constrained_policy", _SUPPORT,
     'covered[:, log["actions"]] = True'),
    ("q3_logged_frequency", "q3", "q3_constrained_policy", _ARGMAX,
     "counts = np.zeros(q_hat.shape)\n"
     '    np.add.at(counts, (log["observations"], log["actions"]), 1)\n'
     "    return np.argmax(counts, axis=1)"),
    ("q3_masks_with_zero", "q3", "q3_constrained_policy", _ARGMAX, "return np.argmax(q_hat * covered, axis=1)"),
    ("q3_index_in_subset", "q3", "q3_constrained_policy", _ARGMAX,
     "return np.array([np.argmax(q_hat[x][covered[x]]) for x in range(len(q_hat))])"),
    ("q3_ignores_support", "q3", "q3_constrained_policy", _ARGMAX, "return np.argmax(q_hat, axis=1)"),
    # TODO 4: a policy's value
    ("q4_unweighted_mean", "q4", "q4_policy_value", _VALUE,
     "return float(np.mean(reward_table[rows, np.asarray(policy)]))"),
    ("q4_broadcast_table", "q4", "q4_policy_value", _VALUE,
     "return float(np.sum(context_probs * reward_table[:, np.asarray(policy)]))"),
    # TODO 5: the showcase on one log
    ("q5_greedy_valued_by_model", "q5", "q5_compare_policies",
     "greedy_true = policy_value(greedy, true_reward, context_probs)",
     "greedy_true = policy_value(greedy, q_hat, context_probs)"),
    ("q5_constrained_valued_by_model", "q5", "q5_compare_policies",
     "constrained_true = policy_value(constrained, true_reward, context_probs)",
     "constrained_true = policy_value(constrained, q_hat, context_probs)"),
    ("q5_estimates_from_truth", "q5", "q5_compare_policies",
     ("greedy_estimated = policy_value(greedy, q_hat, context_probs)",
      "constrained_estimated = policy_value(constrained, q_hat, context_probs)"),
     ("greedy_estimated = policy_value(greedy, true_reward, context_probs)",
      "constrained_estimated = policy_value(constrained, true_reward, context_probs)")),
    ("q5_greedy_of_the_truth", "q5", "q5_compare_policies",
     "greedy = greedy_policy(q_hat)", "greedy = greedy_policy(true_reward)"),
    # the questions
    ("q7_wrong_letter", "q7", "q7_answer", 'answer_showcase_question = Q7.letter("support")',
     'answer_showcase_question = Q7.letter("model")'),
    ("q8_promise_not_truth", "q8", "q8_answer", "RIDGE)[1, 1] - world.behaviour_value()",
     "RIDGE)[1, 0] - world.behaviour_value()"),
]


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    return grade_mutants(LAB, MUTANTS, tmp_path_factory)


def test_every_graded_cell_is_a_column(graded):
    row = graded["reference"]
    assert set(cells(row)) == {"q1_visible", "q1_hidden", "q2_visible", "q2_hidden", "q3_visible", "q3_hidden",
                               "q4_visible", "q4_hidden", "q5_visible", "q5_hidden", "q6_assertion",
                               "q7_check", "q8_check"}, row


def test_reference_scores_full_marks(graded):
    row = graded["reference"]
    assert row["status"] == "graded", row
    assert float(row["total"]) == float(row["max"]) == 17, row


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


@pytest.mark.parametrize("student", ["q7_wrong_letter", "q8_promise_not_truth"])
def test_a_wrong_answer_to_a_question_loses_exactly_its_points(graded, student):
    assert_loses_exactly(graded, student, student.split("_")[0])


def test_the_assertion_cell_catches_a_showcase_scored_with_the_model(graded):
    """Scoring a policy with the model (the mistake offline RL cannot see) fails the
    ten-log assertion, and so do policies built from a broken model or a pooled support."""
    for student in ("q5_greedy_valued_by_model", "q5_constrained_valued_by_model", "q5_estimates_from_truth",
                    "q1_ips_target", "q3_support_pooled_over_contexts", "q3_logged_frequency"):
        assert cells(graded[student])["q6_assertion"] == 0, (student, cells(graded[student]))


def test_the_visible_check_sees_a_penalty_right_only_at_ridge_1(graded):
    """lambda ** 2 and sqrt(lambda) agree with lambda at 1: the visible check's ridge 2 catches them."""
    for student in ("q1_ridge_squared", "q1_ridge_sqrt"):
        got = cells(graded[student])
        assert got["q1_visible"] == 0 and got["q1_hidden"] == 0, (student, got)


def test_hidden_checks_catch_what_visible_checks_miss(graded):
    """On the toy the constrained policy's estimate equals its true value, so scoring it with the
    model passes the visible check; the hidden bandits do not forgive it."""
    got = cells(graded["q5_constrained_valued_by_model"])
    assert got["q5_visible"] > 0 and got["q5_hidden"] == 0, got
