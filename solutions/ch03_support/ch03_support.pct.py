# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Chapter 3 — The data, the behavior policy, and support
#
# *Offline Reinforcement Learning, lecture 17 — code lab 3.*
#
# To talk about "actions in the data" precisely we need one piece of vocabulary: the
# **behavior policy** $\pi_\beta(a|s)$, the distribution of actions that actually
# appear in the log. An action is *in support* where $\pi_\beta$ is meaningfully
# positive and *out of distribution* (OOD) where $\pi_\beta \approx 0$. In this lab you
# estimate $\pi_\beta$ from a log, draw its support, measure how far a policy strays
# from it, and then test the tempting escape hatch "just collect more data".
#
# **You will**
# 1. estimate $\pi_\beta(a|s)$ from logged (state, action) counts, with and without
#    smoothing;
# 2. mark which actions are in support (estimated $\pi_\beta \ge$ a threshold);
# 3. measure distributional shift: the probability a policy puts on OOD actions, and
#    its KL divergence from $\pi_\beta$;
# 4. let an optimizer climb a learned reward model and compare what the model promises
#    at its peak with the true reward there;
# 5. show that 10x, 100x, 1000x more data from the same $\pi_\beta$ does not close that
#    gap, while data with wider coverage does.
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

from labkit import support
from labkit.checks import expect_array, expect_choice, expect_close, expect_float, grading_rng, record
from labkit.term import Choices, term_int
from labkit.support import expect_mask

# %% [markdown]
# ## 1. The behavior policy $\pi_\beta$
#
# The fixed log was collected by *some* policy: a human teleoperator, an old
# controller, a mixture of many. Whatever it was, call it the behavior policy
# $\pi_\beta(a|s)$: the distribution of actions that actually appear in the dataset at
# each state. The dataset $\mathcal D$ is samples from it.
#
# We never get to see $\pi_\beta$ itself, only the log, so we estimate it by counting:
# split the action axis into bins, count how often each (state, action bin) pair was
# logged, and normalise each state's counts into a distribution over the bins. A state
# the log never visited has no counts at all, and a bin it never tried at a state gets
# probability 0 there. **Additive (Laplace) smoothing** adds a pseudo-count to every
# (state, bin) before normalising, so no estimate is ever exactly 0. Section 3 shows
# what that does to a divergence from $\pi_\beta$.
#
# **The world of this lab.** One state and a continuous action $a \in [-1, 1]$ (the
# lecture's action axis): the $S = 1$ case of $\pi_\beta(a|s)$. The logger was
# cautious: it only ever acted in a hump around $a = -0.6$. Each logged interaction is
# an action and its noisy reward. `support.BIN_EDGES` cuts $[-1, 1]$ into 40 bins of
# width 0.05.
#
# A toy log you can check by hand comes with it: 5 actions
# $(0.1, 0.2, 0.6, 0.9, 1.0)$ in 4 bins $[0, 0.5), [0.5, 1), [1, 1.5), [1.5, 2]$,
# logged at states $(0, 0, 0, 1, 1)$ of a world with 3 states (state 2 never visited).

# %% nbgrader={"grade": false, "grade_id": "world", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the chapter's log (2000 interactions from the narrow pi_beta) and the toy log.
LOG_SEED = term_int("ch03-log", 0, 0, 10_000)       # one log per term
log_actions, log_rewards = support.sample_log(2000, "narrow", seed=LOG_SEED)
bin_edges = support.BIN_EDGES                       # (41,): 40 bins over [-1, 1]
toy_actions = np.array([0.1, 0.2, 0.6, 0.9, 1.0])
toy_edges = np.array([0.0, 0.5, 1.0, 1.5, 2.0])
toy_states = np.array([0, 0, 0, 1, 1])              # 3 states; state 2 is never visited
print(f"{log_actions.size} logged actions, from {log_actions.min():.2f} to {log_actions.max():.2f} "
      f"(mean {log_actions.mean():.2f}); the axis runs from {bin_edges[0]:g} to {bin_edges[-1]:g}")

# %% [markdown]
# ### TODO 1 — estimate $\pi_\beta(a|s)$ from the log
# Write `estimate_pi_beta`: for each state, the fraction of the actions logged at that
# state that fall in each bin, after adding `smoothing` to every count.
# - Count per state: row $s$ bins the actions logged at state $s$ by `np.histogram`'s
#   rule (bin $k$ is $[e_k, e_{k+1})$, the last also holds its right edge; the edges
#   need not be evenly spaced).
# - Add `smoothing` to every count of every state, *then* normalise each row by its own
#   total (per state, not over the whole log): a probability per bin, not a density.
# - A row whose total is 0 (a state never visited, no smoothing) is a row of zeros:
#   do not let $0 / 0$ turn into `nan`.

# %% nbgrader={"grade": false, "grade_id": "q1_estimate_pi_beta", "locked": false, "schema_version": 3, "solution": true, "task": false}
def estimate_pi_beta(states, actions, bin_edges, n_states, smoothing=0.0):
    """Count estimate of the behavior policy pi_beta(a|s): one row per state.

    states:    (N,) int in [0, n_states), the state of each logged interaction
    actions:   (N,) float, the logged actions, all inside [bin_edges[0], bin_edges[-1]]
    bin_edges: (K+1,) float, increasing (not necessarily evenly spaced)
    n_states:  int S, the number of states (some may never appear in the log)
    smoothing: float >= 0, the additive (Laplace) pseudo-count given to every (state, bin)
    returns:   (S, K) float; row s is (counts[s] + smoothing) / its total, the estimated
               pi_beta(.|s) as a probability per bin (each visited row sums to 1)

    A state the log never visits has no evidence. With smoothing > 0 its row holds the
    pseudo-counts alone, so it is uniform (1/K per bin). With smoothing = 0 its row is all
    zeros (it sums to 0, not 1): no action there is in support, which is the honest
    answer. A uniform row would claim that every action is supported at a state nobody
    has seen, and 0/0 would give nan.

    Smoothing and KL: with smoothing > 0 every bin has a positive estimate, so
    KL(pi || pi_beta_hat) is finite for every policy pi. But a bin the log never tried at
    state s then holds smoothing / (N_s + K * smoothing), a number set by the smoothing
    and not by the data: the KL turns finite while the support gap is still there.
    Smoothing hides the gap; it does not close it.
    """
    ### BEGIN SOLUTION
    states, actions = np.asarray(states), np.asarray(actions, dtype=float)
    counts = np.stack([np.histogram(actions[states == s], bins=bin_edges)[0]
                       for s in range(n_states)]).astype(float)              # (S, K) logged counts
    counts = counts + smoothing                                              # Laplace pseudo-counts
    totals = counts.sum(axis=1, keepdims=True)                               # (S, 1) per state
    return np.divide(counts, totals, out=np.zeros_like(counts), where=totals > 0)   # (S, K)
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q1_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 1 on the toy log.
# One state (S = 1): counts 2, 2, 1, 0 out of 5.
p = estimate_pi_beta(np.zeros(5, dtype=int), toy_actions, toy_edges, 1)
record("q1_visible/toy", p)
expect_array(p, (1, 4), "estimate_pi_beta")
expect_close(p.sum(), 1.0, "the estimate should sum to 1: divide the counts by the number of logged actions "
             "(a probability per bin, not a density)")
expect_close(p[0], [0.4, 0.4, 0.2, 0.0], "toy log: 2 of 5 actions in [0, 0.5), 2 in [0.5, 1), and 1.0 "
             "belongs to [1, 1.5) (a bin holds its left edge)")
p = estimate_pi_beta(np.zeros(2, dtype=int), np.array([2.0, 0.25]), toy_edges, 1)
record("q1_visible/right_edge", p)
expect_close(p, [[0.5, 0.0, 0.0, 0.5]], "the last bin holds its right edge: 2.0 belongs to [1.5, 2]")
# Three states: state 0 logged 0.1, 0.2, 0.6; state 1 logged 0.9, 1.0; state 2 nothing.
p = estimate_pi_beta(toy_states, toy_actions, toy_edges, 3)
record("q1_visible/by_state", p)
if p is not None and np.isnan(np.asarray(p, dtype=float)).any():
    raise AssertionError("estimate_pi_beta holds nan: state 2 was never visited, so its total is 0; "
                         "without smoothing return a row of zeros there, not 0 / 0")
expect_array(p, (3, 4), "estimate_pi_beta")
expect_close(p[:2].sum(axis=1), [1.0, 1.0], "each visited state's row should sum to 1: normalise each row "
             "by its own total (per state, not over the whole log)")
expect_close(p, [[2 / 3, 1 / 3, 0, 0], [0, 0.5, 0.5, 0], [0, 0, 0, 0]],
             "state 0: 2 of its 3 actions in [0, 0.5), 1 in [0.5, 1); state 1: 0.9 and 1.0 fall in "
             "[0.5, 1) and [1, 1.5); state 2 has no evidence: a row of zeros")
# The same log with smoothing 1: counts + 1 per (state, bin), then normalise each row.
p = estimate_pi_beta(toy_states, toy_actions, toy_edges, 3, smoothing=1.0)
record("q1_visible/by_state_smoothed", p)
expect_array(p, (3, 4), "estimate_pi_beta with smoothing")
expect_close(p, [[3 / 7, 2 / 7, 1 / 7, 1 / 7], [1 / 6, 2 / 6, 2 / 6, 1 / 6], [0.25, 0.25, 0.25, 0.25]],
             "with smoothing 1 add 1 to every count *before* normalising: state 0 has 3, 2, 1, 1 out of 7, "
             "state 1 has 1, 2, 2, 1 out of 6, and the unvisited state 2 becomes uniform")
print("TODO 1: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q1_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 1 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q1_hidden"), []
for _S, _K, _N, _smoothing, _narrow in [(1, 8, 64, 0.0, False), (3, 40, 1000, 0.0, True), (4, 5, 7, 0.0, False),
                                         (5, 12, 300, 0.5, True), (3, 6, 40, 1.0, False)]:
    _edges = np.sort(_rng.uniform(-2.0, 2.0, _K + 1))                 # uneven bins
    if _narrow:                                                        # a hump: many empty bins
        _a = np.clip(_rng.normal(_edges[_K // 3], 0.1, _N), _edges[0], _edges[-1])
    else:
        _a = _rng.uniform(_edges[0], _edges[-1], _N)
    _a[:3] = _edges[[0, 1, -1]]                                        # actions exactly on edges
    _s = _rng.integers(0, max(_S - 1, 1), _N)                          # with S > 1 the last state is never visited
    _out = expect_array(estimate_pi_beta(_s.copy(), _a.copy(), _edges.copy(), _S, _smoothing), (_S, _K),
                        "estimate_pi_beta")
    record(f"q1_hidden/case{len(_cases)}", _out,
           hint="estimate_pi_beta differs from the reference on a random log (several states, uneven bins, "
                "with and without smoothing, a state never visited): count each state's actions with the "
                "bin edges you are given (np.histogram's rule), add the smoothing to every count, then "
                "normalise each state's row by its own total (a row of zeros if that total is 0)")
    _cases.append((_s, _a, _edges, _S, _smoothing, _out))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_pi_beta(s, a, edges, S, smoothing):
    counts = np.histogram2d(s, a, bins=[np.arange(S + 1) - 0.5, edges])[0] + smoothing   # (S, K)
    totals = counts.sum(axis=1, keepdims=True)
    return np.where(totals > 0, counts / np.where(totals > 0, totals, 1.0), 0.0)

for _s, _a, _edges, _S, _smoothing, _out in _cases:
    expect_close(_out, _ref_pi_beta(_s, _a, _edges, _S, _smoothing),
                 "estimate_pi_beta differs from the reference on a random log")
### END HIDDEN TESTS

# %% [markdown]
# The chapter's world has one state, so its $\hat\pi_\beta$ is the single row of the
# $S = 1$ estimate (given). The experiments below use this helper, and through it your
# `estimate_pi_beta`; the hidden checks of the later TODOs put a correct estimate in its
# place while they run, so a mistake here costs this TODO's points, not theirs.

# %% nbgrader={"grade": false, "grade_id": "one_state", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the one-state world is the S = 1 case of estimate_pi_beta.
def pi_beta_one_state(actions, bin_edges, smoothing=0.0):
    """Estimated pi_beta over the action bins of a one-state log: (K,), row 0 of the S = 1 estimate."""
    actions = np.asarray(actions, dtype=float)
    return estimate_pi_beta(np.zeros(actions.size, dtype=int), actions, bin_edges, 1, smoothing)[0]


# %% [markdown]
# Your estimate of the chapter's log against the true hump (given). The bars are
# drawn as densities (probability / bin width) so they sit on the true curve.

# %% nbgrader={"grade": false, "grade_id": "pi_beta_plot", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the estimated behavior policy of the chapter's log.
pi_beta_hat = None   # filled by your estimate_pi_beta below
pi_beta_hat = pi_beta_one_state(log_actions, bin_edges)             # (40,)
print(f"estimated pi_beta: sums to {pi_beta_hat.sum():.3f}; largest bin {pi_beta_hat.max():.3f}; "
      f"{int((pi_beta_hat == 0).sum())} of {pi_beta_hat.size} bins were never tried")
fig, ax = plt.subplots(figsize=(6, 3), layout="constrained")
support.plot_behaviour(ax, bin_edges, pi_beta_hat)
ax.set_title(r"The log only covers a hump of the action axis")
plt.show()

# %% [markdown]
# ## 2. In support and out of distribution
#
# An action $a$ at state $s$ is **in-distribution (in-support)** if $\pi_\beta(a|s)$ is
# meaningfully positive: the log contains examples of it. It is
# **out-of-distribution (OOD)** if $\pi_\beta(a|s) \approx 0$: the log essentially
# never tried it. "Meaningfully positive" needs a number: here, a bin is in support if
# it holds at least a fraction `threshold` of the log (the chapter uses
# `support.SUPPORT_THRESHOLD` = 0.01, 1% of the log).
#
# ### TODO 2 — the support mask
# Write `in_support`: True for the bins whose **estimated** $\pi_\beta$ (your
# `estimate_pi_beta`, through `pi_beta_one_state`) is at least `threshold`.
# - The threshold is a fraction of the log, not a number of actions.
# - A bin exactly at the threshold is in support ($\ge$).

# %% nbgrader={"grade": false, "grade_id": "q2_in_support", "locked": false, "schema_version": 3, "solution": true, "task": false}
def in_support(actions, bin_edges, threshold):
    """Which action bins the log supports.

    actions:   (N,) float, the logged actions
    bin_edges: (K+1,) float
    threshold: float, the smallest estimated pi_beta (a fraction of the log) that counts
    returns:   (K,) bool, True where the estimated pi_beta >= threshold
    """
    ### BEGIN SOLUTION
    return pi_beta_one_state(actions, bin_edges) >= threshold          # (K,)
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q2_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 2 on the toy log (estimated pi_beta = 0.4, 0.4, 0.2, 0).
m = in_support(toy_actions, toy_edges, 0.3)
record("q2_visible/threshold_0.3", m)
expect_mask(m, (4,), "in_support")
assert m.tolist() == [True, True, False, False], (
    f"with threshold 0.3 only the two bins holding 40% of the log are in support, got {m.tolist()}: "
    "compare the estimated pi_beta (a fraction of the log), not the counts, with the threshold")
m = in_support(toy_actions, toy_edges, 0.2)
record("q2_visible/threshold_0.2", m)
assert m.tolist() == [True, True, True, False], (
    f"with threshold 0.2 the bin holding exactly 20% is in support (>=), got {m.tolist()}")
print("TODO 2: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q2_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 2 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q2_hidden"), []
_edges = np.linspace(-1.0, 1.0, 9)                                      # 8 bins of width 0.25
_centres = 0.5 * (_edges[:-1] + _edges[1:])
_runs = []
for _log_id in range(3):
    _counts = _rng.multinomial(64, _rng.dirichlet(np.full(8, 0.5)))     # 64 actions: exact fractions
    _a = _rng.permutation(np.repeat(_centres, _counts))
    _ties = sorted({int(c) for c in _counts if c > 0})
    _runs += [(_a, _t) for _t in [_ties[0] / 64, _ties[len(_ties) // 2] / 64, (_ties[-1] - 0.5) / 64, 0.5 / 64]]


# TODO 2 on its own: while in_support runs, the estimate_pi_beta it reaches (through the given
# pi_beta_one_state) is the grader's, so a mistake in TODO 1 costs TODO 1's checks, not this one
# (the student's is put back after).
def _graders_pi_beta(states, actions, bin_edges, n_states, smoothing=0.0):
    states, actions = np.asarray(states), np.asarray(actions, dtype=float)
    counts = np.stack([np.histogram(actions[states == s], bins=bin_edges)[0]
                       for s in range(n_states)]).astype(float) + smoothing
    totals = counts.sum(axis=1, keepdims=True)
    return np.where(totals > 0, counts / np.where(totals > 0, totals, 1.0), 0.0)

_theirs = {_k: globals().get(_k) for _k in ("estimate_pi_beta",)}
estimate_pi_beta = _graders_pi_beta
try:
    _outs = [in_support(_a.copy(), _edges, _t) for _a, _t in _runs]
finally:
    globals().update(_theirs)
del _graders_pi_beta
for (_a, _t), _out in zip(_runs, _outs):
    _out = expect_mask(_out, (8,), "in_support")
    record(f"q2_hidden/case{len(_cases)}", _out,
           hint="in_support differs from the reference on a random log, computed with a correct "
                "estimate_pi_beta (so it is TODO 2's own code): compare the estimated pi_beta "
                "(fractions, not counts) with the threshold, and keep bins exactly at it (>=)")
    _cases.append((_a, _t, _out))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
for _a, _t, _out in _cases:
    _want = np.histogram(_a, bins=_edges)[0] / len(_a) >= _t
    assert np.array_equal(_out, _want), (
        f"in_support differs from the reference at threshold {_t:.4f}: got {_out.tolist()}")
### END HIDDEN TESTS

# %% [markdown]
# The chapter's support (given): teal bins are in support, grey ones are OOD.

# %% nbgrader={"grade": false, "grade_id": "support_plot", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the support of the chapter's log.
support_bins = None   # filled by your in_support below
support_bins = in_support(log_actions, bin_edges, support.SUPPORT_THRESHOLD)     # (40,)
inside = bin_edges[:-1][support_bins]
print(f"{int(support_bins.sum())} of {support_bins.size} bins are in support: actions from "
      f"{inside.min():.2f} to {inside.max() + 0.05:.2f}; everything else is OOD")
fig, ax = plt.subplots(figsize=(6, 3), layout="constrained")
support.plot_behaviour(ax, bin_edges, pi_beta_one_state(log_actions, bin_edges), support_bins)
ax.set_title(r"In support: estimated $\pi_\beta \geq$ 1% of the log")
plt.show()

# %% [markdown]
# ## 3. Distributional shift, measured
#
# **Distributional shift** is the gap between the actions the learned policy $\pi$
# wants to take and the actions $\pi_\beta$ actually provided. The bigger that gap,
# the more the value function is being asked about regions it has no evidence for.
# Two ways to put a number on it, for a policy given as a probability per bin:
#
# - the **OOD mass**: the probability $\pi$ puts on out-of-support bins,
#   $\sum_{k \,:\, \hat\pi_\beta(k) < \text{threshold}} \pi(k)$;
# - the **KL divergence** $D_{KL}(\pi \,\|\, \hat\pi_\beta) = \sum_k \pi(k) \log \frac{\pi(k)}{\hat\pi_\beta(k)}$.
#
# The formula's terms are not all defined: a bin can have $\pi(k) = 0$, or
# $\hat\pi_\beta(k) = 0$, or both. Deciding what such a bin contributes is part of the
# job, and it is where the KL earns its keep as a measure of distributional shift.
#
# ### TODO 3 — two measures of distributional shift
# Write `ood_mass` and `kl_to_behavior`, using your `in_support` and `pi_beta_one_state`
# (the unsmoothed estimate: `smoothing` left at 0).
# - The OOD mass weighs bins by the **policy's** probabilities, not the log's.
# - For the KL (natural log), decide what each kind of zero bin contributes. Two guides
#   that agree: the limit of a term $p \log(p / q)$ as $p \to 0$ (with $q$ fixed, or
#   $q = 0$ too), and as $q \to 0$ with $p > 0$; and what the number should tell you
#   about a policy that acts where the log never did. The checks below set each kind
#   of zero bin beside a nearby case without that zero; work the toy cases out by hand
#   first.

# %% nbgrader={"grade": false, "grade_id": "q3_shift", "locked": false, "schema_version": 3, "solution": true, "task": false}
def ood_mass(pi, actions, bin_edges, threshold):
    """Probability the policy puts on out-of-support bins.

    pi:        (K,) float, the policy's probability of each bin (sums to 1)
    actions, bin_edges, threshold: the log and the support rule, as in in_support
    returns:   float in [0, 1]
    """
    ### BEGIN SOLUTION
    pi = np.asarray(pi, dtype=float)
    return float(pi[~in_support(actions, bin_edges, threshold)].sum())
    ### END SOLUTION


def kl_to_behavior(pi, actions, bin_edges):
    """KL(pi || estimated pi_beta), natural log.

    pi:        (K,) float, the policy's probability of each bin (sums to 1)
    actions, bin_edges: the log, as in in_support
    returns:   float in [0, inf] (np.inf is a float), never nan
    """
    ### BEGIN SOLUTION
    pi = np.asarray(pi, dtype=float)
    pi_beta_hat = pi_beta_one_state(actions, bin_edges)                # (K,)
    used = pi > 0                                                      # 0 log 0 = 0
    if np.any(pi_beta_hat[used] == 0):                                 # acts where the log never did
        return float(np.inf)
    return float(np.sum(pi[used] * np.log(pi[used] / pi_beta_hat[used])))
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q3_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 3 on the toy log (estimated pi_beta = 0.4, 0.4, 0.2, 0; threshold 0.3,
# so only the first two bins are in support).
for _name, _pi, _want_ood in [("stays_in", [0.5, 0.5, 0.0, 0.0], 0.0), ("clones", [0.4, 0.4, 0.2, 0.0], 0.2),
                              ("rare_bin", [0.0, 0.0, 1.0, 0.0], 1.0), ("never_logged", [0.0, 0.0, 0.5, 0.5], 1.0)]:
    _ood = expect_float(ood_mass(np.array(_pi), toy_actions, toy_edges, 0.3), "ood_mass")
    record(f"q3_visible/ood_{_name}", _ood)
    expect_close(_ood, _want_ood, f"ood_mass of pi = {_pi} should be {_want_ood}: add up the policy's "
                 "probabilities on the bins that are not in support")


def _kl_of(pi, actions, edges, what):
    kl = kl_to_behavior(np.array(pi), actions, edges)
    assert kl is not None and not np.isnan(kl), (
        f"kl_to_behavior of pi = {pi} {what} is {kl}, and it should never be nan (see its docstring): "
        "decide what each kind of zero bin contributes (the limits in the TODO's hints)")
    return kl


# KL with no zero bins: the toy log cut to its first three bins (pi_beta = 0.4, 0.4, 0.2), so the
# formula is defined term by term.
_edges3, _on3 = toy_edges[:4], "on the toy log cut to three bins (pi_beta = 0.4, 0.4, 0.2)"
_kl = expect_float(_kl_of([0.5, 0.25, 0.25], toy_actions, _edges3, _on3), "kl_to_behavior")
record("q3_visible/kl_no_zeros", _kl)
expect_close(_kl, 0.5 * np.log(0.5 / 0.4) + 0.25 * np.log(0.25 / 0.4) + 0.25 * np.log(0.25 / 0.2),
             f"kl_to_behavior of pi = [0.5, 0.25, 0.25] {_on3}: sum pi log(pi / pi_beta) over the bins, "
             "natural log, with the log's estimated pi_beta (not the policy) in the denominator")
_kl = expect_float(_kl_of([0.4, 0.4, 0.2], toy_actions, _edges3, _on3), "kl_to_behavior")
record("q3_visible/kl_clone", _kl)
expect_close(_kl, 0.0, f"kl_to_behavior of pi = pi_beta {_on3} should be 0: a distribution does not "
             "diverge from itself")
# The zero bins, each against a nearby case without that zero: the value at the zero is the value
# the nearby case tends to. Near the policy's zero, a sliver eps of the policy moved onto the bin;
# near the log's zero, a log of a million actions with 1 in the last bin (pi_beta 1e-6 there).
_eps = 1e-9
_near_log = np.repeat([0.25, 0.75, 1.25, 1.75], [400_000, 400_000, 199_999, 1])
_near = "on a log where the last bin holds 1 action in a million"
# 1. a bin the policy does not use, which the log did try
_kl0 = _kl_of([0.5, 0.5, 0.0], toy_actions, _edges3, _on3)
_kl1 = expect_float(_kl_of([0.5 - _eps / 2, 0.5 - _eps / 2, _eps], toy_actions, _edges3, _on3),
                    "kl_to_behavior")
record("q3_visible/kl_unused_bin_is_inf", bool(np.isinf(_kl0)))
_msg = (f"kl_to_behavior {_on3} of pi = [0.5, 0.5, 0] should be the limit of its value as pi's mass p on "
        f"the third bin shrinks to 0, but at p = {_eps:g} your function gives {_kl1:.6f} and at p = 0 "
        f"{_kl0}: work out the limit of p log(p / q) as p -> 0 with q > 0 fixed")
assert np.isfinite(_kl0), _msg
record("q3_visible/kl_unused_bin", float(_kl0))
expect_close(_kl0, _kl1, _msg, atol=1e-6)
# 2. a bin neither the policy nor the log uses
_kl0 = _kl_of([0.5, 0.5, 0.0, 0.0], toy_actions, toy_edges, "on the toy log")
_kl1 = expect_float(_kl_of([0.5, 0.5, 0.0, 0.0], _near_log, toy_edges, _near), "kl_to_behavior")
record("q3_visible/kl_unused_unlogged_is_inf", bool(np.isinf(_kl0)))
_msg = (f"kl_to_behavior of pi = [0.5, 0.5, 0, 0] on the toy log should be the limit of its value as the "
        f"log's mass q on the last bin (which this policy does not use) shrinks to 0, but at q = 1e-6 your "
        f"function gives {_kl1:.6f} and at q = 0 {_kl0}: work out the limit, as q -> 0, of what a bin with "
        "p = 0 < q contributes")
assert np.isfinite(_kl0), _msg
record("q3_visible/kl_unused_unlogged", float(_kl0))
expect_close(_kl0, _kl1, _msg, atol=1e-6)
# 3. a bin the policy uses, which the log never tried
_kl0 = _kl_of([0.0, 0.0, 0.5, 0.5], toy_actions, toy_edges, "on the toy log")
_kl1 = expect_float(_kl_of([0.0, 0.0, 0.5, 0.5], _near_log, toy_edges, _near), "kl_to_behavior")
record("q3_visible/kl_used_unlogged_is_inf", bool(np.isinf(_kl0)))
assert _kl0 >= _kl1, (
    f"kl_to_behavior of pi = [0, 0, 0.5, 0.5] on the toy log (whose last bin, where pi puts 0.5, the log "
    f"never tried) is {_kl0}, smaller than the {_kl1:.4f} your function gives {_near}: the value at q = 0 "
    "is the limit as the log's mass q on that bin shrinks to 0; work out the limit of p log(p / q) as "
    "q -> 0 with p = 0.5 fixed")
del _kl_of, _near_log
print("TODO 3: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q3_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 3 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases, _runs = grading_rng("q3_hidden"), [], []
_edges = np.linspace(-1.0, 1.0, 13)                                     # 12 bins of width 1/6
_centres = 0.5 * (_edges[:-1] + _edges[1:])
for _log_id in range(3):
    _counts = _rng.multinomial(128, _rng.dirichlet(np.full(12, 0.3)))
    _counts[0], _counts[-1] = 0, 0                                      # two bins the log never tried
    _counts[5] += 128 - _counts.sum()                                   # 128 actions: exact fractions
    _a = _rng.permutation(np.repeat(_centres, _counts))
    _logged = _counts > 0
    # a threshold some bin sits on; in the first log the most-logged bin (count > 10), so that
    # a support test on a smoothed estimate, which moves that bin below it, fails at every seed
    _t = float(_counts.max() if _log_id == 0 else _rng.choice(_counts[_logged])) / 128
    _in_log = np.zeros(12)
    _in_log[_logged] = _rng.dirichlet(np.ones(int(_logged.sum())))      # only uses logged bins
    _everywhere = _rng.dirichlet(np.ones(12))
    _everywhere[[0, 3]] = 0.0                                           # zeros, but uses bin 11 (never logged)
    _pis = [_counts / 128.0,                                            # the behavior policy itself
            _in_log, _everywhere / _everywhere.sum(),
            np.eye(12)[int(_rng.integers(1, 11))]]                      # deterministic
    _sliver = _in_log * (1 - 1e-6)
    _sliver[int(_rng.choice([0, 11]))] = 1e-6                           # a sliver on a never-logged bin
    _pis.append(_sliver)
    _runs += [(_a, _t, _pi) for _pi in _pis]


# TODO 3 on its own: while ood_mass and kl_to_behavior run, the in_support and estimate_pi_beta
# they call (the latter through the given pi_beta_one_state) are the grader's, so a mistake in
# TODO 1 or 2 costs their checks, not this one (the student's are put back after).
def _graders_pi_beta(states, actions, bin_edges, n_states, smoothing=0.0):
    states, actions = np.asarray(states), np.asarray(actions, dtype=float)
    counts = np.stack([np.histogram(actions[states == s], bins=bin_edges)[0]
                       for s in range(n_states)]).astype(float) + smoothing
    totals = counts.sum(axis=1, keepdims=True)
    return np.where(totals > 0, counts / np.where(totals > 0, totals, 1.0), 0.0)

def _graders_in_support(actions, bin_edges, threshold):
    actions = np.asarray(actions, dtype=float)
    return np.histogram(actions, bins=bin_edges)[0] / actions.size >= threshold

_theirs = {_k: globals().get(_k) for _k in ("estimate_pi_beta", "in_support")}
estimate_pi_beta, in_support = _graders_pi_beta, _graders_in_support
try:
    _outs = [(ood_mass(_pi.copy(), _a.copy(), _edges, _t), kl_to_behavior(_pi.copy(), _a.copy(), _edges))
             for _a, _t, _pi in _runs]
finally:
    globals().update(_theirs)
del _graders_pi_beta, _graders_in_support
for (_a, _t, _pi), (_ood, _kl) in zip(_runs, _outs):
    _ood = expect_float(_ood, "ood_mass")
    assert _kl is not None and not np.isnan(_kl), ("kl_to_behavior returned nan on a random log and "
                                                   "policy: it should never be nan (see its docstring)")
    _cases.append((_a, _t, _pi, _ood, float(_kl)))
_oods = np.array([c[3] for c in _cases])
_kls = np.array([c[4] for c in _cases])
_hint = ("ood_mass / kl_to_behavior differ from the reference on random logs and policies (some with zero "
         "bins of every kind, one with a tiny but positive mass on a bin the log never tried), computed "
         "with a correct in_support and estimate_pi_beta (so it is TODO 3's own code): weigh the OOD bins "
         "by the policy, keep bins at the threshold in support, and recheck your decision for each kind "
         "of zero bin against the limits in the TODO's hints (a probability is 0 only when it is 0)")
record("q3_hidden/ood", _oods, hint=_hint)
record("q3_hidden/kl_is_inf", np.isinf(_kls).astype(float), hint=_hint)
record("q3_hidden/kl_finite", np.where(np.isinf(_kls), 0.0, _kls), hint=_hint)
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_shift(a, t, pi):
    pb = np.histogram(a, bins=_edges)[0] / len(a)
    ood = pi[pb < t].sum()
    used = pi > 0
    kl = np.inf if np.any(pb[used] == 0) else np.sum(pi[used] * np.log(pi[used] / pb[used]))
    return ood, kl

for _a, _t, _pi, _ood, _kl in _cases:
    _want_ood, _want_kl = _ref_shift(_a, _t, _pi)
    expect_close(_ood, _want_ood, "ood_mass differs from the reference on a random log and policy")
    assert np.isinf(_kl) == np.isinf(_want_kl), ("kl_to_behavior is infinite where the reference is finite, "
                                                 "or finite where it is infinite, on a random log and policy")
    if np.isfinite(_want_kl):
        expect_close(_kl, _want_kl, "kl_to_behavior differs from the reference on a random log and policy")
### END HIDDEN TESTS

# %% [markdown]
# Three policies on the chapter's log (given). *Behavior cloning* copies
# $\hat\pi_\beta$. A *cautious improver* reweights $\hat\pi_\beta$ toward actions the
# learned reward model likes, but only among actions the log tried. The *greedy*
# policy puts all its mass on the model's argmax over the whole axis.

# %% nbgrader={"grade": false, "grade_id": "shift_policies", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the shift of three policies from the chapter's log.
shift_table = None   # filled by your ood_mass and kl_to_behavior below
_p = pi_beta_one_state(log_actions, bin_edges)
_model = support.learned_model(support.BIN_CENTRES)                   # (40,) the learned reward model
_tilted = _p * np.exp((_model - _model.max()) / 0.2)
policies = {"behavior cloning": _p,
            "cautious improver": _tilted / _tilted.sum(),
            "greedy on the model": np.eye(_p.size)[np.argmax(_model)]}
shift_table = {name: (ood_mass(pi, log_actions, bin_edges, support.SUPPORT_THRESHOLD),
                      kl_to_behavior(pi, log_actions, bin_edges)) for name, pi in policies.items()}
print(f"{'policy':22s} {'OOD mass':>9s} {'KL(pi || pi_beta)':>18s}")
for name, (ood, kl) in shift_table.items():
    print(f"{name:22s} {ood:9.3f} {kl:18.3f}")

# %% [markdown]
# Cloning has KL 0, and its OOD mass is only the log's own thin tails (bins that each
# hold under 1% of the log). The cautious improver never uses an action the log did not
# try, so its KL stays finite, but it already moves some mass onto the rare right edge
# of the hump. The greedy policy lives entirely where the log has nothing to say (OOD
# mass 1, KL infinite): every value it relies on is a guess nobody can check.
#
# **Smoothing hides the gap.** Estimate the same log with Laplace smoothing and every
# bin gets a pseudo-count, so no bin of $\hat\pi_\beta$ is 0 and the greedy policy's KL
# becomes a finite number (given, with your `estimate_pi_beta`).

# %% nbgrader={"grade": false, "grade_id": "smoothing_hides_gap", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the greedy policy's KL from smoothed estimates of the same log.
smoothed_kl = None   # filled by your estimate_pi_beta below
_greedy = np.eye(support.N_BINS)[np.argmax(support.learned_model(support.BIN_CENTRES))]   # as above
_used = _greedy > 0                                                    # the one bin it acts in
smoothed_kl = {c: float(np.sum(_greedy[_used] * np.log(
    _greedy[_used] / pi_beta_one_state(log_actions, bin_edges, smoothing=c)[_used]))) for c in (0.01, 1.0)}
for c, kl in smoothed_kl.items():
    print(f"greedy on the model, smoothing {c:g}: KL(pi || smoothed pi_beta) = {kl:.2f} (finite); "
          f"the log still holds {int(np.histogram(log_actions, bins=bin_edges)[0][_used].sum())} actions in that bin")

# %% [markdown]
# The KL is finite, but which finite number depends only on the constant you picked,
# not on the data: the log still holds no example of the action the greedy policy
# takes. A finite KL from a smoothed $\hat\pi_\beta$ hides the support gap; it does not
# close it. The OOD mass, measured on the unsmoothed counts, still says 1.
#
# ## 4. The optimizer finds the gap
#
# The single most important picture in the lecture. Draw the action axis. Over it,
# the data distribution $\pi_\beta$ is a hump covering some actions. The true reward
# is some curve. The learned model matches the truth under the hump, where it has
# data, but is free to extrapolate anywhere outside the hump. The policy's optimizer
# then climbs the model and lands at its peak. If that peak sits outside the hump,
# you get a confident, high-valued action with much lower actual reward.
#
# The learned model here is a cubic polynomial $\hat r(a) = \sum_{j=0}^{3} w_j a^j$
# fitted to the logged (action, reward) pairs by least squares, the way any regression
# model is fitted to a log.
#
# ### TODO 4 — what the model promises at its peak, and what it delivers
# Write `optimizer_gap`: fit the polynomial reward model, let the optimizer pick its
# argmax over the **whole** `grid` (not just where the log has data), and return that
# action, the model's value there and the **true** reward there.
# - `np.polyfit(actions, rewards, degree)` fits by least squares (highest power
#   first, the order `np.polyval` expects).
# - The true reward at the pick is `true_on_grid` at the same index, not the best true reward.

# %% nbgrader={"grade": false, "grade_id": "q4_optimizer_gap", "locked": false, "schema_version": 3, "solution": true, "task": false}
def optimizer_gap(actions, rewards, degree, grid, true_on_grid):
    """Fit a polynomial reward model by least squares and climb it.

    actions, rewards: (N,) float, the log
    degree:           int, degree of the polynomial model
    grid:             (G,) float, the actions the optimizer may pick from
    true_on_grid:     (G,) float, the true reward of each grid action
    returns:          (a_star, promised, actual), three floats: the grid action where the
                      model is largest, the model's value there, the true reward there
    """
    ### BEGIN SOLUTION
    coef = np.polyfit(np.asarray(actions, dtype=float), np.asarray(rewards, dtype=float), degree)
    model = np.polyval(coef, np.asarray(grid, dtype=float))           # (G,)
    i = int(np.argmax(model))
    return float(grid[i]), float(model[i]), float(true_on_grid[i])
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q4_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 4.
# A line through the log (0, 1), (0.5, 2), (1, 3): r_hat(a) = 2a + 1. The optimizer may pick
# from -1, 0, 1, 2; the model is largest at 2 (beyond the data), where it promises 5.
res = optimizer_gap(np.array([0.0, 0.5, 1.0]), np.array([1.0, 2.0, 3.0]), 1,
                    np.array([-1.0, 0.0, 1.0, 2.0]), np.array([0.0, 3.0, 1.0, -4.0]))
assert isinstance(res, tuple) and len(res) == 3, "optimizer_gap should return (a_star, promised, actual)"
res = np.array([expect_float(v, n) for v, n in zip(res, ("a_star", "promised", "actual"))])
record("q4_visible/line", res)
expect_close(res[0], 2.0, "a_star should be 2: the argmax of the model over the whole grid, even "
             "outside the logged actions")
expect_close(res[1], 5.0, "promised should be r_hat(2) = 5 (np.polyval expects np.polyfit's order)")
expect_close(res[2], -4.0, "actual should be the true reward at a_star (-4), not the best true reward (3)")
# A parabola with its top at a = 0.5, inside the data: no gap.
_g = np.linspace(-1.0, 2.0, 7)
res = optimizer_gap(np.array([-1.0, 0.0, 1.0, 2.0]), np.array([-2.25, -0.25, -0.25, -2.25]), 2,
                    _g, -(_g - 0.5) ** 2)
res = np.array([expect_float(v, n) for v, n in zip(res, ("a_star", "promised", "actual"))])
record("q4_visible/parabola", res, atol=1e-9)
expect_close(res, [0.5, 0.0, 0.0], "r_hat(a) = -(a - 0.5)^2 peaks at 0.5 with value 0, as does the truth")
print("TODO 4: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q4_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 4 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q4_hidden"), []
_grid = np.linspace(-1.5, 1.5, 301)
for _deg, _N, _width in [(1, 20, 0.3), (2, 200, 0.25), (3, 500, 0.3), (4, 400, 0.6)]:
    _a = np.clip(_rng.normal(_rng.uniform(-0.4, 0.4), _width, _N), -1.0, 1.0)   # a narrow log
    _r = np.sin(3.0 * _a + _rng.uniform(0, 6.3)) + 0.1 * _rng.normal(size=_N)
    _truth = _rng.normal(size=_grid.size)
    _res = optimizer_gap(_a.copy(), _r.copy(), _deg, _grid.copy(), _truth.copy())
    assert isinstance(_res, tuple) and len(_res) == 3, "optimizer_gap should return (a_star, promised, actual)"
    _res = np.array([expect_float(v, n) for v, n in zip(_res, ("a_star", "promised", "actual"))])
    record(f"q4_hidden/deg{_deg}", _res, rtol=1e-5, atol=1e-8,
           hint=f"optimizer_gap differs from the reference for a degree-{_deg} model on a random log: fit by "
                "least squares, take the argmax over the whole grid, report the model and the truth there")
    _cases.append((_a, _r, _deg, _truth, _res))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_gap(a, r, deg, grid, truth):
    X = lambda x: x[:, None] ** np.arange(deg + 1)
    w = np.linalg.lstsq(X(a), r, rcond=None)[0]
    m = X(grid) @ w
    i = np.argmax(m)
    return np.array([grid[i], m[i], truth[i]])

for _a, _r, _deg, _truth, _res in _cases:
    expect_close(_res, _ref_gap(_a, _r, _deg, _grid, _truth),
                 f"optimizer_gap differs from the reference for a degree-{_deg} model", rtol=1e-5)
### END HIDDEN TESTS

# %% [markdown]
# ## 5. Misconception: more data fixes it
#
# If overestimation came from too little data, more data would cure it. Test it. Take
# the chapter's narrow logger $\pi_\beta$ and let its log grow 1000-fold, from 100 to
# 100,000 interactions (log-spaced sizes; each log is the start of the next, all from
# the *same* $\pi_\beta$). At every size fit the cubic model with your `optimizer_gap`,
# let the optimizer pick over the whole axis and compare the promise with the truth.
# Then repeat with a logger that tried *every* action (uniform over the axis): the same
# sizes, the same model, wider coverage. Each size is run on 10 independent logs and the
# table shows the medians (given). Two more columns for the narrow logger: how much the
# promise varies over the 10 logs (its standard deviation, the model's confidence), and,
# below the table, the gap of an *endless* log of the same $\pi_\beta$ (its actions
# spread over the hump as an endless log's are, its rewards without noise), where ever
# longer logs are heading.

# %% nbgrader={"grade": false, "grade_id": "more_data_run", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the "more data" experiment, with your optimizer_gap.
SIZES = np.unique(np.logspace(2, 5, 7).round().astype(int))       # 100, 316, 1000, ..., 100000
N_REPEATS = 10
grid, truth = support.ACTION_GRID, support.true_reward(support.ACTION_GRID)
narrow_gap = wide_gap = narrow_picks = wide_picks = None   # filled by your optimizer_gap below
runs = {}
for coverage in ("narrow", "wide"):
    out = np.zeros((N_REPEATS, SIZES.size, 3))                   # (repeat, size, (a*, promised, true))
    for rep in range(N_REPEATS):
        actions, rewards = support.sample_log(int(SIZES[-1]), coverage, seed=LOG_SEED + rep)
        for j, n in enumerate(SIZES):
            out[rep, j] = optimizer_gap(actions[:n], rewards[:n], support.MODEL_DEGREE, grid, truth)
    runs[coverage] = out
narrow_picks, wide_picks = np.median(runs["narrow"], axis=0), np.median(runs["wide"], axis=0)   # (S, 3)
narrow_gap = np.median(runs["narrow"][:, :, 1] - runs["narrow"][:, :, 2], axis=0)              # (S,)
wide_gap = np.median(runs["wide"][:, :, 1] - runs["wide"][:, :, 2], axis=0)

promise_spread = runs["narrow"][:, :, 1].std(axis=0)             # (S,) over the 10 logs
_pick, _promised, _true = optimizer_gap(*support.endless_log(100_000), support.MODEL_DEGREE, grid, truth)
endless_gap = _promised - _true

print("                 narrow pi_beta (the hump)                      wide coverage (every action)")
print("     n     pick  promised   true    gap  promise std      pick  promised   true    gap")
for j, n in enumerate(SIZES):
    print(f"{n:6d}   {narrow_picks[j, 0]:6.2f} {narrow_picks[j, 1]:8.2f} {narrow_picks[j, 2]:7.2f} "
          f"{narrow_gap[j]:6.2f} {promise_spread[j]:12.3f}    {wide_picks[j, 0]:6.2f} {wide_picks[j, 1]:8.2f} "
          f"{wide_picks[j, 2]:7.2f} {wide_gap[j]:6.2f}")
print(f"an endless narrow log: pick {_pick:.2f}, promised {_promised:.2f}, true {_true:.2f}, gap {endless_gap:.2f}")
print(f"best true reward anywhere: {truth.max():.2f} at a = {grid[np.argmax(truth)]:.2f}")
fig, ax = plt.subplots(figsize=(6.5, 3.6), layout="constrained")
support.plot_more_data(ax, SIZES, narrow_picks[:, 1:], wide_picks[:, 1:], truth.max())
plt.show()

# %% nbgrader={"grade": true, "grade_id": "q5_more_data", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Visible checks: volume without coverage, measured with your optimizer_gap.
expect_array(narrow_gap, (SIZES.size,), "narrow_gap")
expect_array(wide_gap, (SIZES.size,), "wide_gap")
record("q5_more_data/narrow_gap", narrow_gap, rtol=1e-5, hint="the narrow-log experiment differs from the reference")
record("q5_more_data/wide_gap", wide_gap, rtol=1e-5, hint="the wide-coverage experiment differs from the reference")
record("q5_more_data/narrow_true", narrow_picks[:, 2], rtol=1e-5, hint="the narrow-log picks differ from the reference")
_big = SIZES >= 1000
assert np.all(narrow_gap[_big] > 3), (
    f"with 1000+ logged actions from the hump the model should still promise > 3 more than the truth "
    f"at its peak; got gaps {np.round(narrow_gap[_big], 2).tolist()}: does the optimizer search the whole grid?")
assert narrow_gap[-1] >= 0.8 * narrow_gap[0], (
    f"from {SIZES[0]} to {SIZES[-1]} actions of the same pi_beta the gap should not close (stay >= 80% of "
    f"where it started); got {narrow_gap[0]:.2f} -> {narrow_gap[-1]:.2f}")
assert np.all(np.abs(wide_gap[_big]) < 0.3), (
    f"with wide coverage the promise should match the truth at the pick (|gap| < 0.3); got "
    f"{np.round(wide_gap[_big], 2).tolist()}")
assert wide_picks[-1, 2] > narrow_picks[-1, 2] + 1.0, "with coverage the optimizer's pick should be far better"
print("More data: visible checks passed; hidden checks run when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_promise_minus_truth(a, r):
    w = np.linalg.lstsq(a[:, None] ** np.arange(support.MODEL_DEGREE + 1), r, rcond=None)[0]
    m = (grid[:, None] ** np.arange(support.MODEL_DEGREE + 1)) @ w
    return m.max() - truth[np.argmax(m)]

for _cov, _gap in (("narrow", narrow_gap), ("wide", wide_gap)):
    _g = np.zeros((N_REPEATS, SIZES.size))
    for _rep in range(N_REPEATS):
        _a, _r = support.sample_log(int(SIZES[-1]), _cov, seed=LOG_SEED + _rep)
        for _j, _n in enumerate(SIZES):
            _g[_rep, _j] = _ref_promise_minus_truth(_a[:_n], _r[:_n])
    expect_close(_gap, np.median(_g, axis=0), f"the {_cov} experiment differs from the reference", rtol=1e-5)
### END HIDDEN TESTS

# %% [markdown]
# As you add data, the model's promise and the reward actually obtained do not come
# together, because more data of the same wrong distribution still leaves the OOD
# actions unsupported. The optimizer always finds the gap.
#
# **Where this differs from the lecture.** The lecture's log-scale plot has the two
# curves *diverge further* as data grows. This lab's do not keep diverging: at small
# sizes the median gap may rise or fall (each log's promise is still far from the
# others': look at its spread), and at large sizes it settles at the endless log's gap
# (printed below the table; at the largest size the median is within 0.5 of it). It
# converges; it does not keep growing. The reason is the setting. Here the
# model class is fixed (a cubic) and the problem has one step: as the log grows, the
# least-squares fit converges to the one cubic that best matches the truth *under the
# hump*, and that cubic still extrapolates wildly outside it. So the gap converges to
# that limit's error, which no volume of hump data can change. What more data does
# change is the model's confidence: the spread of its promise over the ten logs shrinks
# at least five-fold from the smallest log size to the largest. Same wrong answer, given
# ever more consistently. A gap that keeps *growing* with the data needs something that
# grows with it, which this world does not have: for instance a learner that fits a more
# flexible model to a bigger log, or, in Q-learning, a max that feeds each overestimate
# into the next target (chapter 2's spiral). Either way, the lecture's point stands:
# volume does not close the gap.
#
# A billion miles of highway driving still contains almost no
# examples of swerving hard left at 70 mph, so a value function will still happily
# over-value "swerve hard left", and the policy will still chase it.
#
# What you need is not more data but **coverage** of the actions your policy wants to
# take. Volume without coverage does not close the support gap; it just makes you more
# confident in the supported region while the unsupported region stays a fantasy. With
# coverage, the same model and the same optimizer find the true peak.
#
# ## 6. The demo: data coverage vs the policy's peak
#
# The shaded hump is the behavior data $\pi_\beta$ over the action axis. The dashed
# curve is the true reward; the warm curve is the learned model (accurate under the
# hump, wild outside it). The marker is where the policy's optimizer lands; the grey
# band is how far from the data it may search. Slide the policy's aggressiveness: at 0
# it stays inside the data (safe, modest reward); push it right and its peak leaves the
# hump: the model promises a huge value but the true reward there (the cross)
# collapses. That gap is distributional shift made visible.

# %% nbgrader={"grade": false, "grade_id": "demo", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the interactive demo (a static figure is shown where widgets cannot run).
support.coverage_demo()

# %% [markdown]
# ## 7. Check your understanding
#
# **Question.** A robotics team has 10x more logged driving data and offline
# Q-learning still over-values dangerous maneuvers. Why doesn't more data fix it?
#
# The options are shown by the cell below (their order changes from term to term).
#
# Set `answer_more_data` to the letter of your answer.

# %% nbgrader={"grade": false, "grade_id": "q6_options", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the question's options.
Q6 = Choices("ch03-q6", {
    "too_few": (r"Ten times is not enough: the gap closes at a rate of $1/\sqrt{n}$, so with 100x "
          r"more data the over-valuation would be gone."),
    "overfit": (r"More data makes the Q-network overfit the logged maneuvers, which inflates the "
          r"values of all the others."),
    "same_coverage": (r"The new data comes from the same behavior policy, so the dangerous maneuvers are"
          r" still (almost) never in the log: they stay out of support, the value function "
          r"still extrapolates there unchecked, and the max still finds them."),
    "ignores_rewards": (r"Offline Q-learning ignores the rewards in the log, so the amount of data does "
          r"not matter.")})
Q6.show()

# %% nbgrader={"grade": false, "grade_id": "q6_answer", "locked": false, "schema_version": 3, "solution": true, "task": false}
answer_more_data = None   # a letter shown above, e.g. "A"
### BEGIN SOLUTION
answer_more_data = Q6.letter("same_coverage")
### END SOLUTION

# %% nbgrader={"grade": true, "grade_id": "q6_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
record("q6", expect_choice(answer_more_data, Q6.letters, "answer_more_data"),
       hint="not quite: reread what more data of the same distribution does to the unsupported actions")
print("Question: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert answer_more_data == Q6.letter("same_coverage"), (
    "not quite: volume without coverage leaves the dangerous maneuvers out of support, where the "
    "value function extrapolates unchecked and the max finds them")
### END HIDDEN TESTS

# %% [markdown]
# ## What to remember
# - The behavior policy $\pi_\beta(a|s)$ is the distribution of actions in the log; all
#   you ever see of it is the log, so you estimate it, state by state, from (state,
#   action) counts. Smoothing makes every estimate positive but adds no evidence: a
#   state or an action the log never saw stays unsupported.
# - In support: $\pi_\beta$ meaningfully positive. OOD: $\pi_\beta \approx 0$, where the
#   learned model is free to say anything and nothing can check it.
# - Distributional shift is how much the learned policy wants actions $\pi_\beta$ did not
#   provide: its OOD mass, or its KL from $\pi_\beta$ (infinite as soon as it uses an
#   action the log never tried).
# - More data of the same distribution does not close the gap; coverage of the actions
#   the policy wants does. Every offline RL algorithm in the chapters ahead is a
#   different way of keeping the policy's peak under (or honest about) the hump.

# %% [markdown]
# ## Before you submit
# Save the notebook (Ctrl+S), then press **Check my notebook**: it runs the saved file from
# the top in a fresh kernel, as grading will, and lists every graded cell by its heading.
# Hidden checks run only when your notebook is graded, so a clean report is not full marks.

# %% nbgrader={"grade": false, "grade_id": "self_check", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the course's own check of your saved notebook (the report of `python -m labkit.validate`).
from labkit.validate import self_check
self_check("ch03_support.ipynb")
