"""The chapter 4 reference measures the lecture's leash table (too tight ~ imitation, a sweet
spot strictly inside the epsilon range, too loose -> OOD mass rises and the true return falls),
its building blocks behave as the lecture derives, and the epsilon-slider demo works."""
import contextlib
import io
import time

import numpy as np
import pytest

from conftest import load_reference
from labkit import constraints
from labkit.term import parse_term

LAB = "ch04_policy_constraints"
OTHER_TERMS = ("2026-fall", "2027-spring", "2027-fall", "2028-spring", "2031-fall")


@pytest.fixture(scope="module")
def ref():
    with contextlib.redirect_stdout(io.StringIO()):
        return load_reference(LAB)


def sweep(ref, problem, q_hat, epsilons):
    """True return, promised return, OOD mass and mean KL of the leashed policy at each epsilon."""
    rows = []
    for e in epsilons:
        pi = ref["leash_policy"](problem["pi_beta"], q_hat, e)
        rows.append((constraints.policy_return(pi, problem["q_true"]), constraints.policy_return(pi, q_hat),
                     constraints.ood_mass(pi, problem["pi_beta"]),
                     float(np.mean(ref["kl_divergence"](pi, problem["pi_beta"])))))
    return np.array(rows).T


def assert_leash_table(true, promised, ood, kl, epsilons, imitation, greedy_true):
    best = int(np.argmax(true))
    assert 0 < best < len(epsilons) - 1, f"best true return at the edge of the sweep (epsilon {epsilons[best]})"
    assert true[0] == pytest.approx(imitation, abs=1e-9), "epsilon = 0 is imitation exactly"
    assert true[1] - imitation < 0.25 * (true[best] - imitation), "a very tight leash stays near imitation"
    assert true[best] > imitation + 0.3, "the sweet spot clearly beats imitation"
    assert np.all(np.diff(ood) > 0), f"OOD mass should rise with epsilon: {np.round(ood, 4)}"
    assert ood[best] < 0.1 and ood[-1] > 0.99, "in support at the sweet spot, all OOD at the loose end"
    assert np.all(np.diff(promised) >= -1e-9), "the Q estimate always thinks a looser leash is better"
    assert np.all(np.diff(true[best:]) < 0), "past the sweet spot the true return only falls"
    assert true[-1] < imitation and true[-1] == pytest.approx(greedy_true, abs=1e-3), (
        "a leash long enough for anything is the greedy policy's collapse")
    assert np.all(kl <= np.asarray(epsilons) + 1e-9), "every leashed policy keeps its leash"


def test_the_learned_q_is_accurate_in_support_and_optimistic_off_support(ref):
    pb, err = ref["pi_beta"], ref["q_hat"] - ref["q_true"]
    assert np.allclose(pb.sum(axis=1), 1.0) and (pb > 0).all()
    assert np.all(err[pb < constraints.SUPPORT_THRESHOLD] > 0.5), "off-support the learned Q is too high"
    assert np.abs(err[pb >= 0.05]).max() < 0.5, "where the log is dense it is close to the truth"
    greedy = constraints.greedy_policy(ref["q_hat"])
    assert constraints.ood_mass(greedy, pb) == 1.0, "the greedy policy chases an OOD fantasy in every state"
    assert constraints.policy_return(greedy, ref["q_true"]) < ref["imitation_return"] - 1.0


def test_the_leash_table_as_the_lecture_states_it(ref):
    assert_leash_table(ref["leash_true"], ref["leash_promised"], ref["leash_ood"], ref["leash_kl"],
                       ref["EPSILONS"], ref["imitation_return"], ref["greedy_true"])
    print("\n".join(f"eps {e:5g}: true {t:6.2f} promised {p:5.2f} OOD {o:6.1%}" for e, t, p, o in
                    zip(ref["EPSILONS"], ref["leash_true"], ref["leash_promised"], ref["leash_ood"])))


@pytest.mark.parametrize("term", OTHER_TERMS)
def test_the_leash_table_holds_in_other_terms(ref, term):
    t = parse_term(term)
    problem = constraints.make_problem(t)
    assert not np.allclose(problem["q_true"], ref["q_true"]), "another term, other numbers"
    q_hat, _ = constraints.fit_q(problem, constraints.sample_log(problem, term=t))
    eps = ref["EPSILONS"]
    true, promised, ood, kl = sweep(ref, problem, q_hat, eps)
    assert_leash_table(true, promised, ood, kl, eps, constraints.policy_return(problem["pi_beta"], problem["q_true"]),
                       constraints.policy_return(constraints.greedy_policy(q_hat), problem["q_true"]))


def test_kl_divergence_rule_for_zeros_and_its_order(ref):
    kl = ref["kl_divergence"]
    p, q = np.array([0.7, 0.2, 0.1]), np.array([0.2, 0.3, 0.5])
    assert kl(p, q) == pytest.approx(np.sum(p * np.log(p / q))) and kl(p, q) != pytest.approx(kl(q, p))
    with np.errstate(over="raise", invalid="raise"):                        # no warning, no nan
        assert kl(np.array([1.0, 0.0]), np.array([0.5, 0.5])) == pytest.approx(np.log(2))
        assert np.isinf(kl(np.array([0.5, 0.5]), np.array([1.0, 0.0])))
        assert kl(np.array([0.5, 0.5, 0.0]), np.array([0.5, 0.5, 0.0])) == 0.0
    rows = kl(np.array([[0.5, 0.5], [1.0, 0.0]]), np.array([[1.0, 0.0], [0.5, 0.5]]))
    assert rows.shape == (2,) and np.isinf(rows[0]) and rows[1] == pytest.approx(np.log(2))


def test_kl_improvement_is_the_penalised_optimum(ref):
    tilt, kl = ref["kl_improvement"], ref["kl_divergence"]
    rng = np.random.default_rng(0)
    pb = rng.dirichlet(np.ones(6))
    pb[2] = 0.0
    pb /= pb.sum()
    q = rng.normal(size=6)
    for lam in (0.1, 1.0, 10.0):
        pi = tilt(pb, q, lam)
        assert pi.sum() == pytest.approx(1.0) and pi[2] == 0.0
        objective = lambda d: d @ q - lam * kl(d, pb)
        for _ in range(200):                               # no distribution does better
            other = rng.dirichlet(np.ones(6)) * (pb > 0)
            assert objective(pi) >= objective(other / other.sum()) - 1e-12
    np.testing.assert_allclose(tilt(pb, q, np.inf), pb)
    np.testing.assert_allclose(tilt(pb, q, 1e-4), np.eye(6)[np.argmax(np.where(pb > 0, q, -np.inf))], atol=1e-12)
    with np.errstate(over="raise", invalid="raise"):
        assert np.isfinite(tilt(np.array([0.5, 0.5]), np.array([1e4, 0.0]), 1e-6)).all()


def test_lambda_for_epsilon_keeps_the_bound_and_is_the_smallest(ref):
    lam_for, tilt, kl = ref["lambda_for_epsilon"], ref["kl_improvement"], ref["kl_divergence"]
    rng = np.random.default_rng(1)
    for _ in range(20):
        pb, q = rng.dirichlet(np.ones(7)), rng.normal(0, 1.5, 7)
        eps = float(rng.uniform(0.01, 0.9) * kl(tilt(pb, q, 1e-3), pb))   # a binding leash
        lam = lam_for(pb, q, eps)
        assert kl(tilt(pb, q, lam), pb) <= eps, "the answer keeps the leash"
        assert kl(tilt(pb, q, lam * np.exp(-2e-6)), pb) > eps, "and no smaller lambda (up to tol) does"
    pb, q = np.array([0.5, 0.5]), np.array([0.0, 1.0])
    lams = [lam_for(pb, q, e) for e in (0.0, 1e-3, 0.01, 0.1, 0.5, 1.0)]
    assert np.isinf(lams[0]) and all(a > b for a, b in zip(lams[1:], lams[2:-1])) and lams[-1] == 1e-3


def test_bcq_sweeps_from_the_mode_through_the_support_to_the_fantasy(ref):
    rows = {t: (true, ood) for t, _, true, ood in ref["bcq_rows"]}
    assert rows[0.0] == (pytest.approx(ref["greedy_true"]), 1.0), "threshold 0: no filter, plain greedy"
    assert rows[0.1][1] == 0.0 and rows[0.1][0] > ref["leash_true"].max(), (
        "a ratio filter that keeps the hump and drops the glitches earns more than any KL leash here")
    insup = np.where(ref["pi_beta"] >= 0.05, ref["q_true"], -np.inf).max(axis=1).mean()
    assert rows[0.1][0] == pytest.approx(insup, abs=0.05), "close to the best in-support action everywhere"
    assert rows[1.0][1] == 0.0 and rows[1.0][0] < rows[0.1][0]


def test_the_greedy_policy_needs_a_leash_of_minus_log_pi_beta(ref):
    a = np.argmax(ref["q_hat"][0])
    assert ref["answer_greedy_kl"] == pytest.approx(-np.log(ref["pi_beta"][0, a]))
    assert ref["answer_greedy_kl"] > ref["EPSILONS"][int(np.argmax(ref["leash_true"]))]


def test_the_question_answer_follows_the_term(ref):
    q = ref["Q_CONSTRAINT"]
    assert ref["answer_constraint"] == q.letter("restrict") and sorted(q.keys) == sorted(q.options)


def _optimal_in_data(mdp, in_data, gamma, iters=2000):
    """The optimal values of the logged sub-MDP (only logged pairs, true rewards), by value
    iteration to convergence: what a sealed backup must converge to on a deterministic log."""
    q = np.zeros(in_data.shape)
    for _ in range(iters):
        v = np.where(in_data, q, -np.inf).max(axis=1)
        v[constraints.GOAL] = 0.0
        q = mdp["reward"] + gamma * np.where(mdp["next_state"] == constraints.GOAL, 0.0, v[mdp["next_state"]])
    return np.where(in_data, q, 0.0)


def _backups(ref, term=None):
    mdp = constraints.make_mdp(term)
    data = constraints.sample_mdp_log(mdp, term=term)
    in_data = np.zeros_like(mdp["logged"])
    in_data[data["observations"], data["actions"]] = True
    support = in_data.copy()
    support[constraints.GOAL] = True
    naive = constraints.run_fqi(data, ref["constrained_target"], np.ones_like(in_data))
    cons = constraints.run_fqi(data, ref["constrained_target"], support)
    return mdp, data, in_data, support, naive, cons


def test_the_naive_backup_spirals_and_the_constrained_one_converges_to_the_data(ref):
    bound = 1.0 / (1.0 - constraints.MDP_GAMMA)
    naive, cons = ref["naive_curve"], ref["constrained_curve"]
    assert np.all(np.diff(naive[2:]) > 0) and naive[10] > bound and naive[-1] > 100 * bound
    # the spiral's rate: each iteration multiplies the error by about gamma * (1 + EXTRA_OPTIMISM)
    rate = naive[-1] / naive[-2]
    assert rate == pytest.approx(constraints.MDP_GAMMA * (1 + constraints.EXTRA_OPTIMISM), rel=0.02), rate
    assert np.all(cons <= bound)
    mdp, data, in_data, support, _, q = _backups(ref)
    np.testing.assert_array_equal(in_data, ref["in_data"])
    want = _optimal_in_data(mdp, in_data, constraints.MDP_GAMMA)
    assert np.abs(np.where(in_data, q[-1] - want, 0.0)).max() < constraints.MDP_GAMMA ** 40 * bound
    assert ref["naive_true"] < 0 < ref["constrained_true"]
    assert ref["constrained_q"][-1][0, ref["constrained_policy"][0]] == pytest.approx(ref["constrained_true"], abs=0.1)
    # the naive greedy policy takes a move the log never made in a narrow cell
    narrow = np.flatnonzero(mdp["narrow"])
    assert not in_data[narrow, ref["naive_policy"][narrow]].all()
    print("\n".join(f"iteration {k:2d}: naive {naive[k]:9.2f}  constrained {cons[k]:5.2f}" for k in (1, 5, 10, 20, 40)))
    print(f"from cell 0: naive earns {ref['naive_true']:.2f}, constrained {ref['constrained_true']:.2f}")


@pytest.mark.parametrize("term", OTHER_TERMS)
def test_the_backups_in_other_terms(ref, term):
    t = parse_term(term)
    mdp, data, in_data, support, naive, cons = _backups(ref, t)
    assert not np.array_equal(mdp["reward"], constraints.make_mdp()["reward"]), "another term, other numbers"
    bound = 1.0 / (1.0 - constraints.MDP_GAMMA)
    curve = lambda qs: np.where(in_data, qs, -np.inf).max(axis=(1, 2))
    assert curve(naive)[-1] > 100 * bound and np.all(np.diff(curve(naive)[2:]) > 0)
    assert np.all(curve(cons) <= bound)
    want = _optimal_in_data(mdp, in_data, constraints.MDP_GAMMA)
    assert np.abs(np.where(in_data, cons[-1] - want, 0.0)).max() < 0.2


def _mixed(ref, problem, q_hat):
    pb, qt = problem["pi_beta"], problem["q_true"]
    per_state = np.array([np.sum(ref["leash_policy"](pb, q_hat, e) * qt, axis=1) for e in ref["EPSILONS"]])
    rule_eps = np.maximum(0.0, np.log(problem["n"] / ref["M_COUNT"]))
    rule = np.concatenate([ref["leash_policy"](pb[s:s + 1], q_hat[s:s + 1], rule_eps[s]) for s in range(len(pb))])
    return per_state, constraints.policy_return(rule, qt)


def assert_one_leash_is_crude(per_state, rule_true, broad, epsilons, imitation):
    glob = per_state.mean(axis=1)
    g = epsilons[int(np.argmax(glob))]
    best = epsilons[np.argmax(per_state, axis=0)]
    assert best[broad].min() > best[~broad].max(), f"broad states want a longer leash: {best}"
    assert best[broad].min() > g > np.sort(best[~broad])[-2], (g, best)
    assert rule_true > glob.max() + 0.05, "the per-state rule beats the best global epsilon"
    assert per_state.max(axis=0).mean() - rule_true < 0.1 and glob.max() > imitation


def test_one_global_epsilon_is_crude(ref):
    per_state, rule_true = _mixed(ref, ref["mixed"], ref["mixed_q"])
    np.testing.assert_allclose(per_state, ref["per_state_true"])
    assert rule_true == pytest.approx(ref["rule_true"])
    assert_one_leash_is_crude(per_state, rule_true, ref["mixed"]["broad"], ref["EPSILONS"], ref["mixed_imitation"])
    counts, problem, q_hat = ref["mixed_counts"], ref["mixed"], ref["mixed_q"]
    assert np.all(counts.sum(axis=1) == problem["n"])
    # the text's two kinds of state: a broad state's best action is rare but well logged, so Q
    # is right there; a step off a narrow state's hump is logged a handful of times or never
    broad, best = problem["broad"], np.argmax(problem["q_true"], axis=1)
    rows = np.arange(len(best))
    assert counts[rows, best][broad].min() >= 20 and problem["pi_beta"][rows, best][broad].max() < 0.1
    assert np.abs(q_hat - problem["q_true"])[rows, best][broad].max() < 0.2
    off = np.abs(problem["actions"][None, :] - problem["centres"][:, None]) > 0.3
    assert counts[~broad][off[~broad]].max() <= 10
    print(f"\nbest global epsilon {ref['EPSILONS'][ref['best_global']]:g}: {ref['global_true'].max():.3f}; "
          f"rule {ref['rule_true']:.3f}; oracle {per_state.max(axis=0).mean():.3f}; best per state "
          f"{ref['best_eps_per_state'].tolist()}")


@pytest.mark.parametrize("term", OTHER_TERMS[:3])
def test_one_global_epsilon_is_crude_in_other_terms(ref, term):
    from autograder.claims import choose_redraws, CLAIMS
    t, _ = choose_redraws(parse_term(term), [c for c in CLAIMS if "ch04-mixed" in c.salts])
    problem = constraints.make_mixed_problem(t)
    q_hat, _ = constraints.fit_q(problem, constraints.sample_mixed_log(problem, term=t))
    per_state, rule_true = _mixed(ref, problem, q_hat)
    assert_one_leash_is_crude(per_state, rule_true, problem["broad"], ref["EPSILONS"],
                              constraints.policy_return(problem["pi_beta"], problem["q_true"]))


@pytest.fixture(scope="module")
def demo(ref):
    return constraints.leash_demo(ref["problem"], ref["q_hat"], ref["leash_policy"], ref["kl_divergence"])


def test_demo_slider_redraws_the_policy_and_the_status(ref, demo):
    slider, chooser, image = demo.controls["epsilon"], demo.controls["state"], demo.children[1]
    assert slider.value == 0.0 and chooser.value == 0
    np.testing.assert_allclose(demo.state["policy"], ref["pi_beta"][0])
    assert "too tight" in demo.status.value and demo.state["regime"].startswith("too tight")
    seen, kls, oods = {image.value}, [], []
    for value in (0.1, 1.0, 3.16, 10.0):
        slider.value = value
        assert demo.state["epsilon"] == value and f"ε = {value:g}" in demo.status.value
        assert demo.state["kl"] <= value + 1e-9
        seen.add(image.value)
        kls.append(demo.state["kl"])
        oods.append(demo.state["ood"])
    assert len(seen) == 5, "each slider position draws a different figure"
    assert np.all(np.diff(oods) > 0) and "too loose" in demo.status.value
    np.testing.assert_allclose(demo.state["policy"], ref["leash_policies"][-1][0])
    slider.value = 1.0
    assert "sweet spot" in demo.status.value
    before = image.value
    chooser.value = 3
    assert image.value != before and demo.state["state"] == 3
    np.testing.assert_allclose(demo.state["policy"], ref["leash_policy"](ref["pi_beta"], ref["q_hat"], 1.0)[3])


def test_demo_every_move_is_fast(demo):
    slider, chooser = demo.controls["epsilon"], demo.controls["state"]
    times = []
    for s in (0, 2):
        chooser.value = s
        for _, value in slider.options[::3]:
            start = time.perf_counter()
            slider.value = value
            times.append(time.perf_counter() - start)
    print(f"slider moves: mean {np.mean(times) * 1e3:.1f} ms, max {np.max(times) * 1e3:.1f} ms")
    assert max(times) < 0.25


def test_demo_has_a_static_fallback(demo):
    bundle = demo._repr_mimebundle_()[0]
    assert "application/vnd.jupyter.widget-view+json" in bundle
    assert bundle["image/png"].startswith(b"\x89PNG")


def test_demo_renders_as_a_static_figure_without_a_kernel():
    """With no widget state saved (JupyterLab's default), nbconvert falls back to the PNG."""
    import nbformat
    from nbconvert import HTMLExporter

    from conftest import REPO, errors, execute

    nb, seconds = execute(REPO / "solutions" / LAB / f"{LAB}.ipynb", store_widget_state=False)
    print(f"solution notebook: {seconds:.1f} s")
    assert errors(nb) == []
    demo = next(c for c in nb.cells if c.id == "demo")
    bundle = demo.outputs[0]["data"]
    assert "application/vnd.jupyter.widget-view+json" in bundle and "image/png" in bundle
    html, _ = HTMLExporter().from_notebook_node(nbformat.from_dict({**nb, "cells": [demo]}))
    assert 'src="data:image/png;base64' in html, "the demo shows nothing without a kernel"
