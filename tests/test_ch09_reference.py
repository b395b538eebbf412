"""The chapter 9 reference reproduces the lecture's D4RL claim on a stitching maze
(imitation far below CQL and IQL, which tie near the expert; the policy constraint in
between at its fixed leash, on the mean over seeds), for this term and for other terms' logs
and seeds; the maze, its log and the five methods behave as the lab says (CQL is the CQL(H)
objective's fixed point, IQL's policy the advantage-weighted one); the demo works."""
import time

import gymnasium as gym
import numpy as np
import pytest
import torch

from conftest import load_reference
from labkit import capstone
from labkit.capstone import GOAL, JUNCTION, START, MazeEnv, TablePolicy
from labkit.datasets import load_dataset
from labkit.term import parse_term, term_seed

LAB = "ch09_capstone"
BC, NAIVE, PC = "BC", "naive FQI", "policy constraint"
CQL, IQL = "CQL", "IQL"
FAR_BELOW = 30.0     # "BC clearly below CQL and IQL": at least this many points on the mean


def _penalty(q, a, alpha):
    """This file's CQL(H) regulariser: alpha * mean(logsumexp_a Q - Q(s, a_data)), stable."""
    m = q.max(dim=1, keepdim=True).values
    lse = m.squeeze(1) + torch.log(torch.exp(q - m).sum(dim=1))
    return alpha * (lse - q[torch.arange(len(a)), a]).mean()


def _weights(q, v, s, a, beta, w_max=100.0):
    return np.clip(np.exp(beta * (q[s, a] - v[s])), None, w_max)


def _awr(w, s, a, n_s, n_a):
    pi = np.full((n_s, n_a), 1.0 / n_a)
    for state in np.unique(s):
        at = s == state
        pi[state] = np.bincount(a[at], weights=w[at], minlength=n_a) / w[at].sum()
    return pi


def _train(data):
    return capstone.train_all(data, _penalty, _weights, _awr)


@pytest.fixture(scope="module")
def ref():
    return load_reference(LAB)


def _evaluate(env, policy, n, seed):
    out = np.zeros(n)
    for i in range(n):
        obs, _ = env.reset(seed=seed) if i == 0 else env.reset()
        done = False
        while not done:
            obs, r, te, tr, _ = env.step(policy(obs))
            out[i] += r
            done = te or tr
    return out


def _benchmark(data, first_seed, n_seeds=5, n_episodes=40):
    """The lab's benchmark, with this file's own score and table: {name: (mean, std)}."""
    env = MazeEnv()
    lo = _evaluate(env, TablePolicy(capstone.random_table(), first_seed), 200, first_seed).mean()
    hi = _evaluate(env, TablePolicy(capstone.expert_table(), first_seed), 200, first_seed + 1).mean()
    per_seed = {name: [] for name in capstone.METHODS}
    for seed in first_seed + np.arange(n_seeds):
        trained = _train(capstone.bootstrap(data, int(seed)))
        for name, (policy, _) in trained.items():
            R = _evaluate(env, TablePolicy(policy, int(seed)), n_episodes, int(seed) + 1000)
            per_seed[name].append(100 * (R.mean() - lo) / (hi - lo))
    return {name: (np.mean(v), np.std(v)) for name, v in per_seed.items()}


def _assert_ranking(score):
    bc, pc, cql, iql = (score[n][0] for n in (BC, PC, CQL, IQL))
    assert bc < pc < min(cql, iql), score
    assert bc + FAR_BELOW < min(cql, iql), score
    assert min(cql, iql) > 90 and score[NAIVE][0] < 10, score
    assert abs(cql - iql) < 5, score                                  # the tie of section 8


def test_the_reference_reproduces_the_lectures_ranking(ref):
    names, mean, std = ref["NAMES"], ref["score_mean"], ref["score_std"]
    assert names == [BC, NAIVE, PC, CQL, IQL]
    score = {n: (m, s) for n, m, s in zip(names, mean, std)}
    print("\n" + "\n".join(f"{n:24s} {m:6.1f} ± {s:4.1f}" for n, (m, s) in score.items()))
    _assert_ranking(score)
    assert ref["scores"].shape == (5, ref["N_SEEDS"], ref["N_EPISODES"]) and ref["N_SEEDS"] >= 5
    # the references: random never reaches G in time, the expert is a few slips above 24 moves
    assert ref["r_random"] == pytest.approx(-capstone.MAX_STEPS, abs=2.0)
    assert -24 / (1 - capstone.SLIP) - 2 < ref["r_expert"] < -24
    # the reference's table agrees with this file's independent benchmark
    mine = _benchmark(ref["data"], ref["SEED"])
    for i, n in enumerate(names):
        assert mean[i] == pytest.approx(mine[n][0], abs=1e-6) and std[i] == pytest.approx(mine[n][1], abs=1e-6)


@pytest.mark.parametrize("term", ["2027-spring", "2026-fall"])
def test_the_ranking_holds_for_other_terms_logs_and_seeds(term):
    t = parse_term(term)
    data = capstone.maze_dataset(seed=term_seed("data:ch09_maze", t))
    first = int(np.random.default_rng(term_seed("ch09-seed", t)).integers(0, 10**6))
    _assert_ranking(_benchmark(data, first))


def test_the_log_never_goes_from_start_to_goal_and_must_be_stitched():
    data = load_dataset("ch09_maze")
    assert set(data) == {"observations", "actions", "rewards", "next_observations", "terminals", "timeouts"}
    goes_on = ~(data["terminals"] | data["timeouts"])[:-1]             # within a trajectory s'_t = s_t+1
    assert np.array_equal(data["observations"][1:][goes_on], data["next_observations"][:-1][goes_on])
    traj = capstone.trajectory_ids(data)
    assert traj.max() + 1 == sum(n for _, _, n in capstone.PIECES) == 32
    for k in range(traj.max() + 1):
        obs, nxt = data["observations"][traj == k], data["next_observations"][traj == k]
        visits = np.concatenate([obs[:1], nxt])
        if START in visits and GOAL in visits:               # only the G -> S piece has both, backwards
            assert np.flatnonzero(visits == GOAL)[-1] < np.flatnonzero(visits == START)[0], k
    assert (data["rewards"] == -1).all() and data["terminals"].sum() > 0
    assert not data["terminals"][data["next_observations"] != GOAL].any()
    # imitation turns towards the dead end at J; the log does contain the turn towards G
    tables = capstone.LogTables.from_log(data)
    to_dead_end = capstone.shortest_path_actions(capstone.DEAD_END)[JUNCTION]
    to_goal = capstone.shortest_path_actions(GOAL)[JUNCTION]
    assert to_dead_end != to_goal and tables.counts[JUNCTION, to_dead_end] > 1.5 * tables.counts[JUNCTION, to_goal] > 0
    regen = capstone.maze_dataset(seed=0)
    assert all(np.array_equal(regen[k], data[k]) for k in data)


def test_the_maze_env_follows_the_gymnasium_api_and_refuses_to_step_past_the_end():
    env = MazeEnv(slip=0.0)
    obs, info = env.reset(seed=0)
    assert obs == START and info == {} and env.observation_space.n == capstone.N_STATES
    path = capstone.shortest_path_actions(GOAL)
    for t in range(24):
        obs, r, te, tr, _ = env.step(int(path[obs]))
        assert r == -1.0 and te == (t == 23) and not tr
    assert obs == GOAL
    with pytest.raises(RuntimeError, match="after the episode ended"):
        env.step(0)
    env = MazeEnv(slip=0.0, max_steps=3)
    env.reset()
    assert [env.step(0)[3] for _ in range(3)] == [False, False, True]
    with pytest.raises(RuntimeError):
        env.step(0)
    slips, moved = MazeEnv(slip=0.3), []
    slips.reset(seed=1)
    for _ in range(400):
        slips.reset()
        moved.append(slips.step(capstone.RIGHT)[0] != START)
    assert 0.63 < np.mean(moved) < 0.77                                  # 70% of the moves work
    wrapped = gym.wrappers.TimeLimit(MazeEnv(slip=0.0), max_episode_steps=5)
    assert _evaluate(wrapped, TablePolicy(np.eye(4)[np.zeros(capstone.N_STATES, int)]), 2, 0).tolist() == [-5, -5]


def test_the_given_methods_do_what_the_lab_says():
    data = load_dataset("ch09_maze")
    tables = capstone.LogTables.from_log(data)
    trained = _train(data)
    logged, visited = tables.logged, tables.visited
    for name, (policy, _) in trained.items():
        assert policy.shape == (capstone.N_STATES, 4) and np.allclose(policy.sum(axis=1), 1.0), name
    # naive FQI believes the start is about to arrive; its episodes never do
    _, q_naive = trained[NAIVE]
    assert q_naive[START].max() > -5 and (q_naive[~logged] == 0).all()
    # CQL started every unlogged pair at the same optimistic 0 and pushed each below the best
    # logged value of its state; its belief at S lower-bounds the expert's discounted value
    policy, q_cql = trained[CQL]
    for s in np.flatnonzero(visited & ~logged.all(axis=1)):
        assert q_cql[s, ~logged[s]].max() < q_cql[s, logged[s]].max() - 1.0, s
    expert_value = -(1 - capstone.GAMMA ** 24) / (1 - capstone.GAMMA)
    assert q_cql[START].max() < expert_value
    # IQL only ever defines Q on logged pairs; CQL, IQL and the leash take logged actions only
    _, q_iql = trained[IQL]
    assert np.isnan(q_iql[~logged]).all() and np.isfinite(q_iql[logged]).all()
    for name in (CQL, IQL, PC):
        assert (trained[name][0][visited][~logged[visited]] == 0).all(), name
    # the leash: eps = 0 is the logged frequencies, eps = 1 the greedy in-sample policy
    beta = capstone.LogTables.from_log(data).counts[visited]
    p0, _ = capstone.leashed_policy(tables, 0.0)
    np.testing.assert_allclose(p0[visited], beta / beta.sum(axis=1, keepdims=True))
    p1, _ = capstone.leashed_policy(tables, 1.0)
    assert set(np.unique(p1[visited])) <= {0.0, 1.0}
    assert capstone.LEASH == 0.5 and capstone.CQL_ALPHA == 1.0
    # BC copies the majority: at J it turns to the dead end
    assert trained[BC][0][JUNCTION].argmax() == capstone.shortest_path_actions(capstone.DEAD_END)[JUNCTION]


@pytest.mark.parametrize("alpha", [0.3, 1.0])
def test_cql_settles_at_the_stationary_point_of_the_cql_objective(alpha):
    """Run long enough, capstone.cql_q stops where the gradient of the CQL(H) objective vanishes
    at every logged pair: n(s,a) (Q - y) + alpha (n(s) softmax_a Q(s, .) - n(s,a)) = 0, with y the
    mean reward plus gamma times the expected max of Q at s' (this file's own algebra)."""
    data = capstone.bootstrap(load_dataset("ch09_maze"), 3)
    tables = capstone.LogTables.from_log(data)
    _, q = capstone.cql_q(data, _penalty, alpha, n_iters=4000)
    y = tables.backup(q.max(axis=1))
    n, n_s = tables.counts, tables.counts.sum(axis=1, keepdims=True)
    soft = np.exp(q - q.max(axis=1, keepdims=True))
    soft /= soft.sum(axis=1, keepdims=True)
    residual = n * (q - y) + alpha * (n_s * soft - n)
    assert np.abs(residual[tables.logged]).max() < 1e-3
    # so a logged pair's value is its backup minus alpha (pi / pi_beta - 1): below it where the
    # learned policy favours the action more than the log did
    fav = tables.logged & (soft > n / np.maximum(n_s, 1.0))
    assert (q[fav] < y[fav]).all()


def test_iqls_policy_is_the_advantage_weighted_one():
    data = capstone.bootstrap(load_dataset("ch09_maze"), 5)
    policy, q = _train(data)[IQL]
    _, q_alone, v = capstone.tabular_iql(capstone.LogTables.from_log(data), capstone.IQL_TAU, with_v=True)
    np.testing.assert_array_equal(np.isnan(q), np.isnan(q_alone))
    s, a = data["observations"], data["actions"]
    w = np.minimum(np.exp(capstone.IQL_BETA * (q_alone[s, a] - v[s])), capstone.IQL_W_MAX)
    np.testing.assert_allclose(policy, _awr(w, s, a, capstone.N_STATES, 4), atol=1e-12)
    # beta = 10 is nearly greedy on this log, but not exactly: some rows stay stochastic
    assert (policy.max(axis=1) < 1.0).any()


def _weighted_expectile(x, w, tau):
    """This file's own expectile: bisection on the first-order condition (monotone in m)."""
    lo, hi = x.min(), x.max()
    for _ in range(200):
        m = 0.5 * (lo + hi)
        pull = tau * (w * np.maximum(x - m, 0)).sum() - (1 - tau) * (w * np.maximum(m - x, 0)).sum()
        lo, hi = (m, hi) if pull > 0 else (lo, m)
    return 0.5 * (lo + hi)


@pytest.mark.parametrize("tau", [0.5, 0.9])
def test_tabular_iql_settles_where_v_is_the_expectile_of_its_q(tau):
    """Where V's gradient steps and the Q backups stop moving, V(s) is the tau-expectile of
    Q(s, .) over the logged actions (weighted by their counts) and Q backs that V up."""
    tables = capstone.LogTables.from_log(capstone.bootstrap(load_dataset("ch09_maze"), 7))
    _, q = capstone.tabular_iql(tables, tau)
    v = np.full(capstone.N_STATES, capstone.WORST_VALUE)
    for s in np.flatnonzero(tables.visited):
        a = np.flatnonzero(tables.logged[s])
        v[s] = _weighted_expectile(q[s, a], tables.counts[s, a], tau)
    np.testing.assert_allclose(q[tables.logged], tables.backup(v)[tables.logged], atol=1e-6)
    # the expectile sits between the logged actions' mean and max value, at the mean for tau = 0.5
    spread = [s for s in np.flatnonzero(tables.visited) if np.ptp(q[s, tables.logged[s]]) > 1.0]
    assert spread
    for s in spread:
        a = np.flatnonzero(tables.logged[s])
        mean = np.average(q[s, a], weights=tables.counts[s, a])
        if tau == 0.5:
            assert v[s] == pytest.approx(mean, abs=1e-6)
        else:
            assert mean + 1e-6 < v[s] < q[s, a].max()


def test_the_quiz_uses_every_real_option_once_and_no_distractor(ref):
    leak, catch, matches = ref["LEAK"], ref["CATCH"], ref["matches"]
    assert len(matches) == 6
    assert sorted(l for l, _ in matches.values()) == sorted(leak.letter(k) for k in leak.keys if k != "more_data")
    assert sorted(c for _, c in matches.values()) == sorted(catch.letter(k) for k in catch.keys if k != "exact_pi_beta")
    assert ref["answer_frontier"] == ref["Q7"].letter("calibrated")


def test_the_sweeps_are_the_labs_own_settings(ref):
    assert ref["LEASHES"] == (0.0, 0.25, 0.5, 0.75, 1.0) and ref["ALPHAS"] == (0.0, 0.1, 1.0, 10.0)
    leash, alpha = np.array(ref["leash_scores"]), np.array(ref["alpha_scores"])
    print("\nleash", leash[:, 0].round(1), "alpha", alpha[:, 0].round(1))
    assert leash[2, 0] < leash[4, 0] and alpha[3, 0] < 10 < 90 < alpha[2, 0]


def test_the_leash_sweep_goes_from_imitation_to_in_sample(ref):
    data, seed = ref["data"], ref["SEED"]
    env, lo, hi = MazeEnv(), ref["r_random"], ref["r_expert"]
    scores = []
    for eps in (0.0, 0.5, 1.0):
        policy, _ = capstone.leashed_policy(capstone.LogTables.from_log(capstone.bootstrap(data, seed)), eps)
        scores.append(100 * (_evaluate(env, TablePolicy(policy, seed), 40, seed + 1000).mean() - lo) / (hi - lo))
    assert scores[0] < scores[1] < scores[2] and scores[0] < 50 < scores[2], scores


def test_demo_switches_methods_and_episodes(ref):
    box = capstone.drive_demo(ref["trained_full"], ref["evaluate"],
                              dict(zip(ref["NAMES"], zip(ref["score_mean"], ref["score_std"]))))
    method, nxt, image = box.controls["method"], box.controls["next"], box.children[1]
    assert method.value == IQL and box.state["arrived"] and "reached G" in box.status.value
    seen = {image.value}
    for name in (BC, NAIVE, CQL):
        start = time.perf_counter()
        method.value = name
        print(f"{name}: {time.perf_counter() - start:.3f} s")   # measured, not asserted
        assert box.state["method"] == name and box.state["episode"] == 0
        seen.add(image.value)
    method.value = BC
    assert not box.state["arrived"] and "never reached G" in box.status.value and "Normalised score" in box.status.value
    method.value = NAIVE
    assert not box.state["arrived"] and len(box.state["path"]) == capstone.MAX_STEPS + 1
    method.value = CQL
    nxt.click()
    assert box.state["episode"] == 1 and box.state["arrived"] and box.state["path"][0] == START
    seen.add(image.value)
    assert len(seen) == 5, "each (method, episode) should draw a different figure"
    start = time.perf_counter()
    for _ in range(6):
        nxt.click()
    print(f"mean click {(time.perf_counter() - start) / 6:.3f} s")   # measured, not asserted
    assert box.state["episode"] == 1                                  # 6 episodes: round trip


def test_demo_has_a_static_fallback(ref):
    box = capstone.drive_demo(ref["trained_full"], ref["evaluate"])
    bundle = box._repr_mimebundle_()[0]
    assert "application/vnd.jupyter.widget-view+json" in bundle
    assert bundle["image/png"].startswith(b"\x89PNG")


def _cell_source(grade_id):
    import jupytext
    from conftest import REPO
    nb = jupytext.read(REPO / "solutions" / LAB / f"{LAB}.pct.py", fmt="py:percent")
    return next(c.source for c in nb.cells if c.metadata.get("nbgrader", {}).get("grade_id") == grade_id)


def _loop_penalty(q_values, actions, alpha):
    """A correct cql_penalty written as a Python loop over the batch's rows (slow)."""
    rows = [torch.logsumexp(q_values[i], dim=0) - q_values[i, actions[i]] for i in range(len(actions))]
    return alpha * torch.stack(rows).mean()


def test_todo4s_visible_check_warns_a_correct_loop_over_rows_that_it_is_too_slow(ref):
    """A loop over rows is right but makes the notebook time out: its visible check says so
    (and why); the reference, and a vectorised variant, pass it."""
    source = _cell_source("q4_visible")

    def run(penalty):
        exec(compile(source, "<q4_visible>", "exec"), {**ref, "cql_penalty": penalty})

    run(ref["cql_penalty"])
    run(_penalty)                                   # this file's own, stable by hand
    with pytest.raises(AssertionError, match="correct but slow.*not a Python loop over its rows"):
        run(_loop_penalty)


def test_the_speed_checks_count_of_calls_is_the_labs(ref):
    """The visible check's '5 + 1 + 4 * 3' trainings: the benchmark's seeds, the full log, the alpha sweep."""
    assert "(5 + 1 + 4 * 3)" in _cell_source("q4_visible")
    assert ref["N_SEEDS"] == 5 and len(ref["ALPHAS"]) == 4 and len(ref["seeds"][:3]) == 3


def test_the_demo_of_a_blank_lab_raises_not_implemented():
    """The blank lab stops at train_all (TODO 4) in the beliefs cell: trained_full is pre-named,
    and the demo raises NotImplementedError, not a NameError."""
    demo = _cell_source("demo")
    with pytest.raises(NotImplementedError, match="finish TODOs 2, 4 and 5"):
        exec(compile(demo, "<demo>", "exec"), {"trained_full": None, "capstone": capstone, "score_mean": None})
    assert "trained_full = None" in _cell_source("beliefs")
