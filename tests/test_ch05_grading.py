"""Grading ch05 with nbgrader: the reference scores full marks, the blank lab 0, and every
plausible wrong answer loses its TODO's hidden points (and perhaps those of the cells built
on it), nothing of independent TODOs.

All submissions are graded in one `grade_lab` run, the way a TA would.
"""

import pytest

from conftest import assert_loses_exactly, assert_loses_its_todo_only, cells, grade_mutants

LAB = "ch05_cql"

# TODO -> the graded cells whose values come from it: cql_loss (q2) calls cql_penalty (q1),
# conservative_steps (q3) calls cql_loss, the clamp (q4) and the gridworld (q5) run
# conservative_steps, and the numeric question (q7) is answered with cql_penalty. The hidden
# checks of TODOs 2 and 3 swap in the grader's cql_penalty / cql_loss while they run, so only
# the visible checks of the later TODOs build on the student's earlier ones.
DOWNSTREAM = {"q1": {"q2_visible", "q3_visible", "q4", "q5", "q7"}, "q2": {"q3_visible", "q4", "q5"},
              "q3": {"q4", "q5"}, "q6": set(), "q7": set()}

_LSE = "soft_max = torch.logsumexp(q_values, dim=1)"
_DATA = "data_value = q_values.gather(1, actions.long().view(-1, 1)).squeeze(1)"
_PENALTY = "return alpha * (soft_max - data_value).mean()"
_BELLMAN = "bellman = ((predicted - targets.detach()) ** 2).mean()"
_LOSS = "return bellman + cql_penalty(q_values, actions, alpha)"
_GRAD = "(grad,) = torch.autograd.grad(loss, q)"
_STEP = "q = (q - lr * grad).detach().requires_grad_()"
_IN_PLACE = "with torch.no_grad():\n            q -= lr * grad"

# (student id, TODO, cell grade_id, text in the reference, the wrong version); a mutant that
# changes two places gives tuples of texts and wrong versions.
MUTANTS = [
    ("q1_sign_flipped", "q1", "q1_cql_penalty", _PENALTY, "return alpha * (data_value - soft_max).mean()"),
    ("q1_mean_not_logsumexp", "q1", "q1_cql_penalty", _LSE, "soft_max = q_values.mean(dim=1)"),
    ("q1_data_term_over_all_actions", "q1", "q1_cql_penalty", _DATA, "data_value = q_values.mean(dim=1)"),
    ("q1_alpha_ignored", "q1", "q1_cql_penalty", _PENALTY, "return (soft_max - data_value).mean()"),
    ("q1_alpha_twice", "q1", "q1_cql_penalty", _PENALTY, "return alpha * alpha * (soft_max - data_value).mean()"),
    ("q1_sum_over_batch", "q1", "q1_cql_penalty", _PENALTY, "return alpha * (soft_max - data_value).sum()"),
    ("q1_unstable_logsumexp", "q1", "q1_cql_penalty", _LSE, "soft_max = torch.log(torch.exp(q_values).sum(dim=1))"),
    ("q1_data_term_detached", "q1", "q1_cql_penalty", _DATA, _DATA + ".detach()"),
    ("q2_target_not_detached", "q2", "q2_cql_loss", _BELLMAN, "bellman = ((predicted - targets) ** 2).mean()"),
    ("q2_bellman_over_all_actions", "q2", "q2_cql_loss", _BELLMAN,
     "bellman = ((q_values - targets.detach()[:, None]) ** 2).mean()"),
    ("q2_no_penalty", "q2", "q2_cql_loss", _LOSS, "return bellman"),
    ("q2_alpha_twice", "q2", "q2_cql_loss", _LOSS, "return bellman + alpha * cql_penalty(q_values, actions, alpha)"),
    ("q2_penalty_on_detached_q", "q2", "q2_cql_loss", _LOSS,
     "return bellman + cql_penalty(q_values.detach(), actions, alpha)"),
    # The next three step q in place (the other way the hint offers), where these mistakes bite.
    ("q3_gradients_accumulate", "q3", "q3_conservative_steps", (_GRAD, _STEP),
     ("loss.backward()\n        grad = q.grad", _IN_PLACE)),
    ("q3_history_aliased", "q3", "q3_conservative_steps",
     ("path = [q.detach().clone()]", "path.append(q.detach().clone())", _STEP),
     ("path = [q.detach()]", "path.append(q.detach())", _IN_PLACE)),
    ("q3_lr_ignored", "q3", "q3_conservative_steps", _STEP, "q = (q - grad).detach().requires_grad_()"),
    ("q3_modifies_q_init", "q3", "q3_conservative_steps",     # a view of q_init, stepped in place
     ("q = torch.tensor(np.asarray(q_init, dtype=float), requires_grad=True)", _STEP),
     ("q = torch.from_numpy(q_init).requires_grad_()", _IN_PLACE)),
    ("q6_wrong_letter", "q6", "q6_answer", 'answer_cql_question = Q6.letter("lower_bound")', 'answer_cql_question = Q6.letter("no_max")'),
    ("q7_pull_on_a1", "q7", "q7_answer", "answer_push_a0 = float(_q.grad[0, 0])", "answer_push_a0 = float(_q.grad[0, 1])"),
]


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    return grade_mutants(LAB, MUTANTS, tmp_path_factory)


def test_every_graded_cell_is_a_column(graded):
    row = graded["reference"]
    assert set(cells(row)) == {"q1_visible", "q1_hidden", "q2_visible", "q2_hidden", "q3_visible", "q3_hidden",
                               "q4_clamp", "q5_gridworld", "q6_check", "q7_check"}, row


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


# A target that is not detached is invisible to every later cell (their targets carry no
# gradient): it costs TODO 2's points and nothing else; each question is worth its point.
@pytest.mark.parametrize("student", ["q2_target_not_detached", "q6_wrong_letter", "q7_pull_on_a1"])
def test_a_wrong_answer_in_an_independent_todo_loses_exactly_its_points(graded, student):
    assert_loses_exactly(graded, student, student.split("_")[0])


def test_hidden_checks_catch_what_visible_checks_miss(graded):
    """These wrong answers pass every visible check and lose only hidden points."""
    for student in ("q1_unstable_logsumexp", "q2_penalty_on_detached_q"):
        got = cells(graded[student])
        todo = student[:2]
        assert got[f"{todo}_visible"] > 0 and got[f"{todo}_hidden"] == 0, (student, got)


def test_the_clamp_and_the_gridworld_catch_a_broken_learner(graded):
    """A penalty with no gradient into Q (or gradient ascent on it) cannot clamp anything."""
    for student in ("q2_penalty_on_detached_q", "q1_sign_flipped", "q3_gradients_accumulate"):
        got = cells(graded[student])
        assert got["q4_clamp"] == 0 and got["q5_gridworld"] == 0, (student, got)
