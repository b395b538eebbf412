# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Chapter 6 — Fix 3: in-sample learning. IQL never asks about unseen actions
#
# *Offline Reinforcement Learning, lecture 17 — code lab 6.*
#
# The first two fixes both still touch OOD actions: constraints limit how far the
# policy reaches into them, conservatism evaluates them in order to push them down.
# **Implicit Q-Learning** (IQL; Kostrikov, Nair, Levine, 2021) takes the most radical
# stance: never query the Q-function on an out-of-sample action at all. If you only
# ever evaluate $Q$ at state-action pairs that appear in the data, there is no fantasy
# to inflate. The leak is not sealed, it is removed. In this lab you build IQL from its
# one new ingredient, the **expectile**, and then check the lecture's central claim
# with an instrument: a Q table that writes down every pair it is asked about.
#
# **You will**
# 1. write the asymmetric squared loss $L_2^\tau(u) = |\tau - \mathbb 1(u<0)|\,u^2$;
# 2. compute the $\tau$-expectile of a sample **by hand** (iteratively reweighted
#    means), and confirm that it is the mean at $\tau = 0.5$, lies strictly between the
#    mean and the max for $0.5 < \tau < 1$, and approaches the max as $\tau \to 1$;
# 3. write one IQL iteration: the value step ($V$ fits the $\tau$-expectile of
#    $Q(s,a)$ over the *dataset* actions) and the Q step ($r + \gamma V(s')$);
# 4. extract a policy by advantage-weighted regression, with weights
#    $\exp(\beta A)$ clipped;
# 5. stitch the lecture's four waypoints, and a gridworld where cloning settles for a
#    mediocre dock;
# 6. show with the instrumented Q table that IQL only ever reads $Q$ at logged pairs,
#    while a max over actions reads the fantasies;
# 7. derive the one-network shortcut (one expectile over the whole TD target) and
#    measure, in a world with a coin flip, how a high $\tau$ mistakes a lucky transition
#    for a good action while IQL's split into $V$ and $Q$ does not.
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

from labkit import iql, stitching, support_mask
from labkit.checks import expect_array, expect_choice, expect_close, expect_float, grading_rng, record
from labkit.iql import (BETA, TAU, W_MAX, DockGridEnv, RecordingQ, dock_grid_dataset, expect_policy,
                        fantasy_table)
from labkit.stitching import A, B, C, D, LEFT, DOWN, RIGHT, UP, NAMES, WaypointEnv, path_names, waypoint_dataset
from labkit.term import Choices, term_rng


def greedy_walk(env, policy, start, max_steps):
    """Chapter 1's rollout: follow the table policy ``policy`` (S,) int from ``start`` until
    the episode ends or ``max_steps`` steps; returns (path (T + 1,) int, return)."""
    here = int(env.reset(options={"start": int(start)})[0])
    path, earned = [here], 0.0
    while len(path) <= int(max_steps):
        here, paid, ended, cut, _ = env.step(int(policy[here]))
        path.append(int(here))
        earned += float(paid)
        if ended or cut:
            break
    return np.array(path, dtype=np.int64), earned

# %% [markdown]
# ## 1. From SARSA to an in-sample "soft max"
#
# Recall from Lecture 8 that SARSA's target uses the action actually taken next in the
# data, $Q(s',a')$ with $a'$ from the log: never a max, never an OOD action. So a
# SARSA-style backup is automatically in-sample and safe:
#
# $$L(\theta) = \mathbb E_{(s,a,s',a')\sim\mathcal D}\Big[\big(r + \gamma\,
#   Q_{\hat\theta}(s',a') - Q_\theta(s,a)\big)^2\Big].$$
#
# But it only learns the value of the **behavior** policy: it averages over whatever
# actions the log happened to take, good and bad. We want the value of the *best
# in-support* action without ever naming it.
#
# IQL treats the state value as a random variable: fix the state $s$, and $Q(s,a)$
# varies as the action $a$ varies over the data distribution. The maximum of that
# random variable over in-support actions is exactly the best in-data value. A hard
# max would have to query actions, so IQL estimates an **upper expectile** instead: a
# statistic that approaches the in-support maximum as $\tau \to 1$ but is computable
# purely from samples in the data.
#
# ## 2. The asymmetric squared loss
#
# An expectile is the asymmetric-loss cousin of a quantile. The $\tau$-expectile of a
# sample is the value $m$ that minimises an asymmetric squared error, where errors on
# one side weigh more than on the other:
#
# $$L_2^\tau(u) = \big|\,\tau - \mathbb 1(u < 0)\,\big| \cdot u^2 ,
#   \qquad u = \text{target} - \text{estimate}\;\; (\text{in IQL: } u = Q(s,a) - V(s)).$$
#
# Decode it. At $\tau = 0.5$ both signs of $u$ get weight 0.5: ordinary mean-squared
# error (halved), so the $\tfrac12$-expectile is the mean. At $\tau = 0.9$ residuals
# where the target is **above** the estimate ($u > 0$) get weight 0.9, residuals below
# only 0.1: the fit is pulled upward, toward the high values.
#
# ### TODO 1 — the loss
# Write `expectile_loss`: the **mean** of $L_2^\tau(u_i)$ over the residuals.
# - Weight $\tau$ where $u \ge 0$ and $1 - \tau$ where $u < 0$ (at $u = 0$ the loss is 0
#   either way). The weight is never negative.
# - Square the residual: with $|u|$ instead of $u^2$ you get the *quantile* (pinball)
#   loss, a different statistic.

# %% nbgrader={"grade": false, "grade_id": "q1_expectile_loss", "locked": false, "schema_version": 3, "solution": true, "task": false}
def expectile_loss(u, tau):
    """IQL's asymmetric squared loss, averaged over the residuals.

    u:       (N,) float, residuals u_i = target_i - estimate (in IQL: Q(s_i, a_i) - V(s_i))
    tau:     float in (0, 1), the expectile
    returns: float, mean over i of |tau - 1(u_i < 0)| * u_i ** 2
    """
    ### BEGIN SOLUTION
    u = np.asarray(u, dtype=float)
    weight = np.abs(tau - (u < 0))          # tau above the estimate, 1 - tau below
    return float(np.mean(weight * u ** 2))
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q1_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 1.
_l = expect_float(expectile_loss(np.array([3.0]), 0.9), "expectile_loss")
record("q1_visible/above", _l)
expect_close(_l, 8.1, "a residual above the estimate (u = 3 > 0) at tau = 0.9 costs 0.9 * 3^2 = 8.1")
_l = expect_float(expectile_loss(np.array([-3.0]), 0.9), "expectile_loss")
record("q1_visible/below", _l)
expect_close(_l, 0.9, "a residual below the estimate (u = -3 < 0) at tau = 0.9 costs (1 - 0.9) * 3^2 = 0.9: "
             "is the weight of u < 0 equal to 1 - tau (and never negative)?")
_l = expect_float(expectile_loss(np.array([1.0, -2.0]), 0.5), "expectile_loss")
record("q1_visible/half", _l)
expect_close(_l, 1.25, "at tau = 0.5 it is half the mean squared error: 0.5 * (1 + 4) / 2 = 1.25")
_l = expect_float(expectile_loss(np.array([1.0, -2.0, 0.0, 2.0]), 0.9), "expectile_loss")
record("q1_visible/mean", _l)
expect_close(_l, 1.225, "(0.9 * 1 + 0.1 * 4 + 0 + 0.9 * 4) / 4 = 1.225: the mean over residuals (not the sum), "
             "each residual squared (not |u|)")
print("TODO 1: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q1_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 1 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q1_hidden"), []
_us = [_rng.normal(0.0, 2.0, 50), np.abs(_rng.normal(0.0, 1.0, 7)), -np.abs(_rng.normal(0.0, 1.0, 9)),
       np.r_[0.0, 0.0, _rng.normal(0.3, 1.5, 30)], _rng.standard_t(2, 200)]
for _u, _tau in zip(_us, [0.9, 0.7, 0.99, 0.3, float(_rng.uniform(0.55, 0.95))]):
    _l = expect_float(expectile_loss(_u.copy(), _tau), "expectile_loss")
    record(f"q1_hidden/case{len(_cases)}", _l, rtol=1e-9,
           hint="expectile_loss differs from the reference on random residuals (both signs, tau above and "
                "below 0.5): weight tau where u >= 0, 1 - tau where u < 0, square u, average")
    _cases.append((_u, _tau, _l))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_loss(u, tau):
    return np.mean(np.where(u < 0, 1.0 - tau, tau) * u * u)

for _u, _tau, _l in _cases:
    expect_close(_l, _ref_loss(_u, _tau), "expectile_loss differs from the reference on random residuals",
                 rtol=1e-9)
### END HIDDEN TESTS

# %% [markdown]
# Your loss for one residual at a time (given): at $\tau = 0.9$ an estimate that sits
# *below* the target is punished nine times as hard as one above it.

# %% nbgrader={"grade": false, "grade_id": "loss_plot", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: L2_tau(u) with your expectile_loss.
fig, ax = plt.subplots(figsize=(5.5, 3.2), layout="constrained")
iql.plot_loss(ax, expectile_loss)
plt.show()

# %% [markdown]
# ## 3. The expectile, by hand
#
# The $\tau$-expectile $m_\tau$ of a sample $x_1, \dots, x_N$ minimises
# $f(m) = \frac1N \sum_i L_2^\tau(x_i - m)$. Set the derivative to zero. With
# $w_i(m) = \tau$ if $x_i > m$ and $1 - \tau$ if $x_i < m$ (a point exactly at $m$
# contributes nothing):
#
# $$f'(m) = -\frac2N \sum_i w_i(m)\,(x_i - m) = 0
#   \quad\Longleftrightarrow\quad
#   m = \frac{\sum_i w_i(m)\, x_i}{\sum_i w_i(m)} .$$
#
# The expectile is a **weighted mean**, but the weights depend on the answer. So
# iterate: start at the mean, compute the weights at the current $m$, replace $m$ by
# the weighted mean they give, and repeat until the weights stop changing. This is
# Newton's method on $f$: $f$ is quadratic between consecutive sample points, so each
# step lands exactly on the minimiser of the current piece, and from the mean the
# iterates move monotonically to $m_\tau$, at most $N$ steps (usually a handful).
# When the weights repeat, $m$ is exact up to rounding.
#
# The three properties follow from the weights:
# - $\tau = 0.5$: all weights equal, $m$ is the plain mean;
# - $0.5 < \tau < 1$ on a non-constant sample: points above get more weight, so
#   $m >$ mean; every point below the max still pulls with weight $1 - \tau > 0$, so
#   $m <$ max;
# - $\tau \to 1$: the pull from below vanishes and $m$ climbs to the max.
#
# ### TODO 2 — the expectile by iteratively reweighted means
# Write `expectile` as above. **No library call**: `np.quantile`, `np.percentile` or an
# optimiser compute other things or hide the idea.
# - Start at the mean; weights $\tau$ for $x_i > m$, $1 - \tau$ otherwise; the new $m$
#   is $\sum_i w_i x_i / \sum_i w_i$ (divide by the sum of the weights, not by $N$).
# - Stop when the set of points above $m$ no longer changes (not after one step).

# %% nbgrader={"grade": false, "grade_id": "q2_expectile", "locked": false, "schema_version": 3, "solution": true, "task": false}
def expectile(x, tau, max_iters=100):
    """The tau-expectile of a sample, by iteratively reweighted means (Newton steps).

    x:         (N,) float, N >= 1, the sample (in IQL: Q(s, a) over the actions logged at s)
    tau:       float in (0, 1)
    max_iters: a safety bound; stop as soon as the weights stop changing
    returns:   float m minimising mean(L2_tau(x - m)), exact up to rounding
    """
    ### BEGIN SOLUTION
    x = np.asarray(x, dtype=float)
    m = float(x.mean())                               # the answer at tau = 0.5, and the start
    above = x > m
    for _ in range(max_iters):
        w = np.where(above, tau, 1.0 - tau)           # (N,) the weights at the current m
        m = float(np.sum(w * x) / np.sum(w))          # the weighted mean they imply
        now_above = x > m
        if np.array_equal(now_above, above):          # same weights: m is the fixed point
            break
        above = now_above
    return m
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q2_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 2.
_ramp, _spike = np.array([0.0, 1.0, 2.0, 3.0, 4.0]), np.array([0.0, 0.0, 0.0, 4.0])
_m = expect_float(expectile(_spike.copy(), 0.5), "expectile")
record("q2_visible/half", _m)
expect_close(_m, 1.0, "at tau = 0.5 the expectile is the mean, (0 + 0 + 0 + 4) / 4 = 1 (np.quantile would give "
             "the median 0: a quantile is not an expectile)")
_m = expect_float(expectile(_spike.copy(), 0.9), "expectile")
record("q2_visible/spike", _m)
expect_close(_m, 3.0, "0.9-expectile of (0, 0, 0, 4): 0.9 (4 - m) = 0.1 * 3m gives m = 3: weight tau on the points "
             "above m, 1 - tau below, and divide by the sum of the weights")
_m = expect_float(expectile(_spike.copy(), 0.1), "expectile")
record("q2_visible/lower", _m)
expect_close(_m, 1 / 7, "0.1-expectile of (0, 0, 0, 4): 0.1 (4 - m) = 0.9 * 3m gives m = 1/7, below the mean: "
             "are tau and 1 - tau the right way round?")
_m = expect_float(expectile(_ramp.copy(), 0.9), "expectile")
record("q2_visible/ramp", _m)
expect_close(_m, 42 / 13, "0.9-expectile of (0, 1, 2, 3, 4) is 42/13 = 3.2308: only 4 ends above it, "
             "0.9 (4 - m) = 0.1 (4m - 6). If you got 22/7 = 3.1429 you stopped after one reweighting: "
             "iterate until the weights stop changing")
for _x in (np.array([2.5]), np.array([1.0, 1.0, 1.0])):
    _m = expect_float(expectile(_x.copy(), 0.9), "expectile")
    expect_close(_m, _x[0], f"the expectile of {_x.tolist()} is {_x[0]}: a constant sample is its own expectile")
print("TODO 2: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q2_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 2 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q2_hidden"), []
_samples = [(_rng.normal(1.0, 2.0, 50), 0.9), (_rng.exponential(1.0, 200), 0.99),
            (_rng.uniform(-1.0, 1.0, 7), 0.3), (_rng.integers(0, 4, 30).astype(float), 0.75),
            (_rng.normal(0.0, 1.0, 2), 0.95), (_rng.normal(0.0, 1.0, 1), 0.8),
            (_rng.lognormal(0.0, 1.0, 500), 0.999), (_rng.exponential(1.0, 40), 0.05),
            (np.r_[np.zeros(20), 10.0 * _rng.random(3)], float(_rng.uniform(0.6, 0.97)))]
for _x, _tau in _samples:
    _m = expect_float(expectile(_x.copy(), _tau), "expectile")
    record(f"q2_hidden/case{len(_cases)}", _m, rtol=1e-6, atol=1e-8,
           hint="expectile differs from the reference on a random sample (skewed, with ties, tau near 0 "
                "and near 1): iterate the weighted mean until the weights stop changing, weight tau above "
                "and 1 - tau below, no quantile")
    _cases.append((_x, _tau, _m))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_expectile(x, tau):
    xs = np.sort(x)
    n = xs.size
    below_sum = np.r_[0.0, np.cumsum(xs)]                      # sum of the k smallest
    for k in range(n + 1):                                     # k points at or below m
        w_lo, w_hi = (1 - tau) * k, tau * (n - k)
        m = ((1 - tau) * below_sum[k] + tau * (below_sum[n] - below_sum[k])) / (w_lo + w_hi)
        if (k == 0 or xs[k - 1] <= m + 1e-12) and (k == n or m <= xs[k] + 1e-12):
            return m
    raise AssertionError("no consistent partition")

for _x, _tau, _m in _cases:
    expect_close(_m, _ref_expectile(_x, _tau), f"expectile differs from the reference (tau = {_tau:.3f})",
                 rtol=1e-6, atol=1e-8)
### END HIDDEN TESTS

# %% [markdown]
# ### The three properties, measured
#
# Your `expectile` on three samples of this term, at $\tau$ from 0.5 to 0.9999 (given):
# the curve starts at the mean, stays strictly below the max, and climbs toward it.

# %% nbgrader={"grade": false, "grade_id": "property_run", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: your expectile on three samples, tau from 0.5 to 0.9999.
_prop_rng = term_rng("ch06-expectile-samples")
property_samples = {"normal, 12 values": _prop_rng.normal(1.0, 1.0, 12),
                    "skewed, 30 values": _prop_rng.exponential(1.0, 30),
                    "5 values with ties": np.r_[0.0, 3.0, np.round(_prop_rng.uniform(0.0, 3.0, 3) * 2) / 2]}
PROPERTY_TAUS = np.array([0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99, 0.999, 0.9999])
property_curves = None   # filled by your expectile below
property_curves = np.array([[expectile(x.copy(), t) for t in PROPERTY_TAUS] for x in property_samples.values()])
fig, axes = plt.subplots(1, 3, figsize=(11, 3), layout="constrained")
for ax, (name, x), curve in zip(axes, property_samples.items(), property_curves):
    ax.plot(np.arange(PROPERTY_TAUS.size), curve, "o-", color=iql.WARM, label="your expectile")
    ax.axhline(x.mean(), color=iql.GREY, ls=":", label="mean")
    ax.axhline(x.max(), color="black", ls="--", label="max")
    ax.set_xticks(np.arange(PROPERTY_TAUS.size), [f"{t:g}" for t in PROPERTY_TAUS], rotation=45, fontsize=7)
    ax.set(xlabel=r"$\tau$", title=name)
axes[0].legend(fontsize=7)
plt.show()

# %% nbgrader={"grade": true, "grade_id": "q2b_properties", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Visible checks: the expectile's three properties, measured with your expectile.
expect_array(property_curves, (3, PROPERTY_TAUS.size), "property_curves")
record("q2b_properties/curves", property_curves, rtol=1e-6, atol=1e-8,
       hint="your expectile on this term's samples differs from the reference")
_xs = list(property_samples.values())
_means = np.array([x.mean() for x in _xs])[:, None]
_maxes = np.array([x.max() for x in _xs])[:, None]
_at_half = bool(np.allclose(property_curves[:, 0], _means[:, 0], rtol=0, atol=1e-9))
_between = bool(np.all((property_curves[:, 1:] > _means) & (property_curves[:, 1:] < _maxes)))
_climbs = bool(np.all(np.diff(property_curves, axis=1) > 0))
_share_left = (_maxes[:, 0] - property_curves[:, -1]) / (_maxes[:, 0] - _means[:, 0])
_to_max = bool(np.all(_share_left < 0.01))
record("q2b_properties/checks", [_at_half, _between, _climbs, _to_max])
assert _at_half, f"at tau = 0.5 the expectile should be the mean, got {property_curves[:, 0]} vs {_means[:, 0]}"
assert _between, ("for 0.5 < tau < 1 the expectile of a non-constant sample should lie strictly between "
                  "its mean and its max")
assert _climbs, "the expectile should grow with tau"
assert _to_max, (f"at tau = 0.9999 the expectile should have covered more than 99% of the way from the mean to "
                 f"the max; it has {np.round(1 - _share_left, 4).tolist()}")
print("Properties: mean at 0.5, strictly between mean and max, climbing to the max; "
      "hidden checks run when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
for _row, _x in zip(property_curves, _xs):
    expect_close(_row, [_ref_expectile(_x, t) for t in PROPERTY_TAUS],
                 "your expectile on this term's samples differs from the reference", rtol=1e-6, atol=1e-8)
### END HIDDEN TESTS

# %% [markdown]
# That is the precise property that makes the expectile a safe, in-sample stand-in for
# the max: "take an upper percentile of the returns you actually achieved, instead of
# the max over actions you never tried."
#
# ## 4. IQL on a log: a value step and a Q step
#
# **The dynamics-vs-actions trap.** If you took the expectile of the full TD target
# $r + \gamma Q(s',a')$, you would catch not only "a good action" but also "a lucky
# transition", a sample that happened to land in a great next state by chance of the
# dynamics. IQL avoids this with two functions: $V_\psi(s)$ fits the upper expectile of
# $Q$ over **actions** only, and $Q$ is then fitted with plain MSE over transitions,
# which averages the dynamics' luck out:
#
# $$L_V(\psi) = \mathbb E_{(s,a)\sim\mathcal D}\big[L_2^\tau\big(Q_{\hat\theta}(s,a) - V_\psi(s)\big)\big],
#   \qquad
#   L_Q(\theta) = \mathbb E_{(s,a,s')\sim\mathcal D}\big[\big(r + \gamma V_\psi(s') - Q_\theta(s,a)\big)^2\big].$$
#
# Every expectation is over data tuples only. No $a'$ is ever maximised; $Q$ is never
# evaluated at an action the log didn't take.
#
# **With a table** every $V(s)$ and every $Q(s,a)$ is its own parameter, so both losses
# are minimised exactly, state by state and pair by pair:
# - **value step**: $V(s)$ is the $\tau$-expectile of the values $Q(s_i, a_i)$ of the
#   logged transitions $i$ with $s_i = s$. A pair logged three times counts three times
#   (the expectation is over the data). A state where the log never acts has no data:
#   $V = 0$ there, as in chapter 1.
# - **Q step**: $Q(s,a)$ is the mean over the logged transitions of $(s,a)$ of
#   $r_i + \gamma V(s'_i)$, just $r_i$ when $s'_i$ is terminal.
#
# **The instrument.** Your update receives $Q$ as a `RecordingQ`: it reads like a numpy
# array (`q[s, a]`, `q[states, actions]`, `q[s]` for a whole row) and remembers every
# pair it was asked about. `q.outside(logged)` counts the pairs read that the log never
# took. Here it is on a 2 x 3 table where only three pairs are logged (given):

# %% nbgrader={"grade": false, "grade_id": "recorder_demo", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: what a RecordingQ records.
_logged = np.array([[True, False, True], [False, True, False]])
_q = RecordingQ([[1.0, 9.0, 2.0], [9.0, 3.0, 9.0]])                   # 9 = a fantasy nobody logged
print("q[[0, 0, 1], [0, 2, 1]] =", _q[np.array([0, 0, 1]), np.array([0, 2, 1])],
      f"-> pairs read outside the log: {_q.outside(_logged)}")
print("q[0].max() =", _q[0].max(), f"-> pairs read outside the log: {_q.outside(_logged)}  (the row read a fantasy)")
print(_q)

# %% [markdown]
# The visible checks use the lecture's waypoint log from chapter 1: trajectory 1
# A→B→D (its last step a timeout), trajectory 2 D→B→C (entering C pays 1 and ends the
# episode). The waypoints are states A = 0, B = 1, C = 2, D = 3; the actions are
# `left, down, right, up` (given).

# %% nbgrader={"grade": false, "grade_id": "waypoint_data", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the lecture's two-trajectory log.
COLS = ("observations", "actions", "rewards", "next_observations", "terminals")
way = waypoint_dataset()
way_cols = [way[k] for k in COLS]
way_logged = support_mask(way["observations"], way["actions"], 4, 4)
print(" s  action   r   s'  terminal  timeout")
for s, a, r, s2, term, tout in zip(*(way[k] for k in COLS + ("timeouts",))):
    print(f" {NAMES[s]}  {stitching.ACTION_NAMES[a]:<6} {r:4.1f}   {NAMES[s2]}   {str(term):<8}  {tout}")

# %% [markdown]
# ### TODO 3 — one IQL iteration
# Write `iql_update`: the value step with your `expectile`, then the Q step from that
# $V$.
# - Read $Q$ once, at the logged pairs: `q[observations, actions]`. Never a row
#   `q[s]`, a max over actions, or `q[s', .]`: the Q step bootstraps from $V(s')$.
# - $V(s)$ uses every logged transition at $s$ (repeats included); $V = 0$ where the
#   log never acts. `np.add.at` sums targets per pair.
# - Return 0 in `q_new` at pairs the log never took (do not copy `q` there: the loop
#   that calls you keeps the old values itself, and copying would read them).

# %% nbgrader={"grade": false, "grade_id": "q3_iql_update", "locked": false, "schema_version": 3, "solution": true, "task": false}
def iql_update(q, observations, actions, rewards, next_observations, terminals, tau, gamma):
    """One tabular IQL iteration: the value step, then the Q step.

    q:            RecordingQ, the current (S, A) Q table; read it as q[states, actions]
    observations, actions, next_observations: (N,) int; rewards: (N,) float
    terminals:    (N,) bool, True where s'_i is terminal (no bootstrap)
    tau:          float in (0, 1), the expectile; gamma: float, the discount
    returns:      (v, q_new)
      v:     (S,) float; V(s) = tau-expectile (your `expectile`) of Q(s_i, a_i) over the
             logged transitions i with s_i = s, repeats included; 0 where the log never acts
      q_new: (S, A) float; at each logged pair, the mean over its logged transitions of
             r_i + gamma * V(s'_i) (just r_i when terminal); 0 at every pair never logged
    """
    ### BEGIN SOLUTION
    obs, act = np.asarray(observations, dtype=int), np.asarray(actions, dtype=int)
    n_states, n_actions = q.shape
    q_logged = q[obs, act]                                        # (N,) the only lookups: logged pairs
    v = np.zeros(n_states)
    for s in np.unique(obs):
        v[s] = expectile(q_logged[obs == s], tau)                 # value step: in-sample expectile
    bootstrap = np.where(terminals, 0.0, v[np.asarray(next_observations, dtype=int)])
    targets = np.asarray(rewards, dtype=float) + gamma * bootstrap   # (N,)
    sums, visits = np.zeros((n_states, n_actions)), np.zeros((n_states, n_actions))
    np.add.at(sums, (obs, act), targets)                         # per logged pair: total target
    np.add.at(visits, (obs, act), 1.0)                           # ... and how often it was logged
    q_new = np.divide(sums, visits, out=np.zeros_like(sums), where=visits > 0)   # Q step: mean target
    return v, q_new
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q3_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 3 on the lecture's waypoint log (A->B->D, D->B->C; gamma = 0.9).
# Q at the logged pairs (A, right) = 0.5, (B, right) = 0.2, (B, up) = 1, (D, left) = 0.6; a fantasy 9 elsewhere.
_table = np.full((4, 4), 9.0)
_table[[A, B, B, D], [RIGHT, RIGHT, UP, LEFT]] = [0.5, 0.2, 1.0, 0.6]
_q = RecordingQ(_table)
_out = iql_update(_q, *way_cols, 0.9, 0.9)
assert isinstance(_out, tuple) and len(_out) == 2, "iql_update should return (v, q_new)"
_v, _qn = expect_array(_out[0], (4,), "v"), expect_array(_out[1], (4, 4), "q_new")
record("q3_visible/v", _v)
record("q3_visible/q_logged", _qn[way_logged])
assert _q.outside(way_logged) == 0, (
    f"iql_update read Q at {_q.outside(way_logged)} pair(s) the log never took (at "
    f"{np.argwhere(_q.touched & ~way_logged)[:3].tolist()}): read q[observations, actions] only, no row, "
    "no max over actions, no copy of q")
expect_close(_v[[A, D]], [0.5, 0.6], "A and D have one logged action each: V(A) = Q(A, right) = 0.5, V(D) = 0.6")
expect_close(_v[B], 0.92, "V(B) = 0.9-expectile of Q(B, right) = 0.2 and Q(B, up) = 1: (0.9 * 1 + 0.1 * 0.2) / 1 = 0.92 "
             "(a max over all of B's actions would give the fantasy 9)")
expect_close(_v[C], 0.0, "the log never acts at C: V(C) = 0")
expect_close(_qn[way_logged], [0.828, 0.54, 1.0, 0.828],
             "Q step, pairs in order (A, right), (B, right), (B, up), (D, left): 0.9 V(B), 0.9 V(D) "
             "(B -> D is a timeout, it bootstraps), 1 (terminal: no bootstrap), 0.9 V(B)")
expect_close(_qn[~way_logged], np.zeros(12), "q_new should be 0 at pairs the log never took")
# Repeats count: state 0 logs action 0 three times (Q = 1) and action 1 once (Q = 3); tau = 0.5.
_q = RecordingQ([[1.0, 3.0, 9.0], [9.0, 9.0, 9.0]])
_v, _qn = iql_update(_q, np.array([0, 0, 0, 0]), np.array([0, 0, 0, 1]), np.array([1.0, 2.0, 6.0, 0.0]),
                     np.array([1, 1, 1, 1]), np.array([True, True, True, False]), 0.5, 0.5)
record("q3_visible/repeats", np.r_[_v, _qn[0, :2]])
expect_close(_v, [1.5, 0.0], "V(0) at tau = 0.5 is the mean over the 4 logged transitions, (1 + 1 + 1 + 3) / 4 = 1.5 "
             "(repeats count; the mean over distinct actions would be 2); state 1 never acts: V = 0")
expect_close(_qn[0, :2], [3.0, 0.0], "Q(0, 0) is the mean of its three terminal targets (1 + 2 + 6) / 3 = 3; "
             "Q(0, 1) = 0 + 0.5 V(1) = 0")
print("TODO 3: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q3_hidden", "locked": true, "points": 3, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 3 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _inputs, _cases = grading_rng("q3_hidden"), [], []
for _S, _A, _N in [(6, 3, 30), (10, 4, 80), (5, 5, 12)]:
    _obs = _rng.integers(0, _S - 1, _N)                               # state S-1 never acts
    _act = _rng.integers(0, _A, _N)
    _obs[: _N // 4], _act[: _N // 4] = _obs[0], _act[0]               # one pair logged many times
    _nxt = _rng.integers(0, _S, _N)
    _rew = _rng.normal(0.0, 1.0, _N)
    _term = _rng.random(_N) < 0.3
    _term[-2:] = True, False   # at every seed a terminal and a non-terminal transition
    _logged = support_mask(_obs, _act, _S, _A)
    _table = np.where(_logged, _rng.normal(0.0, 1.0, (_S, _A)), _rng.uniform(5.0, 9.0, (_S, _A)))
    _tau, _gamma = float(_rng.choice([0.7, 0.9, 0.97])), float(_rng.uniform(0.5, 0.95))
    _inputs.append((_obs, _act, _rew, _nxt, _term, _table, _logged, _tau, _gamma, RecordingQ(_table)))


# TODO 3 on its own: while iql_update runs, the expectile it calls is the grader's, so a
# mistake in TODO 2 costs TODO 2's checks, not this one (the student's is put back after).
def _graders_expectile(x, tau, max_iters=100):
    x = np.asarray(x, dtype=float)
    m = float(x.mean())
    above = x > m
    for _ in range(max_iters):
        w = np.where(above, tau, 1.0 - tau)
        m = float(np.sum(w * x) / np.sum(w))
        if np.array_equal(x > m, above):
            break
        above = x > m
    return m

_theirs = {_k: globals().get(_k) for _k in ("expectile",)}
expectile = _graders_expectile
try:
    _outs = [iql_update(_q, _obs.copy(), _act.copy(), _rew.copy(), _nxt.copy(), _term.copy(), _tau, _gamma)
             for _obs, _act, _rew, _nxt, _term, _table, _logged, _tau, _gamma, _q in _inputs]
finally:
    globals().update(_theirs)
del _graders_expectile
for (_obs, _act, _rew, _nxt, _term, _table, _logged, _tau, _gamma, _q), _out in zip(_inputs, _outs):
    _S, _A = _table.shape
    assert isinstance(_out, tuple) and len(_out) == 2, "iql_update should return (v, q_new)"
    _v, _qn = expect_array(_out[0], (_S,), "v"), expect_array(_out[1], (_S, _A), "q_new")
    _hint = ("iql_update differs from the reference on a random stochastic log (repeated pairs, terminals, "
             "a state that never acts, fantasies off the data), computed with a correct expectile (so it is "
             "TODO 3's own code): V is the tau-expectile over the logged transitions at s, Q the mean of "
             "r + gamma V(s') over each pair's transitions")
    record(f"q3_hidden/v{len(_cases)}", _v, rtol=1e-6, atol=1e-8, hint=_hint)
    record(f"q3_hidden/q{len(_cases)}", _qn[_logged], rtol=1e-6, atol=1e-8, hint=_hint)
    record(f"q3_hidden/outside{len(_cases)}", float(_q.outside(_logged)),
           hint="iql_update read Q at pairs the log never took: read q[observations, actions] only")
    _cases.append((_obs, _act, _rew, _nxt, _term, _table, _logged, _tau, _gamma, _v, _qn, _q.outside(_logged)))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_update(obs, act, rew, nxt, term, table, tau, gamma):
    S, A = table.shape
    v = np.zeros(S)
    for s in set(obs.tolist()):
        v[s] = _ref_expectile(table[obs[obs == s], act[obs == s]], tau)
    n, tot = np.zeros((S, A)), np.zeros((S, A))
    np.add.at(n, (obs, act), 1.0)
    np.add.at(tot, (obs, act), rew + gamma * (1.0 - term) * v[nxt])
    return v, tot / np.maximum(n, 1.0)

for _obs, _act, _rew, _nxt, _term, _table, _logged, _tau, _gamma, _v, _qn, _outside in _cases:
    _rv, _rq = _ref_update(_obs, _act, _rew, _nxt, _term, _table, _tau, _gamma)
    expect_close(_v, _rv, "iql_update: V differs from the reference on a random log", rtol=1e-6, atol=1e-8)
    expect_close(_qn[_logged], _rq[_logged], "iql_update: Q differs from the reference on a random log",
                 rtol=1e-6, atol=1e-8)
    assert _outside == 0, "iql_update read Q at pairs the log never took"
### END HIDDEN TESTS

# %% [markdown]
# ## 5. Policy extraction: advantage-weighted regression
#
# IQL learns $Q$ and $V$ without a policy. The policy is extracted afterwards by
# **advantage-weighted regression** (AWR): behavioral cloning in which each logged
# transition counts with the weight $\exp(\beta\,A)$, $A = Q(s_i,a_i) - V(s_i)$, which
# also touches only dataset actions:
#
# $$L_\pi = -\,\mathbb E_{(s,a)\sim\mathcal D}\big[\,w(s,a)\,\log \pi(a \mid s)\big],
#   \qquad w(s,a) = \min\big(\exp(\beta\,(Q(s,a) - V(s))),\; w_{\max}\big).$$
#
# An action better than the expectile ($A > 0$) counts more than once, a worse one
# less. The temperature $\beta$ sets how hard: at $\beta = 0$ every weight is 1 and AWR
# *is* behavioral cloning. The weights grow exponentially, so a few transitions with a
# large advantage would carry all the weight (and overflow a float); the IQL authors'
# code clips them at $w_{\max} = 100$ (`W_MAX`). This lab uses the paper's maze settings,
# $\tau = 0.9$ and $\beta = 10$ (`TAU`, `BETA`).
#
# With a table, the weighted log-likelihood is maximised per state by weighted counts:
# $\pi(a \mid s) = \sum_{i:\, s_i = s,\, a_i = a} w_i \,\big/ \sum_{i:\, s_i = s} w_i$.
#
# ### TODO 4 — advantage weights and the weighted-cloning policy
# Write `awr_weights` and `awr_policy`.
# - The weight is $\exp(\beta A)$ **then** clipped at `w_max` (not $\beta A$, and not a
#   clip of $\beta A$); read $Q$ only at the logged pairs.
# - The policy sums weights per (state, action) and normalises per state; a state the
#   log never visits is uniform (as cloning is in chapter 1).

# %% nbgrader={"grade": false, "grade_id": "q4_awr", "locked": false, "schema_version": 3, "solution": true, "task": false}
def awr_weights(q, v, observations, actions, beta, w_max=W_MAX):
    """Clipped advantage weights of the logged transitions.

    q:       RecordingQ (S, A); v: (S,) float, the state values
    observations, actions: (N,) int, the logged pairs
    beta:    float >= 0, the temperature (0: every weight is 1, plain cloning)
    w_max:   float, the clip
    returns: (N,) float, w_i = min(exp(beta * (Q(s_i, a_i) - V(s_i))), w_max)
    """
    ### BEGIN SOLUTION
    obs = np.asarray(observations, dtype=int)
    advantage = q[obs, np.asarray(actions, dtype=int)] - np.asarray(v, dtype=float)[obs]   # (N,)
    return np.minimum(np.exp(beta * advantage), w_max)
    ### END SOLUTION


def awr_policy(weights, observations, actions, n_states, n_actions):
    """Weighted behavioral cloning with a table.

    weights: (N,) float > 0, one per logged transition
    observations, actions: (N,) int
    returns: (S, A) float; pi(a|s) = (sum of the weights of the transitions logged at (s, a))
             / (sum of the weights of the transitions logged at s); uniform where the log never acts
    """
    ### BEGIN SOLUTION
    mass = np.zeros((n_states, n_actions))
    np.add.at(mass, (np.asarray(observations, dtype=int), np.asarray(actions, dtype=int)),
              np.asarray(weights, dtype=float))
    total = mass.sum(axis=1, keepdims=True)                                   # (S, 1)
    return np.where(total > 0, mass / np.where(total > 0, total, 1.0), 1.0 / n_actions)
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q4_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 4: three logged transitions at state 0 of a 2-state, 3-action table.
_q = RecordingQ([[1.0, 1.1, 9.0], [9.0, 9.0, 9.0]])                   # only (0, 0) and (0, 1) are logged
_obs, _act = np.array([0, 0, 0]), np.array([0, 0, 1])
_w = expect_array(awr_weights(_q, np.array([1.0, 0.0]), _obs, _act, 10.0), (3,), "awr_weights")
record("q4_visible/weights", _w)
assert _q.outside(support_mask(_obs, _act, 2, 3)) == 0, "awr_weights read Q at a pair the log never took"
expect_close(_w, [1.0, 1.0, np.exp(1.0)], "A = Q - V is 0, 0 and 0.1: weights exp(10 * A) = 1, 1, e "
             "(exponentiate beta * A; the sign is Q - V)")
_w = expect_array(awr_weights(RecordingQ([[1.0, 2.0]]), np.array([1.5]), np.array([0, 0]), np.array([0, 1]), 0.0),
                  (2,), "awr_weights")
expect_close(_w, [1.0, 1.0], "at beta = 0 every weight is exp(0) = 1: AWR is behavioral cloning")
_w = expect_array(awr_weights(RecordingQ([[2.0, 0.5]]), np.array([1.0]), np.array([0, 0, 0]), np.array([0, 1, 1]),
                              10.0, 100.0), (3,), "awr_weights")
record("q4_visible/clip", _w)
expect_close(_w, [100.0, np.exp(-5.0), np.exp(-5.0)], "A = 1 gives exp(10) = 22026, clipped to w_max = 100; "
             "A = -0.5 gives exp(-5) (clip the weight from above, after exponentiating)")
_pi = expect_policy(awr_policy(np.array([1.0, 1.0, 2.0]), _obs, _act, 3, 3), (3, 3), "awr_policy")
record("q4_visible/policy", _pi)
expect_close(_pi[0], [0.5, 0.5, 0.0], "state 0: action 0 carries 1 + 1, action 1 carries 2, out of 4")
expect_close(_pi[1:], np.full((2, 3), 1 / 3), "states 1 and 2 are never visited: uniform")
print("TODO 4: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q4_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 4 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q4_hidden"), []
for _S, _A, _N, _beta in [(6, 3, 40, 10.0), (9, 4, 100, 3.0), (4, 2, 15, 0.7)]:
    _obs, _act = _rng.integers(0, _S - 2, _N), _rng.integers(0, _A, _N)   # two states never visited
    _table = _rng.normal(0.0, 1.0, (_S, _A))
    _v = _rng.normal(0.0, 1.0, _S)
    _big = _rng.permutation(_N)[: _N // 4]                                # some advantages above log(100) / beta
    _table[_obs[_big], _act[_big]] = _v[_obs[_big]] + _rng.uniform(5.0, 9.0, _big.size) / _beta
    _w = expect_array(awr_weights(RecordingQ(_table), _v.copy(), _obs.copy(), _act.copy(), _beta), (_N,),
                      "awr_weights")
    record(f"q4_hidden/w{len(_cases)}", _w, rtol=1e-6, atol=1e-10,
           hint="awr_weights differs from the reference on random advantages (some large): "
                "w = exp(beta * (Q - V)), then clipped from above at w_max")
    _pw = _rng.uniform(0.01, 3.0, _N)
    _pi = expect_policy(awr_policy(_pw.copy(), _obs.copy(), _act.copy(), _S, _A), (_S, _A), "awr_policy")
    record(f"q4_hidden/pi{len(_cases)}", _pi, rtol=1e-6, atol=1e-10,
           hint="awr_policy differs from the reference on random weights: sum the weights per (s, a), "
                "divide by their sum per state, uniform where the log never acts")
    _cases.append((_obs, _act, _table, _v, _beta, _w, _pw, _pi, _S, _A))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
for _obs, _act, _table, _v, _beta, _w, _pw, _pi, _S, _A in _cases:
    expect_close(_w, np.minimum(np.exp(_beta * (_table[_obs, _act] - _v[_obs])), 100.0),
                 "awr_weights differs from the reference", rtol=1e-6, atol=1e-10)
    _m = np.zeros((_S, _A))
    np.add.at(_m, (_obs, _act), _pw)
    _t = _m.sum(1, keepdims=True)
    expect_close(_pi, np.where(_t > 0, _m / np.where(_t > 0, _t, 1.0), 1.0 / _A),
                 "awr_policy differs from the reference", rtol=1e-6, atol=1e-10)
### END HIDDEN TESTS

# %% [markdown]
# ## 6. Stitching the lecture's waypoints
#
# Now the whole algorithm (given): start from $Q = 0$ at every logged pair, run your
# `iql_update` for a number of iterations, then extract the AWR policy. Off the data we
# fill $Q$ with the lecture's fantasy value 9, what an over-eager function
# approximator might guess. IQL should never notice it.
#
# Cloning is the same extraction with $\beta = 0$.

# %% nbgrader={"grade": false, "grade_id": "run_iql", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: tabular IQL with your iql_update, and the AWR policy with your awr_weights / awr_policy.


def run_iql(data, q_init, tau, gamma, n_iters):
    """n_iters of iql_update from Q = 0 on the logged pairs (q_init elsewhere).

    Returns (q_table (S, A), v (S,) from the final table, touched (S, A) bool: every pair read).
    """
    cols = [data[k] for k in COLS]
    logged = support_mask(data["observations"], data["actions"], *q_init.shape)
    q_table = np.where(logged, 0.0, q_init)               # the fantasies sit off the data, unread
    touched = np.zeros(q_init.shape, dtype=bool)
    for it in range(n_iters + 1):
        q = RecordingQ(q_table)
        v, q_new = iql_update(q, *cols, tau, gamma)
        touched |= q.touched
        if it < n_iters:                                   # the last pass only computes V
            q_table = np.where(logged, q_new, q_table)
    return q_table, v, touched


def iql_policy(data, q_table, v, beta):
    """The AWR policy (S, A) of a learned table, and the pairs awr_weights read."""
    q = RecordingQ(q_table)
    w = awr_weights(q, v, data["observations"], data["actions"], beta)
    return awr_policy(w, data["observations"], data["actions"], *q_table.shape), q.touched


way_env = WaypointEnv()
GAMMA, WAY_ITERS = 0.9, 50
way_q = way_v = way_pi = bc_pi = None                      # filled by your functions below
way_path = way_return = bc_path = bc_return = None
way_q, way_v, _ = run_iql(way, np.full((4, 4), 9.0), TAU, GAMMA, WAY_ITERS)
way_pi, _ = iql_policy(way, way_q, way_v, BETA)
bc_pi, _ = iql_policy(way, way_q, way_v, 0.0)             # beta = 0: behavioral cloning
way_path, way_return = greedy_walk(way_env, way_pi.argmax(axis=1), A, 10)
bc_path, bc_return = greedy_walk(way_env, bc_pi.argmax(axis=1), A, 10)
print("IQL values (tau = 0.9): " + ", ".join(f"V({NAMES[s]}) = {way_v[s]:.4f}" for s in range(4)))
print(f"pi(. | B) over (left, down, right, up): IQL {np.round(way_pi[B], 3)}, cloning {np.round(bc_pi[B], 3)}")
print(f"behavioral cloning from A: {path_names(bc_path)}   (return {bc_return:g})")
print(f"IQL from A:                {path_names(way_path)}   (return {way_return:g})")
fig, axes = plt.subplots(1, 2, figsize=(9, 2.8))
stitching.draw_waypoints(axes[0], bc_path, iql.WARM, title="Cloning (AWR with β = 0) from A")
stitching.draw_waypoints(axes[1], way_path, iql.GREEN, values={s: way_v[s] for s in (A, B, D)},
                         title="IQL from A: stitched, without one OOD lookup")
plt.show()

# %% nbgrader={"grade": true, "grade_id": "q5_waypoints", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Visible checks: the lecture's stitching, by IQL, computed with your functions.
expect_array(way_v, (4,), "way_v")
record("q5_waypoints/v", way_v, rtol=1e-6, hint="IQL's values on the waypoints differ from the reference")
record("q5_waypoints/q", way_q[way_logged], rtol=1e-6, hint="IQL's Q on the waypoints differs from the reference")
record("q5_waypoints/paths", [way_path.astype(float), bc_path.astype(float)],
       hint="a path from A differs from the reference")
assert np.all(np.abs(way_q[way_logged]) <= 1.0), (
    "a logged Q value left [-1, 1]: the fantasy 9 leaked into the backup (a max over actions?)")
assert 0.95 < way_v[B] < 1.0, (
    f"V(B) should sit just below the in-support max Q(B, up) = 1 (a 0.9-expectile), got {way_v[B]:.4f}")
assert list(way_path) == [A, B, C], f"IQL should stitch A -> B -> C, got {path_names(way_path)}"
assert list(bc_path[:3]) == [A, B, D] and C not in bc_path, (
    f"cloning from A should copy trajectory 1 to D and never reach C, got {path_names(bc_path)}")
print("Waypoints: IQL stitches A -> B -> C; hidden checks run when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
_vb = 0.9 / (1.0 - 0.1 * 0.81)                    # V(B) = 0.9 * 1 + 0.1 * 0.81 V(B)
expect_close(way_v, [0.9 * _vb, _vb, 0.0, 0.9 * _vb], "IQL's values on the waypoints differ from the reference")
### END HIDDEN TESTS

# %% [markdown]
# At B the log took two actions: right (trajectory 1, toward D) and up (trajectory 2,
# into C). Cloning sees a tie and copies trajectory 1. IQL's $V(B)$, the 0.9-expectile
# of $Q(B,\text{right}) = 0.81\,V(B)$ and $Q(B,\text{up}) = 1$, sits just below the
# in-support max, so "up" has a positive advantage, "right" a negative one, and the
# weighted cloning turns up. And the fantasy 9 at every unlogged pair never entered a
# single value.
#
# ## 7. The instrument: IQL never asks about unseen actions
#
# Now a bigger log. A delivery robot starts in one of the teal cells on the left. The
# right wall is a charging **dock**: entering it ends the episode with a mediocre
# reward 0.4. The **goal** (the star, top row) pays 1. The logger loved the dock: most
# of its trajectories run east from a start cell to the dock; a few run north from the
# bottom row to the goal. The two kinds cross in the band of start rows, where most of
# the logged actions, taken together, go right. No trajectory goes from a start to the goal (given).

# %% nbgrader={"grade": false, "grade_id": "grid_data", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the dock gridworld and this term's logs.
grid_env = DockGridEnv()
S_GRID, A_GRID = grid_env.n_states, 4
GRID_SEEDS = [int(s) for s in term_rng("ch06-grid-seeds").choice(10_000, size=10, replace=False)]
GRID_ITERS, GRID_STEPS = 40, 40
grid_data = dock_grid_dataset(seed=GRID_SEEDS[0])
grid_logged = support_mask(grid_data["observations"], grid_data["actions"], S_GRID, A_GRID)
starts = list(grid_env.starts)
grid_fantasy = fantasy_table(S_GRID, A_GRID, seed=int(term_rng("ch06-fantasy").integers(2**31)))
ends = np.flatnonzero(grid_data["terminals"] | grid_data["timeouts"])
print(f"{grid_env.width} x {grid_env.height} grid, {len(grid_data['actions'])} logged transitions, "
      f"{len(ends)} trajectories; {int(grid_logged.sum())} of {grid_logged.size} (s, a) pairs are in the log")
print(f"dock reward {grid_env.dock_reward:g}, goal reward 1; trajectories that reach the goal: "
      f"{int((grid_data['rewards'] == 1).sum())}, all from the bottom row")
fig, ax = plt.subplots(figsize=(4.5, 3.4))
iql.draw_dock_grid(ax, grid_env, grid_data, title="The log: east to the dock, north to the goal")
plt.show()

# %% [markdown]
# Run IQL on this log with **every** lookup recorded: all iterations of your
# `iql_update` and the AWR extraction. Off the data, $Q$ holds fantasies between 1.5
# and 3, above any return this world can pay. Then run it again with *different*
# fantasies: if IQL never reads them, nothing may change. For contrast, one value step
# of Chapter 2's leak, $V(s) = \max_a Q(s,a)$ over **all** actions, on the same
# recorded table (given).

# %% nbgrader={"grade": false, "grade_id": "instrument_run", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the instrumented run.
iql_outside = awr_outside = max_outside = None             # filled by your functions below
unchanged_by_fantasy = None
grid_q, grid_v, _touched = run_iql(grid_data, grid_fantasy, TAU, GAMMA, GRID_ITERS)
grid_pi, _touched_awr = iql_policy(grid_data, grid_q, grid_v, BETA)
iql_outside = int(np.sum(_touched & ~grid_logged))
awr_outside = int(np.sum(_touched_awr & ~grid_logged))
_q2, _v2, _ = run_iql(grid_data, grid_fantasy[::-1, ::-1] + 5.0, TAU, GAMMA, GRID_ITERS)   # other fantasies
unchanged_by_fantasy = bool(np.array_equal(_q2[grid_logged], grid_q[grid_logged]) and np.array_equal(_v2, grid_v))
_leak_q = RecordingQ(grid_q)
v_leak = iql.max_backup_value(_leak_q, S_GRID)
max_outside = _leak_q.outside(grid_logged)
print(f"IQL ({GRID_ITERS} iterations): read {int(_touched.sum())} distinct pairs, {iql_outside} outside the log")
print(f"AWR extraction: read {int(_touched_awr.sum())} distinct pairs, {awr_outside} outside the log")
print(f"IQL's result with other fantasies off the data: {'identical' if unchanged_by_fantasy else 'CHANGED'}")
print(f"one max-over-all-actions value step: {max_outside} pairs outside the log read")
print("V at the start cells: IQL " + ", ".join(f"{grid_v[s]:.3f}" for s in starts)
      + " | max over all actions " + ", ".join(f"{v_leak[s]:.3f}" for s in starts))

# %% nbgrader={"grade": true, "grade_id": "q6_instrument", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Visible checks: the lecture's central point, measured with your functions.
record("q6_instrument/outside", [float(expect_float(iql_outside, "iql_outside")),
                                 float(expect_float(awr_outside, "awr_outside"))],
       hint="IQL read Q at pairs the log never took: the value step, the Q step and the AWR weights may only "
            "evaluate Q at logged (s, a) pairs")
record("q6_instrument/unchanged_by_fantasy", bool(unchanged_by_fantasy),
       hint="IQL's result changes with the values off the data: something reads them")
assert iql_outside == 0, (f"your iql_update read Q at {iql_outside} pairs the log never took: IQL only evaluates "
                          "Q at logged pairs (no row q[s], no max over actions, no q[s'] in the Q step)")
assert awr_outside == 0, f"your awr_weights read Q at {awr_outside} pairs the log never took"
assert unchanged_by_fantasy, "IQL's values changed when only the values off the data changed"
assert max_outside > 0 and np.all(v_leak[starts] > 1.0), "the max over all actions reads the fantasies"
print("Instrument: IQL never asked about an unseen action; hidden checks run when your notebook is graded.")
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q6_instrument"), []
for _S, _A, _N in [(7, 4, 40), (12, 3, 90)]:
    _obs, _act = _rng.integers(0, _S - 1, _N), _rng.integers(0, _A, _N)
    _nxt, _rew, _term = _rng.integers(0, _S, _N), _rng.normal(0.0, 1.0, _N), _rng.random(_N) < 0.2
    _term[-2:] = True, False   # at every seed a terminal and a non-terminal transition
    _logged = support_mask(_obs, _act, _S, _A)
    _base = _rng.normal(0.0, 1.0, (_S, _A))
    _outs = []
    for _fill in (_rng.uniform(5.0, 9.0, (_S, _A)), _rng.uniform(-9.0, -5.0, (_S, _A))):
        _q = RecordingQ(np.where(_logged, _base, _fill))
        _v, _qn = iql_update(_q, _obs.copy(), _act.copy(), _rew.copy(), _nxt.copy(), _term.copy(), 0.9, 0.9)
        _w = awr_weights(_q, _v, _obs.copy(), _act.copy(), BETA)
        _outs.append((np.asarray(_v, dtype=float), np.asarray(_qn, dtype=float)[_logged], np.asarray(_w, dtype=float)))
        record(f"q6_instrument/hidden_outside{len(_cases)}", float(_q.outside(_logged)),
               hint="on a random log, IQL read Q at pairs the log never took")
        _cases.append(_q.outside(_logged))
    _same = all(np.array_equal(a, b) for a, b in zip(_outs[0], _outs[1]))
    record(f"q6_instrument/hidden_unchanged{len(_cases)}", bool(_same),
           hint="on a random log, IQL's output changes with the values off the data")
    _cases.append(0 if _same else 1)
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert all(_c == 0 for _c in _cases), "IQL read or used Q at pairs the log never took on a random log"
### END HIDDEN TESTS

# %% [markdown]
# Over every iteration, and the policy extraction, IQL evaluated $Q$ only at pairs the
# log holds: change every value off the data and not a single bit of the result
# moves. One step of the max over actions, on the very same table, reads the
# fantasies at once, and every start cell inherits a value this world cannot pay.
# This is the lecture's central point made checkable: the leak isn't sealed, it's
# removed.
#
# ## 8. Stitching on the grid, and what $\tau$ buys
#
# Now the payoff, over ten logs of this term: cloning ($\beta = 0$) against IQL's AWR
# policy, each rolled out from every start cell. IQL is run for several $\tau$:
# $\tau = 0.5$ is the SARSA-style backup (the behavior's own values, then one step of
# weighted improvement), $\tau \to 1$ approaches the in-support max (given).

# %% nbgrader={"grade": false, "grade_id": "grid_run", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: success rates (reaching the goal) over 10 logs x 3 start cells.
GRID_TAUS = (0.5, 0.7, 0.9)
bc_success = iql_success = None                            # filled by your functions below
_bc = np.zeros((len(GRID_SEEDS), len(starts)))
_iql = np.zeros((len(GRID_TAUS), len(GRID_SEEDS), len(starts)))
grid_paths = {"bc": [], "iql": []}
for i, seed in enumerate(GRID_SEEDS):
    log = dock_grid_dataset(seed=seed)
    for k, tau in enumerate(GRID_TAUS):
        q_t, v_t, _ = run_iql(log, grid_fantasy, tau, GAMMA, GRID_ITERS)
        pol = iql_policy(log, q_t, v_t, BETA)[0].argmax(axis=1)
        if tau == TAU:
            bc_pol = iql_policy(log, q_t, v_t, 0.0)[0].argmax(axis=1)
        for j, s0 in enumerate(starts):
            path, _ = greedy_walk(grid_env, pol, s0, GRID_STEPS)
            _iql[k, i, j] = float(path[-1] == grid_env.goal)
            if i == 0 and tau == TAU:
                grid_paths["iql"].append(path)
    for j, s0 in enumerate(starts):
        path, _ = greedy_walk(grid_env, bc_pol, s0, GRID_STEPS)
        _bc[i, j] = float(path[-1] == grid_env.goal)
        if i == 0:
            grid_paths["bc"].append(path)
bc_success, iql_success = _bc, _iql
print(f"share of runs that reach the goal ({len(GRID_SEEDS)} logs x {len(starts)} start cells):")
print(f"  behavioral cloning:        {bc_success.mean():.2f}")
for k, tau in enumerate(GRID_TAUS):
    print(f"  IQL, tau = {tau:<4g}:           {iql_success[k].mean():.2f}")
fig, axes = plt.subplots(1, 3, figsize=(13, 3.4), layout="constrained")
iql.draw_dock_grid(axes[0], grid_env, grid_data, grid_paths["bc"], iql.WARM, title="Cloning from every start (first log)")
iql.draw_dock_grid(axes[1], grid_env, grid_data, grid_paths["iql"], iql.GREEN,
                   title="IQL (τ = 0.9) from every start (first log)")
iql.plot_tau_sweep(axes[2], GRID_TAUS, iql_success.mean(axis=(1, 2)), bc_success.mean())
plt.show()

# %% nbgrader={"grade": true, "grade_id": "q7_grid", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Visible checks: stitching on the dock grid, measured with your functions.
expect_array(bc_success, (len(GRID_SEEDS), len(starts)), "bc_success")
expect_array(iql_success, (len(GRID_TAUS), len(GRID_SEEDS), len(starts)), "iql_success")
record("q7_grid/bc_success", bc_success, hint="cloning's successes on the dock grid differ from the reference")
record("q7_grid/iql_success", iql_success, hint="IQL's successes on the dock grid differ from the reference")
_k = GRID_TAUS.index(TAU)
assert iql_success[_k].mean() >= 0.9, (
    f"IQL with tau = 0.9 should reach the goal from (almost) every start, got {iql_success[_k].mean():.2f}")
assert bc_success.mean() <= 0.1, f"cloning should (almost) never reach the goal, got {bc_success.mean():.2f}"
assert iql_success[_k].mean() > iql_success[0].mean(), (
    "IQL with tau = 0.9 should beat the SARSA-style tau = 0.5 on this log")
print(f"Grid: IQL (tau = 0.9) {iql_success[_k].mean():.2f}, tau = 0.5 {iql_success[0].mean():.2f}, "
      f"cloning {bc_success.mean():.2f}; hidden checks run when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert np.all(np.isin(bc_success, (0.0, 1.0))) and np.all(np.isin(iql_success, (0.0, 1.0)))
assert iql_success[_k].mean() >= 0.9 and bc_success.mean() <= 0.1
### END HIDDEN TESTS

# %% [markdown]
# Cloning copies the majority, and in the band most logged actions go right, so it
# goes to the dock. IQL's $V$ at a crossing is an upper expectile of the logged
# actions' values, close to the best of them, so "up" (toward the goal) gets a positive
# advantage and the weighted cloning follows it, crossing after crossing: a path no
# trajectory in the log took. At $\tau = 0.5$ the values are the *behavior's*: above
# each crossing the logger mostly turned back toward the dock, so "up" looks little
# better than "right", and the one step of weighted improvement is often not enough.
# That is why the cheat sheet calls $\tau$ a knob.
#
# ## 9. The lucky-transition trap: dynamics versus actions
#
# Section 4 warned that the expectile must be taken over **actions** only. Every world so
# far was deterministic, so the warning had nothing to bite on. Here is one coin flip
# (given). At the start the logger chose between two actions:
# - **safe** leads to a steady state that always cashes out 0.5;
# - **gamble** lands in a jackpot state (cashes out 1) with probability 1/4 and in a
#   ditch (cashes out 0) otherwise.
#
# Cashing out ends the episode. With $\gamma = 0.9$ the true values are
# $Q(\text{start}, \text{safe}) = 0.9 \cdot 0.5 = 0.45$ and
# $Q(\text{start}, \text{gamble}) = 0.9 \cdot \tfrac14 = 0.225$: the gamble is the worse
# action. The logger tried each action 30 times, and some gambles were lucky.
#
# The tempting shortcut is **one** function: regress $Q$ straight on the SARSA target
# with the asymmetric loss,
#
# $$L(\theta) = \mathbb E_{(s,a,r,s',a')\sim\mathcal D}\Big[L_2^\tau\big(r + \gamma\,
#   Q_{\hat\theta}(s',a') - Q_\theta(s,a)\big)\Big].$$
#
# The targets of one pair $(s,a)$ spread out for two reasons. The next **action** $a'$
# varies, and that is a choice the agent could make better, so we want the expectile to
# look at the good end of it. The next **state** $s'$ varies too, and that is the
# dynamics' luck, which no agent can choose. One expectile cannot tell the two apart.
#
# ### TODO 5 — the one-network expectile backup
# Write `td_expectile_update`: one iteration of this backup with a table. Your function
# returns the table that minimises $L(\theta)$ when the targets are computed from the
# current table $Q_{\hat\theta}$.
# - With a table each logged pair's $Q(s,a)$ is its own parameter. Minimise the loss
#   over that one number while its targets stay fixed: you solved this problem in
#   section 3.
# - A pair logged several times has several targets, and all of them count. A terminal
#   transition has no bootstrap.

# %% nbgrader={"grade": false, "grade_id": "q10_td_expectile", "locked": false, "schema_version": 3, "solution": true, "task": false}
def td_expectile_update(q, observations, actions, rewards, next_observations, next_actions, terminals,
                        tau, gamma):
    """One iteration of the one-network expectile backup L(theta) above, with a table.

    q:            RecordingQ, the current (S, A) table Q_theta_hat; read it as q[states, actions]
    observations, actions: (N,) int, the logged pairs (s_i, a_i); rewards: (N,) float
    next_observations, next_actions: (N,) int, the logged (s'_i, a'_i) (a'_i is a placeholder
                  where the transition is terminal)
    terminals:    (N,) bool, True where s'_i is terminal (no bootstrap)
    tau:          float in (0, 1); gamma: float, the discount
    returns:      q_new (S, A) float, the table Q_theta minimising L(theta) for the targets
                  computed from q; 0 at every pair never logged
    """
    ### BEGIN SOLUTION
    obs, act = np.asarray(observations, dtype=int), np.asarray(actions, dtype=int)
    live = ~np.asarray(terminals, dtype=bool)
    bootstrap = np.zeros(obs.size)
    bootstrap[live] = q[np.asarray(next_observations, dtype=int)[live], np.asarray(next_actions, dtype=int)[live]]
    targets = np.asarray(rewards, dtype=float) + gamma * bootstrap        # (N,) fixed while Q moves
    q_new = np.zeros(q.shape)
    for s, a in set(zip(obs.tolist(), act.tolist())):
        # Each pair is its own parameter: the minimiser of the mean asymmetric loss over its
        # targets is their tau-expectile (section 3), luck and choice alike.
        q_new[s, a] = expectile(targets[(obs == s) & (act == a)], tau)
    return q_new
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q10_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 5 on a 2-state, 2-action table (gamma = 0.5).
# Pair (0, 0) is logged four times, terminal, with rewards 0, 0, 0, 4; pair (1, 0) once, with
# reward 1, bootstrapping from the next logged pair (0, 0), where the current table holds 2.
# The terminal transitions name (1, 1) as their placeholder next pair; the table holds 9 there.
_q = RecordingQ([[2.0, 9.0], [9.0, 9.0]])
_lucky_args = (np.array([0, 0, 0, 0, 1]), np.array([0, 0, 0, 0, 0]), np.array([0.0, 0.0, 0.0, 4.0, 1.0]),
               np.array([1, 1, 1, 1, 0]), np.array([1, 1, 1, 1, 0]), np.array([True, True, True, True, False]))
_qn = expect_array(td_expectile_update(_q, *_lucky_args, 0.9, 0.5), (2, 2), "td_expectile_update")
record("q10_visible/tau09", _qn)
expect_close(_qn[1, 0], 2.0, "Q(1, 0) has one target, 1 + 0.5 * Q(0, 0) = 2, with Q(0, 0) = 2 read from the table "
             "you were given (not from the table you are building)")
expect_close(_qn[0, 0], 3.0, "Q(0, 0): four terminal targets 0, 0, 0, 4 (no bootstrap: a terminal transition's "
             "placeholder next pair holds 9). At tau = 0.9 the number that minimises the asymmetric loss over "
             "them is 3, not their mean 1 (that is tau = 0.5) nor their max 4; repeats count")
expect_close(_qn[[0, 1], [1, 1]], [0.0, 0.0], "q_new should be 0 at pairs the log never took")
_qn = expect_array(td_expectile_update(RecordingQ([[2.0, 9.0], [9.0, 9.0]]), *_lucky_args, 0.5, 0.5), (2, 2),
                   "td_expectile_update")
record("q10_visible/tau05", _qn)
expect_close(_qn[0, 0], 1.0, "at tau = 0.5 the loss is half the squared error: Q(0, 0) is the mean target 1")
print("TODO 5: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q10_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 5 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _inputs, _cases = grading_rng("q10_hidden"), [], []
for _S, _A, _N in [(6, 3, 40), (9, 4, 90), (4, 2, 15)]:
    _obs, _act = _rng.integers(0, _S - 1, _N), _rng.integers(0, _A, _N)   # state S-1 never acts
    _obs[: _N // 3], _act[: _N // 3] = _obs[0], _act[0]               # one pair logged many times
    _nxt, _nact = _rng.integers(0, _S, _N), _rng.integers(0, _A, _N)
    _nxt[: _N // 3], _nact[: _N // 3] = _nxt[0], _nact[0]             # ... with repeated targets
    _rew = _rng.normal(0.0, 1.0, _N)
    _rew[: _N // 3] = _rng.integers(-1, 2, _N // 3)
    _term = _rng.random(_N) < 0.3
    _term[:2], _term[-2:] = (True, False), (True, False)   # the repeated pair has both kinds, as has the log
    _table = _rng.normal(0.0, 1.0, (_S, _A))
    _table[_nxt[_term], _nact[_term]] += 5.0              # bootstrapping a terminal moves a target far
    _tau, _gamma = float(_rng.choice([0.7, 0.9, 0.97])), float(_rng.uniform(0.5, 0.95))
    _inputs.append((_obs, _act, _rew, _nxt, _nact, _term, _table, _tau, _gamma))


# TODO 5 on its own: while td_expectile_update runs, the expectile it calls is the grader's,
# so a mistake in TODO 2 costs TODO 2's checks, not this one (the student's is put back after).
def _graders_expectile(x, tau, max_iters=100):
    x = np.asarray(x, dtype=float)
    m = float(x.mean())
    above = x > m
    for _ in range(max_iters):
        w = np.where(above, tau, 1.0 - tau)
        m = float(np.sum(w * x) / np.sum(w))
        if np.array_equal(x > m, above):
            break
        above = x > m
    return m

_theirs = {_k: globals().get(_k) for _k in ("expectile",)}
expectile = _graders_expectile
try:
    _outs = [td_expectile_update(RecordingQ(_table), _obs.copy(), _act.copy(), _rew.copy(), _nxt.copy(),
                                 _nact.copy(), _term.copy(), _tau, _gamma)
             for _obs, _act, _rew, _nxt, _nact, _term, _table, _tau, _gamma in _inputs]
finally:
    globals().update(_theirs)
del _graders_expectile
for (_obs, _act, _rew, _nxt, _nact, _term, _table, _tau, _gamma), _out in zip(_inputs, _outs):
    _qn = expect_array(_out, _table.shape, "td_expectile_update")
    _logged = support_mask(_obs, _act, *_table.shape)
    record(f"q10_hidden/q{len(_cases)}", _qn[_logged], rtol=1e-6, atol=1e-8,
           hint="td_expectile_update differs from the reference on a random log (a pair logged many times, "
                "terminals, random next pairs), computed with a correct expectile (so it is TODO 5's own "
                "code): each logged pair minimises the asymmetric loss over its own targets")
    record(f"q10_hidden/off{len(_cases)}", _qn[~_logged], atol=1e-12,
           hint="td_expectile_update should be 0 at pairs the log never took")
    _cases.append((_obs, _act, _rew, _nxt, _nact, _term, _table, _tau, _gamma, _qn, _logged))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
for _obs, _act, _rew, _nxt, _nact, _term, _table, _tau, _gamma, _qn, _logged in _cases:
    _y = _rew + _gamma * np.where(_term, 0.0, _table[_nxt, _nact])
    _rq = np.zeros(_table.shape)
    for _s, _a in np.argwhere(_logged):
        _rq[_s, _a] = _ref_expectile(_y[(_obs == _s) & (_act == _a)], _tau)
    expect_close(_qn, _rq, "td_expectile_update differs from the reference on a random log", rtol=1e-6, atol=1e-8)
### END HIDDEN TESTS

# %% [markdown]
# Now the trap, measured (given): the coin-flip log, your one-network backup and your
# IQL (`iql_update`, then the AWR pick at the start), each run at several $\tau$ until
# the values settle.

# %% nbgrader={"grade": false, "grade_id": "trap_run", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the coin-flip world's log, the one-network backup and IQL on it at several tau.
LUCKY_TAUS, LUCKY_ITERS = (0.5, 0.6, 0.7, 0.8, 0.9), 10
lucky = iql.lucky_dataset(seed=int(term_rng("ch06-lucky-log").integers(2**31)))
lucky_logged = support_mask(lucky["observations"], lucky["actions"], iql.LUCKY_STATES, iql.LUCKY_ACTIONS)
_start = lucky["observations"] == iql.LUCKY_START
n_safe, n_gambles = (int(np.sum(_start & (lucky["actions"] == a))) for a in (iql.SAFE, iql.GAMBLE))
n_lucky = int(np.sum(_start & (lucky["next_observations"] == iql.LUCKY_JACKPOT)))
true_q_start = np.array([GAMMA * iql.STEADY_REWARD, GAMMA * iql.P_LUCKY * iql.JACKPOT_REWARD])   # (safe, gamble)


def run_one_network(data, tau, gamma, n_iters):
    """n_iters of td_expectile_update from Q = 0; returns the (S, A) table."""
    cols = [data[k] for k in ("observations", "actions", "rewards", "next_observations", "next_actions",
                              "terminals")]
    logged = support_mask(data["observations"], data["actions"], iql.LUCKY_STATES, iql.LUCKY_ACTIONS)
    q_table = np.zeros((iql.LUCKY_STATES, iql.LUCKY_ACTIONS))
    for _ in range(n_iters):
        q_table = np.where(logged, td_expectile_update(RecordingQ(q_table), *cols, tau, gamma), q_table)
    return q_table


one_network_q = iql_start_q = iql_start_v = iql_picks = None     # filled by your functions below
_one, _iq, _iv, _picks = [], [], [], []
for tau in LUCKY_TAUS:
    _one.append(run_one_network(lucky, tau, GAMMA, LUCKY_ITERS)[iql.LUCKY_START])
    q_t, v_t, _ = run_iql(lucky, np.zeros((iql.LUCKY_STATES, iql.LUCKY_ACTIONS)), tau, GAMMA, LUCKY_ITERS)
    _iq.append(q_t[iql.LUCKY_START])
    _iv.append(v_t[iql.LUCKY_START])
    _picks.append(int(iql_policy(lucky, q_t, v_t, BETA)[0][iql.LUCKY_START].argmax()))
one_network_q, iql_start_q, iql_start_v, iql_picks = np.array(_one), np.array(_iq), np.array(_iv), np.array(_picks)
ACTION = ("safe", "gamble")
print(f"the log: {n_safe} safe starts, {n_gambles} gambles, {n_lucky} of them lucky "
      f"(share {n_lucky / n_gambles:.3f}; the world's odds are {iql.P_LUCKY:g})")
print(f"true expected values: Q(start, safe) = {true_q_start[0]:.3f}, Q(start, gamble) = {true_q_start[1]:.3f}")
print(" tau  | one network: Q(safe) Q(gamble) prefers | IQL: Q(safe) Q(gamble) V(start) AWR picks")
for k, tau in enumerate(LUCKY_TAUS):
    print(f" {tau:.1f}  |              {one_network_q[k, 0]:.3f}   {one_network_q[k, 1]:.3f}    "
          f"{ACTION[int(one_network_q[k].argmax())]:<6} |      {iql_start_q[k, 0]:.3f}   {iql_start_q[k, 1]:.3f}"
          f"    {iql_start_v[k]:.3f}    {ACTION[iql_picks[k]]}")
fig, ax = plt.subplots(figsize=(8.5, 3.2), layout="constrained")
iql.plot_lucky_trap(ax, LUCKY_TAUS, one_network_q, iql_start_q, true_q_start)
plt.show()

# %% nbgrader={"grade": true, "grade_id": "q11_trap", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Visible checks: the trap, measured with your functions.
expect_array(one_network_q, (len(LUCKY_TAUS), 2), "one_network_q")
expect_array(iql_start_q, (len(LUCKY_TAUS), 2), "iql_start_q")
record("q11_trap/one_network", one_network_q, rtol=1e-6, atol=1e-8,
       hint="the one-network values at the start differ from the reference")
record("q11_trap/iql", [iql_start_q, iql_start_v], rtol=1e-6, atol=1e-8,
       hint="IQL's values at the start differ from the reference")
record("q11_trap/picks", iql_picks.astype(float), hint="IQL's AWR pick at the start differs from the reference")
_hi, _lo = LUCKY_TAUS.index(TAU), LUCKY_TAUS.index(0.5)
assert one_network_q[_lo, 0] > one_network_q[_lo, 1], (
    "at tau = 0.5 the one-network backup averages the gamble's outcomes and should prefer safe")
assert one_network_q[_hi, 1] > one_network_q[_hi, 0], (
    "at tau = 0.9 the one-network backup should be fooled by the lucky gambles (Q(start, gamble) above "
    "Q(start, safe)): does your td_expectile_update take the expectile over each pair's targets?")
assert np.all(iql_start_q[:, 0] > iql_start_q[:, 1]) and np.all(iql_picks == iql.SAFE), (
    "IQL should prefer safe at every tau: its Q step averages over transitions")
expect_close(iql_start_q[:, 1], np.full(len(LUCKY_TAUS), GAMMA * n_lucky / n_gambles),
             "IQL's Q(start, gamble) is gamma times the log's average outcome of a gamble, at every tau")
print("Trap: one expectile over transitions is fooled by luck at tau = 0.9, IQL is not; "
      "hidden checks run when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
_p = n_lucky / n_gambles
_taus = np.array(LUCKY_TAUS)
_m = _taus * _p / (_taus * _p + (1.0 - _taus) * (1.0 - _p))        # the tau-expectile of 0/1 outcomes
expect_close(one_network_q, np.c_[np.full(_taus.size, GAMMA * iql.STEADY_REWARD), GAMMA * _m],
             "the one-network values at the start differ from the reference", rtol=1e-6, atol=1e-8)
expect_close(iql_start_q, np.c_[np.full(_taus.size, GAMMA * iql.STEADY_REWARD), np.full(_taus.size, GAMMA * _p)],
             "IQL's values at the start differ from the reference", rtol=1e-6, atol=1e-8)
### END HIDDEN TESTS

# %% [markdown]
# Read the table. At $\tau = 0.5$ both methods agree: the one-network backup is then
# plain SARSA, the log's average, and it prefers safe. Raise $\tau$ and the one-network
# value of the gamble climbs toward its lucky outcomes, past the safe action's value:
# at the lab's $\tau = 0.9$ it calls the worse action the better one, and a policy that
# follows it gambles. Nothing was wrong with the data or with in-sample learning; the
# expectile simply treated the coin's luck as if it were a choice.
#
# IQL at the same $\tau$ is not fooled. Its value step takes the expectile over the
# **actions** logged at the start (so $V(\text{start})$ climbs toward the better of
# them, the safe one), and its Q step is a plain mean over each pair's **transitions**,
# so $Q(\text{start}, \text{gamble})$ stays at $\gamma$ times the log's average outcome
# of a gamble, whatever $\tau$. That average is the log's estimate of the true 0.225, off
# by this term's luck in the sample (the printout shows the log's lucky share against the
# world's 1/4), not by a bias that grows with $\tau$.
#
# The lecture's advice, as a rule: put the expectile where the spread is a **choice**
# and the mean where it is **luck**. Use a high $\tau$ (the paper's 0.9 on mazes) only
# in the value step, $V(s)$ against $Q(s,a)$ over logged actions, and fit $Q$ to
# $r + \gamma V(s')$ with plain MSE (a mean, $\tau = 0.5$) over transitions. That is why
# IQL needs separate $V$ and $Q$. With a single function the only $\tau$ that is safe
# in a stochastic world is 0.5, and that is SARSA, the behavior's value, with no
# improvement at all.
#
# ## 10. The demo: slide $\tau$ from the mean to (almost) the max
#
# The dots are the values $Q(s,a)$ for the actions the data took at one state (a
# noisy cloud). The line is the fitted expectile $V(s)$, computed by **your**
# `expectile`. At $\tau = 0.5$ it sits at the mean. Slide $\tau$ up: the asymmetric loss
# up-weights the high residuals (the dot sizes show the weights) and the estimate
# climbs toward the in-support max (dashed), without ever evaluating an action outside
# the cloud. That is IQL's whole move.

# %% nbgrader={"grade": false, "grade_id": "demo", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the interactive demo (a static figure is shown where widgets cannot run).
iql.expectile_demo(expectile)

# %% [markdown]
# ## 11. Check your understanding
#
# **Question 1.** How does IQL get the value of the best in-support action without
# ever querying the Q-function on an out-of-sample action? The options are below
# (their order changes from term to term).

# %% nbgrader={"grade": false, "grade_id": "q8_options", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the options of question 1.
QUESTION_1 = Choices("ch06-in-sample", {
    "expectile": "It fits V(s) to an upper expectile (τ > 0.5) of Q(s, a) over the actions the log took at s, "
                 "an asymmetric squared loss on in-sample residuals, and fits Q to r + γV(s′); as τ → 1 the "
                 "expectile approaches the in-support max, and no max over actions is ever taken.",
    "penalty": "It pushes down the Q-values of actions drawn from a broad distribution μ and pulls up the "
               "logged ones, so unseen actions can never out-score the data.",
    "leash": "It keeps the policy inside a KL ball around the behavior policy, so the max in the target "
             "only ever lands on actions the log supports.",
    "sarsa": "It bootstraps from Q(s′, a′) with the next logged action a′ (the SARSA target), which is the "
             "value of the best in-support action.",
    "clip": "It takes the max over all actions, but clips every Q-value at the largest value seen in the log.",
})
QUESTION_1.show()

# %% [markdown]
# Set `answer_in_sample` to the letter of your answer.

# %% nbgrader={"grade": false, "grade_id": "q8_answer", "locked": false, "schema_version": 3, "solution": true, "task": false}
answer_in_sample = None   # one of the letters shown above, e.g. "A"
### BEGIN SOLUTION
answer_in_sample = QUESTION_1.letter("expectile")
### END SOLUTION

# %% nbgrader={"grade": true, "grade_id": "q8_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
record("q8", expect_choice(answer_in_sample, QUESTION_1.letters, "answer_in_sample"),
       hint="not quite: reread which statistic of the logged actions' values V(s) fits, and what Q bootstraps from")
print("Question 1: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert answer_in_sample == QUESTION_1.letter("expectile"), (
    "not quite: IQL fits V to an upper expectile of Q over the logged actions and bootstraps Q from V(s'); "
    "penalties are CQL, KL balls are policy constraints, and SARSA learns the behavior's value")
### END HIDDEN TESTS

# %% [markdown]
# **Question 2.** On the waypoints (section 6), with $\gamma = 0.9$, IQL's converged
# $V(B)$ depends on the expectile: it is just below the in-support max 1 at
# $\tau = 0.9$. Which $\tau$ makes the converged $V(B)$ exactly $0.95$? Give it to 3
# decimals or better. You can derive it by hand from what IQL's value and Q steps do at
# B (mind that $Q(B, \text{right})$ itself depends on $V(B)$), or search $\tau$ with
# `run_iql`; the two ways should agree.

# %% nbgrader={"grade": false, "grade_id": "q9_answer", "locked": false, "schema_version": 3, "solution": true, "task": false}
answer_tau_junction = None   # a float in (0, 1)
### BEGIN SOLUTION
# V(B) = tau * 1 + (1 - tau) * gamma^2 V(B) at the fixed point (weights tau above, 1 - tau
# below, summing to 1); solved for tau with V(B) = 0.95:
answer_tau_junction = (1 - 0.81) * 0.95 / (1 - 0.81 * 0.95)
### END SOLUTION

# %% nbgrader={"grade": true, "grade_id": "q9_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
record("q9", expect_float(answer_tau_junction, "answer_tau_junction"), atol=5e-4,
       hint="not quite: at the fixed point V(B) appears on both sides, once as the expectile and once inside "
            "Q(B, right) (through V(D)); a tau that gives 0.95 with Q(B, right) frozen at its tau = 0.9 value "
            "is not it. Check your tau with run_iql on the waypoint log")
print("Question 2: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
expect_close(answer_tau_junction, 0.19 * 0.95 / (1.0 - 0.7695), "answer_tau_junction: tau = 0.19 V / (1 - 0.81 V) "
             "at V = 0.95", atol=5e-4)
### END HIDDEN TESTS

# %% [markdown]
# ## What to remember
# - An expectile is the minimiser of the asymmetric squared loss
#   $|\tau - \mathbb 1(u<0)|\,u^2$: a weighted mean whose weights ($\tau$ above,
#   $1 - \tau$ below) depend on the answer. It is the mean at $\tau = 0.5$, strictly
#   between the mean and the max for $0.5 < \tau < 1$, and it approaches the max as
#   $\tau \to 1$.
# - IQL's value step fits $V(s)$ to an upper expectile of $Q(s,a)$ over the **logged**
#   actions; its Q step fits $r + \gamma V(s')$. Every expectation is over data tuples:
#   no max, no OOD action, no fantasy to inflate. An instrumented $Q$ proves it: zero
#   lookups off the data, and results that ignore whatever sits there.
# - The policy comes from advantage-weighted regression, cloning with weights
#   $\exp(\beta A)$ clipped at 100, which again touches only dataset actions. At
#   $\beta = 0$ it is plain cloning; with $\tau$ near 1 and $\beta > 0$ it stitches.
# - $\tau$ is a knob: 0.5 is SARSA (the behavior's value), close to 1 the best
#   in-support value. IQL is, in the lecture's words, just SARSA-style TD with an
#   asymmetric L2 loss.
# - Turn the knob on the action side only. An expectile of the whole TD target also
#   climbs toward lucky transitions, and in a stochastic world a high $\tau$ then
#   prefers a worse action that sometimes pays well. IQL's $V$ takes the expectile over
#   logged actions, its $Q$ a plain mean over transitions, so the dynamics' luck is
#   averaged out and a high $\tau$ is safe.

# %% [markdown]
# ## Before you submit
# Save the notebook (Ctrl+S), then press **Check my notebook**: it runs the saved file from
# the top in a fresh kernel, as grading will, and lists every graded cell by its heading.
# Hidden checks run only when your notebook is graded, so a clean report is not full marks.

# %% nbgrader={"grade": false, "grade_id": "self_check", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the course's own check of your saved notebook (the report of `python -m labkit.validate`).
from labkit.validate import self_check
self_check("ch06_iql.ipynb")
