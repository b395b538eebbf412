# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Chapter 2 — Distributional shift and the overestimation death spiral
#
# *Offline Reinforcement Learning, lecture 17 — code lab 2.*
#
# Q-learning is off-policy, so its target ignores which policy collected the data.
# A frozen log of transitions should be exactly what it needs. It is not: run on a
# log, fitted Q-iteration overvalues actions the log never tried, and the error
# feeds on itself. In this lab you find the exact line where that happens and
# watch it spiral.
#
# **You will**
# 1. write the naive TD target `r + γ max_a' Q(s', a')` for a batch;
# 2. write the honest, in-data target that only maxes over logged actions;
# 3. measure the overestimation, and turn the lecture's worked example (8.55 vs 4.75)
#    into a function of any next state;
# 4. show by Monte Carlo that the max of noisy *unbiased* estimates is biased upward;
# 5. derive the refit of fitted Q-iteration, run it on a real offline dataset and watch
#    the naive values diverge and the greedy policy leave the data, while the in-data
#    backup stays bounded.
#
# **How this lab works.** Cells marked *TODO* are yours: replace
# `raise NotImplementedError()` with your code. The cell after each TODO runs
# *visible checks* on tiny cases you can verify by hand. When your notebook is
# graded, *hidden checks* also compare your code with the reference on random
# inputs, so passing the visible checks is necessary, not sufficient.
# Cells marked *Given* are provided code: run them, read them, do not edit them
# (they are restored when grading).

# %% nbgrader={"grade": false, "grade_id": "setup", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: imports and the course's support package.
import numpy as np
import matplotlib.pyplot as plt

from labkit import load_dataset, support_mask, CorridorEnv
from labkit.checks import expect_array, expect_choice, expect_close, expect_float, grading_rng, record
from labkit.term import Choices
from labkit.features import random_relu_features
from labkit import demos

# %% [markdown]
# ## 1. The offline TD loss and the line where it breaks
#
# Fitted Q-iteration on a dataset $\mathcal D$ minimises
#
# $$L(\theta) = \mathbb E_{(s,a,r,s')\sim\mathcal D}\Big[\big(r + \gamma \max_{a'} Q_{\hat\theta}(s',a') - Q_\theta(s,a)\big)^2\Big].$$
#
# The states $s$, actions $a$ and next states $s'$ all come from the log: they
# happened. The inner $\max_{a'} Q(s',a')$ does not: it ranges over **all** actions,
# including ones never taken at $s'$ anywhere in the log. That is the leak. Online you
# would try the action and correct the estimate; offline you never can.
#
# At a terminal transition there is no next state to bootstrap from: the target is
# just $r$.

# %% [markdown]
# ### TODO 1 — the naive TD target
# Write `naive_td_target` for a batch of $B$ transitions with $A$ actions.
# - `q_next[i]` holds $Q(s'_i, \cdot)$ for every action; take the max over actions.
# - Terminal transitions (`terminals[i]` is True) must not bootstrap.

# %% nbgrader={"grade": false, "grade_id": "q1_naive_td_target", "locked": false, "schema_version": 3, "solution": true, "task": false}
def naive_td_target(rewards, q_next, terminals, gamma):
    """Naive TD target r + gamma * max_a' Q(s', a') for a batch.

    rewards:   (B,) float
    q_next:    (B, A) float, Q(s'_i, a') for every action a'
    terminals: (B,) bool, True where s'_i is terminal (no bootstrap)
    gamma:     float discount
    returns:   (B,) float
    """
    ### BEGIN SOLUTION
    rewards = np.asarray(rewards, dtype=float)
    bootstrap = np.asarray(q_next, dtype=float).max(axis=1)          # (B,)
    return rewards + gamma * np.where(terminals, 0.0, bootstrap)     # (B,)
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q1_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 1: the lecture's state s' with Q = (9, 5, 7), r = 0, gamma = 0.95.
out = naive_td_target(np.array([0.0]), np.array([[9.0, 5.0, 7.0]]), np.array([False]), 0.95)
record("q1_visible/lecture", out)
expect_array(out, (1,), "naive_td_target")
expect_close(out, [8.55], "naive target should be 0 + 0.95 * max(9, 5, 7) = 8.55: "
             "take the max over actions (axis 1) and multiply by gamma")
out = naive_td_target(np.array([1.0, 1.0]), np.array([[9.0, 5.0, 7.0]] * 2), np.array([True, False]), 0.95)
record("q1_visible/terminal", out)
expect_close(out, [1.0, 9.55], "a terminal transition's target is r alone (no bootstrap); "
             "the non-terminal one is 1 + 0.95 * 9")
print("TODO 1: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q1_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 1 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q1_hidden"), []
for _B, _A in [(7, 3), (32, 5), (1, 4)]:
    _t = _rng.random(_B) < 0.3
    _t[0] = True
    _case = (_rng.normal(size=_B), _rng.normal(2.0, 3.0, size=(_B, _A)), _t, float(_rng.uniform(0.5, 0.99)))
    _q_before = _case[1].copy()
    _out = expect_array(naive_td_target(*_case), (_B,), "naive_td_target")
    assert np.array_equal(_case[1], _q_before), "naive_td_target must not modify q_next in place"
    record(f"q1_hidden/batch{len(_cases)}", _out,
           hint="naive_td_target differs from r + gamma * max_a' Q(s', a') on a random batch: "
                "check max (not mean), gamma, and that terminals do not bootstrap")
    _cases.append((_case, _out))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_naive(r, q, t, g):
    return r + g * np.where(t, 0.0, q.max(axis=1))

for (_r, _q, _t, _g), _out in _cases:
    expect_close(_out, _ref_naive(_r, _q, _t, _g), "naive_td_target differs from the reference on a random batch")
### END HIDDEN TESTS

# %% [markdown]
# ### TODO 2 — the honest, in-data target
# The log tells us which actions were actually taken at each state. Given a boolean
# `next_support[i, a]` (True where action `a` appears in the log at $s'_i$), the honest
# target maxes **only over logged actions**.
# - Mask the unsupported actions out of the max (they must not win it, even if every
#   logged value is negative).
# - A next state with **no** logged action has no in-data value to trust: bootstrap 0
#   there, exactly as for a terminal state.

# %% nbgrader={"grade": false, "grade_id": "q2_in_data_td_target", "locked": false, "schema_version": 3, "solution": true, "task": false}
def in_data_td_target(rewards, q_next, next_support, terminals, gamma):
    """In-data TD target r + gamma * max over logged a' of Q(s', a').

    rewards:      (B,) float
    q_next:       (B, A) float, Q(s'_i, a') for every action a'
    next_support: (B, A) bool, True where a' was logged at s'_i
    terminals:    (B,) bool, True where s'_i is terminal
    gamma:        float discount
    returns:      (B,) float. A row with no logged action bootstraps 0 (like a
                  terminal): the log holds no evidence about any action there.
    """
    ### BEGIN SOLUTION
    rewards = np.asarray(rewards, dtype=float)
    support = np.asarray(next_support, dtype=bool)
    masked = np.where(support, np.asarray(q_next, dtype=float), -np.inf)   # (B, A)
    bootstrap = np.where(support.any(axis=1), masked.max(axis=1), 0.0)     # (B,)
    return rewards + gamma * np.where(terminals, 0.0, bootstrap)           # (B,)
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q2_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 2: only a1 was logged at s' (true value 5).
q = np.array([[9.0, 5.0, 7.0]])
out = in_data_td_target(np.array([0.0]), q, np.array([[False, True, False]]), np.array([False]), 0.95)
record("q2_visible/lecture", out)
expect_array(out, (1,), "in_data_td_target")
expect_close(out, [4.75], "honest target should be 0.95 * Q(s', a1) = 4.75: "
             "max only over actions where next_support is True")
out = in_data_td_target(np.array([0.5]), np.array([[-3.0, -1.0, 4.0]]),
                        np.array([[True, True, False]]), np.array([False]), 1.0)
record("q2_visible/negative", out)
expect_close(out, [-0.5], "with logged values (-3, -1) the honest max is -1, so the target is 0.5 - 1: "
             "an unlogged action must not win the max, and a masked 0 must not either")
out = in_data_td_target(np.array([2.0]), q, np.array([[False, False, False]]), np.array([False]), 0.95)
record("q2_visible/no_support", out)
expect_close(out, [2.0], "a next state with no logged action bootstraps 0, so the target is r")
print("TODO 2: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q2_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 2 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q2_hidden"), []
for _B, _A in [(9, 3), (40, 6)]:
    _m = _rng.random((_B, _A)) < 0.4
    _m[0], _m[1] = False, True                       # a row with no logged action, a full row
    _t = _rng.random(_B) < 0.2
    _t[[0, 1, 2]] = False
    _t[3] = True                                     # at every seed a terminal transition
    _case = (_rng.normal(size=_B), _rng.normal(-1.0, 3.0, size=(_B, _A)), _m, _t,  # many Q < 0
             float(_rng.uniform(0.5, 0.99)))
    _out = expect_array(in_data_td_target(*_case), (_B,), "in_data_td_target")
    record(f"q2_hidden/batch{len(_cases)}", _out,
           hint="in_data_td_target differs from the reference on a random batch: max only over "
                "logged actions, bootstrap 0 where none is logged, no bootstrap at terminals")
    _cases.append((_case, _out))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_in_data(r, q, m, t, g):
    v = np.where(m.any(axis=1), np.where(m, q, -np.inf).max(axis=1), 0.0)
    return r + g * np.where(t, 0.0, v)

for _case, _out in _cases:
    expect_close(_out, _ref_in_data(*_case), "in_data_td_target differs from the reference on a random batch")
### END HIDDEN TESTS

# %% [markdown]
# ## 2. The lecture's worked example
#
# One state $s'$, three actions. The log only ever took $a_1$, whose true value is 5.
# The approximator extrapolates the unlogged ones: $Q(s',a_0)=9$, $Q(s',a_1)=5$,
# $Q(s',a_2)=7$. With $\gamma = 0.95$ and $r=0$:
#
# - naive target $= 0.95 \times \max(9,5,7) = 8.55$;
# - honest target $= 0.95 \times 5 = 4.75$;
# - the max inflated the backup by $8.55 - 4.75 = 3.8$, by trusting an action the log
#   never tried.
#
# Next iteration the model extrapolates $a_0$ even higher, say 11, and the naive
# target becomes $0.95 \times 11 = 10.45$.
#
# ### TODO 3 — the overestimation, and the worked example as a function
# Write `overestimation` (naive minus honest target, per transition) with your two
# functions. Then write `worked_example`, which tells the lecture's story for **any**
# next state: the two targets, their gap, and the naive target one iteration later,
# once the action the max picked has climbed to `climbed_to` (in the lecture the unlogged
# $a_0$; where the max picks a logged action, that action climbs).
# - Call your functions (a single transition with $r = 0$, not terminal): hidden checks
#   run `worked_example` on other values of $Q(s',\cdot)$, the support and $\gamma$.

# %% nbgrader={"grade": false, "grade_id": "q3_overestimation", "locked": false, "schema_version": 3, "solution": true, "task": false}
def overestimation(rewards, q_next, next_support, terminals, gamma):
    """How much the naive max inflates each target: naive minus in-data target.

    Shapes as in in_data_td_target; returns (B,) float.
    """
    ### BEGIN SOLUTION
    return (naive_td_target(rewards, q_next, terminals, gamma)
            - in_data_td_target(rewards, q_next, next_support, terminals, gamma))
    ### END SOLUTION


def worked_example(q_row, logged_row, gamma, climbed_to):
    """The worked example at one next state s' (reward 0, not terminal).

    q_row:      (A,) float, Q(s', a) for every action now
    logged_row: (A,) bool, True where a was logged at s' (at least one is)
    gamma:      float discount
    climbed_to: float, the value the action picked by the naive max climbs to next
                iteration (above every current value; the other actions keep theirs)
                q_row and logged_row are the caller's arrays: leave them unchanged
    returns:    (naive, honest, gap, next_naive), four floats: this iteration's naive
                and in-data targets, how much the max inflates the target, and the naive
                target next iteration
    """
    ### BEGIN SOLUTION
    r, t = np.array([0.0]), np.array([False])
    q = np.asarray(q_row, dtype=float)[None, :]                       # (1, A)
    m = np.asarray(logged_row, dtype=bool)[None, :]                   # (1, A)
    naive = float(naive_td_target(r, q, t, gamma)[0])
    honest = float(in_data_td_target(r, q, m, t, gamma)[0])
    gap = float(overestimation(r, q, m, t, gamma)[0])
    q_later = q.copy()
    q_later[0, np.argmax(q[0])] = climbed_to                          # the fantasy climbs
    next_naive = float(naive_td_target(r, q_later, t, gamma)[0])
    return naive, honest, gap, next_naive
    ### END SOLUTION


q_lecture = np.array([[9.0, 5.0, 7.0]])          # Q(s', a0), Q(s', a1), Q(s', a2)
logged_lecture = np.array([[False, True, False]])

# %% nbgrader={"grade": true, "grade_id": "q3_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 3: the lecture's numbers (a0 climbs from 9 to 11).
_q_row, _logged_row = q_lecture[0].copy(), logged_lecture[0].copy()
res = worked_example(_q_row, _logged_row, 0.95, 11.0)
assert np.array_equal(_q_row, q_lecture[0]) and np.array_equal(_logged_row, logged_lecture[0]), (
    "worked_example changed the q_row or logged_row it was given (the caller's array): make the climb "
    "on a copy (np.asarray(q_row, dtype=float) is q_row itself when q_row is already a float array)")
assert (isinstance(res, (tuple, list)) or (isinstance(res, np.ndarray) and res.ndim == 1)) and len(res) == 4, (
    "worked_example should return four numbers, (naive, honest, gap, next_naive)")
lecture_naive, lecture_honest, lecture_gap, lecture_next_naive = res
print(f"naive {lecture_naive:.4g}, honest {lecture_honest:.4g}, gap {lecture_gap:.4g}, "
      f"next naive {lecture_next_naive:.4g}")
for _name, _want in [("lecture_naive", 8.55), ("lecture_honest", 4.75),
                     ("lecture_gap", 3.8), ("lecture_next_naive", 10.45)]:
    _got = expect_float(globals()[_name], _name)
    record(f"q3_visible/{_name}", _got)
    expect_close(_got, _want, f"{_name} should be {_want} as in the lecture")
out = overestimation(np.array([0.0]), q_lecture, logged_lecture, np.array([False]), 0.95)
record("q3_visible/overestimation", out)
expect_array(out, (1,), "overestimation")
expect_close(out, [3.8], "overestimation is naive minus honest (not the other way round)")
print("TODO 3: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q3_hidden", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 3 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng = grading_rng("q3_hidden")
_B, _A = 25, 4
_m = _rng.random((_B, _A)) < 0.5
_m[:, 0] = True
# (at every seed a terminal and a non-terminal transition)
_case = (_rng.normal(size=_B), _rng.normal(0.0, 2.0, size=(_B, _A)), _m, np.r_[True, False, _rng.random(_B - 2) < 0.2], 0.9)


# TODO 3 on its own: while overestimation runs, the TD targets it calls are the grader's, so
# a mistake in TODO 1 or 2 costs their checks, not this one (the student's are put back after).
def _graders_naive(rewards, q_next, terminals, gamma):
    return np.asarray(rewards, float) + gamma * np.where(terminals, 0.0, np.asarray(q_next, float).max(1))

def _graders_in_data(rewards, q_next, next_support, terminals, gamma):
    m = np.asarray(next_support, bool)
    v = np.where(m.any(1), np.where(m, np.asarray(q_next, float), -np.inf).max(1), 0.0)
    return np.asarray(rewards, float) + gamma * np.where(terminals, 0.0, v)

_theirs = {_k: globals().get(_k) for _k in ("naive_td_target", "in_data_td_target")}
naive_td_target, in_data_td_target = _graders_naive, _graders_in_data
# worked_example on other next states: 3 to 5 actions, some logged, the max usually on an
# unlogged one (as in the lecture), once on a logged one (gap 0; that action climbs, as the
# docstring says); the climb is above every value. Then two fixed next states (at every seed)
# where the first logged action is not the best logged one and the max is unlogged and not
# a0, one of them with every value negative (a mask with 0, not -inf, lifts the honest target).
_examples = []
for _A in (3, 4, 5, 4):
    _row = _rng.normal(4.0, 3.0, size=_A)
    _lg = _rng.random(_A) < 0.4
    _lg[_rng.integers(_A)] = True
    if len(_examples) == 3:
        _lg[np.argmax(_row)] = True
    _examples.append((_row, _lg, float(_rng.uniform(0.5, 0.99)), float(_row.max() + _rng.uniform(0.5, 3.0))))
for _row, _lg in [([1.0, 8.0, 3.0, 5.0, 2.0], [True, False, False, True, False]),
                  ([-3.0, -1.0, -6.0, -2.0], [True, False, False, True])]:
    _row = np.array(_row)
    _examples.append((_row, np.array(_lg), float(_rng.uniform(0.5, 0.99)),
                      float(_row.max() + _rng.uniform(0.5, 3.0))))
_passed = [(_row.copy(), _lg.copy()) for _row, _lg, _g, _c in _examples]
try:
    _out = overestimation(*_case)
    _worked = [worked_example(_rp, _lp, _g, _c) for (_rp, _lp), (_row, _lg, _g, _c) in zip(_passed, _examples)]
finally:
    globals().update(_theirs)
del _graders_naive, _graders_in_data
assert all(np.array_equal(_rp, _e[0]) and np.array_equal(_lp, _e[1]) for (_rp, _lp), _e in zip(_passed, _examples)), (
    "worked_example changed the q_row or logged_row it was given (the caller's array): make the climb on a copy")
for _i, _res in enumerate(_worked):
    assert (isinstance(_res, (tuple, list)) or (isinstance(_res, np.ndarray) and _res.ndim == 1)) and len(_res) == 4, (
        "worked_example should return four numbers, (naive, honest, gap, next_naive)")
    record(f"q3_hidden/worked_example{_i}", np.array([expect_float(_v, "worked_example") for _v in _res]),
           hint="worked_example differs from the reference on another next state, run with correct TD targets "
                "(so it is TODO 3's own code): compute each number with your functions from q_row, "
                "logged_row, gamma and climbed_to, not from the lecture's values")
_out = expect_array(_out, (_B,), "overestimation")
assert np.all(_out >= -1e-12), ("overestimation is negative with correct TD targets (TODO 3's own code): "
                                "it is the naive target minus the in-data one")
record("q3_hidden/batch", _out, hint="overestimation differs from naive minus in-data target on a random batch, "
       "computed with correct TD targets (so it is TODO 3's own code): subtract in_data_td_target from "
       "naive_td_target and pass every argument through, terminals and gamma included")
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
_r, _q, _m, _t, _g = _case
_want = (_r + _g * np.where(_t, 0, _q.max(1))) - (_r + _g * np.where(_t, 0, np.where(_m, _q, -np.inf).max(1)))
expect_close(_out, _want, "overestimation differs from naive minus in-data target on a random batch")
for (_row, _lg, _g, _c), _res in zip(_examples, _worked):
    _n, _h = _g * _row.max(), _g * _row[_lg].max()
    expect_close(np.array(_res, dtype=float), [_n, _h, _n - _h, _g * _c],
                 "worked_example differs from the reference on another next state")
### END HIDDEN TESTS

# %% [markdown]
# ## 3. Why the error is biased upward, not just noisy
#
# An approximator's guesses about unseen actions have error in both directions. Say
# every estimate is unbiased: $\hat Q(a) = Q(a) + \varepsilon_a$ with
# $\mathbb E[\varepsilon_a]=0$. The max still picks whichever action got the luckiest
# positive error, so
#
# $$\mathbb E\big[\max_a \hat Q(a)\big] \;\ge\; \max_a \mathbb E\big[\hat Q(a)\big] = \max_a Q(a).$$
#
# (Jensen's inequality: the max is convex.) It is the effect behind Double DQN, but
# offline nothing ever pulls the fantasy back down.
#
# ### TODO 4 — Monte Carlo bias of the max
# Estimate $\mathbb E[\max_a \hat Q(a)] - \max_a Q(a)$ for given true values `q_true`
# and Gaussian noise of standard deviation `noise_std`.
# - Draw `n_trials` noisy copies of `q_true` with the generator `rng` (e.g. `rng.normal`).
# - Average the per-trial max, then subtract the true max.

# %% nbgrader={"grade": false, "grade_id": "q4_max_bias", "locked": false, "schema_version": 3, "solution": true, "task": false}
def max_bias(q_true, noise_std, n_trials, rng):
    """Monte Carlo estimate of E[max_a (q_true[a] + noise_a)] - max_a q_true[a].

    q_true:    (A,) float, the true action values
    noise_std: float, std of the zero-mean Gaussian estimation noise
    n_trials:  int, number of noisy draws
    rng:       np.random.Generator
    returns:   float, the estimated upward bias of the max
    """
    ### BEGIN SOLUTION
    q_true = np.asarray(q_true, dtype=float)
    noisy = q_true + rng.normal(0.0, noise_std, size=(n_trials, q_true.size))  # (N, A)
    return float(noisy.max(axis=1).mean() - q_true.max())
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q4_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 4.
b = max_bias(np.array([1.0, 2.0, 3.0]), 0.0, 100, np.random.default_rng(0))
record("q4_visible/no_noise", expect_float(b, "max_bias"), atol=1e-9)
expect_close(b, 0.0, "with no noise the max is exact: bias should be 0")
b = max_bias(np.array([4.0]), 1.0, 20000, np.random.default_rng(1))
record("q4_visible/one_action", expect_float(b, "max_bias"), atol=0.05)
expect_close(b, 0.0, "one action: the max of one unbiased estimate is unbiased (|bias| < 0.05)", atol=0.05)
b = max_bias(np.array([0.0, 0.0]), 1.0, 20000, np.random.default_rng(2))
record("q4_visible/two_actions", expect_float(b, "max_bias"), atol=0.03)
expect_close(b, 1 / np.sqrt(np.pi), "two equal actions with unit noise: E[max of 2 normals] = "
             "1/sqrt(pi) = 0.564; average the per-trial max, then subtract max(q_true)", atol=0.03)
print("TODO 4: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q4_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 4 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q4_hidden"), []
for _A, _s in [(4, 2.0), (8, 0.7), (16, 1.5)]:
    _q = _rng.normal(0.0, 0.5, size=_A)
    _q[1:3] = _q[0]                                  # ties, where the bias is largest
    _got = expect_float(max_bias(_q.copy(), _s, 40_000, np.random.default_rng(_rng.integers(2**32))), "max_bias")
    # 6 standard errors of a 40k-trial mean of the max (its std is below the noise std).
    record(f"q4_hidden/A{_A}", _got, atol=6 * _s / np.sqrt(40_000),
           hint=f"max_bias for {_A} actions and noise {_s} is off: average the per-trial max over "
                "noisy copies, then subtract the true max")
    _cases.append((_q, _s, _got))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_bias(q, s, n, rng):
    return float((q + rng.normal(0.0, s, size=(n, q.size))).max(1).mean() - q.max())

for _q, _s, _got in _cases:
    expect_close(_got, _ref_bias(_q, _s, 400_000, np.random.default_rng(0)), "max_bias is off on a random case",
                 atol=6 * _s / np.sqrt(40_000))
### END HIDDEN TESTS

# %% [markdown]
# How does the bias grow with the number of actions and the noise? Run the sweep
# (given). The bias grows like $\sigma\sqrt{2\ln A}$: more unseen actions, more chances
# for one lucky error; more noise, bigger lucky errors.

# %% nbgrader={"grade": false, "grade_id": "q4_sweep", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the bias of the max over A equal actions, for several noise levels.
n_actions_grid = [1, 2, 4, 8, 16, 32]
noise_grid = [0.5, 1.0, 2.0]
sweep_rng = np.random.default_rng(0)
bias_table = np.array([[max_bias(np.zeros(A), s, 4000, sweep_rng) for s in noise_grid]
                       for A in n_actions_grid])                      # (len(A), len(sigma))
print("A    " + "  ".join(f"sigma={s:<4}" for s in noise_grid))
for A, row in zip(n_actions_grid, bias_table):
    print(f"{A:<4} " + "  ".join(f"{v:10.3f}" for v in row))
fig, ax = plt.subplots(figsize=(5, 3))
for j, s in enumerate(noise_grid):
    ax.plot(n_actions_grid, bias_table[:, j], "o-", label=f"noise std {s}")
ax.set(xscale="log", xlabel="number of actions A", ylabel="E[max] - max (bias)",
       title="The max of unbiased estimates is biased upward")
ax.legend()
plt.show()

# %% [markdown]
# ## 4. The death spiral, for real
#
# The loop the lecture traces:
# 1. the max picks an OOD action whose Q is an over-optimistic guess;
# 2. that inflated guess becomes the target for $Q(s,a)$;
# 3. the policy prefers the OOD action: because its Q is now highest, the greedy policy
#    chooses it even more;
# 4. offline, nothing ever corrects it, and the next backup starts from a higher fantasy.
#
# In fitted Q-iteration the greedy policy is not a separate learner: it *is* the max in
# the target, $\pi(s') = \arg\max_{a'} Q(s',a')$. So step 3 can be measured: the share of
# backups whose greedy next action the log never took at $s'$, and how far that pick leads
# the best logged action. What this lab adds to the lecture's loop is *why* the fantasy
# climbs from one iteration to the next (the lecture's "the model extrapolates $a_0$ even
# higher"): the approximator. Every action's value is read off one weight vector, so
# fitting the logged $Q(s,a)$ to an inflated target moves the weights, and with them the
# extrapolated values of the actions the log never took. Below you watch both: the values
# running past anything a policy can earn, and the greedy policy moving off the data.
#
# **The data.** A robot in a corridor of 8 cells; reaching the last cell pays 1 and
# ends the episode. It can move `back` (−1), `wait` (0), `step` (+1) or `jump` (+2).
# The log came from a cautious controller that only ever waited or stepped, so `back`
# and `jump` never appear. No return can exceed $r_{\max}/(1-\gamma) = 10$ with $\gamma = 0.9$.
#
# **The approximator.** A one-hidden-layer ReLU network with a frozen random first
# layer: $Q_w(s,a) = \phi(s,a)^\top w$. Only the last layer $w$ is learned, so each
# fit of FQI is a regression of the targets $y$ on the logged features
# $\Phi$ (row $i$ is $\phi(s_i,a_i)^\top$), with a small penalty that keeps $w$ finite:
#
# $$w = \arg\min_w \; \sum_{i=1}^{B}\big(y_i - \phi(s_i,a_i)^\top w\big)^2 + \lambda\,\lVert w\rVert^2 .$$
#
# ReLUs extrapolate linearly in the action, which is what real networks do off the data.

# %% nbgrader={"grade": false, "grade_id": "fqi_data", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the logged dataset, its support, and the features.
data = load_dataset("ch02_corridor")
env = CorridorEnv()
n_states, n_actions = env.observation_space.n, env.action_space.n
moves = np.array(CorridorEnv.MOVES)
support = support_mask(data["observations"], data["actions"], n_states, n_actions)   # (S, A)
print(f"{len(data['actions'])} logged transitions; actions seen per state:")
for s in range(n_states):
    print(f"  cell {s}: " + ", ".join(n for n, ok in zip(CorridorEnv.ACTION_NAMES, support[s]) if ok))

GAMMA, RIDGE, N_ITERS, N_FEATURES = 0.9, 0.1, 25, 32


def fqi_inputs(data, feature_seed):
    """Features of the logged (s, a) pairs and of (s', every action), plus the support at s'."""
    phi = random_relu_features(N_FEATURES, feature_seed, n_states)
    B = len(data["actions"])
    phi_sa = phi(data["observations"], moves[data["actions"]])                          # (B, H)
    phi_next = np.stack([phi(data["next_observations"], np.full(B, m)) for m in moves], 1)  # (B, A, H)
    return phi_sa, phi_next, support[data["next_observations"]]                          # (B, A)

# %% [markdown]
# ### TODO 5 — fitted Q-iteration, naive and in-data
# Starting from $w = 0$, repeat `n_iters` times: compute the targets from the current
# $w$ with **your** TD-target function (naive, or in-data when `in_sample=True`), record
# their mean, then refit $w$: the minimiser of the penalised loss above, with
# $\lambda$ = `ridge`.
# - $Q_w(s', a') = $ `phi_next @ w` has shape (B, A).
# - The refit is yours to derive: set the gradient of the loss with respect to $w$ to
#   zero and solve the linear system you get (`np.linalg.solve`, not an inverse). Mind
#   the factors of 2: both terms have one.

# %% nbgrader={"grade": false, "grade_id": "q5_fitted_q_iteration", "locked": false, "schema_version": 3, "solution": true, "task": false}
def fitted_q_iteration(phi_sa, phi_next, rewards, terminals, next_support, gamma,
                       n_iters, ridge, in_sample):
    """Linear fitted Q-iteration on a fixed log.

    phi_sa:       (B, H) features of the logged (s, a)
    phi_next:     (B, A, H) features of (s', a') for every action a'
    rewards:      (B,), terminals: (B,) bool, next_support: (B, A) bool
    gamma:        float discount; n_iters: int
    ridge:        float, the weight lambda of the penalty on |w|^2 in each fit
    in_sample:    False -> naive max over all actions; True -> max over logged actions
    returns:      (w, mean_targets): w (H,) the last fit, mean_targets (n_iters,) the
                  mean TD target used at each iteration (iteration 0 uses w = 0)
    """
    ### BEGIN SOLUTION
    H = phi_sa.shape[1]
    gram = phi_sa.T @ phi_sa + ridge * np.eye(H)                      # (H, H)
    w = np.zeros(H)
    mean_targets = np.zeros(n_iters)
    for k in range(n_iters):
        q_next = phi_next @ w                                         # (B, A)
        if in_sample:
            y = in_data_td_target(rewards, q_next, next_support, terminals, gamma)
        else:
            y = naive_td_target(rewards, q_next, terminals, gamma)    # (B,)
        mean_targets[k] = y.mean()
        w = np.linalg.solve(gram, phi_sa.T @ y)                       # (H,)
    return w, mean_targets
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q5_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 5: one transition, one feature; the unlogged action has
# feature 2 (it extrapolates twice as far). r = 1, gamma = 0.5, no ridge.
# Naive: w = 0 -> y = 1 -> w = 1 -> y = 1 + 0.5 * 2 = 2 -> w = 2 -> y = 3 ...
# In-data: y = 1, 1.5, 1.75, ... -> 2.
_args = dict(phi_sa=np.array([[1.0]]), phi_next=np.array([[[1.0], [2.0]]]), rewards=np.array([1.0]),
             terminals=np.array([False]), next_support=np.array([[True, False]]),
             gamma=0.5, n_iters=4, ridge=0.0)
res = fitted_q_iteration(**_args, in_sample=False)
assert isinstance(res, tuple) and len(res) == 2, "fitted_q_iteration should return (w, mean_targets)"
w, tgt = res
record("q5_visible/naive", tgt)
expect_array(np.asarray(w, float), (1,), "w")
expect_array(tgt, (4,), "mean_targets")
expect_close(tgt, [1, 2, 3, 4], "naive targets should be 1, 2, 3, 4: record the mean target *before* "
             "each refit, starting from w = 0, and max over both actions")
tgt = fitted_q_iteration(**_args, in_sample=True)[1]
record("q5_visible/in_data", tgt)
expect_close(tgt, [1, 1.5, 1.75, 1.875],
             "in-data targets should be 1, 1.5, 1.75, 1.875: only the logged action is maxed over")
print("TODO 5: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q5_hidden", "locked": true, "points": 3, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 5 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q5_hidden"), []
_B, _A, _H = 30, 3, 5
_m = _rng.random((_B, _A)) < 0.5
_m[:, 1] = True
# (at every seed a terminal and a non-terminal transition: a target that bootstraps terminals differs)
_case = (_rng.random((_B, _H)), _rng.random((_B, _A, _H)) * 1.5, _rng.normal(size=_B),
         np.r_[True, False, _rng.random(_B - 2) < 0.2], _m, 0.8, 6, 0.5)


# TODO 5 on its own: while fitted_q_iteration runs, the TD targets it calls are the grader's, so
# a mistake in TODO 1 or 2 costs their checks, not this one (the student's are put back after).
def _graders_naive(rewards, q_next, terminals, gamma):
    return np.asarray(rewards, float) + gamma * np.where(terminals, 0.0, np.asarray(q_next, float).max(1))

def _graders_in_data(rewards, q_next, next_support, terminals, gamma):
    m = np.asarray(next_support, bool)
    v = np.where(m.any(1), np.where(m, np.asarray(q_next, float), -np.inf).max(1), 0.0)
    return np.asarray(rewards, float) + gamma * np.where(terminals, 0.0, v)

_theirs = {_k: globals().get(_k) for _k in ("naive_td_target", "in_data_td_target")}
naive_td_target, in_data_td_target = _graders_naive, _graders_in_data
try:
    _runs = [(_ins, fitted_q_iteration(*_case, _ins)) for _ins in (False, True)]
finally:
    globals().update(_theirs)
del _graders_naive, _graders_in_data
for _ins, _res in _runs:
    assert isinstance(_res, tuple) and len(_res) == 2, "fitted_q_iteration should return (w, mean_targets)"
    _w, _y = _res
    expect_array(_y, (6,), "mean_targets")
    _hint = (f"fitted_q_iteration(in_sample={_ins}) differs from the reference on random features, run with "
             "correct TD targets (so it is TODO 5's own loop): check the ridge term, which target in_sample "
             "picks, that terminals and next_support are passed through, when you record the mean target, and "
             "that you compute in float64 (NumPy's default), not float32")
    record(f"q5_hidden/targets_in_sample_{_ins}", _y, hint=_hint)
    record(f"q5_hidden/w_in_sample_{_ins}", np.asarray(_w, dtype=float), hint=_hint)
    _cases.append((_ins, _w, _y))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_fqi(P, P2, r, t, m, g, n, lam, ins):
    G = P.T @ P + lam * np.eye(P.shape[1])
    w, out = np.zeros(P.shape[1]), []
    for _ in range(n):
        q = P2 @ w
        v = np.where(m.any(1), np.where(m, q, -np.inf).max(1), 0.0) if ins else q.max(1)
        y = r + g * np.where(t, 0.0, v)
        out.append(y.mean())
        w = np.linalg.solve(G, P.T @ y)
    return w, np.array(out)

for _ins, _w, _y in _cases:
    _w_ref, _y_ref = _ref_fqi(*_case, _ins)
    expect_close(_y, _y_ref, f"fitted_q_iteration(in_sample={_ins}) targets differ from the reference")
    expect_close(_w, _w_ref, f"fitted_q_iteration(in_sample={_ins}) final w differs from the reference")
### END HIDDEN TESTS

# %% [markdown]
# Now run both on the corridor log and plot the mean target against iteration
# (given). The y axis is logarithmic.

# %% nbgrader={"grade": false, "grade_id": "fqi_run", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: naive vs in-data fitted Q-iteration on the corridor log.
FEATURE_SEED = 0
naive_curve = in_data_curve = None   # filled by your fitted_q_iteration below
phi_sa, phi_next, next_support = fqi_inputs(data, FEATURE_SEED)
fqi_args = (phi_sa, phi_next, data["rewards"], data["terminals"], next_support, GAMMA, N_ITERS, RIDGE)
_, naive_curve = fitted_q_iteration(*fqi_args, in_sample=False)
_, in_data_curve = fitted_q_iteration(*fqi_args, in_sample=True)
value_bound = 1.0 / (1.0 - GAMMA)

print("iter   naive mean target   in-data mean target")
for k in range(0, N_ITERS, 4):
    print(f"{k:4d}   {naive_curve[k]:17.4g}   {in_data_curve[k]:19.4f}")
fig, ax = plt.subplots(figsize=(6, 3.5))
ax.plot(np.maximum(naive_curve, 1e-3), color="tab:orange", label="naive max (all actions)")
ax.plot(np.maximum(in_data_curve, 1e-3), color="teal", label="in-data max (logged actions)")
ax.axhline(value_bound, ls="--", color="gray", label=r"$r_{max}/(1-\gamma)$: no return is higher")
ax.set(yscale="log", xlabel="FQI iteration", ylabel="mean TD target",
       title="The death spiral: naive values diverge, in-data values stay bounded")
ax.legend(fontsize=8)
plt.show()

# %% [markdown]
# Now step 3, on the same run (given): after each naive fit, the greedy action at the next
# state of every non-terminal logged transition, whether the log ever took it there, and
# its lead $\max_{a'} Q(s',a') - \max_{a'\,\text{logged}} Q(s',a')$. The cell reruns **your**
# `fitted_q_iteration` for 1, 2, ... fits to read off each fit's weights.

# %% nbgrader={"grade": false, "grade_id": "fqi_greedy", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the lecture's step 3 measured: how often the naive greedy policy leaves the data.
def greedy_off_data(fqi, args, n_fits):
    """After each of fits 1 ... n_fits of naive FQI (``fqi`` is your fitted_q_iteration),
    over the non-terminal backups: (share whose greedy next action is unlogged at s',
    mean lead of the greedy value over the best logged value). Both (n_fits,)."""
    phi_sa, phi_next, rewards, terminals, next_support, gamma, _, ridge = args
    live, rows = ~np.asarray(terminals, bool), np.arange(len(rewards))
    share, lead = np.zeros(n_fits), np.zeros(n_fits)
    for k in range(1, n_fits + 1):
        w = np.asarray(fqi(phi_sa, phi_next, rewards, terminals, next_support, gamma, k, ridge,
                           in_sample=False)[0], dtype=float)
        q = phi_next @ w                                                      # (B, A)
        share[k - 1] = np.mean(~next_support[rows, q.argmax(axis=1)][live])
        lead[k - 1] = np.mean((q.max(axis=1) - np.where(next_support, q, -np.inf).max(axis=1))[live])
    return share, lead


ood_share, ood_lead = greedy_off_data(fitted_q_iteration, fqi_args, N_ITERS)
print("fit   greedy next action outside the data   its lead over the best logged action")
for k in [0, 1, 2, 3, 4] + list(range(8, N_ITERS, 4)):
    print(f"{k + 1:3d}   {ood_share[k]:35.0%}   {ood_lead[k]:36.4g}")
fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.2))
ax1.plot(np.arange(1, N_ITERS + 1), ood_share, "o-", color="tab:orange")
ax1.set(ylim=(0, 1.05), xlabel="naive FQI fit", ylabel="share of backups",
        title="greedy next action outside the data")
ax2.plot(np.arange(1, N_ITERS + 1), np.maximum(ood_lead, 1e-3), "o-", color="tab:orange")
ax2.set(yscale="log", xlabel="naive FQI fit", ylabel="mean lead",
        title="how far the OOD pick leads the data")
plt.tight_layout()
plt.show()

# %% [markdown]
# Read the two panels against the lecture's step 3. After the first fit the targets are
# just the rewards, and at some next states the greedy action is still a logged one. From
# the third fit on, at least 80% of the backups' max lands on a move the log never took
# there (at a few next states the pick flips between fits, so the share can alternate), and
# the share ends higher than it started. A share cannot grow past 100%, so
# "chooses it even more" shows up in the right panel too: the greedy pick's lead over the
# best logged action keeps growing, by orders of magnitude (it zig-zags from one fit to the
# next, but after the fifth fit it is always higher than two fits before). The policy
# commits to the unseen moves early, then prefers them by an ever larger margin, and it is
# the approximator's extrapolation, fed by those very backups, that widens the margin.

# %% [markdown]
# Is that one unlucky network? Repeat with 20 different random first layers (given):

# %% nbgrader={"grade": false, "grade_id": "fqi_seeds", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the same experiment over 20 feature seeds.
finals = []
for seed in range(20):
    args = fqi_inputs(data, seed)
    a = (*args[:2], data["rewards"], data["terminals"], args[2], GAMMA, N_ITERS, RIDGE)
    finals.append((fitted_q_iteration(*a, in_sample=False)[1][-1],
                   fitted_q_iteration(*a, in_sample=True)[1].max()))
finals = np.array(finals)
print(f"naive above the bound {value_bound:g} after {N_ITERS} iterations: "
      f"{int((finals[:, 0] > value_bound).sum())}/20 networks")
print(f"in-data ever above the bound: {int((finals[:, 1] > value_bound).sum())}/20 networks "
      f"(largest in-data mean target {finals[:, 1].max():.3f})")

# %% nbgrader={"grade": true, "grade_id": "q6_spiral", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Visible checks: the spiral, measured with your fitted_q_iteration.
expect_array(naive_curve, (N_ITERS,), "naive_curve")
expect_array(in_data_curve, (N_ITERS,), "in_data_curve")
record("q6_spiral/naive_curve", naive_curve,
       hint="naive FQI's mean targets on the corridor log differ from the reference's (beyond a relative "
            "1e-6): it runs your naive_td_target (TODO 1) in your fitted_q_iteration (TODO 5). If either "
            "failed its checks, fix it first; if both passed, check that TODO 5 computes in float64 (NumPy's default), "
            "not float32: the diverging naive spiral amplifies rounding errors")
record("q6_spiral/in_data_curve", in_data_curve,
       hint="in-data FQI's mean targets on the corridor log differ from the reference's (beyond a relative "
            "1e-6): it runs your in_data_td_target (TODO 2) in your fitted_q_iteration (TODO 5). If either "
            "failed its checks, fix it first; if both passed, check that TODO 5 computes in float64 (NumPy's default), not float32")
assert naive_curve[-1] > value_bound, (
    f"naive FQI should end above r_max/(1-gamma) = {value_bound:g} (a value no policy can earn); "
    f"got {naive_curve[-1]:.3g}: does your naive target (TODO 1) max over all actions?")
assert np.all(np.diff(naive_curve[5:]) > 0), ("naive mean targets should keep growing after iteration 5: "
                                              "check TODO 1's target and TODO 5's loop")
expect_array(ood_share, (N_ITERS,), "ood_share")
record("q6_spiral/ood_share", ood_share, atol=1e-9,
       hint="the naive greedy policy's choices on the corridor log differ from the reference: they come from "
            "your fitted_q_iteration (TODO 5) and naive_td_target (TODO 1). If either failed its checks, fix it "
            "first; if both passed, check that TODO 5 computes in float64 (NumPy's default), not float32")
assert ood_share[-1] > ood_share[0] and ood_share[2:].min() >= 0.8, (
    "the naive greedy next action should leave the data in at least 80% of the backups from the third fit "
    f"on, and more often at the end than after the first fit; got {np.round(ood_share, 2)}: check that "
    "TODO 5 returns the weights of its last fit and that TODO 1 maxes over all actions")
assert np.all(ood_lead[7:] > ood_lead[5:-2]), (
    "the OOD pick's lead over the best logged action should be higher than two fits before, after the "
    "fifth fit: check TODO 1's max and TODO 5's loop")
assert in_data_curve.max() <= value_bound, (
    f"in-data FQI should stay below {value_bound:g}; got {in_data_curve.max():.3g}: "
    "does your in-data target (TODO 2) ignore unlogged actions?")
print("The spiral: visible checks passed; hidden checks run when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
_, _y_ref = _ref_fqi(phi_sa, phi_next, data["rewards"], data["terminals"], next_support,
                     GAMMA, N_ITERS, RIDGE, True)
expect_close(in_data_curve, _y_ref, "in-data FQI on the corridor log differs from the reference", rtol=1e-6)
_, _y_ref = _ref_fqi(phi_sa, phi_next, data["rewards"], data["terminals"], next_support,
                     GAMMA, N_ITERS, RIDGE, False)
expect_close(naive_curve, _y_ref, "naive FQI on the corridor log differs from the reference", rtol=1e-6)
_live, _rows, _share = ~data["terminals"].astype(bool), np.arange(len(data["actions"])), []
for _k in range(1, N_ITERS + 1):
    _q = phi_next @ _ref_fqi(phi_sa, phi_next, data["rewards"], data["terminals"], next_support,
                             GAMMA, _k, RIDGE, False)[0]
    _share.append(np.mean(~next_support[_rows, _q.argmax(1)][_live]))
expect_close(ood_share, _share, "the naive greedy policy's share of OOD picks differs from the reference", atol=1e-9)
### END HIDDEN TESTS

# %% [markdown]
# ## 5. The demo: the max chases the fantasy
#
# Three actions at $s'$. The teal bar $a_1$ is in the data, pinned at its true value 5.
# The grey OOD bars $a_0, a_2$ extrapolate. **Naive backup**: the max picks the highest
# OOD bar, and the approximator's generalisation pushes the OOD bars further up, so the
# warm target line $\gamma\max_a Q(s',a)$ runs away. **Conservative backup**: a penalty
# pushes the OOD bars below the in-data value, the max settles on $a_1$ and the target
# settles at $0.95 \times 5 = 4.75$.

# %% nbgrader={"grade": false, "grade_id": "demo", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the interactive demo (a static figure is shown where widgets cannot run).
demos.ood_backup_demo()

# %% [markdown]
# ## 6. Check your understanding
#
# **Question 1.** In the offline TD target $r + \gamma\max_{a'} Q(s',a')$, why is the
# error biased upward rather than just being random noise?
#
# The options are shown by the cell below (their order changes from term to term).
#
# Set `answer_bias_question` to the letter of your answer.

# %% nbgrader={"grade": false, "grade_id": "q7_options", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the question's options.
Q7 = Choices("ch02-q7", {
    "always_overestimate": r"Function approximators always overestimate inputs they have not seen.",
    "discount": r"The discount $\gamma$ multiplies the noise at every backup.",
    "max_unseen": (r"The max selects whichever action got the most positive error, and offline no "
          r"real reward ever corrects those unseen actions, so the inflation feeds the next "
          r"backup."),
    "noisy_rewards": r"The logged rewards are noisy, and noise in rewards is always positive."})
Q7.show()

# %% nbgrader={"grade": false, "grade_id": "q7_answer", "locked": false, "schema_version": 3, "solution": true, "task": false}
answer_bias_question = None   # a letter shown above, e.g. "A"
### BEGIN SOLUTION
answer_bias_question = Q7.letter("max_unseen")
### END SOLUTION

# %% nbgrader={"grade": true, "grade_id": "q7_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
record("q7", expect_choice(answer_bias_question, Q7.letters, "answer_bias_question"),
       hint="not quite: reread why unbiased noise becomes a bias under a max")
print("Question 1: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert answer_bias_question == Q7.letter("max_unseen"), (
    "not quite: unbiased noise becomes a bias because the max picks the luckiest error, "
    "and offline nothing corrects it")
### END HIDDEN TESTS

# %% [markdown]
# **Question 2.** In the worked example, the next iteration extrapolates
# $Q(s',a_0)$ to 11 while $a_1$ stays at its true value 5. By how much does the naive
# target now exceed the honest one (with $\gamma = 0.95$, $r = 0$)? Compute it with your
# functions or by hand.

# %% nbgrader={"grade": false, "grade_id": "q8_answer", "locked": false, "schema_version": 3, "solution": true, "task": false}
answer_next_gap = None   # a float
### BEGIN SOLUTION
answer_next_gap = float(overestimation(np.array([0.0]), np.array([[11.0, 5.0, 7.0]]),
                                       logged_lecture, np.array([False]), 0.95)[0])
### END SOLUTION

# %% nbgrader={"grade": true, "grade_id": "q8_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
record("q8", expect_float(answer_next_gap, "answer_next_gap"), atol=1e-6,
       hint="not quite: compare the naive and the honest target after the extrapolation")
print("Question 2: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
expect_close(answer_next_gap, 0.95 * 11 - 0.95 * 5, "answer_next_gap: the gap is 0.95 x (11 - 5)", atol=1e-6)
### END HIDDEN TESTS

# %% [markdown]
# ## What to remember
# - The leak is one line: the $\max_{a'}$ in the target evaluates actions the log never took.
# - A max over noisy estimates is biased upward, more so with more actions and more noise.
# - Offline, that bias compounds through bootstrapping: the death spiral. The greedy policy
#   (the max in the target) moves onto the unlogged actions and prefers them by a growing
#   margin, and the approximator's extrapolation, fitted to those targets, feeds the margin.
# - Restricting the backup to logged actions keeps the values honest, and is the seed of
#   every fix in the chapters ahead (constraints, CQL, IQL).

# %% [markdown]
# ## Before you submit
# Save the notebook (Ctrl+S), then press **Check my notebook**: it runs the saved file from
# the top in a fresh kernel, as grading will, and lists every graded cell by its heading.
# Hidden checks run only when your notebook is graded, so a clean report is not full marks.

# %% nbgrader={"grade": false, "grade_id": "self_check", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the course's own check of your saved notebook (the report of `python -m labkit.validate`).
from labkit.validate import self_check
self_check("ch02_ood_overestimation.ipynb")
