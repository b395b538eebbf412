"""Grading ch08 with nbgrader: the reference scores full marks, the blank lab 0, and every
plausible wrong answer loses its TODO's hidden points (plus those of the cells built on it),
nothing of independent TODOs.

All submissions are graded in one `grade_lab` run, the way a TA would.
"""

import pytest

from conftest import assert_loses_exactly, assert_loses_its_todo_only, cells, grade_mutants

LAB = "ch08_diffuser"

# TODO -> the graded cells whose values come from it. guided_step (TODO 4) calls reverse_step
# (TODO 2), but TODO 4's hidden checks swap in the grader's reverse_step, so each TODO is graded
# on its own: what depends on TODO 2 is only TODO 4's visible check (the student's reverse_step)
# and the measured rates (q5), which sample with the student's TODOs 2 and 3.
DOWNSTREAM = {"q1": set(), "q2": {"q4_visible", "q5"}, "q3": {"q5"}, "q4": set(), "q6": set(), "q7": set()}

_SIGNAL = "signal = np.sqrt(alpha_bar[t])"
_SPREAD = "spread = np.sqrt(1.0 - alpha_bar[t])"
_MEAN = "mean = (x_t - betas[t] / np.sqrt(1.0 - alpha_bar[t]) * eps_hat) / np.sqrt(1.0 - betas[t])"
_VAR = "var = betas[t] * (1.0 - alpha_bar_prev) / (1.0 - alpha_bar[t])"
_FIRST = "    x[0], x[-1] = start, goal\n    chain = [x]"
_LOOP = ("        x = np.array(step(chain[-1], t), dtype=float)\n"
         "        x[0], x[-1] = start, goal                        # inpaint after every step")
_GUIDE = "return noisy + scale * var * return_grad(mean)"

# (student id, TODO, cell grade_id, text in the reference, the wrong version); a mutant that
# changes two places gives tuples of texts and wrong versions.
MUTANTS = [
    # TODO 1: the forward process
    ("q1_alpha_bar_not_its_root", "q1", "q1_q_sample", _SIGNAL, "signal = alpha_bar[t]"),
    ("q1_noise_variance_not_std", "q1", "q1_q_sample", _SPREAD, "spread = 1.0 - alpha_bar[t]"),
    ("q1_one_minus_root", "q1", "q1_q_sample", _SPREAD, "spread = 1.0 - np.sqrt(alpha_bar[t])"),
    ("q1_previous_step", "q1", "q1_q_sample", (_SIGNAL, _SPREAD),
     ("signal = np.sqrt(alpha_bar[t - 1])", "spread = np.sqrt(1.0 - alpha_bar[t - 1])")),
    # TODO 2: one reverse step
    ("q2_noise_coef_root", "q2", "q2_reverse_step", _MEAN,
     "mean = (x_t - np.sqrt(1.0 - alpha_bar[t]) * eps_hat) / np.sqrt(1.0 - betas[t])"),
    ("q2_divides_by_alpha_bar", "q2", "q2_reverse_step", _MEAN,
     "mean = (x_t - betas[t] / np.sqrt(1.0 - alpha_bar[t]) * eps_hat) / np.sqrt(alpha_bar[t])"),
    ("q2_adds_the_noise_estimate", "q2", "q2_reverse_step", _MEAN,
     "mean = (x_t + betas[t] / np.sqrt(1.0 - alpha_bar[t]) * eps_hat) / np.sqrt(1.0 - betas[t])"),
    ("q2_variance_times_z", "q2", "q2_reverse_step", "return mean + np.sqrt(var) * np.asarray(z, dtype=float)",
     "return mean + var * np.asarray(z, dtype=float)"),
    ("q2_sigma_is_beta", "q2", "q2_reverse_step", _VAR, "var = betas[t]"),
    ("q2_prev_wraps_at_t0", "q2", "q2_reverse_step", "alpha_bar_prev = alpha_bar[t - 1] if t > 0 else 1.0",
     "alpha_bar_prev = alpha_bar[t - 1]"),
    ("q2_guard_off_by_one", "q2", "q2_reverse_step", "alpha_bar_prev = alpha_bar[t - 1] if t > 0 else 1.0",
     "alpha_bar_prev = alpha_bar[t - 1] if t > 1 else 1.0"),
    ("q2_network_asked_previous_step", "q2", "q2_reverse_step", "eps_hat = eps_model(x_t, t)",
     "eps_hat = eps_model(x_t, max(t - 1, 0))"),
    # TODO 3: the sampler with inpainting
    ("q3_inpaint_only_at_the_end", "q3", "q3_sample_plan",
     (_FIRST, _LOOP, "    return np.stack(chain)"),
     ("    chain = [x]", "        x = np.array(step(chain[-1], t), dtype=float)",
      "    chain[-1][0], chain[-1][-1] = start, goal\n    return np.stack(chain)")),
    ("q3_inpaint_before_the_step", "q3", "q3_sample_plan", _LOOP,
     "        x = np.array(chain[-1], dtype=float)\n"
     "        x[0], x[-1] = start, goal\n"
     "        x = np.array(step(x, t), dtype=float)"),
    ("q3_no_inpainting", "q3", "q3_sample_plan", (_FIRST, _LOOP),
     ("    chain = [x]", "        x = np.array(step(chain[-1], t), dtype=float)")),
    ("q3_noise_not_inpainted", "q3", "q3_sample_plan", _FIRST, "    chain = [x]"),
    # stores the inpainted frames, but feeds the next step the raw (un-inpainted) output
    ("q3_feeds_the_raw_output", "q3", "q3_sample_plan", (_FIRST, _LOOP),
     (_FIRST + "\n    raw = x",
      "        raw = np.array(step(raw, t), dtype=float)\n        x = raw.copy()\n"
      "        x[0], x[-1] = start, goal")),
    ("q3_steps_ascending", "q3", "q3_sample_plan", "for t in range(n_steps - 1, -1, -1):", "for t in range(n_steps):"),
    ("q3_start_and_goal_swapped", "q3", "q3_sample_plan", _LOOP,
     "        x = np.array(step(chain[-1], t), dtype=float)\n        x[0], x[-1] = goal, start"),
    ("q3_changes_the_callers_noise", "q3", "q3_sample_plan", "x = np.array(x_T, dtype=float)", "x = x_T"),
    # TODO 4: the guided step
    ("q4_wrong_sign", "q4", "q4_guided_step", _GUIDE, "return noisy - scale * var * return_grad(mean)"),
    ("q4_gradient_at_x_t", "q4", "q4_guided_step", _GUIDE,
     "return noisy + scale * var * return_grad(np.asarray(x_t, dtype=float))"),
    ("q4_gradient_at_the_noisy_sample", "q4", "q4_guided_step", _GUIDE, "return noisy + scale * var * return_grad(noisy)"),
    ("q4_no_variance", "q4", "q4_guided_step", _GUIDE, "return noisy + scale * return_grad(mean)"),
    ("q4_std_not_variance", "q4", "q4_guided_step", _GUIDE, "return noisy + scale * np.sqrt(var) * return_grad(mean)"),
    # the questions
    ("q6_wrong_letter", "q6", "q6_answer", 'answer_mechanism = Q6.letter("manifold")',
     'answer_mechanism = Q6.letter("penalty")'),
    ("q7_wrong_letter", "q7", "q7_answer", 'answer_strong_guide = Q7.letter("optimiser")',
     'answer_strong_guide = Q7.letter("noise")'),
]


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    return grade_mutants(LAB, MUTANTS, tmp_path_factory)


def test_every_graded_cell_is_a_column(graded):
    row = graded["reference"]
    assert set(cells(row)) == {"q1_visible", "q1_hidden", "q2_visible", "q2_hidden", "q3_visible", "q3_hidden",
                               "q4_visible", "q4_hidden", "q5_rates", "q6_check", "q7_check"}, row


def test_reference_scores_full_marks(graded):
    row = graded["reference"]
    assert row["status"] == "graded", row
    assert float(row["total"]) == float(row["max"]) == 16, row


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


@pytest.mark.parametrize("student", ["q6_wrong_letter", "q7_wrong_letter"])
def test_a_wrong_answer_to_a_question_loses_exactly_its_points(graded, student):
    assert_loses_exactly(graded, student, student.split("_")[0])


def test_the_rates_cell_catches_a_broken_sampler(graded):
    """A wrong reverse step or a sampler that does not inpaint after every step changes the
    measured plans: the rates cell's records differ from the reference's."""
    for student in ("q2_noise_coef_root", "q2_divides_by_alpha_bar", "q2_sigma_is_beta", "q3_inpaint_only_at_the_end",
                    "q3_inpaint_before_the_step", "q3_no_inpainting", "q3_steps_ascending"):
        assert cells(graded[student])["q5_rates"] == 0, (student, cells(graded[student]))


def test_hidden_checks_catch_what_visible_checks_miss(graded):
    """Every visible guided case has z = 0 (or no guide), where the noisy sample is the mean:
    a gradient taken at the noisy sample passes them; the hidden cases, with noise, do not."""
    got = cells(graded["q4_gradient_at_the_noisy_sample"])
    assert got["q4_visible"] > 0 and got["q4_hidden"] == 0, got
