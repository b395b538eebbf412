"""The chapter 5 reference reproduces the lecture's CQL clamp (Q = 9, 5, 7 at s' with only a1
logged: both OOD values end below the in-data value, the backed-up target is 0.95 x 5 = 4.75
instead of 8.55), tabular CQL beats naive fitted Q-iteration on the gridworld logs (pessimistic
on unseen actions, alpha = 0 is the naive failure, a very large alpha is imitation), and the
"Conservative backup" demo behaves as the lecture says."""
import time

import numpy as np
import pytest
import torch

from conftest import load_reference
from labkit import cql
from labkit.term import parse_term, term_rng

LAB = "ch05_cql"


@pytest.fixture(scope="module")
def ref():
    return load_reference(LAB)


# --- TODOs 1 and 2: the regulariser and the loss -----------------------------------------

def _greedy(q):
    """argmax_a Q(s, a) per state (labkit ships no greedy policy: chapter 7's TODO)."""
    return np.asarray(q).argmax(axis=1)


def test_penalty_is_the_lecture_log_sum_exp_and_its_gradient_is_softmax_minus_onehot(ref):
    q = torch.tensor([[9.0, 5.0, 7.0]], dtype=torch.float64, requires_grad=True)
    out = ref["cql_penalty"](q, torch.tensor([1]), 1.0)
    assert float(out.detach()) == pytest.approx(np.log(np.exp(9) + np.exp(5) + np.exp(7)) - 5.0, abs=1e-12)
    out.backward()
    soft = np.exp([9.0, 5.0, 7.0]) / np.exp([9.0, 5.0, 7.0]).sum()
    np.testing.assert_allclose(q.grad.numpy()[0], soft - np.eye(3)[1], atol=1e-12)
    assert soft[0] == pytest.approx(0.8668, abs=1e-4), "a0 is pushed hardest: 87% of the softmax weight"
    assert ref["answer_push_a0"] == pytest.approx(soft[0], abs=1e-12)
    # Never negative, zero only in the limit; stable where exp overflows.
    big = torch.tensor([[1000.0, 1000.0]], dtype=torch.float64, requires_grad=True)
    assert float(ref["cql_penalty"](big, torch.tensor([0]), 2.0).detach()) == pytest.approx(2 * np.log(2.0))
    rng = np.random.default_rng(0)
    for _ in range(20):
        qs = torch.tensor(rng.normal(0, 3, (6, 4)))
        assert float(ref["cql_penalty"](qs, torch.tensor(rng.integers(0, 4, 6)), 1.0)) > 0


def test_loss_regresses_only_the_logged_action_and_never_trains_the_target(ref):
    q = torch.tensor([[9.0, 5.0, 7.0]], dtype=torch.float64, requires_grad=True)
    loss = ref["cql_loss"](q, torch.tensor([1]), 0.95 * q.max(dim=1).values, 0.5)
    loss.backward()
    soft = np.exp([9.0, 5.0, 7.0]) / np.exp([9.0, 5.0, 7.0]).sum()
    want = 0.5 * (soft - np.eye(3)[1])
    want[1] += 2 * (5.0 - 8.55)
    np.testing.assert_allclose(q.grad.numpy()[0], want, atol=1e-12)
    assert float(loss.detach()) == pytest.approx((5 - 8.55) ** 2 + 0.5 * (np.log(np.exp(9) + np.exp(5) + np.exp(7)) - 5))


# --- TODO 3 and the clamp ---------------------------------------------------------------

def test_the_clamp_reproduces_the_lecture(ref):
    path, naive = ref["clamp_path"], ref["naive_path"]
    assert path.shape == (ref["CLAMP_STEPS"] + 1, 3)
    np.testing.assert_array_equal(path[0], [9.0, 5.0, 7.0])
    final = path[-1]
    print(f"\nclamp after {ref['CLAMP_STEPS']} steps (alpha {ref['CLAMP_ALPHA']}, lr {ref['CLAMP_LR']}): "
          f"Q = {np.round(final, 4)}, target {ref['clamp_target']:.4f}; max on a1 from step {ref['first_on_data']}")
    assert max(final[0], final[2]) < final[1], "both OOD values end below the in-data value"
    assert ref["clamp_target"] == pytest.approx(0.95 * 5.0, abs=1e-2), "the backed-up target is 4.75"
    assert 0.95 * path[0].max() == pytest.approx(8.55), "instead of the naive 8.55"
    # alpha = 0 is the naive loss: the fantasies never move and the target stays at 8.55.
    np.testing.assert_array_equal(naive[:, [0, 2]], np.tile([9.0, 7.0], (naive.shape[0], 1)))
    assert 0.95 * naive[-1].max() == pytest.approx(8.55)
    # The most over-valued action is pushed hardest, the data action is first pulled up.
    assert path[0, 0] - path[1, 0] > path[0, 2] - path[1, 2] > 0
    assert path[:, 1].max() > 5.3 and abs(final[1] - 5.0) < 0.01
    assert np.all(path[:, 0] >= path[:, 2] - 1e-9), "a0 catches up with a2 but never passes below it"
    assert 0 < ref["first_on_data"] < 100
    assert np.all(path[ref["first_on_data"]:].argmax(axis=1) == cql.IN_DATA), "once on a1, the max stays there"


def lecture_clamp_path(alpha, lr: float, n_steps: int) -> np.ndarray:
    """Gradient descent at the lecture's s' for one or several alphas, in closed form (kept
    here, not in labkit: at s' it is TODO 3). The loss (Q(s', a1) - 5)^2 + alpha *
    (logsumexp_a Q(s', a) - Q(s', a1)) has gradient 2 (Q(a1) - 5) e_1 + alpha (softmax(Q) - e_1).
    returns: (n_steps + 1, 3) for a float alpha, (n_steps + 1, K, 3) for a (K,) array."""
    alphas = np.atleast_1d(np.asarray(alpha, dtype=float))            # (K,)
    q = np.tile(cql.LECTURE_Q, (alphas.size, 1))                      # (K, 3)
    onehot = np.eye(3)[cql.IN_DATA]
    path = np.empty((n_steps + 1, alphas.size, 3))
    path[0] = q
    for k in range(n_steps):
        weights = np.exp(q - q.max(axis=1, keepdims=True))
        weights /= weights.sum(axis=1, keepdims=True)                 # softmax over actions
        grad = alphas[:, None] * (weights - onehot)
        grad[:, cql.IN_DATA] += 2.0 * (q[:, cql.IN_DATA] - cql.TRUE_VALUE)
        q = q - lr * grad
        path[k + 1] = q
    return path[:, 0] if np.ndim(alpha) == 0 else path


def test_the_closed_form_is_the_labs_gradient_descent_and_the_demos_axes_hold_it(ref):
    steps = ref["conservative_steps"]
    args = (cql.LECTURE_Q[None, :], np.array([0]), np.array([cql.IN_DATA]), np.array([cql.TRUE_VALUE]))
    for alpha, lr in [(0.0, 0.3), (0.7, 0.2), (2.5, 0.1)]:
        np.testing.assert_allclose(steps(*args, alpha, lr, 200)[:, 0], lecture_clamp_path(alpha, lr, 200),
                                   atol=1e-10)
    np.testing.assert_allclose(ref["clamp_path"], lecture_clamp_path(1.0, 0.2, 1000), atol=1e-10)
    both = lecture_clamp_path(np.array([0.0, 1.0]), 0.2, 50)
    assert both.shape == (51, 2, 3)
    np.testing.assert_allclose(both[:, 1], lecture_clamp_path(1.0, 0.2, 50))
    every = lecture_clamp_path(cql.DEMO_ALPHAS, cql.DEMO_LR, cql.DEMO_STEPS)
    assert every.min() > cql.DEMO_YLOW and every.max() < 10.5, "the demo's fixed axes hold every alpha's path"


def test_conservative_steps_leaves_unlogged_rows_and_its_input_alone(ref):
    q0 = np.random.default_rng(1).normal(size=(3, 4))
    before = q0.copy()
    path = ref["conservative_steps"](q0, np.array([0, 0, 1]), np.array([2, 1, 3]), np.array([1.0, 0.0, 2.0]), 1.5, 0.3, 4)
    np.testing.assert_array_equal(q0, before)
    np.testing.assert_array_equal(path[:, 2], np.tile(before[2], (5, 1)))
    assert not np.allclose(path[1], path[2]), "every stored table is a copy"


# --- The gridworld ----------------------------------------------------------------------

def test_the_gridworld_and_its_log(ref):
    pb = cql.behaviour_policy()
    assert np.allclose(pb[~cql.TERMINAL].sum(axis=1), 1.0) and np.all(pb[cql.TERMINAL] == 0)
    short, long = _greedy(pb).copy(), _greedy(pb).copy()
    short[cql.JUNCTION] = cql.RIGHT
    assert cql.true_return(short) == pytest.approx(0.9 ** 6) == pytest.approx(ref["optimal_return"])
    assert cql.true_return(long) == pytest.approx(0.9 ** 10)
    for data in ref["logs"]:
        assert set(data) == {"observations", "actions", "rewards", "next_observations", "terminals", "timeouts"}
        n = len(data["actions"])
        assert all(len(v) == n for v in data.values()) and data["terminals"].sum() == cql.N_EPISODES
        assert np.all(pb[data["observations"], data["actions"]] > 0), "only the logger's actions"
        assert not np.isin(data["next_observations"], cql.LAVA).any() and not data["timeouts"].any()
        at_j = data["actions"][data["observations"] == cql.JUNCTION]
        assert at_j.size == cql.N_EPISODES and 0 < np.mean(at_j == cql.RIGHT) < 0.5
    d1, d2 = cql.gridworld_dataset(seed=3), cql.gridworld_dataset(seed=3)
    assert all(np.array_equal(d1[k], d2[k]) for k in d1)
    assert not np.array_equal(cql.gridworld_dataset(seed=4)["actions"], d1["actions"])


def test_cql_beats_naive_fqi_on_every_log(ref):
    cql_r, naive_r, bc_r = ref["cql_returns"], ref["naive_returns"], ref["bc_returns"]
    print(f"\ntrue returns: CQL (alpha {ref['ALPHA_CQL']}) {cql_r}, naive FQI {naive_r}, BC {bc_r}, "
          f"logger {ref['logger_return']:.3f}, optimal {ref['optimal_return']:.3f}")
    assert len(cql_r) >= 5
    assert np.all(cql_r > naive_r), "CQL's greedy policy earns more than naive FQI's on every log"
    assert np.all(naive_r <= 0.0), "naive FQI never reaches the goal"
    assert np.all(cql_r >= bc_r) and cql_r.mean() > bc_r.mean() and cql_r.mean() > ref["logger_return"]


def test_cql_is_pessimistic_on_unseen_actions_and_naive_is_optimistic(ref):
    p = ref["pessimism"]
    print(f"\nunseen pairs, learned - true value: naive {np.round(p['naive'], 2)}, CQL {np.round(p['cql'], 2)}")
    assert np.all(p["cql"] < -1.0) and np.all(p["naive"] > 0.5)
    assert p["cql_clamped"].all(), "in every logged cell every unseen action is valued below the best logged one"
    for q, data in zip(ref["naive_q"], ref["logs"]):     # naive: the max often lands on an unseen action
        seen = cql.logged_pairs(data)
        cells = np.flatnonzero(cql.visited_states(data))
        assert np.mean([not seen[s, q[s].argmax()] for s in cells]) > 0.25


def test_alpha_zero_reproduces_naive_fqi(ref):
    q0 = ref["sweep_q"][0]
    for q, guess, naive, data in zip(q0, ref["guesses"], ref["naive_q"], ref["logs"]):
        seen = cql.logged_pairs(data)
        np.testing.assert_array_equal(q[~seen], guess[~seen])    # no regulariser: unseen pairs get no gradient
        np.testing.assert_allclose(q[seen], naive[seen], atol=0.05)
        np.testing.assert_array_equal(_greedy(q), _greedy(naive))
    np.testing.assert_array_equal(ref["sweep_returns"][0], ref["naive_returns"])


def test_a_very_large_alpha_collapses_to_imitation(ref):
    big = ref["sweep_q"][-1]
    assert ref["ALPHAS"][-1] >= 100
    for q, data in zip(big, ref["logs"]):
        bc = cql.bc_policy(data)
        route = cql.rollout(bc)[:-1]
        np.testing.assert_array_equal(_greedy(q)[route], bc[route])
    np.testing.assert_array_equal(ref["sweep_returns"][-1], ref["bc_returns"])


def test_the_sweep_is_best_strictly_inside_its_range(ref):
    means = ref["sweep_returns"].mean(axis=1)
    print("\nalpha sweep, mean true return:", dict(zip(ref["ALPHAS"].tolist(), np.round(means, 3).tolist())))
    best = int(np.argmax(means))
    assert 0 < best < len(means) - 1
    assert means[best] > means[0] + 1.0 and means[best] > means[-1] + 0.1
    assert means[list(ref["ALPHAS"]).index(ref["ALPHA_CQL"])] == pytest.approx(means.max())


def test_the_claims_hold_for_the_logs_of_other_terms(ref):
    """Next terms draw other logs and guesses: CQL still beats naive FQI on every one of them."""
    logs, guesses = [], []
    for term in ("2027-spring", "2027-fall", "2028-spring", "2028-fall"):
        for s, g in term_rng("ch05-gridworld-logs", parse_term(term)).integers(0, 2**31, size=(ref["N_LOGS"], 2)):
            logs.append(cql.gridworld_dataset(seed=int(s)))
            guesses.append(cql.initial_guesses(seed=int(g)))
    stacked, table = cql.stack(logs, guesses)
    returns = {}
    for alpha in (0.0, ref["ALPHA_CQL"], 100.0):
        qs = cql.unstack(ref["cql_fqi"](stacked, table, alpha), len(logs))
        returns[alpha] = np.array([cql.greedy_return(q) for q in qs])
    naive = np.array([cql.greedy_return(cql.naive_fqi(d, g)) for d, g in zip(logs, guesses)])
    bc = np.array([cql.true_return(cql.bc_policy(d)) for d in logs])
    print(f"\n{len(logs)} other logs: CQL mean {returns[ref['ALPHA_CQL']].mean():.3f}, naive {naive.mean():.3f}, "
          f"BC {bc.mean():.3f}, alpha 100 {returns[100.0].mean():.3f}")
    assert np.all(returns[ref["ALPHA_CQL"]] > naive) and np.all(returns[ref["ALPHA_CQL"]] >= bc)
    assert np.all(naive <= 0) and np.mean(returns[0.0] == naive) >= 0.9
    assert np.mean(returns[100.0] == bc) >= 0.9


# --- The demo ---------------------------------------------------------------------------

def test_demo_alpha_slider_and_backup_button_change_figure_and_status(ref):
    box = cql.conservative_backup_demo(ref["conservative_steps"])
    alpha, steps, backup, reset = (box.controls[k] for k in ("alpha", "steps", "backup", "reset"))
    image = box.children[2]
    assert (alpha.min, alpha.max, alpha.value) == (0.0, 3.0, 1.0) and steps.value == 0
    assert backup.description == "Conservative backup"
    assert box.status.value.startswith("Ready") and box.state["target"] == pytest.approx(8.55)
    seen = {image.value}
    for _ in range(4):
        start = time.perf_counter()
        backup.click()
        print(f"backup: {time.perf_counter() - start:.3f} s")   # measured, not asserted (shared machine)
        seen.add(image.value)
    assert box.state["step"] == 4 * cql.DEMO_STEP_SIZE and len(seen) == 5
    assert box.state["leader"] == cql.IN_DATA and "in-data action a1" in box.status.value
    steps.value = cql.DEMO_STEPS
    assert box.state["target"] == pytest.approx(4.75, abs=1e-2) and max(box.state["q"][[0, 2]]) < box.state["q"][1]
    assert f"{box.state['target']:.2f}" in box.status.value
    alpha.value = 0.0
    assert box.state["target"] == pytest.approx(8.55) and box.status.value.startswith("α = 0")
    np.testing.assert_array_equal(box.state["q"], [9.0, 5.0, 7.0])
    seen.add(image.value)
    alpha.value = 3.0
    assert box.state["alpha"] == 3.0 and box.state["leader"] == cql.IN_DATA
    seen.add(image.value)
    assert len(seen) == 7
    reset.click()
    assert box.state["step"] == 0 and box.status.value.startswith("Ready")


def test_demo_stronger_alpha_clamps_sooner(ref):
    box = cql.conservative_backup_demo(ref["conservative_steps"])
    box.controls["steps"].value = 50
    leaders, targets = [], []
    for a in (0.0, 0.5, 1.0, 2.0, 3.0):
        box.controls["alpha"].value = a
        leaders.append(box.state["leader"])
        targets.append(box.state["target"])
    assert leaders[0] == 0 and leaders[-1] == cql.IN_DATA
    assert np.all(np.diff(targets) <= 1e-9), targets


def test_demo_every_move_is_fast(ref):
    box = cql.conservative_backup_demo(ref["conservative_steps"])
    for a in np.round(np.arange(0.0, 3.0001, 0.5), 1):     # each alpha's first visit runs TODO 3 once
        box.controls["alpha"].value = float(a)
    start = time.process_time()
    for a in np.round(np.arange(0.0, 3.0001, 0.5), 1):
        box.controls["alpha"].value = float(a)
    for k in range(0, 301, 50):
        box.controls["steps"].value = k
    per_move = (time.process_time() - start) / 13
    print(f"mean CPU time per demo move {per_move:.3f} s")
    assert per_move < 0.25, "each move redraws one precomputed state"


def test_demo_has_a_static_fallback(ref):
    bundle = cql.conservative_backup_demo(ref["conservative_steps"])._repr_mimebundle_()[0]
    assert "application/vnd.jupyter.widget-view+json" in bundle
    assert bundle["image/png"].startswith(b"\x89PNG")


def test_the_demo_draws_what_the_students_conservative_steps_computes(ref):
    """The demo computes no path of its own (at s' that would be TODO 3): a blank TODO stops it
    with the TODO's message, a wrong one is what it draws, and each alpha runs it once."""
    def blank(*args):
        raise NotImplementedError("conservative_steps is a TODO")
    with pytest.raises(NotImplementedError):
        cql.conservative_backup_demo(blank)

    calls = []
    def frozen(q_init, states, actions, targets, alpha, lr, n_steps):    # a TODO that never moves
        calls.append(alpha)
        return np.repeat(np.asarray(q_init, float)[None], n_steps + 1, axis=0)
    box = cql.conservative_backup_demo(frozen)
    box.controls["steps"].value = cql.DEMO_STEPS
    np.testing.assert_array_equal(box.state["q"], cql.LECTURE_Q)
    for a in (2.0, 0.5, 2.0, 1.0):
        box.controls["alpha"].value = a
    assert sorted(set(calls)) == [0.5, 1.0, 2.0] and len(calls) == 3, calls
    start = time.perf_counter()
    np.testing.assert_allclose(cql.DemoPaths(ref["conservative_steps"])[10], lecture_clamp_path(1.0, cql.DEMO_LR, cql.DEMO_STEPS),
                               atol=1e-10)
    print(f"one alpha with the reference's conservative_steps: {time.perf_counter() - start:.2f} s")
