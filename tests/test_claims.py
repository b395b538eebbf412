"""Every lab's claims hold in every term: as the lecture term draws them, and in other terms
after `build --term` redraws what breaks them (autograder/claims.py)."""
import json
import subprocess

import numpy as np
import pytest

from autograder import claims
from labkit import bandit
from labkit.term import current, parse_term, term_int, with_redraws
from conftest import REPO, load_reference

LECTURE = parse_term("lecture")
CH00 = [c for c in claims.CLAIMS if c.lab == "ch00_runaway_bandit"]
UNTRAINED = [c for c in claims.CLAIMS if not c.trained]


def test_every_claim_holds_in_the_lecture_term_as_drawn():
    assert claims.choose_redraws(LECTURE) == (LECTURE, {})
    assert claims.failing(LECTURE) == []


def test_the_claims_see_the_world_the_lab_draws():
    """claims.py re-draws chapter 0's world with code of its own: it must be the lab's."""
    ref = load_reference("ch00_runaway_bandit")
    assert claims._ch00_seed(LECTURE) == ref["LOG_SEED"]
    env, log = claims._ch00_lab_log(ref["LOG_SEED"])
    assert np.array_equal(log["actions"], ref["log"]["actions"])
    naive, cons, q = claims._ch00_policies(env, log)
    assert (naive, cons) == (ref["naive_index"], ref["cons_index"])
    np.testing.assert_allclose(q, ref["q_hat"], rtol=1e-9, atol=1e-12)


def test_the_chapter2_4_6_claims_see_the_worlds_the_labs_draw():
    """claims.py solves chapters 2, 4 and 6 again with code of its own: on the lecture term
    its numbers must be the reference notebooks' (the visible checks the claims stand for)."""
    term = current()
    ref = load_reference("ch02_ood_overestimation")
    naive, in_data = claims._ch02_runs(claims._ch02_seed(term))[0]
    np.testing.assert_allclose(naive, ref["naive_curve"], rtol=1e-8)
    np.testing.assert_allclose(in_data, ref["in_data_curve"], rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(claims._ch02_runs(claims._ch02_seed(term))[:, 0, -1], ref["finals"][:, 0], rtol=1e-8)
    share, lead = claims._ch02_greedy(claims._ch02_seed(term))          # cell "fqi_greedy"
    np.testing.assert_array_equal(share, ref["ood_share"])
    np.testing.assert_allclose(lead, ref["ood_lead"], rtol=1e-8)
    ref = load_reference("ch04_policy_constraints")
    world = claims.ch04_world(term)
    np.testing.assert_allclose(world["q_hat"], ref["q_hat"], rtol=1e-12)
    np.testing.assert_allclose(world["true"], ref["leash_true"], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(world["ood"], ref["leash_ood"], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(world["bcq_true"], ref["bcq_true"], rtol=1e-12)
    assert list(claims.CH04_BCQ) == list(ref["BCQ_THRESHOLDS"]) and np.array_equal(claims.CH04_EPSILONS, ref["EPSILONS"])
    mdp = claims.ch04_mdp_world(term)                   # section 8: the corridor's two backups
    np.testing.assert_array_equal(mdp["in_data"], ref["in_data"])
    np.testing.assert_allclose(mdp["naive"]["curve"], ref["naive_curve"], rtol=1e-12)
    np.testing.assert_allclose(mdp["constrained"]["curve"], ref["constrained_curve"], rtol=1e-12)
    np.testing.assert_array_equal(mdp["naive"]["policy"], ref["naive_policy"])
    np.testing.assert_array_equal(mdp["constrained"]["policy"], ref["constrained_policy"])
    assert (mdp["naive"]["true"], mdp["constrained"]["true"]) == pytest.approx((ref["naive_true"], ref["constrained_true"]))
    mixed = claims.ch04_mixed_world(term)               # section 9: one leash for every state
    assert claims.CH04_M_COUNT == ref["M_COUNT"]
    np.testing.assert_allclose(mixed["per_state"], ref["per_state_true"], rtol=1e-6, atol=1e-9)
    assert mixed["best_global"] == ref["best_global"] and mixed["rule"] == pytest.approx(ref["rule_true"], rel=1e-6)
    np.testing.assert_array_equal(mixed["best_eps"], ref["best_eps_per_state"])
    ref = load_reference("ch06_iql")
    for mine, theirs in zip(claims.ch06_property_samples(term), ref["property_samples"].values()):
        np.testing.assert_array_equal(mine, theirs)
    curves = [claims.ch06_expectiles(x, ref["PROPERTY_TAUS"]) for x in ref["property_samples"].values()]
    np.testing.assert_allclose(curves, ref["property_curves"], rtol=1e-9, atol=1e-12)
    # the dock grid's ten logs: claims.py's IQL and cloning reach the goal where the lab's do
    assert list(claims._ch06_grid_seeds(term)) == list(ref["GRID_SEEDS"])
    taus = ref["GRID_TAUS"]
    bc, iql = claims.ch06_grid_success(term, taus)
    np.testing.assert_array_equal(bc, ref["bc_success"])
    np.testing.assert_array_equal(iql, ref["iql_success"])
    # the instrument's log (GRID_SEEDS[0]) is the lab's, and its facts are the visible check's
    log = claims._ch06_log(ref["GRID_SEEDS"][0])["data"]
    for key in ("observations", "actions", "next_observations", "terminals", "timeouts"):
        np.testing.assert_array_equal(log[key], ref["grid_data"][key])
    assert claims.ch06_instrument_log(term) == bool(ref["max_outside"] > 0 and np.all(ref["v_leak"][ref["starts"]] > 1))
    # the coin-flip log: claims.py's closed forms are the lab's measured values
    world = claims.ch06_lucky_world(term)
    assert world["share"] == ref["n_lucky"] / ref["n_gambles"] and tuple(world["taus"]) == ref["LUCKY_TAUS"]
    np.testing.assert_allclose(ref["one_network_q"], np.c_[np.full(5, world["safe"]), world["one_network"]], rtol=1e-9)
    np.testing.assert_allclose(ref["iql_start_q"], np.c_[np.full(5, world["safe"]), np.full(5, world["iql"])],
                               rtol=1e-9)
    assert claims.ch06_lucky_trap(term) == bool(
        ref["one_network_q"][0, 0] > ref["one_network_q"][0, 1] and ref["one_network_q"][-1, 1] > ref["one_network_q"][-1, 0]
        and np.all(ref["iql_picks"] == ref["iql"].SAFE))
    ref = load_reference("ch07_showcase")
    np.testing.assert_allclose(claims.ch07_results(term), ref["results"], rtol=1e-12, atol=1e-12)
    assert claims.ch07_promises_and_doctors(ref["results"], ref["world"].behaviour_value())
    assert claims.ch07_differ(ref["results"])


def test_the_chapter1_3_5_claims_see_the_worlds_the_labs_draw():
    """claims.py solves chapters 1, 3 and 5 again with code of its own: on the lecture term
    its worlds and numbers must be the reference notebooks' (ch05's runs its torch CQL sweep:
    the slowest reference here)."""
    from labkit import cql
    term = current()
    ref = load_reference("ch01_stitching")
    assert claims._ch01_seed(term) == ref["GRID_SEED"] and len(ref["GRID_SEEDS"]) == claims.CH01_LOGS
    assert (claims.CH01_ITERS, claims.CH01_STEPS, claims.CH01_GAMMA) == (ref["GRID_ITERS"], ref["GRID_STEPS"], ref["GAMMA"])
    bc, rl = claims.ch01_success(term)
    np.testing.assert_array_equal(bc, ref["bc_success"])
    np.testing.assert_array_equal(rl, ref["rl_success"])
    ref = load_reference("ch03_support")
    assert claims._ch03_seed(term) == ref["LOG_SEED"]
    assert np.array_equal(claims.CH03_SIZES, ref["SIZES"]) and claims.CH03_REPEATS == ref["N_REPEATS"]
    more = claims.ch03_more_data(term)
    for key in ("narrow_gap", "wide_gap", "narrow_picks", "wide_picks"):
        np.testing.assert_allclose(more[key], ref[key], rtol=1e-8, atol=1e-9, err_msg=key)
    np.testing.assert_allclose(claims.ch03_promise_spread(term), ref["promise_spread"], rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(claims.ch03_endless_gap(), ref["endless_gap"], rtol=1e-8)
    assert claims.ch03_gap_settles(term) == claims.ch03_settles(ref["narrow_gap"], ref["promise_spread"],
                                                                ref["endless_gap"])
    world = claims.ch03_world(term)
    np.testing.assert_allclose(world["pi_beta"], ref["pi_beta_hat"], rtol=1e-12)
    np.testing.assert_array_equal(world["support"], ref["support_bins"])
    assert list(world["shift"]) == list(ref["shift_table"])
    np.testing.assert_allclose(list(world["shift"].values()), list(ref["shift_table"].values()), rtol=1e-9)
    ref = load_reference("ch05_cql")
    seeds = claims._ch05_seeds(term)
    for (s, g), log, guess in zip(seeds, ref["logs"], ref["guesses"]):
        mine = cql.gridworld_dataset(seed=s)   # the log claims.ch05_world draws for this seed
        assert mine.keys() == log.keys() and all(np.array_equal(mine[k], log[k]) and mine[k].dtype == log[k].dtype
                                                  for k in log)
        np.testing.assert_array_equal(cql.initial_guesses(seed=g), guess)
    assert np.array_equal(claims.CH05_ALPHAS, ref["ALPHAS"]) and claims.CH05_ALPHA_CQL == ref["ALPHA_CQL"]
    assert (claims.CH05_LOGS, claims.CH05_ITERS, claims.CH05_INNER, claims.CH05_LR_SCALE) == (
        ref["N_LOGS"], ref["N_ITERS"], ref["INNER_STEPS"], ref["LR_SCALE"])
    world = claims.ch05_world(term)
    np.testing.assert_allclose(world["sweep_q"], ref["sweep_q"], rtol=1e-9, atol=1e-10)
    np.testing.assert_array_equal(world["sweep_returns"], ref["sweep_returns"])
    np.testing.assert_array_equal(world["naive_returns"], ref["naive_returns"])
    np.testing.assert_array_equal(world["bc_returns"], ref["bc_returns"])
    for key in ("naive", "cql"):
        np.testing.assert_allclose(world["pessimism"][key], ref["pessimism"][key], rtol=1e-9, err_msg=key)
    np.testing.assert_array_equal(world["pessimism"]["cql_clamped"], ref["pessimism"]["cql_clamped"])


def test_the_chapter9_claims_see_the_world_the_lab_draws():
    """claims.py replays chapter 9's benchmark, its beliefs cell and its demo with its own
    evaluate, normalised score and results table: on the lecture term its numbers must be the
    reference notebook's (the visible check q6_benchmark and the text the claims stand for)."""
    from labkit import capstone
    term = current()
    ref = load_reference("ch09_capstone")
    data_seed, first = claims._ch09_seeds(term)
    assert first == ref["SEED"]
    data = claims._ch09_data(data_seed)
    assert set(data) == set(ref["data"]) and all(np.array_equal(data[k], ref["data"][k]) for k in data)
    bench = claims._ch09_benchmark(data_seed, first)
    assert bench["names"] == ref["NAMES"]
    assert (bench["r_random"], bench["r_expert"]) == (ref["r_random"], ref["r_expert"])
    np.testing.assert_array_equal(bench["returns"], ref["returns"])
    np.testing.assert_allclose(bench["scores"], ref["scores"], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(bench["mean"], ref["score_mean"], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(bench["std"], ref["score_std"], rtol=1e-12, atol=1e-12)
    # cell "leash_sweep": the leash's and CQL's alpha's scores over the first 3 seeds
    sweeps = claims._ch09_sweeps(data_seed, first)
    assert (claims.CH09_LEASHES, claims.CH09_ALPHAS) == (ref["LEASHES"], ref["ALPHAS"])
    np.testing.assert_allclose(sweeps["leash"], ref["leash_scores"], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(sweeps["alpha"], ref["alpha_scores"], rtol=1e-12, atol=1e-12)
    # cell "beliefs" leaves its last method's (IQL's) numbers behind
    policy, q = ref["trained_full"][claims.CH09_IQL]
    believed, worth = claims._ch09_beliefs(data_seed, first)[claims.CH09_IQL]
    assert believed == q[capstone.START, int(policy[capstone.START].argmax())] and worth == ref["worth"]
    # the demo's episodes, as drive_demo records them with the notebook's evaluate
    for name, (policy, _) in ref["trained_full"].items():
        np.testing.assert_array_equal(claims._ch09_full(data_seed)[name][0], policy)
        recorder = capstone.PathRecorder(capstone.MazeEnv())
        ref["evaluate"](recorder, capstone.TablePolicy(policy, seed=0), claims.CH09_DEMO_EPISODES, claims.CH09_DEMO_SEED)
        assert claims.ch09_evaluate(policy, 0, claims.CH09_DEMO_EPISODES, claims.CH09_DEMO_SEED, paths=True)[1] \
            == recorder.paths, name


def test_the_chapter8_claims_see_the_world_the_lab_draws():
    """claims.py samples chapter 8's plans again with code of its own (and the term's trained
    denoiser): on the lecture term its plans' scores must be the reference notebook's."""
    term = current()
    ref = load_reference("ch08_diffuser")
    assert (claims.CH08_OPT, claims.CH08_PLANS, claims.CH08_GUIDED) == (ref["N_OPT"], ref["N_PLANS"], ref["N_GUIDED"])
    assert {"gentle guide": claims.CH08_GENTLE, "strong guide": claims.CH08_STRONG} == ref["GUIDES"]
    log = claims._ch08_log(claims._ch08_seed(term))
    np.testing.assert_allclose(log["plans"], ref["optimiser_plans"], rtol=1e-12)
    assert log["rates"] == ref["rates"]["optimiser"]
    world = claims.ch08_world(term)
    for key in ("reach", "free", "in_wall"):
        assert world["rates"][key] == pytest.approx(ref["rates"]["diffuser"][key], abs=1e-12)
        for scale, name in ((0.0, "no guide"), (claims.CH08_GENTLE, "gentle guide"), (claims.CH08_STRONG, "strong guide")):
            assert world["guide"][scale][key] == pytest.approx(ref["guide_rates"][name][key], abs=1e-12), (name, key)
    for scale, name in ((0.0, "no guide"), (claims.CH08_GENTLE, "gentle guide"), (claims.CH08_STRONG, "strong guide")):
        # the claims run the float32 network on all plans at once, the lab on one plan at a time
        assert world["return"][scale] == pytest.approx(ref["mean_return"][name], rel=1e-6), name


@pytest.fixture(scope="module")
def swept():
    return claims.sweep(20, train=False)


def test_on_twenty_terms_every_claim_holds_after_the_builds_redraws(swept):
    """Claims on a trained network are checked where it is built (no training here: see
    test_instructor's term build for a term trained in the suite)."""
    for claim, raw, fixed, checked in swept:
        print(f"{claim.lab} {raw:2d} -> {fixed:2d} / {checked}  {claim.text}")
        assert checked == 20 or claim.trained, f"{claim.lab}: '{claim.text}' was checked in {checked} of 20 terms"
        assert fixed == checked, f"{claim.lab}: '{claim.text}' fails in {checked - fixed} of {checked} terms even after redraws"


def test_the_redraw_is_needed_and_deterministic():
    """Some term's first draw breaks a chapter 0 claim (so the check can fail); its redraw
    is the same every time, holds every claim and is what the lab then reads."""
    broken = next(name for name in claims.sample_terms(50) if claims.failing(parse_term(name), CH00))
    term, redraws = claims.choose_redraws(parse_term(broken), UNTRAINED)
    assert redraws and claims.choose_redraws(parse_term(broken), UNTRAINED) == (term, redraws)
    assert claims.failing(term, UNTRAINED) == []
    assert term_int("ch00-log", 0, 0, 10_000, term) != term_int("ch00-log", 0, 0, 10_000, parse_term(broken))


def test_set_term_records_the_redraws_and_the_labs_read_them(tmp_path, monkeypatch):
    from autograder.terms import set_term
    broken = next(name for name in claims.sample_terms(50) if claims.failing(parse_term(name), UNTRAINED))
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    data = tmp_path / "data"
    lines = []
    from labkit import datasets   # this test is about term.json, not training
    monkeypatch.setattr(datasets, "TRAINED", {})
    monkeypatch.setattr(datasets, "ARTEFACTS", dict(datasets.GENERATORS))
    set_term(broken, data, log=lines.append)
    saved = json.loads((data / "term.json").read_text())
    assert saved["term"] == broken and saved["redraws"] == claims.choose_redraws(parse_term(broken), UNTRAINED)[1]
    assert any("redrawn" in line for line in lines), lines
    assert current(data) == claims.choose_redraws(parse_term(broken), UNTRAINED)[0]
    # a damaged redraw count is refused with the command that rebuilds it
    (data / "term.json").write_text(json.dumps({"term": broken, "redraws": {"ch00-log": "two"}}))
    with pytest.raises(ValueError, match="build --term"):
        current(data)


def test_the_chapter0_demo_picks_inside_the_data_in_every_sampled_term():
    for name in claims.sample_terms(20):
        term = claims.choose_redraws(parse_term(name), CH00)[0]   # ch00-log's redraw depends on ch00's claims only
        env, log = claims._ch00_lab_log(claims._ch00_seed(term))
        models = bandit.demo_models(env, log, fit=claims.ridge_fit)
        i = int(np.argmax(models["conservative"][-1]))
        logged = env.actions[log["actions"]]
        assert logged.min() <= env.actions[i] <= logged.max(), f"{name}: the conservative pick left the data"
        top = bandit.demo_ylim(models)[1]
        assert max(float(m.max()) for m in models["naive"]) <= top, f"{name}: the naive marker is off the axes"


def test_the_dock_grid_claims_fail_on_a_log_that_loved_the_goal(monkeypatch):
    """ch06's instrument and cloning claims are not true of any dock grid: with a logger that
    mostly went north (4 east-bound trajectories, 18 north-bound) both must fail."""
    import functools
    from labkit import iql
    monkeypatch.setattr(iql, "dock_grid_dataset", functools.partial(iql.dock_grid_dataset, n_east=4, n_north=18))
    for cache in (claims._ch06_log, claims._ch06_run):
        cache.cache_clear()
    try:
        assert not claims.ch06_instrument_log(LECTURE)
        assert not claims.ch06_cloning_docks(LECTURE)
    finally:
        monkeypatch.undo()
        for cache in (claims._ch06_log, claims._ch06_run):
            cache.cache_clear()
    assert claims.ch06_instrument_log(LECTURE) and claims.ch06_cloning_docks(LECTURE)


def test_the_showcase_claim_fails_where_the_text_would_be_false():
    results = claims.ch07_results(LECTURE)                                      # (10, 2, 2)
    doctors = float(results[:, 1, 1].min()) - 0.01
    assert claims.ch07_promises_and_doctors(results, doctors)
    assert not claims.ch07_promises_and_doctors(results, float(results[:, 1, 1].min()) + 0.01)   # doctors win once
    honest_greedy = results.copy()
    honest_greedy[:, 0, 0] = honest_greedy[:, 0, 1] + 0.01                      # greedy's promise barely off
    assert not claims.ch07_promises_and_doctors(honest_greedy, doctors)


def test_the_ten_logs_differ_claim_fails_on_identical_logs():
    results = claims.ch07_results(LECTURE)                                      # (10, 2, 2)
    assert claims.ch07_differ(results)
    assert not claims.ch07_differ(np.repeat(results[:1], 10, axis=0))          # ten copies of log 0


def test_the_more_data_settles_claim_fails_where_the_text_would_be_false():
    more, spread = claims.ch03_more_data(LECTURE), claims.ch03_promise_spread(LECTURE)
    gap, endless = more["narrow_gap"], claims.ch03_endless_gap()
    assert claims.ch03_settles(gap, spread, endless)
    assert not claims.ch03_settles(gap + 0.6, spread, endless)                 # still moving at 100,000
    assert not claims.ch03_settles(gap, np.full_like(spread, spread[0]), endless)   # no more confident
    assert not claims.ch03_settles(gap, spread[::-1], endless)


def test_the_chapter4_backup_and_leash_claims_fail_where_their_text_would_be_false(monkeypatch):
    """A corridor whose approximator guesses no higher than the data does not spiral, and a
    bandit whose narrow states are logged as richly as the broad ones needs no per-state leash."""
    from labkit import constraints
    assert claims.ch04_backup_spirals(LECTURE) and claims.ch04_global_eps_crude(LECTURE)
    monkeypatch.setattr(constraints, "EXTRA_OPTIMISM", 0.0)
    monkeypatch.setattr(constraints, "EXTRA_BONUS", 0.0)
    monkeypatch.setattr(claims, "_CH04_MDPS", {})
    assert not claims.ch04_backup_spirals(LECTURE)
    monkeypatch.setattr(constraints, "MIXED_N_NARROW", constraints.MIXED_N_BROAD)
    monkeypatch.setattr(claims, "_CH04_MIXED", {})
    assert not claims.ch04_global_eps_crude(LECTURE)


def test_a_claim_that_no_redraw_can_satisfy_is_named():
    impossible = claims.Claim("ch00_runaway_bandit", "never true", ("ch00-log",), lambda term: False)
    with pytest.raises(RuntimeError, match="never true"):
        claims.choose_redraws(parse_term("2027-spring"), [impossible])


def test_the_terms_check_command_as_the_readme_prints_it():
    command = ".venv/bin/python -m autograder terms check --n 50"
    assert command in (REPO / "README.md").read_text()
    run = subprocess.run(command, shell=True, cwd=REPO, capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
    assert "every claim holds in every term" in run.stdout and "claim(s) fail" not in run.stdout, run.stdout
    assert all(f"/ 50  {c.text}" in run.stdout for c in UNTRAINED), run.stdout
    assert all(f"  {c.text}" in run.stdout for c in claims.CLAIMS if c.trained), run.stdout
