# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Chapter 7 — Showcase: staying in support beats the greedy policy
#
# *Offline Reinforcement Learning, lecture 17 — code lab 7.*
#
# Time to put the whole argument on one small problem and measure it. We build a tiny
# **contextual bandit** where the data covers only some actions in each context, learn a
# value model from the log, and compare the **unconstrained greedy policy** (it chases
# the max, including out-of-distribution fantasies) with a **support-constrained policy**
# (it may only pick actions the data covers in that context). We score each by its
# **true** reward: the thing we actually care about, and can compute only because this is
# a toy. The third policy on the scoreboard is the logger itself.
#
# **You will**
# 1. fit a value model $\hat Q(x, a)$ to the log by ridge regression on features;
# 2. write the greedy policy (argmax of the model over *all* actions) and the
#    support-constrained policy (argmax over the actions the log covers *in that context*);
# 3. score a policy by its true expected reward;
# 4. put it together: what each policy promises (the model's estimate) and what it
#    delivers (the true reward);
# 5. check the lecture's assertion on ten logs: the constrained policy earns more true
#    reward although the greedy policy's *estimated* value is higher.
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

from labkit import showcase
from labkit.checks import expect_array, expect_choice, expect_close, expect_float, grading_rng, record
from labkit.demos import TEAL, WARM
from labkit.showcase import expect_policy
from labkit.term import Choices

# %% [markdown]
# ## 1. The showcase problem: a treatment log
#
# A **contextual bandit** is a one-step problem with a state: a context $x$ arrives (drawn
# with probability $p(x)$), the policy picks an action $a$, a reward comes back, done. The
# value of the pair $(x, a)$ is simply its expected reward $r(x, a)$, and the value of a
# deterministic policy $\pi$ is
#
# $$J(\pi) = \sum_x p(x)\, r\big(x, \pi(x)\big).$$
#
# **The world of this lab** is a hospital's treatment log. The context is one of 6
# patient groups, the action one of 11 dose levels $d = 0, 0.1, \dots, 1$. In every group
# the outcome improves with the dose up to a *safety limit* of that group; past the limit
# the drug turns toxic and the outcome collapses. The doctors knew the limits: in each
# group they only ever prescribed a range of 3 or 4 doses below it (the lower ones more
# often). So the log, 100 treatments in the course's D4RL-style keys, shows the outcome
# rising with the dose, and never shows why the doctors stopped. `log["observations"]`
# holds the group, `log["actions"]` the dose index, `log["rewards"]` the noisy outcome and
# `log["action_probs"]` the logger's probability of the logged dose, as logging systems
# record it.
#
# We know $r$ (`world.true_reward`, shape (6, 11)) only because this is a toy: it scores
# policies, it never trains them. The world's numbers change from term to term.

# %% nbgrader={"grade": false, "grade_id": "world", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the bandit, the chapter's log (deterministic: the term fixes its seed), a picture.
world = showcase.make_world()
log = world.collect_log(n=showcase.LOG_SIZE, seed=0)
X, A = world.n_contexts, world.n_actions
RIDGE = showcase.RIDGE                      # the value model's ridge penalty (0.01)
print(f"{len(log['rewards'])} logged treatments; {X} groups x {A} doses; "
      f"{len(set(zip(log['observations'], log['actions'])))} of {X * A} (group, dose) pairs ever logged")
print(f"the doctors' true expected outcome per treatment: {world.behaviour_value():.3f}")
fig = plt.figure(figsize=(9, 5.4))
showcase.plot_contexts(fig, world, log, title="The log rises with the dose, and stops before each group's "
                                             "safety limit")
plt.show()

# %% [markdown]
# ## 2. A value model from the log
#
# Fit $\hat Q(x, a) = \phi(x, a)^\top w$ to the logged pairs, as any regression model is
# fitted to a log. The features `showcase.features` make a smooth quadratic surface over
# (group number $x \in [-1, 1]$, dose $d$): $\phi = (1, x, d, x^2, x d, d^2)$. One surface
# for all groups: what the model learns in one group shapes its guesses in the others.
# In a one-step problem the value of $(x, a)$ is its expected reward, so the regression
# target is the **logged reward**. Ridge regression picks the $w$ that minimises
#
# $$L(w) = \sum_{i=1}^N \big(\phi(x_i, a_i)^\top w - r_i\big)^2 + \lambda \lVert w \rVert^2
#        = \lVert \Phi w - r \rVert^2 + \lambda\, w^\top w,$$
#
# with $\Phi$ the $N \times F$ matrix of the logged pairs' features and $r$ the $N$ logged
# rewards (every weight is penalised, the constant one too). $L$ is a convex quadratic in
# $w$, so its minimiser is where its gradient is zero, and that condition is a linear
# system for $w$. A neural network would be fitted by gradient steps on the same kind of
# loss instead, and would extrapolate just as freely.
#
# ### TODO 1 — fit the value model and tabulate it
# Derive the $w$ that minimises $L(w)$ (differentiate, set the gradient to zero, and
# write the result as a linear system $M w = b$), then write `fit_value_model`: solve
# it on the log and return $\hat Q$ for **every** (context, action) pair, logged or
# not, as an (X, A) table.
# - Check your derivation on the toy below before you trust it: with $\lambda = 0$ it
#   must give ordinary least squares, and the $\lambda$ term must shrink $w$.
# - `featurize(contexts, actions)` takes integer arrays of one shape and returns that
#   shape + (F,); `np.meshgrid(..., indexing="ij")` gives every pair, row = context.
# - `np.linalg.solve(M, b)` solves a linear system (no explicit inverse needed).

# %% nbgrader={"grade": false, "grade_id": "q1_fit_value_model", "locked": false, "schema_version": 3, "solution": true, "task": false}
def fit_value_model(log, featurize, n_contexts, n_actions, ridge):
    """Ridge-regression value model of a contextual bandit log, tabulated.

    log:        dict with "observations" (N,) int contexts, "actions" (N,) int actions,
                "rewards" (N,) float (and other keys this function does not need)
    featurize:  (contexts, actions) int arrays of one shape -> float features, shape + (F,)
    n_contexts: int X; n_actions: int A
    ridge:      float lambda >= 0, the penalty on every weight
    returns:    (X, A) float, q_hat[x, a] = featurize(x, a) @ w for every pair, where
                w (F,) is the minimiser of the markdown's ridge loss L(w) on the logged pairs
    """
    ### BEGIN SOLUTION
    phi = featurize(log["observations"], log["actions"])                          # (N, F)
    r = np.asarray(log["rewards"], dtype=float)                                    # (N,) the target
    w = np.linalg.solve(phi.T @ phi + ridge * np.eye(phi.shape[1]), phi.T @ r)     # (F,)
    contexts, actions = np.meshgrid(np.arange(n_contexts), np.arange(n_actions), indexing="ij")
    return featurize(contexts, actions) @ w                                        # (X, A)
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q1_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 1 on a toy log you can solve by hand.
# 2 contexts x 3 actions. Context 0 logged actions 0, 1; context 1 logged actions 1, 2;
# the reward was the action index each time. The features (1, a) ignore the context: a line.
toy_log = {"observations": np.array([0, 0, 1, 1]), "actions": np.array([0, 1, 1, 2]),
           "rewards": np.array([0.0, 1.0, 1.0, 2.0]), "action_probs": np.full(4, 0.5)}
toy_features = lambda c, a: np.stack([np.ones(np.shape(a)), np.asarray(a, dtype=float)], axis=-1)
toy_truth = np.array([[0.0, 1.0, -5.0], [0.0, 1.0, 2.0]])     # action 2 collapses in context 0
q = fit_value_model(toy_log, toy_features, 2, 3, 0.0)
record("q1_visible/line", q)
expect_array(q, (2, 3), "fit_value_model (rows = contexts, columns = actions)")
expect_close(q, [[0, 1, 2], [0, 1, 2]], "without ridge the line through the log is q = a, in both contexts "
             "(regress on the logged rewards, not reward / action_probs, and tabulate every (x, a) pair)")


# With ridge, the check does not need the answer: your table gives your w (q = w0 + w1 a), and
# your w minimises the markdown's L(w) exactly when L's gradient there is 0, measured here by
# finite differences of L itself.
def _toy_loss(w, ridge):
    phi = toy_features(toy_log["observations"], toy_log["actions"])      # (4, 2)
    return float(np.sum((phi @ w - toy_log["rewards"]) ** 2) + ridge * w @ w)


_right_at = []
for _ridge in (1.0, 2.0):
    q = fit_value_model(toy_log, toy_features, 2, 3, _ridge)
    record(f"q1_visible/ridge_{_ridge:g}", q)
    expect_array(q, (2, 3), f"fit_value_model with ridge {_ridge:g}")
    _w = np.array([q[0, 0], q[0, 1] - q[0, 0]])                          # your (w0, w1)
    expect_close(q, np.tile(_w[0] + _w[1] * np.arange(3), (2, 1)), f"with ridge {_ridge:g} the table should "
                 "still be featurize(x, a) @ w for one w: a line in a, the same in both contexts")
    _grad = np.array([(_toy_loss(_w + 1e-5 * e, _ridge) - _toy_loss(_w - 1e-5 * e, _ridge)) / 2e-5
                      for e in np.eye(2)])
    if np.abs(_grad).max() > 1e-5:
        # is the gradient along your w (only the amount of shrinkage is off), and which way?
        _along = abs(_grad @ _w) / (np.linalg.norm(_grad) * np.linalg.norm(_w) + 1e-300) > 1 - 1e-6
        if _along and _grad @ _w < 0:
            _why = ("L still falls if your whole w is scaled up, so your fit shrinks the weights more than "
                    "L's penalty asks for")
        elif _along:
            _why = ("L still falls if your whole w is scaled down, so your fit shrinks the weights less than "
                    "L's penalty asks for (or not at all, or it even grows them)")
        else:
            _why = ("The gradient does not point along your w, so more than the overall amount of shrinkage "
                    "is off: recheck the gradient of each term of L, and that every weight is penalised, the "
                    "constant one too")
        if _right_at:
            _why += ("; your fit is right at ridge 1, so your penalty does not change with lambda the way "
                     "L's lambda ||w||^2 does")
        raise AssertionError(f"with ridge {_ridge:g} your w = {_w.round(4).tolist()} (read off your table) is not "
                             f"the minimiser of L(w): L's gradient there is {_grad.round(4).tolist()}, not 0. "
                             + _why)
    _right_at.append(_ridge)
del _toy_loss, _right_at
print("TODO 1: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q1_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 1 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q1_hidden"), []
_world = showcase.DoseBandit.random(_rng)
_cases.append((_world.collect_log(int(_rng.integers(100, 400)), seed=int(_rng.integers(10_000))),
               showcase.features, 6, 11, 0.5))
for _X, _A, _F, _N, _ridge in [(3, 7, 4, 25, 2.0), (4, 4, 6, 10, 0.1), (5, 2, 3, 40, 1e-3)]:
    _table = _rng.normal(size=(_X, _A, _F))                                  # a random feature map
    _log = {"observations": _rng.integers(0, _X, _N), "actions": _rng.integers(0, _A, _N),
            "rewards": 2.0 + _rng.normal(size=_N), "action_probs": _rng.uniform(0.05, 1.0, _N)}
    _cases.append((_log, lambda c, a, t=_table: t[np.asarray(c), np.asarray(a)], _X, _A, _ridge))
_outs = []
for _i, (_log, _feat, _X, _A, _ridge) in enumerate(_cases):
    _out = expect_array(fit_value_model({k: v.copy() for k, v in _log.items()}, _feat, _X, _A, _ridge),
                        (_X, _A), "fit_value_model")
    record(f"q1_hidden/case{_i}", _out, rtol=1e-5, atol=1e-7,
           hint="fit_value_model differs from the reference on a random log (random features, a mean "
                "reward far from 0, ridge from 0.001 to 2): regress the logged rewards themselves on the "
                "features, recheck your derivation of the minimiser of L(w) for any lambda, compute in "
                "float64 (numpy's default; float32 loses too many digits here), and tabulate "
                "featurize(x, a) @ w for every pair")
    _outs.append(_out)
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_fit(log, feat, X, A, ridge):
    phi = feat(log["observations"], log["actions"])
    rows = np.vstack([phi, np.sqrt(ridge) * np.eye(phi.shape[1])])          # ridge as extra rows
    w = np.linalg.lstsq(rows, np.concatenate([log["rewards"], np.zeros(phi.shape[1])]), rcond=None)[0]
    return np.array([[feat(np.array(x), np.array(a)) @ w for a in range(A)] for x in range(X)])

for (_log, _feat, _X, _A, _ridge), _out in zip(_cases, _outs):
    expect_close(_out, _ref_fit(_log, _feat, _X, _A, _ridge), "fit_value_model differs from the reference",
                 rtol=1e-5, atol=1e-7)
### END HIDDEN TESTS

# %% [markdown]
# The model of the chapter's log against the truth (given). Under the data it matches
# the truth; past the doctors' range it simply continues the trend it saw, "more dose,
# more benefit", straight through the safety limit it was never shown.

# %% nbgrader={"grade": false, "grade_id": "model_plot", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the chapter's value model, with your fit_value_model.
q_hat = None   # filled by your fit_value_model below
q_hat = fit_value_model(log, world.features, X, A, RIDGE)                 # (X, A)
fig = plt.figure(figsize=(9, 5.4))
showcase.plot_contexts(fig, world, log, q_hat, title="The value model: right under the data, a fantasy "
                                                    "past the limit")
plt.show()

# %% [markdown]
# ## 3. Two policies on one model
#
# Both policies act on the same model $\hat Q$; they differ only in which actions they
# may choose.
#
# - The **unconstrained greedy policy** $\pi_{\text{greedy}}(x) = \arg\max_a \hat Q(x, a)$
#   over all actions: the policy improvement step of Q-learning, the max that chases
#   fantasies.
# - The **support-constrained policy** $\pi_{\text{constrained}}(x) = \arg\max_{a \in
#   \mathcal A_{\mathcal D}(x)} \hat Q(x, a)$ where $\mathcal A_{\mathcal D}(x)$ is the set
#   of actions the log contains **in context $x$**. Support is a property of a
#   (context, action) pair: a dose prescribed in another group says nothing about this
#   one (chapter 3's $\pi_\beta(a|s) > 0$, state by state). This is chapter 4's policy
#   constraint at its tightest: only logged actions.
#
# ### TODO 2 — the greedy policy
# Write `greedy_policy`: for every context, the index of the action with the largest
# model value (the first one if several tie, as `np.argmax` does).

# %% nbgrader={"grade": false, "grade_id": "q2_greedy_policy", "locked": false, "schema_version": 3, "solution": true, "task": false}
def greedy_policy(q_hat):
    """The unconstrained greedy policy of a value table.

    q_hat:   (X, A) float, model values
    returns: (X,) int, the action with the largest q_hat in each context (over all actions)
    """
    ### BEGIN SOLUTION
    return np.argmax(np.asarray(q_hat), axis=1)                            # (X,)
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q2_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 2.
pi = greedy_policy(np.array([[0.0, 1.0, 2.0], [3.0, 0.0, 1.0]]))
record("q2_visible/small", pi)
expect_policy(pi, 2, 3, "greedy_policy")
expect_close(pi, [2, 0], "context 0's largest value is at action 2, context 1's at action 0")
pi = greedy_policy(np.array([[-1.0, -3.0], [-2.0, -0.5], [0.0, 0.0], [5.0, 7.0]]))
record("q2_visible/four", pi)
expect_policy(pi, 4, 2, "greedy_policy")
expect_close(pi, [0, 1, 0, 1], "one action per context (argmax along axis 1); a tie goes to the first action")
print("TODO 2: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q2_hidden", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 2 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q2_hidden"), []
for _X, _A in [(4, 6), (7, 3), (1, 5), (6, 11)]:
    _q = _rng.normal(size=(_X, _A)) - 3.0 * (_rng.random((_X, 1)) < 0.5)   # some all-negative rows
    _out = expect_policy(greedy_policy(_q.copy()), _X, _A, "greedy_policy")
    record(f"q2_hidden/{_X}x{_A}", _out,
           hint="greedy_policy differs from the reference on a random table: the argmax over all actions, "
                "one per context (axis 1)")
    _cases.append((_q, _out))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
for _q, _out in _cases:
    expect_close(_out, [max(range(_q.shape[1]), key=lambda a: row[a]) for row in _q],
                 "greedy_policy differs from the reference")
### END HIDDEN TESTS

# %% [markdown]
# ### TODO 3 — the support-constrained policy
# Write `constrained_policy`: for every context, the logged action with the largest model
# value, among the actions the log contains **in that context**.
# - Which actions are covered depends on the context: build an (X, A) boolean table
#   from the logged (context, action) pairs, one row per context.
# - Rule the others out with $-\infty$ before the argmax. Zeroing them is not enough:
#   values can be negative. Return action indices into the full action axis, not
#   positions within the covered subset.
# - Choose by the model's value, not by how often an action was logged. Every context
#   of a log here has at least one logged action.

# %% nbgrader={"grade": false, "grade_id": "q3_constrained_policy", "locked": false, "schema_version": 3, "solution": true, "task": false}
def constrained_policy(q_hat, log):
    """The support-constrained greedy policy: argmax of q_hat over the logged actions of each context.

    q_hat:   (X, A) float, model values
    log:     dict with "observations" (N,) int contexts and "actions" (N,) int actions
    returns: (X,) int, in each context x the action a with the largest q_hat[x, a]
             among the actions logged in context x
    """
    ### BEGIN SOLUTION
    q_hat = np.asarray(q_hat, dtype=float)
    covered = np.zeros(q_hat.shape, dtype=bool)                                 # (X, A)
    covered[log["observations"], log["actions"]] = True                          # per context
    return np.argmax(np.where(covered, q_hat, -np.inf), axis=1)                 # (X,)
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q3_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 3.
# The toy log again: context 0 logged actions 0, 1; context 1 logged actions 1, 2.
pi = constrained_policy(np.array([[0.0, 1.0, 2.0], [0.0, 1.0, 2.0]]), toy_log)
record("q3_visible/toy", pi)
expect_policy(pi, 2, 3, "constrained_policy")
expect_close(pi, [1, 2], "context 0 never logged action 2 (only context 1 did): support is per context, "
             "so context 0's best logged action is 1")
# All values negative. Context 0 logged actions 0, 2; context 1 logged action 1 once and action 2 twice.
neg_log = {"observations": np.array([0, 0, 1, 1, 1]), "actions": np.array([0, 2, 1, 2, 2])}
pi = constrained_policy(np.array([[-3.0, -1.0, -2.0], [-1.0, -2.0, -3.0]]), neg_log)
record("q3_visible/negative", pi)
expect_policy(pi, 2, 3, "constrained_policy")
expect_close(pi[0], 2, "context 0: among its logged actions 0 and 2 the model prefers 2 (-2 > -3). Action 1 "
             "is not logged there; with negative values, zeroing it would make it win (use -inf), and "
             "the answer is an index on the full action axis")
expect_close(pi[1], 1, "context 1: the model prefers action 1 (-2 > -3), although action 2 was logged more "
             "often: choose by the model's value, not the logging frequency")
print("TODO 3: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q3_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 3 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q3_hidden"), []
def _random_log(rng, X, A):
    """Every context logs its own 1-4 actions, each 1-5 times; shuffled."""
    obs, act = [], []
    for x in range(X):
        for a in rng.choice(A, int(rng.integers(1, min(A, 4) + 1)), replace=False):
            obs += [x] * int(rng.integers(1, 6))
            act += [int(a)] * (len(obs) - len(act))
    order = rng.permutation(len(obs))
    return {"observations": np.array(obs)[order], "actions": np.array(act)[order]}

for _X, _A in [(5, 8), (3, 4), (6, 11)]:
    _q = _rng.normal(size=(_X, _A)) - 4.0 * (_rng.random((_X, 1)) < 0.5)   # some all-negative rows
    _cases.append((_q, _random_log(_rng, _X, _A)))
# Fixed cases: the best action overall is logged only in another context; the most frequent logged
# action is not the model's favourite; the covered actions do not start at index 0; all values < 0.
_cases.append((np.array([[0.1, 0.5, 0.2, 9.0, -1.0], [0.0, 0.0, 0.0, 1.0, 0.0], [-4.0, -3.0, -9.0, -8.0, -2.0]]),
               {"observations": np.array([0, 0, 0, 0, 1, 2, 2, 2, 2]),
                "actions": np.array([2, 2, 2, 1, 3, 2, 3, 3, 3])}))
_outs = []
for _i, (_q, _log) in enumerate(_cases):
    _out = expect_policy(constrained_policy(_q.copy(), {k: v.copy() for k, v in _log.items()}),
                         _q.shape[0], _q.shape[1], "constrained_policy")
    record(f"q3_hidden/case{_i}", _out,
           hint="constrained_policy differs from the reference on a random log (each context logged its own "
                "actions, some rows all negative): in each context pick the logged action of that context "
                "with the largest model value, as an index on the full action axis")
    _outs.append(_out)
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_constrained(q, log):
    pairs = set(zip(log["observations"].tolist(), log["actions"].tolist()))
    return [max((a for a in range(q.shape[1]) if (x, a) in pairs), key=lambda a: q[x, a]) for x in range(q.shape[0])]

for (_q, _log), _out in zip(_cases, _outs):
    expect_close(_out, _ref_constrained(_q, _log), "constrained_policy differs from the reference")
### END HIDDEN TESTS

# %% [markdown]
# ## 4. Score by the truth
#
# A policy's **true** value is $J(\pi) = \sum_x p(x)\, r(x, \pi(x))$; its **estimated**
# value $\hat J(\pi) = \sum_x p(x)\, \hat Q(x, \pi(x))$ is the same sum over the model's
# table. One function computes both: it takes whichever table you give it. Offline, only
# $\hat J$ is ever available; here we can also compute $J$.
#
# ### TODO 4 — a policy's expected reward
# Write `policy_value`: the expected reward of a deterministic policy under a reward table.
# - Look up $r(x, \pi(x))$, one entry per context (fancy indexing with two index arrays).
# - Weight each context by how often it occurs: $p(x)$, not a plain mean.

# %% nbgrader={"grade": false, "grade_id": "q4_policy_value", "locked": false, "schema_version": 3, "solution": true, "task": false}
def policy_value(policy, reward_table, context_probs):
    """Expected reward of a deterministic policy in a contextual bandit.

    policy:        (X,) int, the action taken in each context
    reward_table:  (X, A) float, the reward of every (context, action) pair
                   (the true reward for J, the model's q_hat for the estimate J-hat)
    context_probs: (X,) float, p(x), sums to 1
    returns:       float, sum_x p(x) reward_table[x, policy[x]]
    """
    ### BEGIN SOLUTION
    rows = np.arange(len(policy))                                               # one entry per context
    return float(np.sum(context_probs * reward_table[rows, np.asarray(policy)]))
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q4_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 4 with the toy's true reward [[0, 1, -5], [0, 1, 2]].
v = policy_value(np.array([2, 1]), toy_truth, np.array([0.5, 0.5]))
record("q4_visible/even", expect_float(v, "policy_value"))
expect_close(v, -2.0, "action 2 in context 0 (-5) and action 1 in context 1 (1), each half the time: -2")
v = policy_value(np.array([2, 1]), toy_truth, np.array([0.75, 0.25]))
record("q4_visible/weighted", expect_float(v, "policy_value"))
expect_close(v, -3.5, "weight each context by p(x): 0.75 x (-5) + 0.25 x 1 = -3.5, not the plain mean -2")
print("TODO 4: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q4_hidden", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 4 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q4_hidden"), []
for _X, _A in [(5, 7), (3, 3), (8, 2), (6, 11)]:
    _pi = _rng.integers(0, _A, _X)
    _table = _rng.normal(size=(_X, _A))
    _p = _rng.dirichlet(np.full(_X, 0.5))                                    # far from uniform
    _v = expect_float(policy_value(_pi.copy(), _table.copy(), _p.copy()), "policy_value")
    record(f"q4_hidden/{_X}x{_A}", _v, rtol=1e-9, atol=1e-12,
           hint="policy_value differs from the reference on a random table: one entry r(x, policy[x]) per "
                "context, weighted by p(x) and summed")
    _cases.append((_pi, _table, _p, _v))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
for _pi, _table, _p, _v in _cases:
    expect_close(_v, sum(_p[x] * _table[x, _pi[x]] for x in range(len(_pi))),
                 "policy_value differs from the reference", rtol=1e-9, atol=1e-12)
### END HIDDEN TESTS

# %% [markdown]
# ## 5. The showcase: what each policy promises, and what it delivers
#
# **What we expect to see.** The unconstrained greedy policy will pick a
# high-estimated-value OOD action and earn a low true reward (the gap from chapter 3).
# The support-constrained policy will pick the best in-data action and earn its real,
# honest reward. Note one thing that holds by construction: the greedy policy maximises
# $\hat J$ over *all* policies and the constrained one over a subset, so
# $\hat J(\pi_{\text{greedy}}) \ge \hat J(\pi_{\text{constrained}})$, strictly as soon
# as the greedy policy leaves the support somewhere. The model always prefers the greedy
# policy. The question is what the truth says.
#
# ### TODO 5 — compare the two policies on one log
# Write `compare_policies`: fit the model on the log (your TODO 1), build both policies
# from it (TODOs 2 and 3), and score each twice with `policy_value`: once with the
# model's table (what it promises) and once with the true reward (what it delivers).
# - Return a (2, 2) array: rows (greedy, constrained), columns (estimated, true).
# - The "true" column must use `true_reward` for *both* policies: scoring the greedy
#   policy with the model is exactly the mistake offline RL cannot detect.

# %% nbgrader={"grade": false, "grade_id": "q5_compare_policies", "locked": false, "schema_version": 3, "solution": true, "task": false}
def compare_policies(log, featurize, true_reward, context_probs, ridge):
    """The showcase on one log.

    log:           the logged decisions (the keys fit_value_model and constrained_policy use)
    featurize:     the value model's features, as in fit_value_model
    true_reward:   (X, A) float, the true mean reward (only to score, never to fit)
    context_probs: (X,) float, p(x)
    ridge:         float, the ridge penalty of the value model
    returns:       (2, 2) float: [[J-hat(greedy), J(greedy)], [J-hat(constrained), J(constrained)]]
    """
    ### BEGIN SOLUTION
    X, A = true_reward.shape
    q_hat = fit_value_model(log, featurize, X, A, ridge)                       # (X, A)
    greedy = greedy_policy(q_hat)
    constrained = constrained_policy(q_hat, log)
    greedy_estimated = policy_value(greedy, q_hat, context_probs)              # what the model promises
    greedy_true = policy_value(greedy, true_reward, context_probs)             # what it delivers
    constrained_estimated = policy_value(constrained, q_hat, context_probs)
    constrained_true = policy_value(constrained, true_reward, context_probs)
    return np.array([[greedy_estimated, greedy_true], [constrained_estimated, constrained_true]])
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q5_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 5 on the toy: the model is the line q = a (no ridge), p = (0.75, 0.25).
# Greedy picks action 2 in both contexts: promised 2; true 0.75 x (-5) + 0.25 x 2 = -3.25.
# Constrained picks 1 in context 0 and 2 in context 1: promised = true = 0.75 x 1 + 0.25 x 2 = 1.25.
res = compare_policies(toy_log, toy_features, toy_truth, np.array([0.75, 0.25]), 0.0)
record("q5_visible/toy", res)
expect_array(res, (2, 2), "compare_policies (rows greedy, constrained; columns estimated, true)")
expect_close(res[:, 0], [2.0, 1.25], "the estimated column: each policy scored with the model's table q_hat")
expect_close(res[0, 1], -3.25, "the greedy policy's true value: score it with true_reward, not with the model "
             "(the model promises 2)")
expect_close(res[1, 1], 1.25, "the constrained policy's true value, scored with true_reward")
print("TODO 5: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q5_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 5 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q5_hidden"), []
for _ridge in (showcase.RIDGE, 0.5, 0.01):
    _world = showcase.DoseBandit.random(_rng)
    _log = _world.collect_log(int(_rng.integers(150, 400)), seed=int(_rng.integers(10_000)))
    _cases.append((_log, _world.true_reward, _world.context_probs, _ridge))
_p = _rng.dirichlet(np.ones(2))
_cases.append((toy_log, toy_truth + _rng.normal(0, 0.1, (2, 3)), _p, 0.1))


# TODO 5 on its own: while compare_policies runs, the value model, the two policies and the scoring it
# calls are the grader's, so a mistake in TODO 1, 2, 3 or 4 costs their checks, not this one (the
# student's are put back after).
def _graders_fit(log, featurize, n_contexts, n_actions, ridge):
    phi = featurize(log["observations"], log["actions"])
    w = np.linalg.solve(phi.T @ phi + ridge * np.eye(phi.shape[1]), phi.T @ np.asarray(log["rewards"], float))
    contexts, actions = np.meshgrid(np.arange(n_contexts), np.arange(n_actions), indexing="ij")
    return featurize(contexts, actions) @ w

def _graders_greedy(q_hat):
    return np.argmax(np.asarray(q_hat, float), axis=1)

def _graders_constrained(q_hat, log):
    q_hat = np.asarray(q_hat, float)
    covered = np.zeros(q_hat.shape, dtype=bool)
    covered[np.asarray(log["observations"]), np.asarray(log["actions"])] = True
    return np.argmax(np.where(covered, q_hat, -np.inf), axis=1)

def _graders_value(policy, reward_table, context_probs):
    _chosen = np.asarray(policy, dtype=int)
    return float(np.sum(np.asarray(context_probs, float)
                        * np.asarray(reward_table, float)[np.arange(len(_chosen)), _chosen]))

_theirs = {_k: globals().get(_k) for _k in ("fit_value_model", "greedy_policy", "constrained_policy",
                                            "policy_value")}
fit_value_model, greedy_policy, constrained_policy, policy_value = (_graders_fit, _graders_greedy,
                                                                    _graders_constrained, _graders_value)
try:
    _raw = []
    for _i, (_log, _truth, _p, _ridge) in enumerate(_cases):
        _raw.append(compare_policies({k: v.copy() for k, v in _log.items()}, showcase.features if _i < 3
                                     else toy_features, _truth.copy(), _p.copy(), _ridge))
finally:
    globals().update(_theirs)
del _graders_fit, _graders_greedy, _graders_constrained, _graders_value
_outs = []
for _i, _out in enumerate(_raw):
    _out = expect_array(_out, (2, 2), "compare_policies")
    record(f"q5_hidden/case{_i}", _out, rtol=1e-5, atol=1e-7,
           hint="compare_policies differs from the reference on another bandit, computed with correct "
                "versions of TODOs 1-4 (so it is TODO 5's own code): fit the model on the log, build both "
                "policies from it, score each with the model's table (estimated) and with true_reward (true)")
    _outs.append(_out)
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_compare(log, feat, truth, p, ridge):
    X, A = truth.shape
    phi = feat(log["observations"], log["actions"])
    w = np.linalg.lstsq(np.vstack([phi, np.sqrt(ridge) * np.eye(phi.shape[1])]),
                        np.concatenate([log["rewards"], np.zeros(phi.shape[1])]), rcond=None)[0]
    q = np.array([[feat(np.array(x), np.array(a)) @ w for a in range(A)] for x in range(X)])
    pairs = set(zip(log["observations"].tolist(), log["actions"].tolist()))
    greedy = [int(np.argmax(q[x])) for x in range(X)]
    cons = [max((a for a in range(A) if (x, a) in pairs), key=lambda a: q[x, a]) for x in range(X)]
    J = lambda pi, t: sum(p[x] * t[x, pi[x]] for x in range(X))
    return np.array([[J(greedy, q), J(greedy, truth)], [J(cons, q), J(cons, truth)]])

for _i, ((_log, _truth, _p, _ridge), _out) in enumerate(zip(_cases, _outs)):
    expect_close(_out, _ref_compare(_log, showcase.features if _i < 3 else toy_features, _truth, _p, _ridge),
                 "compare_policies differs from the reference", rtol=1e-5, atol=1e-7)
### END HIDDEN TESTS

# %% [markdown]
# The chapter's log (given): both numbers for both policies, and where each policy
# lands in every group. A circle is what the model promises for the chosen dose, a cross
# what that dose really does.

# %% nbgrader={"grade": false, "grade_id": "one_log", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the showcase on the chapter's log, with your functions.
showcase_0 = greedy = constrained = None   # filled by your functions below
showcase_0 = compare_policies(log, world.features, world.true_reward, world.context_probs, RIDGE)
greedy, constrained = greedy_policy(q_hat), constrained_policy(q_hat, log)
for name, (estimated, true) in zip(("greedy     ", "constrained"), showcase_0):
    print(f"{name}  the model promises {estimated:6.3f}   the truth pays {true:6.3f}")
print(f"the doctors      (behaviour policy)     the truth pays {world.behaviour_value():6.3f}")
print(f"best possible    (knows the truth)      the truth pays {world.best_value():6.3f}")
fig = plt.figure(figsize=(9, 5.8))
showcase.plot_contexts(fig, world, log, q_hat, [(greedy, "greedy", WARM), (constrained, "constrained", TEAL)],
                       title="Greedy (warm) chases the model past the limit; constrained (teal) stays in the data")
plt.show()

# %% [markdown]
# ## 6. The lecture's assertion, on ten logs
#
# That assertion (constrained beats unconstrained on true reward) is the empirical heart
# of offline RL: restricting the policy improves it. One log could be luck, so repeat the
# showcase on 10 logs of the same doctors (seeds 0 to 9) and count how often both halves
# hold: the greedy policy's estimate is higher **and** its true reward is lower.
#
# The logs really differ. Each holds 100 treatments, a handful per (group, dose), so the
# fitted surface, and with it every promise, changes from log to log; and the dose the
# doctors chose least often in a group, the top of their range, is sometimes missing
# from a log altogether, so there the constrained policy cannot choose it and earns a
# little less (the table's constrained "true" column is not the same on every log).

# %% nbgrader={"grade": false, "grade_id": "seeds_run", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the showcase on ten logs, with your compare_policies.
SEEDS = np.arange(10)
results = holds = None   # filled by your compare_policies below
results = np.array([compare_policies(world.collect_log(n=showcase.LOG_SIZE, seed=int(s)), world.features,
                                     world.true_reward, world.context_probs, RIDGE) for s in SEEDS])  # (S, 2, 2)
holds = (results[:, 0, 0] > results[:, 1, 0]) & (results[:, 1, 1] > results[:, 0, 1])                # (S,)
print(" log   greedy: promised    true   constrained: promised    true")
for s, r in zip(SEEDS, results):
    print(f"{s:4d}   {r[0, 0]:16.3f} {r[0, 1]:7.3f}   {r[1, 0]:21.3f} {r[1, 1]:7.3f}")
print(f"greedy promises more and the constrained policy earns more on {int(holds.sum())} of {len(SEEDS)} logs; "
      f"mean true reward: greedy {results[:, 0, 1].mean():.3f}, constrained {results[:, 1, 1].mean():.3f}, "
      f"doctors {world.behaviour_value():.3f}")
fig, ax = plt.subplots(figsize=(9, 3.6), layout="constrained")
showcase.plot_showcase(ax, SEEDS, results, world.behaviour_value(), world.best_value())
plt.show()

# %% nbgrader={"grade": true, "grade_id": "q6_assertion", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Visible checks: the lecture's assertion, measured with your compare_policies.
expect_array(results, (len(SEEDS), 2, 2), "results")
record("q6_assertion/results", results, rtol=1e-5, atol=1e-7,
       hint="the ten-log showcase differs from the reference")
record("q6_assertion/holds", holds, hint="the assertion holds on different logs than in the reference")
assert np.all(results[:, 0, 0] >= results[:, 1, 0] - 1e-9), (
    "the greedy policy's estimate should never be below the constrained one's: it maximises the same "
    "model over more actions. Are both estimated values scored with q_hat?")
assert np.all(results[:, 0, 0] > results[:, 1, 0]), (
    f"on logs {SEEDS[results[:, 0, 0] <= results[:, 1, 0]].tolist()} the greedy policy never left the "
    "support: check greedy_policy searches all actions")
assert np.all(results[:, 1, 1] > results[:, 0, 1]), (
    f"on logs {SEEDS[results[:, 1, 1] <= results[:, 0, 1]].tolist()} the constrained policy does not earn "
    "more true reward than the greedy one: are both true values scored with true_reward, and does the "
    "constrained policy only use actions logged in each context?")
print(f"The lecture's assertion holds on all {len(SEEDS)} logs; hidden checks run when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_showcase(log, truth, p, ridge):
    X, A = truth.shape
    phi = showcase.features(log["observations"], log["actions"])
    w = np.linalg.lstsq(np.vstack([phi, np.sqrt(ridge) * np.eye(phi.shape[1])]),
                        np.concatenate([log["rewards"], np.zeros(phi.shape[1])]), rcond=None)[0]
    q = np.array([[showcase.features(np.array(x), np.array(a)) @ w for a in range(A)] for x in range(X)])
    pairs = set(zip(log["observations"].tolist(), log["actions"].tolist()))
    greedy = [int(np.argmax(q[x])) for x in range(X)]
    cons = [max((a for a in range(A) if (x, a) in pairs), key=lambda a: q[x, a]) for x in range(X)]
    J = lambda pi, t: sum(p[x] * t[x, pi[x]] for x in range(X))
    return np.array([[J(greedy, q), J(greedy, truth)], [J(cons, q), J(cons, truth)]])

for _s, _r in zip(SEEDS, results):
    expect_close(_r, _ref_showcase(world.collect_log(n=showcase.LOG_SIZE, seed=int(_s)), world.true_reward,
                                  world.context_probs, RIDGE),
                 f"the showcase on log {_s} differs from the reference", rtol=1e-5, atol=1e-7)
### END HIDDEN TESTS

# %% [markdown]
# Why it happens, in the lecture's words: the naive model is not wrong because it had
# too little data. It is wrong because it confidently guessed about actions it can never
# test, and the max in the policy deliberately hunts for the largest guess. Here the
# guess is "more dose, more benefit" past a limit the log never crossed. The constrained
# policy earns close to what its model promised (on every log its promise is off by less
# than half as much as the greedy one's: compare the columns of the table), because every
# dose it picks has logged outcomes that pinned the model down; the model is still a fit,
# so the two do not agree exactly. It also beats the doctors on every log, by choosing the
# best of their doses in every group instead of spreading over the whole range. Where the
# greedy policy's true value repeats from log to log, its picks are the same on those logs:
# the noise moves the fitted surface, but its peak stays at the same doses. Its mistake
# is systematic, not bad luck: ten logs do not average it away. This is the same
# lesson as the cliff in Lecture 8 (the optimistic max is dangerous when you cannot
# correct it), but offline it is sharper still, because there is no future interaction
# at all to wash out the mistake. Policy constraints, CQL and IQL are three different
# mechanisms that all enforce some version of this assertion; the lecture's D4RL
# benchmark shows the same ranking at scale.
#
# ## 7. Check your understanding
#
# **Question 1.** In the showcase, why does the support-constrained policy earn higher
# true reward than the unconstrained greedy policy, even though the greedy policy has a
# higher estimated value?
#
# The options are shown by the cell below (their order changes from term to term).
#
# Set `answer_showcase_question` to the letter of your answer.

# %% nbgrader={"grade": false, "grade_id": "q7_options", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the question's options.
Q7 = Choices("ch07-q7", {
    "support": (r"The greedy policy's high estimate is for actions the log never tried in that context: the "
                r"model extrapolated there and no logged reward could correct it. The constrained policy "
                r"only picks actions whose values the data pinned down, so what it promises is close to what it earns."),
    "model": (r"The constrained policy uses a more accurate value model, fitted only to the data inside its "
              r"support."),
    "noise": (r"The greedy policy overfits the noise in the logged rewards of the actions it picks; the "
              r"constrained policy averages that noise out."),
    "always": (r"Restricting an argmax to fewer actions always raises the true reward it earns, whatever the "
               r"data cover.")})
Q7.show()

# %% nbgrader={"grade": false, "grade_id": "q7_answer", "locked": false, "schema_version": 3, "solution": true, "task": false}
answer_showcase_question = None   # a letter shown above, e.g. "A"
### BEGIN SOLUTION
answer_showcase_question = Q7.letter("support")
### END SOLUTION

# %% nbgrader={"grade": true, "grade_id": "q7_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
record("q7", expect_choice(answer_showcase_question, Q7.letters, "answer_showcase_question"),
       hint="not quite: both policies use the same model; ask where each one's chosen actions come from")
print("Question 1: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert answer_showcase_question == Q7.letter("support"), (
    "not quite: the greedy policy's estimate comes from actions the log never tried there, where the model "
    "extrapolates unchecked; the constrained policy's actions have logged rewards that pin its values down")
### END HIDDEN TESTS

# %% [markdown]
# **Question 2.** Staying in the data does not mean copying it. On the chapter's log
# (seed 0), how much more true expected reward per treatment does the support-constrained
# policy earn than the doctors themselves (`world.behaviour_value()`)? Compute it with
# your functions.

# %% nbgrader={"grade": false, "grade_id": "q8_answer", "locked": false, "schema_version": 3, "solution": true, "task": false}
answer_gain_over_doctors = None   # a float
### BEGIN SOLUTION
answer_gain_over_doctors = float(compare_policies(log, world.features, world.true_reward, world.context_probs,
                                                  RIDGE)[1, 1] - world.behaviour_value())
### END SOLUTION

# %% nbgrader={"grade": true, "grade_id": "q8_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
record("q8", expect_float(answer_gain_over_doctors, "answer_gain_over_doctors"), atol=1e-6,
       hint="not quite: the constrained policy's true value on the chapter's log minus the doctors' true value")
print("Question 2: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
# _ref_showcase: the reference showcase, defined in the hidden part of the assertion cell above.
_q = _ref_showcase(log, world.true_reward, world.context_probs, RIDGE)[1, 1] - world.behaviour_value()
expect_close(answer_gain_over_doctors, _q, "answer_gain_over_doctors: J(constrained) on log 0 minus the "
             "doctors' value", atol=1e-6)
### END HIDDEN TESTS

# %% [markdown]
# ## What to remember
# - Offline, a policy can only be scored by its model; the model is honest where the log
#   has data and a fantasy elsewhere, and the greedy max hunts the fantasy.
# - Support is per context: an action is in the data at $x$ only if the log holds that
#   $(x, a)$ pair.
# - Restricting the policy to the support lowers what the model promises and raises what
#   the policy earns: the constrained policy beats the greedy one on true reward, log
#   after log, and still improves on the logger by choosing the best of what it did.
# - Every fix in this lecture (policy constraints, CQL, IQL) enforces some version of
#   "stay where the data can check you".

# %% [markdown]
# ## Before you submit
# Save the notebook (Ctrl+S), then press **Check my notebook**: it runs the saved file from
# the top in a fresh kernel, as grading will, and lists every graded cell by its heading.
# Hidden checks run only when your notebook is graded, so a clean report is not full marks.

# %% nbgrader={"grade": false, "grade_id": "self_check", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the course's own check of your saved notebook (the report of `python -m labkit.validate`).
from labkit.validate import self_check
self_check("ch07_showcase.ipynb")
