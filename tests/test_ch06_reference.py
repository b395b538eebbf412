"""The chapter 6 reference: the expectile's properties on random samples, IQL stitches the
lecture's waypoints and the dock grid where cloning fails, the instrumented Q table shows
IQL never reads an unlogged pair (and catches a max over all actions), and the "expectile
tau slider" demo behaves as the lecture says."""
import time
import warnings

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from conftest import load_reference
from labkit import iql, support_mask
from labkit.datasets import KEYS
from labkit.stitching import A, B, C, D, RIGHT, UP
from labkit.term import Choices, parse_term, term_rng

LAB = "ch06_iql"
COLS = ("observations", "actions", "rewards", "next_observations", "terminals")


@pytest.fixture(scope="module")
def ref():
    return load_reference(LAB)


def _bisect_expectile(x, tau, iters=200):
    """An independent expectile: bisection on the (increasing) derivative of the loss."""
    lo, hi = float(x.min()), float(x.max())
    for _ in range(iters):
        m = 0.5 * (lo + hi)
        grad = np.sum(np.where(x > m, tau, 1 - tau) * (m - x))
        lo, hi = (m, hi) if grad < 0 else (lo, m)
    return 0.5 * (lo + hi)


def _sample(rng):
    kind, n = rng.integers(5), int(rng.integers(1, 120))
    if kind == 0:
        return rng.normal(rng.normal(), rng.uniform(0.1, 5), n)
    if kind == 1:
        return rng.exponential(rng.uniform(0.1, 3), n)
    if kind == 2:
        return rng.integers(-3, 4, n).astype(float)                 # many ties
    if kind == 3:
        return rng.lognormal(0.0, 1.5, n)                          # heavy right tail
    return np.r_[np.zeros(n), rng.uniform(1, 10, int(rng.integers(1, 4)))]   # a few outliers


# --- the expectile: property tests on random samples (plain loops over seeds) -----------

def test_expectile_matches_an_independent_solver_and_is_a_fixed_point(ref):
    expectile = ref["expectile"]
    for seed in range(300):
        rng = np.random.default_rng(seed)
        x = _sample(rng)
        tau = float(rng.choice([rng.uniform(0.01, 0.99), 0.5, 0.999, 0.001]))
        m = expectile(x.copy(), tau)
        assert isinstance(m, float)
        assert m == pytest.approx(_bisect_expectile(x, tau), rel=1e-9, abs=1e-9), (seed, tau)
        w = np.where(x > m, tau, 1 - tau)                          # the first-order condition holds
        assert abs(np.sum(w * (x - m))) <= 1e-9 * (1 + np.abs(x).sum()), (seed, tau)


def test_expectile_properties_on_random_samples(ref):
    expectile = ref["expectile"]
    for seed in range(200):
        rng = np.random.default_rng(1000 + seed)
        x = _sample(rng)
        if np.ptp(x) == 0:
            assert expectile(x, 0.9) == pytest.approx(x[0])
            continue
        mean, top = x.mean(), x.max()
        assert expectile(x, 0.5) == pytest.approx(mean, abs=1e-12 * (1 + abs(mean)))
        taus = np.sort(rng.uniform(0.5, 1.0, 6))[1:]
        ms = np.array([expectile(x, t) for t in taus])
        assert np.all((ms > mean) & (ms < top)), (seed, taus, ms, mean, top)   # strictly between
        assert np.all(np.diff(ms) >= -1e-12), (seed, ms)                       # grows with tau
        gaps = [top - expectile(x, 1 - 10.0 ** -k) for k in (1, 2, 3, 4, 5)]
        assert np.all(np.diff(gaps) < 0) and gaps[-1] < 1e-2 * (top - mean), (seed, gaps)   # -> max
        t = float(rng.uniform(0.05, 0.95))                          # mirror, shift and scale
        assert expectile(-x, t) == pytest.approx(-expectile(x, 1 - t), rel=1e-9, abs=1e-9)
        assert expectile(3 * x + 2, t) == pytest.approx(3 * expectile(x, t) + 2, rel=1e-9, abs=1e-9)


def test_the_expectile_minimises_the_reference_loss(ref):
    loss, expectile = ref["expectile_loss"], ref["expectile"]
    for seed in range(50):
        rng = np.random.default_rng(5000 + seed)
        x, tau = _sample(rng), float(rng.uniform(0.05, 0.99))
        m = expectile(x, tau)
        best = loss(x - m, tau)
        for delta in (1e-3, 1e-2, 0.1, 1.0):
            assert best <= loss(x - m - delta, tau) + 1e-12 and best <= loss(x - m + delta, tau) + 1e-12
    u = np.array([3.0, -3.0, 0.0])
    assert loss(u, 0.9) == pytest.approx((0.9 * 9 + 0.1 * 9) / 3)
    assert loss(np.array([1.0, -2.0]), 0.5) == pytest.approx(0.5 * np.mean([1.0, 4.0]))   # half the MSE


def test_the_lecture_weights_at_tau_0_9(ref):
    loss = ref["expectile_loss"]
    assert loss(np.array([1.0]), 0.9) == pytest.approx(0.9)    # above the estimate: weight 0.9
    assert loss(np.array([-1.0]), 0.9) == pytest.approx(0.1)   # below: weight 0.1


def test_the_notebooks_property_cell_holds_for_other_terms(ref):
    expectile = ref["expectile"]
    for name in ("lecture", "2027-spring", "2027-fall", "2028-spring"):
        rng = term_rng("ch06-expectile-samples", parse_term(name))
        for x in (rng.normal(1.0, 1.0, 12), rng.exponential(1.0, 30),
                  np.r_[0.0, 3.0, np.round(rng.uniform(0.0, 3.0, 3) * 2) / 2]):
            curve = np.array([expectile(x, t) for t in ref["PROPERTY_TAUS"]])
            assert abs(curve[0] - x.mean()) < 1e-9
            assert np.all((curve[1:] > x.mean()) & (curve[1:] < x.max())) and np.all(np.diff(curve) > 0)
            assert (x.max() - curve[-1]) / (x.max() - x.mean()) < 0.01


# --- IQL on the waypoints -------------------------------------------------------------

def test_iql_stitches_the_waypoints_and_bc_does_not(ref):
    assert list(ref["way_path"]) == [A, B, C] and ref["way_return"] == 1.0
    bc = list(ref["bc_path"])
    assert bc[:3] == [A, B, D] and C not in bc and ref["bc_return"] == 0.0
    vb = 0.9 / (1 - 0.1 * 0.81)                                  # V(B) = 0.9 * 1 + 0.1 * 0.81 V(B)
    np.testing.assert_allclose(ref["way_v"], [0.9 * vb, vb, 0.0, 0.9 * vb], rtol=1e-12)
    q, logged = ref["way_q"], ref["way_logged"]
    assert q[B, UP] == 1.0 and q[B, RIGHT] == pytest.approx(0.81 * vb) and q[A, RIGHT] == pytest.approx(0.9 * vb)
    assert np.all(q[~logged] == 9.0), "the fantasies off the data are never updated"
    # Question 2: the tau whose fixed point is V(B) = 0.95, checked by running IQL at that tau
    _, v95, _ = ref["run_iql"](ref["way"], np.full((4, 4), 9.0), ref["answer_tau_junction"], 0.9, 200)
    assert v95[B] == pytest.approx(0.95, abs=1e-9)
    assert 0.5 < ref["answer_tau_junction"] < 0.9
    np.testing.assert_allclose(ref["bc_pi"][B], [0, 0, 0.5, 0.5])   # cloning: a tie at B
    assert ref["way_pi"][B, UP] > 0.8                                # IQL: up


def test_sarsa_style_tau_half_gives_the_behaviour_value_on_the_waypoints(ref):
    _, v, _ = ref["run_iql"](ref["way"], np.full((4, 4), 9.0), 0.5, 0.9, 80)
    assert v[B] == pytest.approx(0.5 / (1 - 0.5 * 0.81))           # the mean of Q(B, right), Q(B, up)


# --- the instrument ----------------------------------------------------------------------

def test_iql_only_reads_logged_pairs_and_ignores_the_fantasies(ref):
    assert ref["iql_outside"] == 0 and ref["awr_outside"] == 0
    assert ref["unchanged_by_fantasy"] is True
    assert ref["max_outside"] > 0 and np.all(ref["v_leak"][ref["starts"]] > 1.0)
    logged = ref["grid_logged"]
    _, _, touched = ref["run_iql"](ref["grid_data"], ref["grid_fantasy"], 0.9, 0.9, 5)
    assert np.array_equal(touched, logged), "IQL reads exactly the logged pairs, every one of them"


def test_the_instrument_catches_a_max_over_all_actions(ref):
    """IQL's update reads no unlogged pair; a value step or a Q step that maxes over all
    actions, on the same table, reads the fantasies."""
    data, fantasy = ref["grid_data"], ref["grid_fantasy"]
    logged = support_mask(data["observations"], data["actions"], *fantasy.shape)
    cols = [data[k] for k in COLS]

    def fresh():
        return iql.RecordingQ(np.where(logged, 0.0, fantasy))

    q = fresh()
    ref["iql_update"](q, *cols, 0.9, 0.9)
    assert q.outside(logged) == 0
    q = fresh()
    iql.max_backup_value(q, q.shape[0])                             # V(s) = max over every action
    assert q.outside(logged) > 0
    q = fresh()
    [np.max(q[s]) for s in data["next_observations"]]               # r + gamma max_a' Q(s', a')
    assert q.outside(logged) > 0


def test_recording_q_records_every_kind_of_index_and_refuses_a_full_read():
    q = iql.RecordingQ(np.arange(12.0).reshape(4, 3))
    assert q[1, 2] == 5.0 and q.lookups == 1
    np.testing.assert_array_equal(q[np.array([0, 0, 3]), np.array([1, 1, 2])], [1.0, 1.0, 11.0])
    assert q.lookups == 4 and q.touched.sum() == 3
    q[2]                                                            # a row: every action at state 2
    q[:, 0]
    assert q.touched[2].all() and q.touched[:, 0].all() and q.touched.sum() == 9
    logged = np.zeros((4, 3), dtype=bool)
    logged[[0, 3], [1, 2]] = True
    assert q.outside(logged) == 7
    with pytest.raises(TypeError, match="RecordingQ"):
        np.asarray(q)
    with pytest.raises(TypeError):
        np.max(q, axis=1)
    with pytest.raises(ValueError):
        q[0][0] = 1.0                                               # read-only
    assert q.shape == (4, 3) and len(q) == 4 and "lookups" in repr(q)


def test_recording_q_shape_is_no_read_and_numpy_reads_are_refused():
    """The shape is no value: q.shape, np.shape(q) and a table shaped like q (zeros_like,
    ones_like, full_like, empty_like) read nothing; any numpy function of the values is refused."""
    q = iql.RecordingQ(np.arange(12.0).reshape(4, 3))
    np.testing.assert_array_equal(np.zeros_like(q), np.zeros((4, 3)))
    np.testing.assert_array_equal(np.full_like(q, 2.0), np.full((4, 3), 2.0))
    assert np.ones_like(q).sum() == 12 and np.empty_like(q).shape == (4, 3)
    assert np.zeros_like(q, dtype=int).dtype == int and np.zeros_like(q).dtype == float
    assert np.shape(q) == (4, 3) and np.ndim(q) == 2 == q.ndim and np.size(q) == 12 == q.size
    assert q.dtype == float and np.zeros(q.shape, dtype=q.dtype).shape == (4, 3)
    assert q.lookups == 0 and not q.touched.any()
    for read in (np.copy, np.mean, np.sum, lambda t: np.max(t, axis=1), lambda t: np.where(True, t, 0.0),
                 lambda t: np.full_like(np.zeros(3), t), np.array, lambda t: np.maximum(t, 0.0)):
        with pytest.raises(TypeError, match="read every pair"):
            read(q)
    assert q.lookups == 0 and not q.touched.any()


# --- the dock grid -----------------------------------------------------------------------

def test_grid_iql_stitches_where_cloning_goes_to_the_dock(ref):
    bc, succ, taus = ref["bc_success"], ref["iql_success"], ref["GRID_TAUS"]
    assert bc.shape == (10, 3) and succ.shape == (len(taus), 10, 3)
    k = taus.index(0.9)
    assert succ[k].mean() >= 0.9 and bc.mean() <= 0.1, (succ[k].mean(), bc.mean())
    assert succ[k].mean() > succ[taus.index(0.5)].mean() + 0.15, succ.mean(axis=(1, 2))
    print(f"\ncloning {bc.mean():.2f}; IQL by tau: " + ", ".join(
        f"{t}: {s:.2f}" for t, s in zip(taus, succ.mean(axis=(1, 2)))))


def _grid_success(ref, seeds, taus):
    env = ref["grid_env"]
    out = {t: [] for t in ("bc",) + tuple(taus)}
    for seed in seeds:
        log = iql.dock_grid_dataset(seed=int(seed))
        for tau in taus:
            q, v, _ = ref["run_iql"](log, ref["grid_fantasy"], tau, 0.9, ref["GRID_ITERS"])
            pols = {tau: ref["iql_policy"](log, q, v, iql.BETA)[0].argmax(1)}
            if tau == taus[0]:
                pols["bc"] = ref["iql_policy"](log, q, v, 0.0)[0].argmax(1)
            for name, pol in pols.items():
                for s0 in env.starts:
                    out[name].append(ref["greedy_walk"](env, pol, s0, 40)[0][-1] == env.goal)
    return {k: float(np.mean(v)) for k, v in out.items()}


def test_grid_claims_hold_for_other_terms(ref):
    for name in ("2027-spring", "2027-fall", "2028-spring"):
        seeds = term_rng("ch06-grid-seeds", parse_term(name)).choice(10_000, size=10, replace=False)
        rates = _grid_success(ref, seeds, (0.9, 0.5))
        print(name, rates)
        assert rates[0.9] >= 0.9 and rates["bc"] <= 0.1 and rates[0.9] > rates[0.5], (name, rates)


def test_the_dock_grid_world_and_its_log(ref):
    env = iql.DockGridEnv()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(env, skip_render_check=True)
    data = iql.dock_grid_dataset(seed=3)
    assert set(data) == set(KEYS) and all(len(v) == len(data["actions"]) for v in data.values())
    for k in KEYS:
        np.testing.assert_array_equal(data[k], iql.dock_grid_dataset(seed=3)[k])   # deterministic
    assert not np.array_equal(data["actions"], iql.dock_grid_dataset(seed=4)["actions"])
    ends = np.flatnonzero(data["terminals"] | data["timeouts"])
    begins = np.r_[0, ends[:-1] + 1]
    assert data["terminals"][ends].all(), "every logged trajectory ends at the dock or at the goal"
    for b, e in zip(begins, ends):
        if data["observations"][b] in env.starts:
            assert data["next_observations"][e] in env.docks, "no trajectory goes from a start to the goal"
    assert set(np.unique(data["rewards"])) == {0.0, iql.DOCK_REWARD, 1.0}
    # the greedy walk on the env: from a start cell, always right, reaches the dock
    path, ret = ref["greedy_walk"](env, np.full(env.n_states, RIGHT), env.starts[0], 40)
    assert path[-1] in env.docks and ret == iql.DOCK_REWARD and len(path) == env.width


# --- the demo and the questions -------------------------------------------------------------

def test_demo_slider_climbs_from_the_mean_to_the_max(ref):
    box = iql.expectile_demo(ref["expectile"])
    slider, image = box.controls["tau"], box.children[1]
    assert (slider.min, slider.max, slider.value) == (0.5, 0.99, 0.5) and slider.description == "expectile τ"
    assert box.status.value == "τ = 0.50 — the mean (ordinary MSE)."
    assert box.state["v"] == pytest.approx(box.state["mean"])
    seen, values = {image.value}, [box.state["v"]]
    for tau in (0.6, 0.75, 0.9, 0.99):
        start = time.perf_counter()
        slider.value = tau
        print(f"slider to {tau}: {time.perf_counter() - start:.3f} s")    # measured, not asserted
        assert box.state["tau"] == tau and f"τ = {tau:.2f}" in box.status.value
        assert f"{box.state['v']:.2f}" in box.status.value
        seen.add(image.value)
        values.append(box.state["v"])
    assert len(seen) == 5, "each slider position draws a different figure"
    assert np.all(np.diff(values) > 0) and values[-1] < box.state["max"]
    share = (values[-1] - box.state["mean"]) / (box.state["max"] - box.state["mean"])
    assert share > 0.6 and f"{share:.0%} of the way" in box.status.value, share
    slider.value = 0.5
    assert box.status.value == "τ = 0.50 — the mean (ordinary MSE)."


def test_demo_every_slider_move_is_fast_and_it_has_a_static_fallback(ref):
    box = iql.expectile_demo(ref["expectile"])
    slider = box.controls["tau"]
    start = time.perf_counter()
    for value in np.round(np.arange(0.5, 0.9901, 0.01), 2):
        slider.value = float(value)
    print(f"mean slider move {(time.perf_counter() - start) / 50:.3f} s")   # measured, not asserted
    bundle = box._repr_mimebundle_()[0]
    assert "application/vnd.jupyter.widget-view+json" in bundle and bundle["image/png"].startswith(b"\x89PNG")


def test_the_questions(ref):
    question = ref["QUESTION_1"]
    assert ref["answer_in_sample"] == question.letter("expectile")
    assert set(question.letters) == set("ABCDE")
    orders = {tuple(Choices("ch06-in-sample", question.options, parse_term(t)).keys)
              for t in ("lecture", "2027-spring", "2027-fall", "2028-spring")}
    assert len(orders) > 1, "the option order follows the term"


# --- the lucky-transition trap -------------------------------------------------------------

def _lucky_expected(data, taus, gamma=0.9):
    """Independent values at the start by rollout statistics: the safe action's mean return,
    the gamble's outcomes; the one-network value by bisection on the loss derivative."""
    start = data["observations"] == iql.LUCKY_START
    gamble = start & (data["actions"] == iql.GAMBLE)
    lucky = data["next_observations"][gamble] == iql.LUCKY_JACKPOT
    outcomes = gamma * np.where(lucky, iql.JACKPOT_REWARD, 0.0)
    return (gamma * iql.STEADY_REWARD, np.array([_bisect_expectile(outcomes, t) for t in taus]), outcomes.mean())


def test_the_lucky_world_and_its_log():
    data = iql.lucky_dataset(seed=3)
    assert set(KEYS) | {"next_actions"} == set(data)
    n = data["observations"].size
    assert n == 120 and data["terminals"].sum() == 60 and not data["timeouts"].any()
    start = data["observations"] == iql.LUCKY_START
    assert np.sum(start & (data["actions"] == iql.SAFE)) == np.sum(start & (data["actions"] == iql.GAMBLE)) == 30
    np.testing.assert_array_equal(data["next_observations"][~data["terminals"]],
                                  data["observations"][np.flatnonzero(~data["terminals"]) + 1])
    np.testing.assert_array_equal(data["next_actions"][~data["terminals"]],
                                  data["actions"][np.flatnonzero(~data["terminals"]) + 1])
    paid = dict(zip(data["observations"][data["terminals"]].tolist(), data["rewards"][data["terminals"]].tolist()))
    assert paid == {iql.LUCKY_STEADY: 0.5, iql.LUCKY_JACKPOT: 1.0, iql.LUCKY_DITCH: 0.0}
    assert np.all(data["rewards"][~data["terminals"]] == 0.0)
    big = iql.lucky_dataset(seed=0, n_each=20_000)   # the coin's odds
    gamble = (big["observations"] == iql.LUCKY_START) & (big["actions"] == iql.GAMBLE)
    assert np.mean(big["next_observations"][gamble] == iql.LUCKY_JACKPOT) == pytest.approx(iql.P_LUCKY, abs=0.01)
    assert iql.P_LUCKY * iql.JACKPOT_REWARD < iql.STEADY_REWARD, "the gamble is worse in expectation"


def test_the_trap_one_network_is_fooled_by_luck_and_iql_is_not(ref):
    taus = ref["LUCKY_TAUS"]
    safe, one, mean = _lucky_expected(ref["lucky"], taus)
    np.testing.assert_allclose(ref["one_network_q"][:, 0], safe, rtol=1e-9)
    np.testing.assert_allclose(ref["one_network_q"][:, 1], one, rtol=1e-9)
    np.testing.assert_allclose(ref["iql_start_q"], np.c_[np.full(len(taus), safe), np.full(len(taus), mean)],
                               rtol=1e-9)
    np.testing.assert_allclose(ref["true_q_start"], [0.45, 0.225])
    hi, lo = taus.index(0.9), taus.index(0.5)
    assert ref["one_network_q"][lo, 1] < safe < ref["one_network_q"][hi, 1]
    assert np.all(np.diff(ref["one_network_q"][:, 1]) > 0), "the one-network value climbs with tau"
    assert np.all(ref["iql_picks"] == iql.SAFE)
    # IQL's V at the start climbs with tau toward the better logged action, never past it
    v = ref["iql_start_v"]
    assert np.all(np.diff(v) > 0) and np.all(v < safe)
    print(f"\nlucky share {ref['n_lucky']}/{ref['n_gambles']}; one network Q(start, gamble) by tau "
          + ", ".join(f"{t}: {q:.3f}" for t, q in zip(taus, ref["one_network_q"][:, 1]))
          + f"; IQL {ref['iql_start_q'][0, 1]:.3f}; safe {safe:.3f}")


def test_the_trap_claim_holds_for_other_terms():
    from autograder import claims
    for name in ("2027-spring", "2027-fall", "2028-spring"):
        term, _ = claims.choose_redraws(parse_term(name), claims=[c for c in claims.CLAIMS
                                                                  if c.holds is claims.ch06_lucky_trap])
        data = iql.lucky_dataset(seed=int(term_rng("ch06-lucky-log", term).integers(2**31)))
        safe, one, mean = _lucky_expected(data, (0.5, 0.9))
        assert one[0] < safe < one[1] and mean < safe, (name, one, mean)
