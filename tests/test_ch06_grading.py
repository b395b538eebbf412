"""Grading ch06 with nbgrader: the reference scores full marks, the blank lab 0, and every
plausible wrong answer loses its TODO's hidden points (and perhaps those of the cells built
on it), nothing of independent TODOs. The instrumented Q table catches an update that
reads Q off the data even when every value it returns is right.

All submissions are graded in one `grade_lab` run, the way a TA would.
"""

import pytest

from conftest import assert_loses_exactly, assert_loses_its_todo_only, cells, grade_mutants

LAB = "ch06_iql"

# TODO -> the graded cells whose values come from it: the properties (q2b) measure the
# expectile; the IQL update (q3) uses it; the waypoints (q5), the instrument (q6), the grid
# (q7) and the trap (q11) run the update and the AWR extraction (q4); the trap also runs the
# one-network backup (q10, TODO 5). TODO 3's and TODO 5's hidden checks swap in the grader's
# expectile while they run, so of their cells only the visible checks build on the student's
# expectile. The numeric question (q9) is answered by hand and builds on nothing.
DOWNSTREAM = {"q1": set(), "q2": {"q2b", "q3_visible", "q5", "q7", "q10_visible", "q11"}, "q2b": set(),
              "q3": {"q5", "q6", "q7", "q11"}, "q4": {"q5", "q6", "q7", "q11"}, "q8": set(), "q9": set(),
              "q10": {"q11"}}

_WEIGHT = "weight = np.abs(tau - (u < 0))"
_IRLS_W = "w = np.where(above, tau, 1.0 - tau)"
_V = "v[s] = expectile(q_logged[obs == s], tau)"
_BOOT = "bootstrap = np.where(terminals, 0.0, v[np.asarray(next_observations, dtype=int)])"
_AWR = "return np.minimum(np.exp(beta * advantage), w_max)"
_TD = "q_new[s, a] = expectile(targets[(obs == s) & (act == a)], tau)"
_TD_BOOT = ("bootstrap[live] = q[np.asarray(next_observations, dtype=int)[live], "
            "np.asarray(next_actions, dtype=int)[live]]")
_Q9 = "(1 - 0.81) * 0.95 / (1 - 0.81 * 0.95)"

# (student id, TODO, cell grade_id, text in the reference, the wrong version); a mutant that
# changes two places gives tuples of texts and wrong versions.
MUTANTS = [
    ("q1_tau_swapped", "q1", "q1_expectile_loss", _WEIGHT, "weight = np.abs((1 - tau) - (u < 0))"),
    ("q1_weight_on_wrong_sign", "q1", "q1_expectile_loss", _WEIGHT, "weight = np.abs(tau - (u > 0))"),
    ("q1_pinball_not_squared", "q1", "q1_expectile_loss", "weight * u ** 2", "weight * np.abs(u)"),
    ("q1_sum_not_mean", "q1", "q1_expectile_loss", "np.mean(weight * u ** 2)", "np.sum(weight * u ** 2)"),
    ("q2_np_quantile", "q2", "q2_expectile", "    x = np.asarray(x, dtype=float)\n",
     "    return float(np.quantile(np.asarray(x, dtype=float), tau))\n"),
    ("q2_tau_swapped", "q2", "q2_expectile", _IRLS_W, "w = np.where(above, 1.0 - tau, tau)"),
    ("q2_weight_on_wrong_sign", "q2", "q2_expectile", ("    above = x > m", "now_above = x > m"),
     ("    above = x < m", "now_above = x < m")),
    ("q2_one_reweighting_step", "q2", "q2_expectile", "if np.array_equal(now_above, above):", "if True:"),
    ("q3_v_max_over_all_actions", "q3", "q3_iql_update", _V, "v[s] = np.max(q[s])"),
    ("q3_max_behind_the_recorder", "q3", "q3_iql_update", _V, "v[s] = np.max(q._table[s])"),
    ("q3_v_sarsa_mean", "q3", "q3_iql_update", _V, "v[s] = np.mean(q_logged[obs == s])"),
    ("q3_v_over_distinct_values", "q3", "q3_iql_update", _V,
     "v[s] = expectile(np.unique(q_logged[obs == s]), tau)"),
    ("q3_q_bootstraps_max_q", "q3", "q3_iql_update", _BOOT,
     "bootstrap = np.where(terminals, 0.0, np.array([np.max(q[s2]) for s2 in next_observations]))"),
    ("q3_bootstraps_terminals", "q3", "q3_iql_update", _BOOT,
     "bootstrap = v[np.asarray(next_observations, dtype=int)]"),
    ("q3_reads_rows_right_values", "q3", "q3_iql_update", "q_logged = q[obs, act]",
     "q_logged = np.array([q[s][a] for s, a in zip(obs, act)])"),
    ("q4_not_exponentiated", "q4", "q4_awr", _AWR, "return np.minimum(beta * advantage, w_max)"),
    ("q4_not_clipped", "q4", "q4_awr", _AWR, "return np.exp(beta * advantage)"),
    ("q4_clip_before_exp", "q4", "q4_awr", _AWR, "return np.exp(np.minimum(beta * advantage, w_max))"),
    ("q4_advantage_reversed", "q4", "q4_awr", _AWR, "return np.minimum(np.exp(-beta * advantage), w_max)"),
    ("q4_policy_ignores_weights", "q4", "q4_awr", "np.asarray(weights, dtype=float))", "1.0)"),
    ("q8_wrong_letter", "q8", "q8_answer", 'QUESTION_1.letter("expectile")', 'QUESTION_1.letter("sarsa")'),
    ("q9_tau_is_the_value", "q9", "q9_answer", _Q9, "0.95"),
    ("q9_right_frozen_at_tau_09", "q9", "q9_answer", _Q9, "(0.95 - 0.81 * 0.9793) / (1 - 0.81 * 0.9793)"),
    ("q10_sarsa_mean", "q10", "q10_td_expectile", _TD, "q_new[s, a] = np.mean(targets[(obs == s) & (act == a)])"),
    ("q10_max_target", "q10", "q10_td_expectile", _TD, "q_new[s, a] = np.max(targets[(obs == s) & (act == a)])"),
    ("q10_tau_swapped", "q10", "q10_td_expectile", _TD,
     "q_new[s, a] = expectile(targets[(obs == s) & (act == a)], 1.0 - tau)"),
    ("q10_distinct_targets", "q10", "q10_td_expectile", _TD,
     "q_new[s, a] = expectile(np.unique(targets[(obs == s) & (act == a)]), tau)"),
    ("q10_bootstraps_terminals", "q10", "q10_td_expectile", _TD_BOOT,
     "bootstrap = q[np.asarray(next_observations, dtype=int), np.asarray(next_actions, dtype=int)]"),
    ("q10_bootstraps_max_q", "q10", "q10_td_expectile", _TD_BOOT,
     "bootstrap[live] = [np.max(q[s2]) for s2 in np.asarray(next_observations, dtype=int)[live]]"),
]

# Correct answers written differently from the reference: full marks. The RecordingQ's shape
# is no read of its values: np.zeros_like(q), np.shape(q), np.full_like(q, 0) work and count
# nothing (TODO 3's instrument cell included); a bootstrap that reads the placeholder next
# pair of a terminal transition and then discards it is right too (TODO 5 has no instrument).
_Q10_NEW = "    q_new = np.zeros(q.shape)\n"
HONEST = [
    ("ok_q10_zeros_like", "q10", "q10_td_expectile", _Q10_NEW, "    q_new = np.zeros_like(q)\n"),
    ("ok_q10_np_shape_full_like", "q10", "q10_td_expectile", _Q10_NEW,
     "    n_states, n_actions = np.shape(q)\n    q_new = np.full_like(q, 0.0)\n"),
    ("ok_q10_where_bootstrap", "q10", "q10_td_expectile", _TD_BOOT,
     "bootstrap = np.where(live, q[np.asarray(next_observations, dtype=int), "
     "np.asarray(next_actions, dtype=int)], 0.0)"),
    ("ok_q3_zeros_like", "q3", "q3_iql_update",
     ("n_states, n_actions = q.shape", "sums, visits = np.zeros((n_states, n_actions)), np.zeros((n_states, n_actions))"),
     ("n_states, n_actions = np.shape(q)", "sums, visits = np.zeros_like(q), np.zeros_like(q)")),
    ("ok_q4_shape_and_scalar_reads", "q4", "q4_awr",
     "    advantage = q[obs, np.asarray(actions, dtype=int)] - np.asarray(v, dtype=float)[obs]   # (N,)\n",
     "    assert np.shape(q)[0] == len(v)\n"
     "    advantage = np.array([q[s, a] for s, a in zip(obs, actions)]) - np.asarray(v, dtype=float)[obs]\n"),
]


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    return grade_mutants(LAB, MUTANTS + HONEST, tmp_path_factory)


def test_every_graded_cell_is_a_column(graded):
    assert set(cells(graded["reference"])) == {
        "q1_visible", "q1_hidden", "q2_visible", "q2_hidden", "q2b_properties", "q3_visible", "q3_hidden",
        "q4_visible", "q4_hidden", "q5_waypoints", "q6_instrument", "q7_grid", "q8_check", "q9_check",
        "q10_visible", "q10_hidden", "q11_trap"}


def test_reference_scores_full_marks(graded):
    row = graded["reference"]
    assert row["status"] == "graded", row
    assert float(row["total"]) == float(row["max"]) == 28, row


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


@pytest.mark.parametrize("student", [h[0] for h in HONEST])
def test_a_correct_answer_written_differently_scores_full_marks(graded, student):
    row = graded[student]
    assert row["status"] == "graded" and float(row["total"]) == float(row["max"]), row


@pytest.mark.parametrize("student", ["q1_tau_swapped", "q1_pinball_not_squared", "q8_wrong_letter",
                                     "q9_tau_is_the_value",
                                     "q9_right_frozen_at_tau_09"])
def test_a_wrong_answer_in_an_independent_todo_loses_exactly_its_points(graded, student):
    assert_loses_exactly(graded, student, student.split("_")[0])


def test_the_properties_cell_catches_what_the_brief_lists(graded):
    """np.quantile, swapped weights and a single reweighting step all fail the measured properties."""
    for student in ("q2_np_quantile", "q2_tau_swapped", "q2_weight_on_wrong_sign", "q2_one_reweighting_step"):
        assert cells(graded[student])["q2b_properties"] == 0, student


def test_the_instrument_catches_a_max_over_actions(graded):
    """Any update that reads Q off the data loses the instrument cell, even with right values,
    and so does one that reads the table behind the recorder's back (its result changes with
    the fantasies)."""
    for student in ("q3_v_max_over_all_actions", "q3_q_bootstraps_max_q", "q3_reads_rows_right_values",
                    "q3_max_behind_the_recorder"):
        assert cells(graded[student])["q6_instrument"] == 0, student
    for student in ("q3_v_sarsa_mean", "q3_bootstraps_terminals", "q2_np_quantile"):
        assert cells(graded[student])["q6_instrument"] == 2, student   # wrong values, but in-sample


def test_reading_rows_with_right_values_loses_only_what_the_instrument_checks(graded):
    got, full = cells(graded["q3_reads_rows_right_values"]), cells(graded["reference"])
    lost = {c for c in full if got[c] < full[c]}
    assert lost == {"q3_visible", "q3_hidden", "q6_instrument"}, lost


def test_hidden_checks_catch_what_visible_checks_miss(graded):
    """Bootstrapping through terminals changes nothing on the waypoints or the grid (their
    terminal states never act, V = 0 there): only the hidden random logs catch it."""
    for student in ("q3_bootstraps_terminals",):
        got = cells(graded[student])
        todo = student.split("_")[0]
        assert got[f"{todo}_visible"] > 0 and got[f"{todo}_hidden"] == 0, (student, got)


def test_the_trap_cell_catches_a_backup_that_averages_luck_away(graded):
    """A one-network backup that takes the mean (SARSA) is never fooled, so the trap it
    should show does not happen: the measured cell fails; the right expectile passes it."""
    assert cells(graded["q10_sarsa_mean"])["q11_trap"] == 0
    assert cells(graded["reference"])["q11_trap"] == 2
