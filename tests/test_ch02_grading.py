"""Grading ch02 with nbgrader: the reference scores full marks, the blank lab 0, and every
classic wrong answer loses its TODO's points plus those of the cells that really run it,
nothing else.

Each TODO is graded on its own: the hidden checks of TODO 3 (`overestimation`) and TODO 5
(`fitted_q_iteration`) run the student's function with the grader's own TD targets, so a
mistake in TODO 1 or 2 costs only its own checks and the cells that run the student's whole
pipeline (before: a TODO 1 that passed its visible checks lost 8 of 19 points, the hidden
checks of TODOs 1, 3 and 5 and the spiral).

All submissions are graded in one `grade_lab` run, the way a TA would.
"""
import re

import nbformat
import pytest

from conftest import (GRADING_OUTS, LAB, assert_loses_exactly, assert_loses_its_todo_only, cells,
                      grade_mutants)
from conftest import mutate as _mutate


# TODO -> the graded cells that really use it (a TODO prefix stands for all its cells). The
# hidden checks of TODOs 3 and 5 supply the TD targets themselves, so what depends on TODO 1
# or 2 is only what runs the student's own targets: TODO 3's visible check (the lecture's
# numbers, computed "by calling your functions"), TODO 5's visible check (the tiny FQI), the
# spiral (q6: the student's FQI on the corridor log) and question 2 (q8: the next gap).
DOWNSTREAM = {"q1": {"q3_visible", "q5_visible", "q6", "q8"}, "q2": {"q3_visible", "q5_visible", "q6", "q8"},
              "q3": {"q8"}, "q4": set(), "q5": {"q6"}, "q7": set(), "q8": set()}

_MAX = "np.asarray(q_next, dtype=float).max(axis=1)"
_NAIVE_RETURN = "return rewards + gamma * np.where(terminals, 0.0, bootstrap)"
_OVERESTIMATION = ("    return (naive_td_target(rewards, q_next, terminals, gamma)\n"
                   "            - in_data_td_target(rewards, q_next, next_support, terminals, gamma))")
_WORKED_RETURN = "    return naive, honest, gap, next_naive"
_FQI_TARGETS = ("        if in_sample:\n"
                "            y = in_data_td_target(rewards, q_next, next_support, terminals, gamma)\n"
                "        else:\n"
                "            y = naive_td_target(rewards, q_next, terminals, gamma)    # (B,)")

# (student id, TODO, cell grade_id, text in the reference, the wrong version)
MUTANTS = [
    ("q1_mean_not_max", "q1", "q1_naive_td_target", _MAX, "np.asarray(q_next, dtype=float).mean(axis=1)"),
    ("q1_no_gamma", "q1", "q1_naive_td_target",
     "return rewards + gamma * np.where", "return rewards + np.where"),
    ("q1_bootstraps_terminals", "q1", "q1_naive_td_target",
     "gamma * np.where(terminals, 0.0, bootstrap)", "gamma * bootstrap"),
    # TODO 1 mistakes that pass TODO 1's visible checks (one row, or two equal rows; gamma 0.95)
    ("q1_max_over_whole_batch", "q1", "q1_naive_td_target", _MAX, "np.asarray(q_next, dtype=float).max()"),
    ("q1_hard_coded_gamma", "q1", "q1_naive_td_target",
     "return rewards + gamma * np.where", "return rewards + 0.95 * np.where"),
    ("q1_zeroes_q_next_in_place", "q1", "q1_naive_td_target",
     f"bootstrap = {_MAX}          # (B,)\n    {_NAIVE_RETURN}",
     "q_next = np.asarray(q_next, dtype=float)\n"
     "    q_next[np.asarray(terminals, dtype=bool)] = 0.0                  # the caller's array\n"
     "    return rewards + gamma * q_next.max(axis=1)"),
    ("q2_max_over_all_actions", "q2", "q2_in_data_td_target",
     "masked = np.where(support, np.asarray(q_next, dtype=float), -np.inf)",
     "masked = np.asarray(q_next, dtype=float)"),
    ("q2_masks_with_zero", "q2", "q2_in_data_td_target",
     "np.asarray(q_next, dtype=float), -np.inf)", "np.asarray(q_next, dtype=float), 0.0)"),
    ("q2_bootstraps_terminals", "q2", "q2_in_data_td_target",
     "gamma * np.where(terminals, 0.0, bootstrap)", "gamma * bootstrap"),
    ("q3_sign_flipped", "q3", "q3_overestimation", _OVERESTIMATION,
     "    return (in_data_td_target(rewards, q_next, next_support, terminals, gamma)\n"
     "            - naive_td_target(rewards, q_next, terminals, gamma))"),
    ("q3_hard_coded_to_lecture", "q3", "q3_overestimation", _OVERESTIMATION,
     "    return np.full(len(rewards), 3.8)"),
    # the give-away of issue 19: the lecture's four numbers typed in, not computed
    ("q3_four_numbers_hard_coded", "q3", "q3_overestimation", _WORKED_RETURN,
     "    return 8.55, 4.75, 3.8, 10.45"),
    ("q3_worked_example_hard_coded_gamma", "q3", "q3_overestimation",
     "    naive = float(naive_td_target(r, q, t, gamma)[0])\n"
     "    honest = float(in_data_td_target(r, q, m, t, gamma)[0])\n"
     "    gap = float(overestimation(r, q, m, t, gamma)[0])",
     "    naive = float(naive_td_target(r, q, t, 0.95)[0])\n"
     "    honest = float(in_data_td_target(r, q, m, t, 0.95)[0])\n"
     "    gap = float(overestimation(r, q, m, t, 0.95)[0])"),
    ("q3_next_naive_without_the_climb", "q3", "q3_overestimation",
     "next_naive = float(naive_td_target(r, q_later, t, gamma)[0])",
     "next_naive = float(naive_td_target(r, q, t, gamma)[0])"),
    # the first logged action's value, not the best logged one's (escaped at ~6% of seeds
    # before the fixed hidden next states where the first logged action is not the best)
    ("q3_honest_first_logged_action", "q3", "q3_overestimation",
     "    honest = float(in_data_td_target(r, q, m, t, gamma)[0])",
     "    honest = float(gamma * q[0, np.argmax(m[0])])"),
    # the logged values masked with 0 by hand (the fixed all-negative next state)
    ("q3_honest_masked_with_zero", "q3", "q3_overestimation",
     "    honest = float(in_data_td_target(r, q, m, t, gamma)[0])",
     "    honest = float(gamma * (q * m).max())"),
    # only an unlogged max climbs: the text and docstring say the action the max picked climbs
    ("q3_climbs_only_if_unlogged", "q3", "q3_overestimation",
     "    q_later[0, np.argmax(q[0])] = climbed_to ",
     "    if not m[0, np.argmax(q[0])]:\n        q_later[0, np.argmax(q[0])] = climbed_to "),
    # the climb written into the caller's q_row (np.asarray does not copy a float array)
    ("q3_climbs_in_the_callers_array", "q3", "q3_overestimation",
     "    q_later = q.copy()", "    q_later = q"),
    ("q4_max_of_mean", "q4", "q4_max_bias",
     "noisy.max(axis=1).mean() - q_true.max()", "noisy.mean(axis=0).max() - q_true.max()"),
    ("q4_minus_mean_not_max", "q4", "q4_max_bias",
     "noisy.max(axis=1).mean() - q_true.max()", "noisy.max(axis=1).mean() - q_true.mean()"),
    ("q4_hard_coded_to_visible", "q4", "q4_max_bias",
     "    return float(noisy.max(axis=1).mean() - q_true.max())",
     "    return 0.0 if noise_std == 0 or q_true.size == 1 else float(1 / np.sqrt(np.pi))"),
    ("q5_no_ridge", "q5", "q5_fitted_q_iteration",
     "phi_sa.T @ phi_sa + ridge * np.eye(H)", "phi_sa.T @ phi_sa + 1e-9 * np.eye(H)"),
    ("q5_ignores_in_sample", "q5", "q5_fitted_q_iteration", "if in_sample:", "if False:"),
    # the refit derived from the penalised loss with a factor of 2 lost on one side
    ("q5_ridge_doubled", "q5", "q5_fitted_q_iteration",
     "phi_sa.T @ phi_sa + ridge * np.eye(H)", "phi_sa.T @ phi_sa + 2 * ridge * np.eye(H)"),
    ("q5_ridge_halved", "q5", "q5_fitted_q_iteration",
     "phi_sa.T @ phi_sa + ridge * np.eye(H)", "phi_sa.T @ phi_sa + 0.5 * ridge * np.eye(H)"),
    ("q5_records_after_refit", "q5", "q5_fitted_q_iteration",
     "        mean_targets[k] = y.mean()\n        w = np.linalg.solve(gram, phi_sa.T @ y)",
     "        w = np.linalg.solve(gram, phi_sa.T @ y)\n        mean_targets[k] = (phi_sa @ w).mean()"),
    # its own naive target, not TODO 1's: still TODO 5's mistake (the visible case has no terminal)
    ("q5_own_target_bootstraps_terminals", "q5", "q5_fitted_q_iteration",
     "            y = naive_td_target(rewards, q_next, terminals, gamma)    # (B,)",
     "            y = rewards + gamma * q_next.max(axis=1)                  # (B,)"),
    ("q7_wrong_letter", "q7", "q7_answer", 'answer_bias_question = Q7.letter("max_unseen")', 'answer_bias_question = Q7.letter("always_overestimate")'),
    ("q8_reused_old_gap", "q8", "q8_answer",
     "answer_next_gap = float(", "answer_next_gap = 3.8 or float("),
]

# Correct answers written differently from the reference: full marks. TODO 3 and TODO 5
# without calling TODO 1 or 2 (the grader's TD targets are then unused), or calling them by
# keyword (the grader's targets take the documented parameter names).
HONEST = [
    ("ok_q3_returns_a_list", "q3", "q3_overestimation", _WORKED_RETURN,
     "    return [naive, honest, gap, next_naive]"),
    ("ok_q3_returns_an_array", "q3", "q3_overestimation", _WORKED_RETURN,
     "    return np.array([naive, honest, gap, next_naive])"),
    ("ok_q3_worked_example_by_hand", "q3", "q3_overestimation", _WORKED_RETURN,
     "    q, m = np.asarray(q_row, dtype=float), np.asarray(logged_row, dtype=bool)\n"
     "    return gamma * q.max(), gamma * q[m].max(), gamma * (q.max() - q[m].max()), gamma * climbed_to"),
    ("ok_q3_inline", "q3", "q3_overestimation", _OVERESTIMATION,
     "    q = np.asarray(q_next, dtype=float)\n"
     "    m = np.asarray(next_support, dtype=bool)\n"
     "    logged = np.where(m.any(axis=1), np.where(m, q, -np.inf).max(axis=1), 0.0)\n"
     "    return gamma * np.where(terminals, 0.0, q.max(axis=1) - logged)"),
    ("ok_q3_keywords", "q3", "q3_overestimation", _OVERESTIMATION,
     "    naive = naive_td_target(rewards=rewards, q_next=q_next, terminals=terminals, gamma=gamma)\n"
     "    honest = in_data_td_target(rewards=rewards, q_next=q_next, next_support=next_support,\n"
     "                               terminals=terminals, gamma=gamma)\n"
     "    return naive - honest"),
    ("ok_q5_inline_targets", "q5", "q5_fitted_q_iteration", _FQI_TARGETS,
     "        if in_sample:\n"
     "            logged = np.where(next_support, q_next, -np.inf).max(axis=1)\n"
     "            v = np.where(next_support.any(axis=1), logged, 0.0)\n"
     "        else:\n"
     "            v = q_next.max(axis=1)\n"
     "        y = rewards + gamma * np.where(terminals, 0.0, v)"),
]

# The cells these mistakes lose, exactly: TODO 1's (or 2's) hidden check, and only the cells
# that run the student's own targets where the mistake changes their result.
LOSES = {
    "q1_max_over_whole_batch": {"q1_hidden", "q6_spiral"},               # before: + q3_hidden, q5_hidden
    "q1_hard_coded_gamma": {"q1_hidden", "q5_visible", "q6_spiral"},      # (q5_visible: gamma = 0.5)
    "q1_zeroes_q_next_in_place": {"q1_hidden"},                          # FQI builds a fresh q_next
    "q2_bootstraps_terminals": {"q2_hidden"},                            # before: + q3_hidden, q5_hidden
    "q5_own_target_bootstraps_terminals": {"q5_hidden", "q6_spiral"},
    "q3_honest_first_logged_action": {"q3_hidden"},
    "q3_honest_masked_with_zero": {"q3_hidden"},
    "q3_climbs_only_if_unlogged": {"q3_hidden"},
    "q3_climbs_in_the_callers_array": {"q3_visible", "q3_hidden"},   # not q8: the check passes a copy
}

# TODO 5 computed in float32: its small hidden case is within float32 rounding of the 1e-6
# tolerance (it passes at some seeds), but the corridor's diverging spiral amplifies the
# rounding by percents; the feedback says so rather than blaming TODO 1 or 5's checks.
_FQI_SETUP = "    gram = phi_sa.T @ phi_sa + ridge * np.eye(H)                      # (H, H)\n    w = np.zeros(H)"
OTHER = [
    ("x_q5_float32", "q5", "q5_fitted_q_iteration", _FQI_SETUP,
     "    phi_sa, phi_next = np.asarray(phi_sa, np.float32), np.asarray(phi_next, np.float32)\n"
     "    rewards, gamma, ridge = np.asarray(rewards, np.float32), np.float32(gamma), np.float32(ridge)\n"
     "    gram = phi_sa.T @ phi_sa + ridge * np.eye(H, dtype=np.float32)\n    w = np.zeros(H, np.float32)"),
]


def mutate(grade_id: str, old: str, new: str) -> nbformat.NotebookNode:
    """The reference with one answer cell edited (used by test_grader_runs too)."""
    return _mutate(LAB, grade_id, old, new)


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    return grade_mutants(LAB, MUTANTS + HONEST + OTHER, tmp_path_factory)


def lost(graded, student) -> set:
    full, got = cells(graded["reference"]), cells(graded[student])
    return {c for c in full if got[c] < full[c]}


def test_every_graded_cell_is_a_column(graded):
    assert set(cells(graded["reference"])) == {
        "q1_visible", "q1_hidden", "q2_visible", "q2_hidden", "q3_visible", "q3_hidden", "q4_visible",
        "q4_hidden", "q5_visible", "q5_hidden", "q6_spiral", "q7_check", "q8_check"}


def test_reference_scores_full_marks(graded):
    row = graded["reference"]
    assert row["status"] == "graded", row
    assert float(row["total"]) == float(row["max"]) > 0, row


def test_blank_lab_scores_zero_without_crashing(graded):
    row = graded["blank"]
    assert row["status"] == "graded", row
    assert float(row["total"]) == 0.0 and all(v == 0 for v in cells(row).values()), row


def test_a_missing_notebook_is_reported_not_zeroed_silently(graded):
    assert graded["no_notebook"]["status"] == "missing"


@pytest.mark.parametrize("student,todo", [(m[0], m[1]) for m in MUTANTS])
def test_a_classic_mistake_loses_its_todo_and_only_its_declared_dependents(graded, student, todo):
    assert graded[student]["status"] == "graded", graded[student]
    assert_loses_its_todo_only(graded, student, todo, DOWNSTREAM)


@pytest.mark.parametrize("student", sorted(LOSES))
def test_a_mistake_that_passes_its_visible_checks_loses_exactly_these_cells(graded, student):
    assert lost(graded, student) == LOSES[student], graded[student]


@pytest.mark.parametrize("student", [h[0] for h in HONEST])
def test_a_correct_answer_written_differently_scores_full_marks(graded, student):
    row = graded[student]
    assert row["status"] == "graded" and float(row["total"]) == float(row["max"]), row


@pytest.mark.parametrize("student", ["q4_max_of_mean", "q7_wrong_letter"])
def test_a_wrong_answer_in_an_independent_todo_loses_exactly_its_points(graded, student):
    todo = student.split("_")[0]
    assert_loses_exactly(graded, student, todo)


def test_hidden_checks_catch_what_visible_checks_miss(graded):
    """These wrong answers pass every visible check and lose only hidden points."""
    for student in ("q1_max_over_whole_batch", "q1_zeroes_q_next_in_place", "q2_bootstraps_terminals",
                    "q3_hard_coded_to_lecture", "q3_four_numbers_hard_coded",
                    "q3_worked_example_hard_coded_gamma", "q3_honest_first_logged_action",
                    "q3_honest_masked_with_zero", "q3_climbs_only_if_unlogged", "q5_ridge_doubled", "q4_hard_coded_to_visible", "q5_own_target_bootstraps_terminals"):
        got = cells(graded[student])
        visible = [c for c in got if c.startswith(student[:2]) and c.endswith("visible")]
        assert visible and all(got[c] > 0 for c in visible), (student, got)
        hidden = [c for c in got if c.startswith(student[:2]) and c.endswith("hidden")]
        assert hidden and all(got[c] == 0 for c in hidden), (student, got)


def verdict(student: str, grade_id: str) -> str:
    """What the student's feedback page says under one check (its verdict and hint), on one line."""
    page = (GRADING_OUTS[LAB] / "feedback" / f"{student}.html").read_text(encoding="utf-8")
    found = re.findall(rf"\[course grader\] [^<]*?\({grade_id}\): ([^<]*)", page)
    assert found, f"no verdict for {grade_id} on {student}'s page"
    return " ".join(found[0].split())


def test_feedback_blames_todo_1_where_the_check_runs_it_and_nowhere_else(graded):
    """A TODO 1 that fails its visible check: the visible checks of TODOs 3 and 5 (which run
    the student's targets) say it is TODO 1's fault; the hidden ones of TODOs 3 and 5 pass."""
    blame = "depends on naive_td_target (TODO 1), which failed its own checks: fix TODO 1 first"
    for gid in ("q3_visible", "q5_visible"):
        text = verdict("q1_mean_not_max", gid)
        assert text.startswith("✘ failed") and blame in text, (gid, text)
    for gid in ("q3_hidden", "q5_hidden"):
        assert verdict("q1_mean_not_max", gid).startswith("✔ passed")
    # the measured case: TODO 1 passes its visible checks; nothing of TODO 3 or 5 fails
    for gid in ("q3_visible", "q3_hidden", "q5_visible", "q5_hidden"):
        assert verdict("q1_max_over_whole_batch", gid).startswith("✔ passed"), gid
    assert "naive_td_target (TODO 1)" in verdict("q1_max_over_whole_batch", "q6_spiral")


def test_feedback_of_a_wrong_todo_3_names_todo_3(graded):
    text = verdict("q3_sign_flipped", "q3_hidden")
    assert text.startswith("✘ failed") and "depends on" not in text and "TODO 3" in text, text


def test_a_mutated_input_is_blamed_on_worked_example_not_on_overestimation(graded):
    text = verdict("q3_climbs_in_the_callers_array", "q3_visible")
    assert text.startswith("✘ failed") and "worked_example changed the q_row" in text, text
    assert "overestimation" not in text, text


def test_a_list_return_is_not_told_it_returned_the_wrong_thing(graded):
    for gid in ("q3_visible", "q3_hidden"):
        assert verdict("ok_q3_returns_a_list", gid).startswith("✔ passed"), gid


def test_float32_fqi_loses_the_spiral_and_is_told_why(graded):
    """float32 is off by ~1e-7 relative on TODO 5's small hidden case (so q5_hidden, at 1e-6,
    may go either way with the seed) and by percents on the diverging spiral."""
    got = lost(graded, "x_q5_float32")
    assert "q6_spiral" in got and got <= {"q5_hidden", "q6_spiral"}, graded["x_q5_float32"]
    for gid in sorted(got):
        text = verdict("x_q5_float32", gid)
        assert text.startswith("✘ failed") and "float32" in text, (gid, text)
