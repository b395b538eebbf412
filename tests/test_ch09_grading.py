"""Grading ch09 with nbgrader: the reference scores full marks, the blank lab 0, and every
plausible wrong answer loses its TODO's hidden points (and perhaps the benchmark cell built
on it), nothing of independent TODOs; each quiz entry is graded on its own.

All submissions are graded in one `grade_lab` run, the way a TA would.
"""

import pytest

from conftest import assert_loses_exactly, assert_loses_its_todo_only, cells, grade_mutants

LAB = "ch09_capstone"

# TODO -> the graded cells whose values come from it: the benchmark (q6) runs q1 to q5.
DOWNSTREAM = {"q1": {"q6"}, "q2": {"q6"}, "q3": {"q6"}, "q4": {"q6"}, "q5": {"q6"}, "q7": set(),
              "qnaive": set(), "qbc": set(), "qpc": set(), "qcql": set(), "qiql": set(), "qdiffuser": set()}

_SCORE = "return 100.0 * (np.asarray(returns, dtype=float) - float(r_random)) / gap"
_GAP = "gap = float(r_expert) - float(r_random)"
_RESET = "obs, _ = env.reset(seed=int(seed)) if episode == 0 else env.reset()"
_DONE = "done = terminated or truncated"
_LOOP = ("        done = False\n"
         "        while not done:\n"
         "            obs, reward, terminated, truncated, _ = env.step(policy(obs))\n"
         "            returns[episode] += float(reward)\n"
         "            done = terminated or truncated")
_TABLE = "return per_seed.mean(axis=1), per_seed.std(axis=1)"
_PER_SEED = "per_seed = np.asarray(scores, dtype=float).mean(axis=2)"
_PENALTY = "return alpha * (soft_max - data_value).mean()"
_LSE = "soft_max = torch.logsumexp(q_values, dim=1)"
_ADV = "advantage = q[obs, np.asarray(actions, dtype=int)] - np.asarray(v, dtype=float)[obs]"
_W = "return np.minimum(np.exp(beta * advantage), w_max)"
_PI = "return np.where(total > 0, mass / np.where(total > 0, total, 1.0), 1.0 / n_actions)"

# (student id, TODO, cell grade_id, text in the reference, the wrong version); a mutant that
# changes two places gives tuples of texts and wrong versions.
MUTANTS = [
    ("q1_no_random_baseline", "q1", "q1_normalised_score", _SCORE,
     "return 100.0 * np.asarray(returns, dtype=float) / float(r_expert)"),
    ("q1_no_random_offset", "q1", "q1_normalised_score", _SCORE,
     "return 100.0 * np.asarray(returns, dtype=float) / gap"),
    ("q1_expert_and_random_swapped", "q1", "q1_normalised_score", (_GAP, _SCORE),
     ("gap = float(r_random) - float(r_expert)",
      "return 100.0 * (np.asarray(returns, dtype=float) - float(r_expert)) / gap")),
    ("q1_clipped", "q1", "q1_normalised_score", _SCORE, "return np.clip(100.0 * (np.asarray(returns, dtype=float) "
     "- float(r_random)) / gap, 0.0, 100.0)"),
    ("q1_absolute_gap", "q1", "q1_normalised_score", _GAP, "gap = abs(float(r_expert) - float(r_random))"),
    ("q1_fraction_not_percent", "q1", "q1_normalised_score", _SCORE,
     "return (np.asarray(returns, dtype=float) - float(r_random)) / gap"),
    ("q2_reuses_one_seed", "q2", "q2_evaluate", _RESET, "obs, _ = env.reset(seed=int(seed))"),
    ("q2_seeds_every_episode", "q2", "q2_evaluate", _RESET, "obs, _ = env.reset(seed=int(seed) + episode)"),
    ("q2_never_seeds", "q2", "q2_evaluate", _RESET, "obs, _ = env.reset()"),
    ("q2_ignores_truncation", "q2", "q2_evaluate", _DONE, "done = terminated"),
    ("q2_ignores_termination", "q2", "q2_evaluate", _DONE, "done = truncated"),
    ("q2_own_step_budget", "q2", "q2_evaluate", _LOOP,
     "        for _t in range(env.unwrapped.max_steps):\n"
     "            obs, reward, terminated, truncated, _ = env.step(policy(obs))\n"
     "            returns[episode] += float(reward)\n"
     "            if terminated:\n"
     "                break"),
    ("q2_discounted", "q2", "q2_evaluate", _LOOP,
     "        done, t = False, 0\n"
     "        while not done:\n"
     "            obs, reward, terminated, truncated, _ = env.step(policy(obs))\n"
     "            returns[episode] += 0.99 ** t * float(reward)\n"
     "            done, t = terminated or truncated, t + 1"),
    ("q3_std_over_all_episodes", "q3", "q3_results_table", _TABLE,
     "return per_seed.mean(axis=1), np.asarray(scores, dtype=float).reshape(len(per_seed), -1).std(axis=1)"),
    ("q3_std_over_episodes", "q3", "q3_results_table", _TABLE,
     "return per_seed.mean(axis=1), np.asarray(scores, dtype=float).std(axis=2).mean(axis=1)"),
    ("q3_sample_std", "q3", "q3_results_table", _TABLE, "return per_seed.mean(axis=1), per_seed.std(axis=1, ddof=1)"),
    ("qpc_wrong_catch", "qpc", "quiz_answer", 'CATCH.letter("leash")', 'CATCH.letter("no_stitch")'),
    ("qcql_wrong_leak", "qcql", "quiz_answer", 'LEAK.letter("pushdown")', 'LEAK.letter("constraint")'),
    # TODO 4, the CQL(H) regulariser re-entered
    ("q4_wrong_sign", "q4", "q4_cql_penalty", _PENALTY, "return alpha * (data_value - soft_max).mean()"),
    ("q4_max_not_logsumexp", "q4", "q4_cql_penalty", _LSE, "soft_max = q_values.max(dim=1).values"),
    ("q4_penalises_the_data_action", "q4", "q4_cql_penalty", _PENALTY,
     "return alpha * (soft_max + data_value).mean()"),
    ("q4_no_data_term", "q4", "q4_cql_penalty", _PENALTY, "return alpha * soft_max.mean()"),
    ("q4_sum_not_mean", "q4", "q4_cql_penalty", _PENALTY, "return alpha * (soft_max - data_value).sum()"),
    ("q4_logsumexp_over_the_batch", "q4", "q4_cql_penalty", _LSE, "soft_max = torch.logsumexp(q_values, dim=0).mean()"),
    ("q4_naive_logsumexp", "q4", "q4_cql_penalty", _LSE, "soft_max = torch.log(torch.exp(q_values).sum(dim=1))"),
    # TODO 5, AWR re-entered
    ("q5_no_exponent", "q5", "q5_awr", _W, "return np.minimum(beta * advantage, w_max)"),
    ("q5_weights_on_q", "q5", "q5_awr", _ADV, "advantage = q[obs, np.asarray(actions, dtype=int)]"),
    ("q5_advantage_sign_flipped", "q5", "q5_awr", _ADV,
     "advantage = np.asarray(v, dtype=float)[obs] - q[obs, np.asarray(actions, dtype=int)]"),
    ("q5_clips_before_exp", "q5", "q5_awr", _W, "return np.exp(np.minimum(beta * advantage, w_max))"),
    ("q5_no_clip", "q5", "q5_awr", _W, "return np.exp(beta * advantage)"),
    ("q5_normalised_over_all_states", "q5", "q5_awr", _PI,
     "return np.where(total > 0, mass / mass.sum(), 1.0 / n_actions)"),
    ("q5_unvisited_zero", "q5", "q5_awr", _PI, "return mass / np.where(total > 0, total, 1.0)"),
    ("q7_wrong_letter", "q7", "q7_answer", 'Q7.letter("calibrated")', 'Q7.letter("stronger_pushdown")'),
]


@pytest.fixture(scope="module")
def graded(tmp_path_factory):
    return grade_mutants(LAB, MUTANTS, tmp_path_factory)


def test_every_graded_cell_is_a_column(graded):
    row = graded["reference"]
    assert set(cells(row)) == {"qnaive_check", "qbc_check", "qpc_check", "qcql_check", "qiql_check",
                               "qdiffuser_check", "q1_visible", "q1_hidden", "q2_visible", "q2_hidden",
                               "q3_visible", "q3_hidden", "q4_visible", "q4_hidden", "q5_visible", "q5_hidden",
                               "q6_benchmark", "q7_check"}, row


def test_reference_scores_full_marks(graded):
    row = graded["reference"]
    assert row["status"] == "graded", row
    assert float(row["total"]) == float(row["max"]) == 25, row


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


# The quiz is graded per method, and the frontier question on its own.
@pytest.mark.parametrize("student", ["qpc_wrong_catch", "qcql_wrong_leak", "q7_wrong_letter"])
def test_a_wrong_quiz_entry_loses_exactly_its_point(graded, student):
    assert_loses_exactly(graded, student, student.split("_")[0])


# Mistakes the benchmark cannot see, so only their own hidden checks fail (measured on the
# lecture term: the same mean and std over the 5 seeds): a private step budget happens to match
# MazeEnv's own time limit; the maze's expert beats random, so |expert - random| is the gap
# there; the maze's values (-25 to -100) never overflow a naive exp; pushing the data action
# down with the others, or dropping the data term, still leaves every unlogged action below
# the logged ones on this log; V(s) is one number per state, so exp(beta Q) is exp(beta A)
# times a per-state constant that weighted cloning normalises away (up to the clip); clipping
# or not, and the rows of cells the log never acted in, change some rows of IQL's policy but,
# measured, not the returns of its episodes.
BENCHMARK_SURVIVORS = ("q2_own_step_budget", "q1_absolute_gap", "q4_naive_logsumexp",
                       "q4_penalises_the_data_action", "q4_no_data_term", "q5_weights_on_q",
                       "q5_clips_before_exp", "q5_no_clip", "q5_unvisited_zero")


def test_every_capstone_mistake_also_breaks_the_benchmark(graded):
    """The benchmark cell runs the five TODOs: a wrong one cannot reproduce the reference table,
    except the ones in BENCHMARK_SURVIVORS."""
    for student, todo, *_ in MUTANTS:
        if todo in ("q1", "q2", "q3", "q4", "q5") and student not in BENCHMARK_SURVIVORS:
            assert cells(graded[student])["q6_benchmark"] == 0, student


def test_hidden_checks_catch_what_visible_checks_miss(graded):
    """These wrong answers pass every visible check and lose only hidden points."""
    for student in ("q2_own_step_budget", "q1_absolute_gap"):
        got = cells(graded[student])
        todo = student.split("_")[0]
        assert got[f"{todo}_visible"] > 0 and got[f"{todo}_hidden"] == 0, (student, got)
