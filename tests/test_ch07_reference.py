"""The chapter 7 reference reproduces the lecture's showcase: on a contextual bandit whose log
covers only some actions in each context, the support-constrained policy earns more true
reward than the unconstrained greedy policy, although the greedy policy's estimated value
is higher, on every log the notebook uses (and on every log of many other terms' worlds)."""
import numpy as np
import pytest

from conftest import load_reference
from autograder import claims
from labkit import showcase
from labkit.term import parse_term

LAB = "ch07_showcase"
TERMS = [f"{year}-{season}" for year in range(2027, 2037) for season in ("spring", "fall", "summer")]


@pytest.fixture(scope="module")
def ref():
    return load_reference(LAB)


def support_of(log, X, A):
    covered = np.zeros((X, A), dtype=bool)
    covered[log["observations"], log["actions"]] = True
    return covered


def test_the_lecture_assertion_holds_on_every_log_the_notebook_uses(ref):
    results, seeds, holds = ref["results"], ref["SEEDS"], ref["holds"]
    assert results.shape == (len(seeds), 2, 2) and len(seeds) >= 10
    assert holds.dtype == bool and holds.all(), results
    greedy_est, greedy_true, cons_est, cons_true = (results[:, i, j] for i, j in ((0, 0), (0, 1), (1, 0), (1, 1)))
    print(f"\nmargins over {len(seeds)} logs: estimate greedy - constrained >= {np.min(greedy_est - cons_est):.3f}; "
          f"truth constrained - greedy >= {np.min(cons_true - greedy_true):.3f}")
    assert np.all(greedy_est > cons_est) and np.all(cons_true > greedy_true)
    # Measured: the greedy estimate is far above its truth, the constrained one is honest.
    assert np.all(greedy_est - greedy_true > 1.0)
    assert np.all(np.abs(cons_est - cons_true) < 0.2)
    # Staying in the data still improves on the data: the constrained policy beats the doctors,
    # the greedy one falls far below them.
    world = ref["world"]
    assert np.all(cons_true > world.behaviour_value()) and np.all(greedy_true < world.behaviour_value())
    assert np.all(cons_true <= world.best_value() + 1e-12)


def test_the_ten_logs_differ(ref):
    """A log of 100 treatments is small enough that the logs differ: the promises move from log to
    log, and some log misses a group's top prescribed dose, so the constrained policy's true value
    is not the same on all ten (measured; the claim ch07_logs_differ keeps it true in every term)."""
    results = ref["results"]
    assert showcase.LOG_SIZE == 100
    print(f"\nover the ten logs: greedy true {results[:, 0, 1].min():.3f} .. {results[:, 0, 1].max():.3f}, "
          f"constrained true {results[:, 1, 1].min():.3f} .. {results[:, 1, 1].max():.3f}, "
          f"greedy promise {results[:, 0, 0].min():.3f} .. {results[:, 0, 0].max():.3f}")
    assert len(np.unique(results[:, 1, 1].round(9))) >= 2
    assert len(np.unique(results[:, 0, 0].round(9))) == len(results)     # every log's model differs
    assert claims.ch07_differ(results)


def test_the_greedy_policy_leaves_the_support_and_the_constrained_one_never_does(ref):
    world, log, q_hat = ref["world"], ref["log"], ref["q_hat"]
    covered = support_of(log, world.n_contexts, world.n_actions)
    greedy, constrained = ref["greedy"], ref["constrained"]
    rows = np.arange(world.n_contexts)
    assert covered[rows, constrained].all()
    left = ~covered[rows, greedy]
    assert left.sum() >= claims.CH07_MIN_TEMPTED, greedy
    # Where greedy leaves, the model promises more than the best logged action and the truth pays less.
    assert np.all(q_hat[rows, greedy][left] > q_hat[rows, constrained][left])
    assert np.all(world.true_reward[rows, greedy][left] < world.true_reward[rows, constrained][left])
    # Where it stays, the two policies agree.
    assert np.array_equal(greedy[~left], constrained[~left])
    # The constrained picks are all doses below the group's safety limit.
    assert np.all(showcase.DOSES[constrained] < world.limits)


def test_the_model_is_right_under_the_data_and_a_fantasy_past_the_limit(ref):
    world, log, q_hat = ref["world"], ref["log"], ref["q_hat"]
    covered = support_of(log, world.n_contexts, world.n_actions)
    err = q_hat - world.true_reward
    print(f"\nmax |model - truth| on logged pairs {np.abs(err[covered]).max():.3f}; "
          f"past the limits the model overestimates by {err[showcase.DOSES[None, :] > world.limits[:, None] + 0.1].min():.2f} or more")
    per_decision = np.abs(err[log["observations"], log["actions"]])          # weighted as the log is
    print(f"mean |model - truth| over the logged decisions {per_decision.mean():.3f}")
    # measured on the lecture term's log of 100: max 0.309 (a pair logged a few times), mean 0.058
    # (it was 0.3 and 0.1 with logs of 300, where every logged pair had more data)
    assert np.abs(err[covered]).max() < 0.35 and per_decision.mean() < 0.1
    past = showcase.DOSES[None, :] > world.limits[:, None] + 0.1
    assert np.all(err[past] > 1.0)


def test_the_numeric_answer_is_the_gain_over_the_doctors(ref):
    assert ref["answer_gain_over_doctors"] == pytest.approx(ref["results"][0, 1, 1] - ref["world"].behaviour_value())
    assert ref["answer_gain_over_doctors"] > 0
    assert ref["answer_showcase_question"] == ref["Q7"].letter("support")


def test_the_assertion_holds_on_every_log_in_other_terms_worlds(ref):
    """The world changes with the term; the notebook's ten logs satisfy the assertion in all of these."""
    compare = ref["compare_policies"]
    margins = []
    for name in TERMS:
        world = showcase.make_world(parse_term(name))
        for seed in ref["SEEDS"]:
            r = compare(world.collect_log(n=showcase.LOG_SIZE, seed=int(seed)), world.features,
                        world.true_reward, world.context_probs, showcase.RIDGE)
            assert r[0, 0] > r[1, 0] and r[1, 1] > r[0, 1], (name, seed, r)
            margins.append(r[1, 1] - r[0, 1])
    print(f"\n{len(TERMS)} terms x {len(ref['SEEDS'])} logs: smallest true-reward margin {min(margins):.3f}")


def test_the_world_differs_between_terms_and_is_deterministic():
    lecture, again = showcase.make_world(), showcase.make_world(parse_term("lecture"))
    assert np.array_equal(lecture.true_reward, again.true_reward)
    other = showcase.make_world(parse_term("2027-spring"))
    assert not np.allclose(lecture.true_reward, other.true_reward)
    a, b = lecture.collect_log(seed=3), lecture.collect_log(seed=3)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(lecture.collect_log(seed=4)["actions"], a["actions"])
    assert not np.array_equal(other.collect_log(seed=3)["actions"], a["actions"])


@pytest.mark.parametrize("term", ["lecture", "2027-spring", "2031-fall"])
def test_the_log_only_covers_doses_below_each_groups_limit(term):
    world = showcase.make_world(parse_term(term))
    X, A = world.n_contexts, world.n_actions
    assert world.true_reward.shape == world.behaviour.shape == (X, A) == (showcase.N_CONTEXTS, showcase.N_DOSES)
    np.testing.assert_allclose(world.behaviour.sum(axis=1), 1.0)
    assert world.context_probs.sum() == pytest.approx(1.0) and world.context_probs.min() > 0.4 / X - 1e-12
    log = world.collect_log(n=20_000, seed=1)
    assert set(log) >= {"observations", "actions", "rewards", "next_observations", "terminals", "timeouts",
                        "action_probs"}
    assert log["observations"].dtype == log["actions"].dtype == np.int64 and log["terminals"].all()
    assert np.array_equal(support_of(log, X, A), world.behaviour > 0), "the log covers exactly pi_beta's support"
    np.testing.assert_allclose(log["action_probs"], world.behaviour[log["observations"], log["actions"]])
    np.testing.assert_allclose(np.bincount(log["observations"], minlength=X) / 20_000, world.context_probs, atol=0.01)
    noise = log["rewards"] - world.true_reward[log["observations"], log["actions"]]
    assert abs(noise.mean()) < 0.01 and noise.std() == pytest.approx(showcase.NOISE_STD, rel=0.05)
    for x in range(X):
        doses = showcase.DOSES[world.behaviour[x] > 0]
        assert 3 <= doses.size <= 4 and np.allclose(np.diff(doses), showcase.STEP)
        assert doses.max() < world.limits[x] < doses.max() + showcase.STEP         # stops just below the limit
        assert doses.max() <= showcase.DOSES[-3] + 1e-12                           # the top two are never given
        logged_best = world.true_reward[x][world.behaviour[x] > 0].max()
        assert world.true_reward[x].max() == pytest.approx(logged_best)            # the best dose is logged
        assert np.all(world.true_reward[x, showcase.DOSES > doses.max() + 1e-9] < logged_best)
    assert claims.ch07_tempted_contexts(world).sum() >= claims.CH07_MIN_TEMPTED


def test_reference_functions_on_random_inputs(ref):
    greedy_policy, constrained_policy, policy_value = (ref[k] for k in ("greedy_policy", "constrained_policy",
                                                                        "policy_value"))
    rng = np.random.default_rng(7)
    for _ in range(50):
        X, A = rng.integers(1, 7), rng.integers(1, 9)
        q = rng.normal(size=(X, A)) - 5 * rng.random()
        obs = np.concatenate([np.arange(X), rng.integers(0, X, 10)])
        log = {"observations": obs, "actions": rng.integers(0, A, obs.size)}
        covered = support_of(log, X, A)
        g, c = greedy_policy(q), constrained_policy(q, log)
        assert covered[np.arange(X), c].all()
        assert np.all(q[np.arange(X), c] == np.where(covered, q, -np.inf).max(axis=1))
        assert np.all(q[np.arange(X), g] == q.max(axis=1)) and np.all(q[np.arange(X), g] >= q[np.arange(X), c])
        p = rng.dirichlet(np.ones(X))
        assert policy_value(g, q, p) >= policy_value(c, q, p) - 1e-12
        assert policy_value(c, q, p) == pytest.approx(float(sum(p[x] * q[x, c[x]] for x in range(X))))


def test_the_fit_is_ridge_regression(ref):
    fit = ref["fit_value_model"]
    world = showcase.make_world()
    log = world.collect_log(seed=5)
    for ridge in (0.0, 0.01, 10.0):
        q = fit(log, world.features, world.n_contexts, world.n_actions, ridge)
        phi = world.features(log["observations"], log["actions"])
        w = np.linalg.lstsq(np.vstack([phi, np.sqrt(ridge) * np.eye(6)]),
                            np.concatenate([log["rewards"], np.zeros(6)]), rcond=None)[0]
        c, a = np.meshgrid(np.arange(world.n_contexts), np.arange(world.n_actions), indexing="ij")
        np.testing.assert_allclose(q, world.features(c, a) @ w, rtol=1e-8, atol=1e-10)


def test_the_question_options_follow_the_term(ref):
    from labkit.term import Choices
    options = ref["Q7"].options
    letters = {Choices("ch07-q7", options, parse_term(t)).letter("support") for t in ["lecture"] + TERMS[:12]}
    assert len(letters) > 1, "the right answer's letter should move between terms"
