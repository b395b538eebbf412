# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Chapter 0 — A log you cannot add to
#
# *Offline Reinforcement Learning, lecture 17 — code lab 0.*
#
# You have a log of experience and you may not collect more. Can you still learn a
# policy from it? In this lab you run the most natural thing, fit a value model to the
# log and act greedily on it, on the smallest offline problem there is, and watch it
# fail: the model confidently guesses about actions the log never tried, and the
# greedy policy walks straight to the largest guess. Then you fix it the simplest way,
# by staying where the data is.
#
# **You will**
# 1. fit a value model (a cubic in the action, by ridge regression) to the logged
#    (action, reward) pairs;
# 2. write the greedy policy and find where it lands: off the edge of the data;
# 3. score that action with the true reward: its regret, and how much the model
#    overestimated it;
# 4. restrict the policy to the actions the log supports and show that it earns more
#    true reward than the greedy one, on this log and on 20 others.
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

from labkit import bandit
from labkit.bandit import RunawayBandit, collect_log, plot_bandit
from labkit.checks import expect_array, expect_choice, expect_close, expect_float, grading_rng, record
from labkit.term import Choices, term_int
from labkit.demos import TEAL, WARM


def expect_mask(value, shape, name):
    """The ladder for boolean masks: exists -> type -> shape. Returns the mask."""
    if value is None:
        raise NotImplementedError(f"{name} is None: finish its TODO (assign it, or `return` the result)")
    assert isinstance(value, np.ndarray) and value.dtype == bool, (
        f"{name} should be a numpy bool array (a comparison such as `dist <= tol`), got "
        f"{type(value).__name__} {getattr(value, 'dtype', '')}")
    assert value.shape == tuple(shape), f"{name} should have shape {tuple(shape)}, got {value.shape}"
    return value

# %% [markdown]
# ## 1. A log you cannot add to
#
# A self-driving car company has driven millions of miles. A warehouse robot has been
# teleoperated through ten thousand pick-and-place demonstrations. A hospital has years
# of treatment records. In every case there is a mountain of logged experience on disk,
# and a hard rule: **you may not go and collect more.** New on-road data costs one to
# two months per data point; a bad exploratory action smashes a robot arm into a shelf;
# in drug discovery a wrong "action" is a dead patient. The only data you will ever
# have is the data you already have.
#
# That is **offline reinforcement learning** (batch RL): learn the best policy you can
# from a fixed dataset of transitions, with zero new interaction. No exploring, no
# trying: just the log.
#
# > **The whole lecture in one sentence.** Online RL learns by trying things and seeing
# > what happens. Offline RL has to learn from a frozen log, and the instant your value
# > function assigns a high value to an action that is not in the log, you can never
# > check it, so the policy chases a fantasy. Defeating that one failure,
# > *overestimation of out-of-distribution actions*, is what every offline RL algorithm
# > is really about.
#
# Why not just run off-policy Q-learning on the log? Its target
# $r + \gamma \max_{a'} Q(s', a')$ does not depend on which policy collected the data,
# so a static log of transitions is exactly what it was built to consume. It should
# just work. It does not, and this lab shows why on the smallest problem there is.

# %% [markdown]
# ## 2. The smallest offline problem: a bandit with a frozen log
#
# **One state, one step.** Every episode is a single action $a$ and a reward, then it
# ends. Q-learning's target is then $r + \gamma \cdot 0 = r$: there is nothing to
# bootstrap from, so $Q(a) = \mathbb E[r \mid a]$ and fitted Q-iteration is a single
# regression of the logged rewards on the logged actions. The max does not disappear,
# though: it moves into the policy,
#
# $$\pi(s) = \arg\max_a \hat Q(a).$$
#
# That is where this lab breaks (Chapter 2 puts the same max back into the target).
#
# **The world.** The action is a number $a \in [-1, 1]$, finely discretised into 201
# actions (step 0.01). The true mean reward is a bump,
#
# $$r(a) = \exp\!\big(-((a - 0.15)/0.3)^2\big) - 0.2,$$
#
# so the best action is $a^\star = 0.15$ and pays 0.8, while the edges pay about $-0.2$.
# We know $r$ only because this is a toy: we use it to *score* policies, never to train
# them. Every logged reward carries sensor noise $\mathcal N(0, 0.1^2)$.
#
# **The logger** only ever played the middle actions: its behaviour policy
# $\pi_\beta(a)$ is a hump over $|a| \le 0.45$ and exactly zero beyond (Chapter 3's
# picture). The log holds 50 one-step episodes in the course's usual D4RL-style keys;
# `log["actions"]` are indices into `env.actions`.

# %% nbgrader={"grade": false, "grade_id": "the_log", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the bandit, its frozen log (deterministic: one seed per term), and the picture.
env = RunawayBandit()
LOG_SEED = term_int("ch00-log", 0, 0, 10_000)
log = collect_log(n=50, seed=LOG_SEED, env=env)
log_a = env.actions[log["actions"]]     # (N,) the logged action values
log_r = log["rewards"]                  # (N,) their noisy rewards
DEGREE, RIDGE = 3, 1e-4                 # the value model: a cubic, lightly regularised
SUPPORT_TOL = 0.025                     # "in the data": a logged action within 2.5 grid steps

print(f"{len(log_r)} logged episodes; actions {env.action_space.n} on [-1, 1]; "
      f"logged action values span [{log_a.min():+.2f}, {log_a.max():+.2f}]")
print(f"true best action a* = {env.actions[np.argmax(env.true_reward)]:+.2f}, "
      f"paying {env.true_reward.max():.2f}")
fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 3.3))
ax0.fill_between(env.actions, env.behaviour, color=TEAL, alpha=0.4, label=r"logger $\pi_\beta(a)$")
ax0.set(xlabel="action a", ylabel="probability", title="the behaviour policy: a hump in the middle")
ax0.legend(fontsize=8)
plot_bandit(ax1, env, log, title="the frozen log and the (hidden) true reward")
plt.tight_layout()
plt.show()

# %% [markdown]
# ## 3. A value model that extrapolates
#
# The approximator is a cubic in the action, linear in its weights:
#
# $$\hat Q_w(a) = \sum_{k=0}^{d} w_k\, a^k = \phi(a)^\top w, \qquad
# \phi(a) = (1, a, a^2, \dots, a^d),\quad d = 3.$$
#
# Stack the $N$ logged actions into $\Phi \in \mathbb R^{N \times (d+1)}$ (row $i$ is
# $\phi(a_i)^\top$) and the rewards into $r$. Ridge regression minimises
#
# $$L(w) = \lVert \Phi w - r \rVert^2 + \lambda \lVert w \rVert^2,\qquad
# \nabla_w L = 2\Phi^\top(\Phi w - r) + 2\lambda w = 0
# \;\Longrightarrow\; w = (\Phi^\top \Phi + \lambda I)^{-1} \Phi^\top r .$$
#
# The ridge $\lambda$ penalises every weight, the bias $w_0$ included, and keeps the
# solve well posed. Like a neural network, the cubic does not return "I don't know"
# off the data: it extrapolates, and nothing in the loss pins down what it does there.
#
# ### TODO 1 — the value model
# Write `poly_features` and `fit_value_model`.
# - Column $k$ of the features is $a^k$ for $k = 0, \dots, d$: column 0 is the bias, all ones.
# - Solve the ridge normal equations with `np.linalg.solve` (not an explicit inverse).

# %% nbgrader={"grade": false, "grade_id": "q1_value_model", "locked": false, "schema_version": 3, "solution": true, "task": false}
def poly_features(actions, degree):
    """Polynomial features of action values.

    actions: (N,) float action values
    degree:  int d >= 0
    returns: (N, d + 1) float; column k is actions**k (column 0 is the bias, all ones)
    """
    ### BEGIN SOLUTION
    return np.asarray(actions, dtype=float)[:, None] ** np.arange(degree + 1)   # (N, d+1)
    ### END SOLUTION


def fit_value_model(actions, rewards, degree, ridge):
    """Ridge regression of the logged rewards on poly_features(actions, degree).

    actions, rewards: (N,) float, the logged pairs
    degree:  int d; ridge: float lambda >= 0 (it penalises every weight, the bias too)
    returns: (d + 1,) float weights w minimising ||Phi w - r||^2 + ridge * ||w||^2
    """
    ### BEGIN SOLUTION
    phi = poly_features(actions, degree)                                     # (N, d+1)
    gram = phi.T @ phi + ridge * np.eye(degree + 1)                          # (d+1, d+1)
    return np.linalg.solve(gram, phi.T @ np.asarray(rewards, dtype=float))   # (d+1,)
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q1_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 1.
phi = poly_features(np.array([2.0, -1.0, 0.0]), 2)
record("q1_visible/features", phi)
expect_array(phi, (3, 3), "poly_features")
expect_close(phi, [[1, 2, 4], [1, -1, 1], [1, 0, 0]],
             "row i should be (1, a_i, a_i^2): column 0 is the bias (all ones), column k is a**k")
w = fit_value_model(np.array([-1.0, 0.0, 1.0, 2.0]), np.array([-1.0, 1.0, 3.0, 5.0]), 1, 0.0)
record("q1_visible/exact_line", w)
expect_array(w, (2,), "fit_value_model")
expect_close(w, [1.0, 2.0], "the points lie on r = 1 + 2a, so with ridge 0 the fit is exact: w = (1, 2)")
w = fit_value_model(np.array([0.3, -0.5, 0.9]), np.array([1.0, 2.0, 3.0]), 0, 1.0)
record("q1_visible/ridge", w)
expect_close(w, [1.5], "degree 0, ridge 1: w0 minimises sum_i (w0 - r_i)^2 + w0^2, so "
             "w0 = sum(r) / (N + 1) = 6 / 4 = 1.5; add ridge * I to Phi^T Phi")
print("TODO 1: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q1_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 1 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q1_hidden"), []
for _N, _d in [(30, 3), (12, 0), (45, 5)]:
    _a, _r, _lam = _rng.uniform(-1.0, 1.0, size=_N), _rng.normal(0.0, 2.0, size=_N), float(_rng.uniform(0.01, 1.0))
    _phi = expect_array(poly_features(_a.copy(), _d), (_N, _d + 1), "poly_features")
    _w = expect_array(fit_value_model(_a.copy(), _r.copy(), _d, _lam), (_d + 1,), "fit_value_model")
    record(f"q1_hidden/features{len(_cases)}", _phi,
           hint=f"poly_features(degree={_d}) differs from the reference on random actions: columns a**0 .. a**d")
    record(f"q1_hidden/weights{len(_cases)}", _w, rtol=1e-5, atol=1e-8,
           hint=f"fit_value_model(degree={_d}) differs from ridge regression on random data: "
                "solve (Phi^T Phi + ridge * I) w = Phi^T r, with the identity on the diagonal only")
    _cases.append((_a, _r, _d, _lam, _phi, _w))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_fit(a, r, d, lam):
    P = np.vander(a, d + 1, increasing=True)
    return P, np.linalg.solve(P.T @ P + lam * np.identity(d + 1), P.T @ r)

for _a, _r, _d, _lam, _phi, _w in _cases:
    _P_ref, _w_ref = _ref_fit(_a, _r, _d, _lam)
    expect_close(_phi, _P_ref, f"poly_features(degree={_d}) differs from the reference on random actions")
    expect_close(_w, _w_ref, f"fit_value_model(degree={_d}) differs from ridge regression on random data",
                 rtol=1e-5, atol=1e-8)
### END HIDDEN TESTS

# %% [markdown]
# Fit the model to the log and look at it over the **whole** action axis (given).

# %% nbgrader={"grade": false, "grade_id": "fit_run", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the naive value model on the frozen log, over the whole axis.
def predict(w, actions):
    """The model's values at action values (A,): phi(a)^T w."""
    return poly_features(actions, len(w) - 1) @ np.asarray(w, dtype=float)


w_naive = q_hat = None   # filled by your fit_value_model below
w_naive = fit_value_model(log_a, log_r, DEGREE, RIDGE)
q_hat = predict(w_naive, env.actions)                                        # (A,)
in_data = (env.actions >= log_a.min()) & (env.actions <= log_a.max())
print("weights w =", np.round(w_naive, 3))
print(f"largest |model - truth| inside the data: {np.abs(q_hat - env.true_reward)[in_data].max():.3f}; "
      f"outside: {np.abs(q_hat - env.true_reward)[~in_data].max():.2f}")
_reach = np.abs(log_a).max()
print(f"the log reaches only |a| <= {_reach:.2f}: at a = -1 the cubic term w_3 a^3 is "
      f"(1 / {_reach:.2f})^3 = {_reach ** -3:.0f} times larger than anywhere the model was checked")
fig, ax = plt.subplots(figsize=(6, 3.5))
plot_bandit(ax, env, log, model=q_hat, title="under the hump the model matches; off it, it guesses")
plt.show()

# %% [markdown]
# Under the hump the cubic stays close to the truth, within a few noise standard
# deviations: it has data there.
# Off the hump nothing pins it down. The logged actions reach only $|a| \le m$ (printed
# above for your term's log), so at $a = -1$ the cubic term $w_3 a^3$ is $(1/m)^3$ times
# larger than anywhere the model was checked, and its sign was decided by the curvature
# of a few noisy points near the edge of the data.
#
# ## 4. The greedy policy hunts the largest guess
#
# The greedy policy takes the action with the highest estimated value. Nothing forces
# that argmax to land on an action the log contains.
#
# ### TODO 2 — the greedy action
# Write `greedy_action`, then use it for the **naive policy**: greedy over the whole
# axis of `q_hat`.
# - Return an index into `q_values` (an int), not the value.
# - With `allowed`, only allowed actions may win (even if every allowed value is negative);
#   you will need this in TODO 4.

# %% nbgrader={"grade": false, "grade_id": "q2_greedy_action", "locked": false, "schema_version": 3, "solution": true, "task": false}
def greedy_action(q_values, allowed=None):
    """The greedy policy: the index of the highest value.

    q_values: (A,) float, the model's value of every action
    allowed:  (A,) bool or None; if given, only actions where it is True may be chosen
              (at least one is True)
    returns:  int, an index into q_values (ties go to the lowest index, like np.argmax)
    """
    ### BEGIN SOLUTION
    q_values = np.asarray(q_values, dtype=float)
    if allowed is None:
        return int(np.argmax(q_values))
    return int(np.argmax(np.where(allowed, q_values, -np.inf)))   # an unallowed action never wins
    ### END SOLUTION


naive_index = None      # the naive policy: greedy over the WHOLE axis of q_hat, an int
naive_action = None     # its action value, env.actions[naive_index], a float
naive_estimate = None   # what the model promises there, q_hat[naive_index], a float
### BEGIN SOLUTION
naive_index = greedy_action(q_hat)
naive_action = float(env.actions[naive_index])
naive_estimate = float(q_hat[naive_index])
### END SOLUTION

print(f"the naive greedy policy plays a = {naive_action:+.2f}; the model promises {naive_estimate:.2f}")

# %% nbgrader={"grade": true, "grade_id": "q2_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 2.
i = greedy_action(np.array([1.0, 3.0, 2.0]))
record("q2_visible/plain", expect_float(i, "greedy_action"))
assert isinstance(i, (int, np.integer)), f"greedy_action should return an int index, got {type(i).__name__}"
expect_close(i, 1, "the highest of (1, 3, 2) is at index 1")
i = greedy_action(np.array([-3.0, -1.0, -2.0, 5.0]), np.array([True, False, True, False]))
record("q2_visible/allowed", expect_float(i, "greedy_action"))
expect_close(i, 2, "only actions 0 and 2 are allowed, with values -3 and -2: the answer is index 2 of the "
             "whole array (not of the allowed subset), and an unallowed action must not win even when "
             "every allowed value is negative")
# The lab's naive policy.
_i, _a, _q = (expect_float(v, n) for v, n in [(naive_index, "naive_index"), (naive_action, "naive_action"),
                                              (naive_estimate, "naive_estimate")])
record("q2_visible/naive", [_i, _a, _q])
expect_close(_q, q_hat[int(_i)], "naive_estimate should be the model's value at naive_index, q_hat[naive_index]")
assert not (log_a.min() <= _a <= log_a.max()), (
    f"the naive greedy action a = {_a:+.2f} should lie outside the logged actions "
    f"[{log_a.min():+.2f}, {log_a.max():+.2f}]: take the argmax over the whole axis (q_hat), not over the log")
print(f"TODO 2: visible checks passed (the naive policy left the data: a = {_a:+.2f}); "
      "hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q2_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 2 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q2_hidden"), []
for _A in (7, 50, 201):
    _qv = _rng.normal(-2.0, 1.0, size=_A)                    # mostly negative values
    _m = _rng.random(_A) < 0.3
    _m[_rng.integers(_A)] = True
    _q_before = _qv.copy()
    _free, _masked = greedy_action(_qv, None), greedy_action(_qv, _m)
    assert np.array_equal(_qv, _q_before), "greedy_action must not modify q_values in place"
    record(f"q2_hidden/free{len(_cases)}", expect_float(_free, "greedy_action"),
           hint="greedy_action without `allowed` differs from the index of the largest value")
    record(f"q2_hidden/masked{len(_cases)}", expect_float(_masked, "greedy_action"),
           hint="greedy_action with `allowed` differs from the reference on random (mostly negative) "
                "values: return an index into the whole array, and never pick an unallowed action")
    _cases.append((_qv, _m, _free, _masked))
# At every seed one case whose overall best value is not allowed (random masks above may all
# happen to allow it, and then ignoring `allowed` passes).
_qv = _rng.normal(-2.0, 1.0, size=9)
_m = _rng.random(9) < 0.5
_m[np.argmax(_qv)], _m[np.argmin(_qv)] = False, True
_free, _masked = greedy_action(_qv.copy(), None), greedy_action(_qv.copy(), _m.copy())
record(f"q2_hidden/masked{len(_cases)}", expect_float(_masked, "greedy_action"),
       hint="greedy_action picked an action that is not allowed: the best allowed value wins, "
            "even when a larger value sits at an unallowed action")
_cases.append((_qv, _m, _free, _masked))
# TODO 2 on its own: the naive policy is judged on YOUR q_hat (greedy over its whole axis), so a
# mistake in TODO 1's model costs TODO 1's checks, not this one; with no q_hat at all there is
# nothing to judge it on (that is TODO 1's loss, said in the output).
_qh = q_hat if isinstance(q_hat, np.ndarray) and q_hat.shape == env.actions.shape else None
if _qh is None:
    print("naive_index is not judged here: q_hat (TODO 1) is missing or has the wrong shape")
    _judged = [True, True, True]
else:
    _i = int(expect_float(naive_index, "naive_index"))
    _judged = [_i == int(np.argmax(_qh)), expect_float(naive_action, "naive_action") == float(env.actions[_i]),
               expect_float(naive_estimate, "naive_estimate") == float(_qh[_i])]
record("q2_hidden/naive_is_greedy", _judged,
       hint="naive_index should be the greedy action over the whole axis of your q_hat (its argmax), "
            "naive_action env.actions[naive_index] and naive_estimate q_hat[naive_index]")
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
for _qv, _m, _free, _masked in _cases:
    expect_close(_free, np.argmax(_qv), "greedy_action without `allowed` differs from the reference")
    expect_close(_masked, np.flatnonzero(_m)[np.argmax(_qv[_m])],
                 "greedy_action with `allowed` differs from the reference on random values")
expect_close(naive_index, np.argmax(q_hat), "naive_index is not the greedy action over the whole axis of q_hat")
expect_close([naive_action, naive_estimate], [env.actions[naive_index], q_hat[naive_index]],
             "naive_action and naive_estimate should be env.actions and q_hat at naive_index")
### END HIDDEN TESTS

# %% [markdown]
# ## 5. What the greedy action really earns
#
# Offline you could never find out. Here the toy lets us score an action $a$ by its
# true reward, and by two gaps:
#
# $$\text{regret}(a) = \max_{a'} r(a') - r(a) \;\ge 0, \qquad
# \text{overestimate}(a) = \hat Q(a) - r(a).$$
#
# Regret is what the policy loses against the best action; the overestimate is how much
# more the model promised than the action pays.
#
# ### TODO 3 — score an action
# Write `score_action`, then score the naive policy's action.
# - Regret compares with the best true reward (the max *value*, not its index).
# - Return three plain floats.

# %% nbgrader={"grade": false, "grade_id": "q3_score_action", "locked": false, "schema_version": 3, "solution": true, "task": false}
def score_action(index, q_values, true_reward):
    """What an action promises, what it pays, and what it costs.

    index:       int, the chosen action
    q_values:    (A,) float, the model's values
    true_reward: (A,) float, the true mean rewards
    returns:     (true, regret, overestimate), three floats:
                 true = true_reward[index]; regret = max(true_reward) - true;
                 overestimate = q_values[index] - true
    """
    ### BEGIN SOLUTION
    true = float(true_reward[index])
    return true, float(np.max(true_reward)) - true, float(q_values[index]) - true
    ### END SOLUTION


naive_true = None           # the true reward of the naive action, a float
naive_regret = None         # its regret, a float
naive_overestimate = None   # model minus truth at the naive action, a float
### BEGIN SOLUTION
naive_true, naive_regret, naive_overestimate = score_action(naive_index, q_hat, env.true_reward)
### END SOLUTION

print(f"naive action a = {naive_action:+.2f}: the model promised {naive_estimate:.2f}, it pays "
      f"{naive_true:.2f} (regret {naive_regret:.2f}, overestimated by {naive_overestimate:.2f})")

# %% nbgrader={"grade": true, "grade_id": "q3_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 3: three actions, the model likes action 1.
out = score_action(1, np.array([0.0, 5.0, 1.0]), np.array([2.0, -1.0, 3.0]))
assert isinstance(out, tuple) and len(out) == 3, "score_action should return a tuple (true, regret, overestimate)"
t, g, o = (expect_float(v, n) for v, n in zip(out, ("true", "regret", "overestimate")))
record("q3_visible/hand", [t, g, o])
expect_close(t, -1.0, "true should be true_reward[index] = -1")
expect_close(g, 4.0, "regret is the best true reward minus this one: 3 - (-1) = 4 (the max value, not its index)")
expect_close(o, 6.0, "overestimate is what the model promised minus what the action pays: 5 - (-1) = 6")
# The lab's naive policy.
_t, _g, _o = (expect_float(v, n) for v, n in [(naive_true, "naive_true"), (naive_regret, "naive_regret"),
                                              (naive_overestimate, "naive_overestimate")])
record("q3_visible/naive", [_t, _g, _o])
expect_close(_t, env.true_reward[int(naive_index)], "naive_true should be the true reward at naive_index")
assert _g > 0.5, f"the naive action should be far from the best one (regret above 0.5), got {_g:.3f}"
assert _o > 1.0, f"the model should promise far more than the naive action pays (by more than 1), got {_o:.3f}"
print("TODO 3: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q3_hidden", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 3 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q3_hidden"), []
while len(_cases) < 3:
    _qv, _tr = _rng.normal(0.0, 2.0, size=30), _rng.normal(0.0, 1.0, size=30)
    _k = int(_rng.integers(30))
    _out = score_action(_k, _qv.copy(), _tr.copy())
    assert isinstance(_out, tuple) and len(_out) == 3, "score_action should return (true, regret, overestimate)"
    _out = [expect_float(v, n) for v, n in zip(_out, ("true", "regret", "overestimate"))]
    record(f"q3_hidden/case{len(_cases)}", _out,
           hint="score_action differs from the reference for a random action (not necessarily the "
                "model's favourite): check each of true, regret and overestimate")
    _cases.append((_k, _qv, _tr, _out))
# TODO 3 on its own: the naive action is scored where YOUR naive_index and q_hat put it, so a
# mistake in TODO 1 or 2 costs their checks, not this one (and without them there is nothing to score).
_qh = q_hat if isinstance(q_hat, np.ndarray) and q_hat.shape == env.actions.shape else None
_i = int(naive_index) if isinstance(naive_index, (int, np.integer)) and 0 <= naive_index < env.actions.size else None
if _qh is None or _i is None:
    print("the naive action's scores are not judged here: q_hat (TODO 1) or naive_index (TODO 2) is missing")
    _judged = True
else:
    _got = [expect_float(v, n) for v, n in [(naive_true, "naive_true"), (naive_regret, "naive_regret"),
                                            (naive_overestimate, "naive_overestimate")]]
    _tr = env.true_reward
    _judged = bool(np.allclose(_got, [_tr[_i], _tr.max() - _tr[_i], _qh[_i] - _tr[_i]], rtol=1e-9, atol=1e-12))
record("q3_hidden/naive", _judged,
       hint="naive_true, naive_regret, naive_overestimate should score your naive_index on your q_hat with "
            "score_action(naive_index, q_hat, env.true_reward)")
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
for _k, _qv, _tr, _out in _cases:
    expect_close(_out, [_tr[_k], _tr.max() - _tr[_k], _qv[_k] - _tr[_k]],
                 "score_action differs from the reference for a random action")
expect_close([naive_true, naive_regret, naive_overestimate],
             [env.true_reward[naive_index], env.true_reward.max() - env.true_reward[naive_index],
              q_hat[naive_index] - env.true_reward[naive_index]], "the naive action's scores differ from the reference")
### END HIDDEN TESTS

# %% [markdown]
# **It is not a matter of too little data.** The naive model is not wrong because it
# had too little data. It is wrong because it confidently guessed about actions it can
# never test, and the max in the policy then deliberately hunts for the largest guess.
# Collect 10, 100, 1000 times more episodes *from the same logger* and see (given):

# %% nbgrader={"grade": false, "grade_id": "more_data", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the same logger, ever bigger logs (seeds 100, 101, ...), with your functions.
more_data = None   # rows: (log size, naive action, model's promise, true reward)
_rows = []
for _k, _n in enumerate([50, 500, 5_000, 50_000]):
    _log = collect_log(n=_n, seed=LOG_SEED + 100 + _k, env=env)
    _q = predict(fit_value_model(env.actions[_log["actions"]], _log["rewards"], DEGREE, RIDGE), env.actions)
    _i = greedy_action(_q)
    _rows.append((_n, env.actions[_i], _q[_i], env.true_reward[_i]))
more_data = np.array(_rows)
print("log size   naive action   model promises   true reward")
for _n, _a, _q, _t in more_data:
    print(f"{int(_n):8d}   {_a:+12.2f}   {_q:14.2f}   {_t:11.2f}")

# %% [markdown]
# More data of the same distribution makes the model *more* certain of the same
# fantasy: the noise averages out, but the log still says nothing about the edges, and
# the cubic's best fit to the hump still bends upward off it. What would help is not
# volume but **coverage** of the actions the policy wants to take (Chapter 3).
#
# ## 6. Stay where the data is
#
# Chapter 3's vocabulary: an action is **in-support** if the behaviour policy puts
# meaningful probability on it, i.e. the log contains examples of it; otherwise it is
# out-of-distribution (OOD). On our fine axis we call action $a$ in-support if some
# logged action lies within a tolerance $\tau$ of it:
#
# $$\operatorname{supp}(a) \iff \min_j |a - a_j| \le \tau, \qquad \tau = 0.025 .$$
#
# The **conservative policy** is greedy over in-support actions only. Why that is safe:
# let $\varepsilon = \max_{a \in \text{supp}} |\hat Q(a) - r(a)|$ be the model's error
# where it has data (printed below the figure after TODO 4, for your term's log). For
# the conservative action $a_c$ and the
# best in-support action $a_s^\star$,
#
# $$r(a_c) \ge \hat Q(a_c) - \varepsilon \ge \hat Q(a_s^\star) - \varepsilon \ge r(a_s^\star) - 2\varepsilon,$$
#
# so it is within $2\varepsilon$ of the best the data can vouch for. The naive policy has
# no such guarantee: off the support the error is unbounded, and the max seeks it out.
#
# ### TODO 4 — the support and the conservative policy
# Write `logged_support`, then the conservative policy: greedy over `q_hat` restricted to
# `in_support` (use your `greedy_action`), scored with your `score_action`.
# - Distances are absolute, to the **nearest** logged action (not to their mean or range).
# - `actions[:, None] - logged_actions[None, :]` gives all (A, N) differences at once.

# %% nbgrader={"grade": false, "grade_id": "q4_logged_support", "locked": false, "schema_version": 3, "solution": true, "task": false}
def logged_support(actions, logged_actions, tol):
    """Which actions the log covers: True where some logged action lies within tol.

    actions:        (A,) float, every action value on the axis
    logged_actions: (N,) float, the action values in the log (repeats allowed)
    tol:            float >= 0
    returns:        (A,) bool, True where min_j |actions[i] - logged_actions[j]| <= tol
    """
    ### BEGIN SOLUTION
    gaps = np.abs(np.asarray(actions, dtype=float)[:, None] - np.asarray(logged_actions, dtype=float)[None, :])
    return gaps.min(axis=1) <= tol                                           # (A,)
    ### END SOLUTION


in_support = None    # (A,) bool: logged_support of env.actions with SUPPORT_TOL
cons_index = None    # the conservative policy: greedy over in-support actions only, an int
cons_true = None     # its true reward, a float
cons_regret = None   # its regret, a float
### BEGIN SOLUTION
in_support = logged_support(env.actions, log_a, SUPPORT_TOL)
cons_index = greedy_action(q_hat, in_support)
cons_true, cons_regret, _ = score_action(cons_index, q_hat, env.true_reward)
### END SOLUTION

print(f"{int(in_support.sum())} of {env.action_space.n} actions are in the data")
print(f"conservative action a = {env.actions[cons_index]:+.2f}: pays {cons_true:.2f} (regret {cons_regret:.3f}); "
      f"naive a = {naive_action:+.2f}: pays {naive_true:.2f}")

# %% nbgrader={"grade": true, "grade_id": "q4_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 4: logged actions 0, 0, 0.3 and tolerance 0.05.
m = logged_support(np.array([-0.2, -0.05, 0.0, 0.1, 0.2, 0.3, 0.4]), np.array([0.0, 0.0, 0.3]), 0.05)
record("q4_visible/hand", expect_mask(m, (7,), "logged_support"))
assert m.tolist() == [False, True, True, False, False, True, False], (
    f"logged_support gave {m.tolist()}; expected [F, T, T, F, F, T, F]: only -0.05, 0 (near 0) and 0.3 are "
    "within 0.05 of a logged action. Use absolute distances to the nearest logged action, not the mean "
    "or the range of the log")
# The lab's conservative policy.
expect_mask(in_support, env.actions.shape, "in_support")
_c, _t, _g = (expect_float(v, n) for v, n in [(cons_index, "cons_index"), (cons_true, "cons_true"),
                                              (cons_regret, "cons_regret")])
record("q4_visible/conservative", [_c, _t, _g])
record("q4_visible/in_support", in_support)
assert in_support[int(_c)], "the conservative action must be in the support: pass in_support as `allowed`"
expect_close(_t, env.true_reward[int(_c)], "cons_true should be the true reward at cons_index")
print("TODO 4: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q4_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 4 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q4_hidden"), []
for _A, _N in [(101, 12), (60, 1), (201, 40)]:
    _acts = np.sort(_rng.uniform(-1.0, 1.0, size=_A))
    _logged = np.concatenate([_rng.uniform(-0.9, -0.3, size=_N - _N // 2), _rng.uniform(0.2, 0.6, size=_N // 2)])
    _tol = float(_rng.uniform(0.01, 0.1))
    _m = expect_mask(logged_support(_acts.copy(), _logged.copy(), _tol), (_A,), "logged_support")
    record(f"q4_hidden/support{len(_cases)}", _m,
           hint="logged_support differs from the reference on a log with two clusters: use absolute "
                "distances to the nearest logged action, compared with <= tol")
    _cases.append((_acts, _logged, _tol, _m))
expect_mask(in_support, env.actions.shape, "in_support")
record("q4_hidden/in_support", in_support, hint="in_support is not logged_support of the axis with SUPPORT_TOL")
# TODO 4 on its own: the conservative policy is checked against YOUR q_hat, greedy_action and
# score_action (TODOs 1-3, each graded by its own checks): is it their greedy action restricted to
# your in_support, scored by them? Where they give nothing to check against, it is not judged.
_qh = q_hat if isinstance(q_hat, np.ndarray) and q_hat.shape == env.actions.shape else None
try:
    _c_theirs = int(greedy_action(_qh.copy(), np.asarray(in_support, dtype=bool).copy()))
    _scored = [float(v) for v in score_action(_c_theirs, _qh.copy(), env.true_reward.copy())[:2]]
except Exception:      # no q_hat, or TODO 2 / 3 not written: nothing to judge the wiring on
    _c_theirs = _scored = None
if _c_theirs is None:
    print("cons_index is not judged here: q_hat (TODO 1), greedy_action (TODO 2) or score_action (TODO 3) "
          "gave nothing to check it against")
    _judged = [True, True]
else:
    _judged = [int(expect_float(cons_index, "cons_index")) == _c_theirs,
               bool(np.allclose([expect_float(cons_true, "cons_true"), expect_float(cons_regret, "cons_regret")],
                                _scored, rtol=1e-9, atol=1e-12))]
record("q4_hidden/conservative", _judged,
       hint="the conservative policy should be greedy_action over q_hat restricted to in_support "
            "(pass in_support as `allowed`), scored with score_action")
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_support(acts, logged, tol):
    return np.array([np.min(np.abs(logged - x)) <= tol for x in acts])

for _acts, _logged, _tol, _m in _cases:
    assert np.array_equal(_m, _ref_support(_acts, _logged, _tol)), "logged_support differs from the reference"
_sup_ref = _ref_support(env.actions, log_a, SUPPORT_TOL)
assert np.array_equal(in_support, _sup_ref), "in_support differs from the reference"
_c_ref = int(np.flatnonzero(_sup_ref)[np.argmax(q_hat[_sup_ref])])
expect_close([cons_index, cons_true, cons_regret],
             [_c_ref, env.true_reward[_c_ref], env.true_reward.max() - env.true_reward[_c_ref]],
             "the conservative policy differs from the reference")
### END HIDDEN TESTS

# %% [markdown]
# Both policies on the same model (given): the warm marker is where the naive policy
# lands, the teal one the conservative policy; each cross is the true reward there.

# %% nbgrader={"grade": false, "grade_id": "both_policies", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the two policies on the lab's log.
expect_array(q_hat, env.actions.shape, "q_hat")
expect_float(naive_index, "naive_index"), expect_float(cons_index, "cons_index")
fig, ax = plt.subplots(figsize=(6.5, 3.6))
plot_bandit(ax, env, log, model=q_hat, marks=[(naive_index, "naive greedy", WARM),
                                              (cons_index, "in-support greedy", TEAL)],
            title="same model, two policies: o = model's promise, x = true reward")
plt.show()
if np.shape(in_support) == q_hat.shape:
    _eps = np.abs(q_hat - env.true_reward)[np.asarray(in_support, dtype=bool)].max()
    print(f"epsilon, the model's largest error where it has data: {_eps:.3f}, so the conservative "
          f"action is within 2 epsilon = {2 * _eps:.2f} of the best in-support action's true reward")

# %% [markdown]
# Is that one lucky log? Repeat on 20 logs from the same logger (seeds `LOG_SEED` to
# `LOG_SEED + 19`; the first is the lab's), with your functions (given).

# %% nbgrader={"grade": false, "grade_id": "many_logs", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: naive vs conservative on 20 logs.
sweep = None   # rows: (naive left the data, naive promise, naive true reward, conservative true reward)
_rows = []
for _seed in range(LOG_SEED, LOG_SEED + 20):
    _log = collect_log(n=50, seed=_seed, env=env)
    _a = env.actions[_log["actions"]]
    _q = predict(fit_value_model(_a, _log["rewards"], DEGREE, RIDGE), env.actions)
    _i, _c = greedy_action(_q), greedy_action(_q, logged_support(env.actions, _a, SUPPORT_TOL))
    _rows.append((not (_a.min() <= env.actions[_i] <= _a.max()), _q[_i], env.true_reward[_i], env.true_reward[_c]))
sweep = np.array(_rows, dtype=float)
print(f"naive left the data on {int(sweep[:, 0].sum())}/20 logs, promising {sweep[:, 1].min():.1f} to "
      f"{sweep[:, 1].max():.1f} (no action pays more than {env.true_reward.max():.2f})")
print(f"mean true reward: naive {sweep[:, 2].mean():.2f}, conservative {sweep[:, 3].mean():.2f}; "
      f"conservative ahead on {int((sweep[:, 3] > sweep[:, 2]).sum())}/20 logs")

# %% nbgrader={"grade": true, "grade_id": "q5_showdown", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Visible checks: restricting the policy improves it, on the lab's log and on 20 others.
_nt, _ct, _ng, _cg = (expect_float(v, n) for v, n in [(naive_true, "naive_true"), (cons_true, "cons_true"),
                                                      (naive_regret, "naive_regret"), (cons_regret, "cons_regret")])
expect_array(sweep, (20, 4), "sweep")
record("q5_showdown/lab_log", [_nt, _ct, _ng, _cg], hint="the two policies on the lab's log differ from the reference")
record("q5_showdown/sweep", sweep, rtol=1e-5, atol=1e-8, hint="the 20-log comparison differs from the reference")
assert _ct > _nt, (f"the conservative policy should earn more true reward than the naive one: got {_ct:.3f} "
                   f"vs {_nt:.3f}. Is the conservative action restricted to in_support?")
assert _cg < _ng, "the conservative policy's regret should be below the naive one's"
assert sweep[:, 0].sum() >= 18, "the naive policy should leave the data on (nearly) every log"
assert np.all(sweep[:, 3] > sweep[:, 2]), "the conservative policy should earn more than the naive one on every log"
print("The showdown: visible checks passed; hidden checks run when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_policies(a, r):
    P = np.vander(a, DEGREE + 1, increasing=True)
    qq = np.vander(env.actions, DEGREE + 1, increasing=True) @ np.linalg.solve(P.T @ P + RIDGE * np.identity(DEGREE + 1), P.T @ r)
    ok = np.array([np.min(np.abs(a - x)) <= SUPPORT_TOL for x in env.actions])
    return qq, int(np.argmax(qq)), int(np.flatnonzero(ok)[np.argmax(qq[ok])])

_qq, _i_ref, _c_ref = _ref_policies(log_a, log_r)
_best = env.true_reward.max()
expect_close([naive_true, cons_true, naive_regret, cons_regret],
             [env.true_reward[_i_ref], env.true_reward[_c_ref], _best - env.true_reward[_i_ref],
              _best - env.true_reward[_c_ref]], "the two policies on the lab's log differ from the reference")
_sweep_ref = []
for _seed in range(LOG_SEED, LOG_SEED + 20):
    _lg = collect_log(n=50, seed=_seed, env=env)
    _aa = env.actions[_lg["actions"]]
    _qq, _i_ref, _c_ref = _ref_policies(_aa, _lg["rewards"])
    _sweep_ref.append((not (_aa.min() <= env.actions[_i_ref] <= _aa.max()), _qq[_i_ref],
                       env.true_reward[_i_ref], env.true_reward[_c_ref]))
expect_close(sweep, np.array(_sweep_ref, dtype=float), "the 20-log comparison differs from the reference",
             rtol=1e-5, atol=1e-8)
### END HIDDEN TESTS

# %% [markdown]
# That is the central, counter-intuitive result of offline RL in its smallest form:
# **restricting the policy improves it.** The greedy policy has the higher *estimated*
# value and the lower *true* reward.
#
# ## 7. The demo: Train naive, Train conservative
#
# The lecture's demo on the lab's log. The dashed curve is the true reward, the teal
# dots the logged actions (the grey edges were never logged). Press **Train naive**: the
# fitted value model (warm curve) matches the truth where it has data, but the longer it
# trains the more wildly it extrapolates on the unseen edge, and the greedy policy (the
# marker) marches straight to the highest fantasy. Then press **Train conservative**.
#
# How the demo trains: each press lowers the ridge tenfold (training longer is, for a
# least-squares fit, much like regularising less); the fourth press is your model.
# The conservative model is the same fit minus a penalty that grows with the distance to
# the nearest logged action, $\hat Q(a) - \beta \max(\min_j |a - a_j| - \tau, 0)$: a
# first taste of Chapters 4 and 5 (stay near the data, push down what you never saw).
# How steep, $\beta$, is the knob every conservative method has (Chapter 5's $\alpha$);
# the demo reads it off the log (just steep enough, with a margin of 1.5, that no guess
# off the data outranks the best value on it) and shows it after each press. Your TODO 4
# is the limit $\beta \to \infty$: unlogged actions are simply not allowed.

# %% nbgrader={"grade": false, "grade_id": "demo", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the interactive demo (a static figure is shown where widgets cannot run); every
# press trains your fit_value_model from TODO 1.
bandit.runaway_demo(env, log, fit=fit_value_model)

# %% [markdown]
# ## 8. Check your understanding
#
# **Question.** Q-learning is off-policy, so its target ignores which policy collected
# the data. Why does running it naively on a fixed log still fail catastrophically?
#
# The options are shown by the cell below (their order changes from term to term).
#
# Set `answer_offline_question` to the letter of your answer.

# %% nbgrader={"grade": false, "grade_id": "q6_options", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the question's options.
Q6 = Choices("ch00-q6", {
    "needs_probabilities": (r"Off-policy learning needs the behaviour policy's action probabilities for "
          r"importance weights, and a log does not store them."),
    "max_unseen": (r"Its max ranges over every action, including actions the log never tried; the "
          r"model's values there are guesses no real reward ever checks, so the max hunts "
          r"the largest guess, and offline nothing ever corrects it."),
    "too_little_data": (r"The log is too small: with enough episodes from the same logger, the model would"
          r" become accurate everywhere."),
    "stale_rewards": r"Logged rewards are stale: the environment has changed since they were recorded."})
Q6.show()

# %% nbgrader={"grade": false, "grade_id": "q6_answer", "locked": false, "schema_version": 3, "solution": true, "task": false}
answer_offline_question = None   # a letter shown above, e.g. "A"
### BEGIN SOLUTION
answer_offline_question = Q6.letter("max_unseen")
### END SOLUTION

# %% nbgrader={"grade": true, "grade_id": "q6_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
record("q6", expect_choice(answer_offline_question, Q6.letters, "answer_offline_question"),
       hint="not quite: reread what the max does with actions the log never tried, and what more data did")
print("Question: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert answer_offline_question == Q6.letter("max_unseen"), (
    "not quite: the max queries actions the log never tried, their values are unchecked guesses, "
    "and offline nothing corrects them")
### END HIDDEN TESTS

# %% [markdown]
# ## Where this is going
#
# First we separate offline RL from imitation (Chapter 1) and pin down exactly where
# the bootstrap queries an unseen action and how the error spirals (Chapters 2–3). Then
# three families of fixes: **policy constraints**, stay close to the data (Chapter 4);
# **conservatism**, push down out-of-distribution values, the idea behind CQL
# (Chapter 5); and **in-sample** methods, IQL, which never queries an unseen action at
# all (Chapters 6–7). Finally a different paradigm: planning by generating whole
# trajectories with a diffusion model, Diffuser (Chapter 8).
#
# ## What to remember
# - Offline RL learns from a frozen log: an action the log never tried can never be checked.
# - A function approximator extrapolates off the data, confidently, and its guesses there
#   are unchecked; the greedy max then hunts for the largest one.
# - More data from the same logger does not help: it sharpens the same fantasy. Coverage does.
# - Staying where the data is (here, greedy over in-support actions only) earns more true
#   reward than the unconstrained greedy policy: restricting the policy improves it.

# %% [markdown]
# ## Before you submit
# Save the notebook (Ctrl+S), then press **Check my notebook**: it runs the saved file from
# the top in a fresh kernel, as grading will, and lists every graded cell by its heading.
# Hidden checks run only when your notebook is graded, so a clean report is not full marks.

# %% nbgrader={"grade": false, "grade_id": "self_check", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the course's own check of your saved notebook (the report of `python -m labkit.validate`).
from labkit.validate import self_check
self_check("ch00_runaway_bandit.ipynb")
