# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Chapter 4 — Fix 1: policy constraints (stay near the data)
#
# *Offline Reinforcement Learning, lecture 17 — code lab 4.*
#
# The most direct response to "the policy keeps leaving the data" is: don't let it. A
# **policy-constraint** method changes the policy-improvement step so the learned policy
# $\pi$ cannot stray too far from the behavior policy $\pi_\beta$. Instead of the
# unconstrained greedy improvement $\pi = \arg\max_a Q(s,a)$ it solves
#
# $$\pi = \arg\max_\pi \; \mathbb E_{a\sim\pi}\big[Q(s,a)\big] \quad\text{subject to}\quad D\big(\pi(\cdot|s),\,\pi_\beta(\cdot|s)\big) \le \epsilon ,$$
#
# with $D$ a divergence (here the KL divergence) and $\epsilon$ the **leash**. In this lab
# you build that step from its parts, measure the lecture's leash table on a small
# offline problem, and meet its catch: the leash is hard to set.
#
# **You will**
# 1. write the KL divergence between discrete action distributions, with its rule for zeros;
# 2. derive and write the KL-regularised improvement step
#    $\pi(a|s) \propto \pi_\beta(a|s)\,e^{Q(s,a)/\lambda}$, numerically stable;
# 3. turn the penalty $\lambda$ into the leash $\epsilon$: find by bisection the $\lambda$
#    whose policy satisfies $\mathrm{KL}(\pi\,\|\,\pi_\beta) \le \epsilon$;
# 4. write BCQ's filtered greedy policy: greedy only among actions $\pi_\beta$ often takes;
# 5. sweep $\epsilon$ and measure the leash table: too tight is imitation, too loose lets
#    the out-of-distribution actions back in, and the sweet spot sits in between.
# 6. put the leash in the value target of a multi-step problem: write the constrained
#    backup, and watch the naive one spiral while the constrained one stays bounded;
# 7. measure why one $\epsilon$ for every state is crude, against a per-state leash.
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

from labkit import constraints
from labkit.checks import expect_array, expect_choice, expect_close, expect_float, grading_rng, record
from labkit.constraints import expect_divergence, expect_lambda, expect_policy
from labkit.term import Choices

# %% [markdown]
# ## 1. The world: a log, and a learned Q that is wrong off-support
#
# A contextual bandit: 6 states (contexts), 9 actions on an action axis from $-1$ to $1$,
# one step, the reward is the value: $Q(s,a) = \mathbb E[r \mid s,a]$. In every state the
# logging controller acted in a hump of nearby actions, and only glitched onto the others,
# about once in a thousand interactions in all. Its probabilities $\pi_\beta(a|s)$ are
# known here (chapter 3 showed how to estimate them). An action is **in support** where
# $\pi_\beta(a|s) \ge 1\%$ (`constraints.SUPPORT_THRESHOLD`), **out of distribution**
# (OOD) otherwise.
#
# The true values are better at the edge of the hump than at its centre (there is
# something to improve), and collapse far from it (the dangerous actions). The log holds
# 200 interactions per state. The learned $\hat Q$ is what an approximator makes of it:
# each $(s,a)$'s average logged reward, pulled towards the approximator's own
# extrapolation where the log holds (almost) nothing, and that extrapolation is
# optimistic. So $\hat Q$ is accurate where the data is dense and wrong, upwards,
# off-support: the lecture's picture.

# %% nbgrader={"grade": false, "grade_id": "world", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the problem, its log and the learned Q (the numbers follow the term).
problem = constraints.make_problem()
pi_beta, q_true = problem["pi_beta"], problem["q_true"]       # (S, A), (S, A)
log = constraints.sample_log(problem)
q_hat, counts = constraints.fit_q(problem, log)                 # (S, A) learned Q, (S, A) log counts
n_states, n_actions = pi_beta.shape
in_support = pi_beta >= constraints.SUPPORT_THRESHOLD           # (S, A) bool

imitation_return = constraints.policy_return(pi_beta, q_true)
greedy = constraints.greedy_policy(q_hat)
print(f"{len(log['actions'])} logged interactions over {n_states} states and {n_actions} actions")
print(f"state 0:    " + " ".join(f"{a:6.2f}" for a in problem["actions"]))
print(f"  pi_beta   " + " ".join(f"{p:6.3f}" for p in pi_beta[0]))
print(f"  logged    " + " ".join(f"{int(c):6d}" for c in counts[0]))
print(f"  Q true    " + " ".join(f"{v:6.2f}" for v in q_true[0]))
print(f"  Q learned " + " ".join(f"{v:6.2f}" for v in q_hat[0]))
err = q_hat - q_true
print(f"learned minus true Q: in support within {np.abs(err[in_support]).max():.2f}; "
      f"off support {err[~in_support].min():.2f} to {err[~in_support].max():.2f} too high")
print(f"imitation (pi_beta itself): true return {imitation_return:.2f}")
print(f"greedy on the learned Q:    promised {constraints.policy_return(greedy, q_hat):.2f}, "
      f"true {constraints.policy_return(greedy, q_true):.2f}, OOD mass "
      f"{constraints.ood_mass(greedy, pi_beta):.0%}")
fig, ax = plt.subplots(figsize=(6.5, 3.2), layout="constrained")
constraints.draw_state(ax, problem, q_hat, greedy[0], 0, "state 0: the greedy policy on the learned Q")
plt.show()

# %% [markdown]
# The unconstrained greedy policy does what chapter 2 predicted: it lands on the highest
# fantasy, an action the log (almost) never tried, and its true return collapses. Imitation
# is safe but leaves the better actions at the edge of the hump mostly unused. A policy
# constraint sits in between.
#
# ## 2. The KL divergence and its rule for zeros
#
# For distributions $p, q$ over the same $A$ actions,
#
# $$\mathrm{KL}(p\,\|\,q) = \sum_a p(a) \log\frac{p(a)}{q(a)} \;\ge 0, \qquad = 0 \iff p = q .$$
#
# It is not symmetric: $\mathrm{KL}(\pi\,\|\,\pi_\beta)$, the one policy constraints use,
# weighs the log-ratio by the **policy's** probabilities. Zeros need a rule:
# - $p(a) = 0$: the action contributes $0 \log 0 = 0$, whatever $q(a)$ is (the limit
#   $x \log x \to 0$), so actions the policy never takes cost nothing;
# - $p(a) > 0$ where $q(a) = 0$: the divergence is $+\infty$. A policy that takes an
#   action $\pi_\beta$ never takes is infinitely far from the data.
#
# ### TODO 1 — `kl_divergence`
# Write `kl_divergence(p, q)`: $\mathrm{KL}(p\,\|\,q)$ over the last axis (one divergence per
# row of a table), natural log, with the rule above.
# - Only sum the terms where $p > 0$; `np.where` evaluates both branches, so wrap the
#   logs in `np.errstate(divide="ignore", invalid="ignore")` (a warning counts as a failure).
# - Return `np.inf` (not nan, not a large number) for a row that uses an action $q$ never does.

# %% nbgrader={"grade": false, "grade_id": "q1_kl_divergence", "locked": false, "schema_version": 3, "solution": true, "task": false}
def kl_divergence(p, q):
    """KL(p || q) = sum_a p(a) log(p(a) / q(a)) over the last axis, natural log.

    p, q:    (..., A) float, distributions over the same A actions (each row sums to 1)
    returns: (...) float, one divergence per row (a numpy float for (A,) inputs)

    Zeros: an action with p(a) = 0 contributes 0 (0 log 0 = 0) whatever q(a) is; a row
    with p(a) > 0 where q(a) = 0 has divergence +inf (np.inf), never nan.
    """
    ### BEGIN SOLUTION
    p, q = np.asarray(p, dtype=float), np.asarray(q, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        terms = np.where(p > 0, p * np.log(p / q), 0.0)       # (..., A); +inf where q = 0 < p
    return np.sum(terms, axis=-1)                               # (...)
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q1_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 1.
d = kl_divergence(np.array([0.5, 0.5]), np.array([0.5, 0.5]))
record("q1_visible/same", expect_divergence(d, (), "kl_divergence"), atol=1e-12)
expect_close(d, 0.0, "the divergence of a distribution from itself is 0")
d = kl_divergence(np.array([0.5, 0.5]), np.array([0.25, 0.75]))
record("q1_visible/two_actions", expect_divergence(d, (), "kl_divergence"))
expect_close(d, 0.5 * np.log(2.0) + 0.5 * np.log(2.0 / 3.0),
             "KL((0.5, 0.5) || (0.25, 0.75)) = 0.5 log(0.5/0.25) + 0.5 log(0.5/0.75) = 0.1438; "
             "if you got 0.1308 the arguments are swapped: the log-ratio is p / q, weighted by p")
d = kl_divergence(np.array([1.0, 0.0]), np.array([0.5, 0.5]))
record("q1_visible/zero_in_p", expect_divergence(d, (), "kl_divergence"))
expect_close(d, np.log(2.0), "p = (1, 0): the second action contributes 0 log 0 = 0, so KL = log 2")
d = kl_divergence(np.array([0.5, 0.5]), np.array([1.0, 0.0]))
d = expect_divergence(d, (), "kl_divergence")
record("q1_visible/zero_in_q", bool(np.isinf(d)))
assert np.isinf(d), (f"p uses an action q never takes, so KL(p || q) = +inf; got {d:.6g}: do not smooth q, "
                     "return np.inf")
d = kl_divergence(np.array([[0.5, 0.5, 0.0], [0.2, 0.3, 0.5]]), np.array([[0.25, 0.75, 0.0], [0.2, 0.3, 0.5]]))
record("q1_visible/rows", expect_divergence(d, (2,), "kl_divergence"))
expect_close(d, [0.5 * np.log(2.0) + 0.5 * np.log(2.0 / 3.0), 0.0],
             "a table gives one divergence per row: sum over the last axis only (both 0 at the third "
             "action of row 0 contributes 0)")
print("TODO 1: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q1_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 1 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q1_hidden"), []
for _S, _A in [(6, 5), (5, 9), (0, 4), (0, 7)]:                     # _S = 0: one (A,) distribution
    _shape = (max(_S, 1), _A)
    _p, _q = _rng.dirichlet(np.full(_A, 0.7), _shape[0]), _rng.dirichlet(np.full(_A, 0.7), _shape[0])
    _p[0, 0] = 0.0                                                   # 0 log 0, q > 0 there
    if _S:
        _q[1, 2] = 0.0                                               # p > 0 where q = 0: inf
        _p[2, 3], _q[2, 3] = 0.0, 0.0                                # both 0: contributes 0
        _q[3, 1] = 0.0
        _p[3, 1] = 0.0                                               # q = 0 but p = 0 too: finite
    _p, _q = _p / _p.sum(1, keepdims=True), _q / _q.sum(1, keepdims=True)
    if not _S:
        _p, _q = _p[0], _q[0]
    _args = (_p.copy(), _q.copy())
    import warnings as _warnings
    with _warnings.catch_warnings():                                 # the TODO's rule: a warning is a failure
        _warnings.simplefilter("error", RuntimeWarning)
        _out = expect_divergence(kl_divergence(*_args), _p.shape[:-1], "kl_divergence")
    assert np.array_equal(_args[0], _p) and np.array_equal(_args[1], _q), "kl_divergence must not modify its inputs"
    record(f"q1_hidden/case{len(_cases)}", [np.isinf(_out), np.where(np.isinf(_out), 0.0, _out)],
           hint="kl_divergence differs from the reference on random distributions with zeros: the order "
                "is KL(p || q) = sum p log(p / q), natural log, per row; 0 log 0 = 0; inf where p > 0 = q")
    _cases.append((_p, _q, _out))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_kl(p, q):
    out = np.zeros(p.shape[:-1])
    for idx in np.ndindex(out.shape):
        pr, qr = p[idx], q[idx]
        if np.any((pr > 0) & (qr == 0)):
            out[idx] = np.inf
        else:
            used = pr > 0
            out[idx] = float(np.sum(pr[used] * np.log(pr[used] / qr[used])))
    return out

for _p, _q, _out in _cases:
    _want = _ref_kl(np.atleast_2d(_p), np.atleast_2d(_q)).reshape(_p.shape[:-1])
    assert np.array_equal(np.isinf(_out), np.isinf(_want)), "kl_divergence: inf in the wrong places"
    expect_close(np.where(np.isinf(_want), 0.0, _out), np.where(np.isinf(_want), 0.0, _want),
                 "kl_divergence differs from the reference on random distributions")
### END HIDDEN TESTS

# %% [markdown]
# ## 3. The KL-regularised improvement step
#
# The leash is a constraint. Move it into the objective with a multiplier $\lambda > 0$
# (the Lagrangian), and in each state maximise
#
# $$\sum_a \pi(a)\,Q(s,a) \;-\; \lambda \sum_a \pi(a) \log\frac{\pi(a)}{\pi_\beta(a|s)}
# \qquad\text{over distributions } \pi .$$
#
# Add $\mu\,(\sum_a \pi(a) - 1)$ for the normalisation and set the derivative in
# $\pi(a)$ to zero: $Q(s,a) - \lambda\big(\log\frac{\pi(a)}{\pi_\beta(a|s)} + 1\big) + \mu = 0$, so
#
# $$\pi(a|s) = \frac{\pi_\beta(a|s)\, e^{Q(s,a)/\lambda}}{\sum_{a'} \pi_\beta(a'|s)\, e^{Q(s,a')/\lambda}} .$$
#
# The behavior policy, re-weighted by the exponentiated value. Read it at its ends:
# - $\lambda \to \infty$ (a huge penalty): $e^{Q/\lambda} \to 1$ and $\pi = \pi_\beta$, imitation;
# - $\lambda \to 0$ (no penalty): all the mass goes to the best action **among those
#   $\pi_\beta$ gives any probability**. An action with $\pi_\beta(a|s) = 0$ gets
#   $\pi(a|s) = 0$ for every $\lambda$: the leak is sealed at the source. But an action
#   $\pi_\beta$ takes once in ten thousand is not sealed, only discounted.
#
# Computed as written, $e^{Q/\lambda}$ overflows as soon as $Q/\lambda$ passes about 709.
# Work with the log-weights $\log \pi_\beta(a|s) + Q(s,a)/\lambda$ and subtract each
# row's largest before exponentiating: the shift cancels in the normalisation.
#
# ### TODO 2 — `kl_improvement`
# Write `kl_improvement(pi_beta, q, lam)`: the policy above, per state (row).
# - Log-weights first; $\log 0 = -\infty$ is right for an action $\pi_\beta$ never takes
#   (silence the warning with `np.errstate(divide="ignore")`).
# - Subtract each row's max log-weight, exponentiate, normalise each row over the actions.
# - `lam = np.inf` must give $\pi_\beta$ itself.

# %% nbgrader={"grade": false, "grade_id": "q2_kl_improvement", "locked": false, "schema_version": 3, "solution": true, "task": false}
def kl_improvement(pi_beta, q, lam):
    """The KL-regularised improvement step pi(a|s) proportional to pi_beta(a|s) exp(Q(s,a) / lam).

    pi_beta: (..., A) float, the behavior policy per state (each row sums to 1, may hold zeros)
    q:       (..., A) float, the (learned) Q values
    lam:     float > 0 or np.inf, the KL penalty's weight
    returns: (..., A) float, the improved policy; each row sums to 1, is 0 where pi_beta is 0,
             and equals pi_beta for lam = np.inf. Stable for tiny lam (no overflow, no nan).
    """
    ### BEGIN SOLUTION
    pi_beta, q = np.asarray(pi_beta, dtype=float), np.asarray(q, dtype=float)
    with np.errstate(divide="ignore"):
        logits = np.log(pi_beta) + q / lam                      # (..., A); -inf where pi_beta = 0
    logits = logits - logits.max(axis=-1, keepdims=True)        # largest weight is e^0 = 1: no overflow
    weights = np.exp(logits)                                    # (..., A)
    return weights / weights.sum(axis=-1, keepdims=True)        # (..., A), rows sum to 1
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q2_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 2.
pi = kl_improvement(np.array([0.5, 0.5]), np.array([0.0, 2 * np.log(3.0)]), 2.0)
record("q2_visible/two_actions", expect_policy(pi, (2,), "kl_improvement"))
expect_close(pi, [0.25, 0.75], "with pi_beta = (0.5, 0.5), Q = (0, 2 log 3) and lambda = 2 the weights are "
             "0.5 e^0 and 0.5 e^(log 3) = 1.5, so pi = (0.25, 0.75): exponentiate Q / lambda (not lambda * Q)")
pi = kl_improvement(np.array([0.2, 0.3, 0.5]), np.array([1.0, 1.0, 1.0]), 0.1)
record("q2_visible/flat_q", expect_policy(pi, (3,), "kl_improvement"))
expect_close(pi, [0.2, 0.3, 0.5], "with equal Q values the step returns pi_beta: weight by pi_beta, "
             "not by the values alone")
pi = kl_improvement(np.array([0.5, 0.5, 0.0]), np.array([0.0, 0.0, 100.0]), 1.0)
record("q2_visible/unseen_action", expect_policy(pi, (3,), "kl_improvement"))
expect_close(pi, [0.5, 0.5, 0.0], "an action pi_beta never takes gets probability 0, however large its Q")
pi = kl_improvement(np.array([0.5, 0.5]), np.array([1000.0, 0.0]), 1e-3)
record("q2_visible/tiny_lambda", expect_policy(pi, (2,), "kl_improvement"))
expect_close(pi, [1.0, 0.0], "Q / lambda = 1e6: the best action gets everything (subtract the row's max "
             "log-weight before exp, or it overflows to inf / inf = nan)")
pi = kl_improvement(np.array([0.2, 0.8]), np.array([5.0, 0.0]), np.inf)
record("q2_visible/infinite_lambda", expect_policy(pi, (2,), "kl_improvement"))
expect_close(pi, [0.2, 0.8], "lambda = inf is an infinite penalty: pi = pi_beta")
pi = kl_improvement(np.array([[0.5, 0.5], [0.9, 0.1]]), np.array([[0.0, np.log(3.0)], [0.0, 0.0]]), 1.0)
record("q2_visible/rows", expect_policy(pi, (2, 2), "kl_improvement"))
expect_close(pi, [[0.25, 0.75], [0.9, 0.1]], "a table is one state per row: normalise each row over its "
             "actions (the last axis)")
print("TODO 2: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q2_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 2 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q2_hidden"), []
_S, _A = 6, 7
_pb = _rng.dirichlet(np.full(_A, 0.8), _S)
_pb[_rng.random((_S, _A)) < 0.25] = 0.0
_pb[:, 0] += 0.05                                                    # every row keeps some support
_q = _rng.normal(0.0, 2.0, (_S, _A))
# Row 0: the best action is never logged, and it beats the rest by >= 1, so at lambda = 1e-3
# a shift by the max of Q / lambda (not of the log-weights) underflows every weight, whatever the seed.
_best0 = int(np.argmax(_q[0]))
_q[0, _best0] = np.delete(_q[0], _best0).max() + _rng.uniform(1.0, 2.0)
_pb[0, _best0] = 0.0
_pb = _pb / _pb.sum(1, keepdims=True)
for _lam in (1e-3, 0.05, 0.5, 2.0, 50.0, np.inf):
    _out = expect_policy(kl_improvement(_pb.copy(), _q.copy(), _lam), (_S, _A), "kl_improvement")
    record(f"q2_hidden/lam{_lam:g}", _out, rtol=1e-6, atol=1e-9,
           hint=f"kl_improvement differs from the reference at lambda = {_lam:g} on a random table: "
                "pi proportional to pi_beta * exp(Q / lambda) per row, computed with the row's max "
                "log-weight subtracted, normalised over the actions")
    _cases.append((_lam, _out))
_row = expect_policy(kl_improvement(_pb[3].copy(), _q[3].copy(), 0.7), (_A,), "kl_improvement")
record("q2_hidden/one_row", _row, rtol=1e-6, atol=1e-9, hint="kl_improvement on a single (A,) row differs")
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_tilt(pb, q, lam):
    out = np.zeros_like(pb)
    for s in range(pb.shape[0]):
        used = pb[s] > 0
        z = np.log(pb[s, used]) + (q[s, used] / lam if np.isfinite(lam) else 0.0)
        z = np.exp(z - z.max())
        out[s, used] = z / z.sum()
    return out

for _lam, _out in _cases:
    expect_close(_out, _ref_tilt(_pb, _q, _lam), f"kl_improvement differs from the reference at lambda = {_lam:g}",
                 rtol=1e-6, atol=1e-9)
expect_close(_row, _ref_tilt(_pb[3:4], _q[3:4], 0.7)[0], "kl_improvement differs on a single row", atol=1e-9)
### END HIDDEN TESTS

# %% [markdown]
# ## 4. From the penalty $\lambda$ to the leash $\epsilon$
#
# The lecture states the constraint as a leash, $\mathrm{KL}(\pi\,\|\,\pi_\beta) \le \epsilon$,
# not as a penalty. The two are the same family: for the policy $\pi_\lambda$ of TODO 2,
# $\mathrm{KL}(\pi_\lambda\,\|\,\pi_\beta)$ **falls** as $\lambda$ grows (from the greedy
# in-support policy's divergence at $\lambda \to 0$ down to 0 at $\lambda \to \infty$),
# while its expected value $\mathbb E_{\pi_\lambda}[Q]$ rises as $\lambda$ shrinks. So the
# best policy inside the ball of radius $\epsilon$ is $\pi_{\lambda^*}$ with $\lambda^*$
# the **smallest** $\lambda$ whose policy still satisfies the bound.
#
# $\lambda^*$ has no closed form, but a monotone function is what bisection is for. Search
# on $\log\lambda$ (the useful values span decades) between `lam_lo` and `lam_hi`, keeping
# the invariant "the low end breaks the bound, the high end keeps it", and return the end
# that **keeps** it, so the answer never violates the leash. Two cases need no search:
# - even `lam_lo` keeps the bound (a loose leash): return `lam_lo`;
# - even `lam_hi` breaks it (e.g. $\epsilon = 0$): only $\pi_\beta$ itself is close
#   enough; return `np.inf` (TODO 2 gives $\pi_\beta$ for it).
#
# The lecture's constraint holds in **every** state, $D(\pi(\cdot|s), \pi_\beta(\cdot|s)) \le \epsilon$,
# so each state gets its own $\lambda$: one row at a time.
#
# ### TODO 3 — `lambda_for_epsilon`
# Write `lambda_for_epsilon(pi_beta, q, epsilon, ...)` for one state, with **your**
# `kl_improvement` and `kl_divergence` (in the order $\mathrm{KL}(\pi\,\|\,\pi_\beta)$).
# - Bisect on $\log\lambda$ until the bracket is narrower than `tol` (in $\log\lambda$).
# - Return the end that keeps the bound: the answer must never give a policy with KL $> \epsilon$.

# %% nbgrader={"grade": false, "grade_id": "q3_lambda_for_epsilon", "locked": false, "schema_version": 3, "solution": true, "task": false}
def lambda_for_epsilon(pi_beta, q, epsilon, lam_lo=1e-3, lam_hi=1e3, tol=1e-6):
    """The smallest lambda in [lam_lo, lam_hi] whose KL-improved policy is within the leash.

    pi_beta, q: (A,) float, one state's behavior policy and Q values
    epsilon:    float >= 0, the leash: KL(pi || pi_beta) <= epsilon
    lam_lo, lam_hi: floats, 0 < lam_lo < lam_hi, the search range
    tol:        float, the bisection stops when log(hi) - log(lo) < tol
    returns:    float lambda with KL(kl_improvement(pi_beta, q, lambda) || pi_beta) <= epsilon,
                at most exp(tol) times the smallest such lambda; lam_lo if lam_lo already
                keeps the bound; np.inf if even lam_hi breaks it (only pi_beta is close enough)
    """
    ### BEGIN SOLUTION
    def kl_at(log_lam):
        return float(kl_divergence(kl_improvement(pi_beta, q, np.exp(log_lam)), pi_beta))

    lo, hi = np.log(lam_lo), np.log(lam_hi)
    if kl_at(hi) > epsilon:
        return np.inf                               # only lambda = inf (pi = pi_beta) is close enough
    if kl_at(lo) <= epsilon:
        return float(lam_lo)                        # a loose leash: the sharpest allowed policy fits
    while hi - lo >= tol:                           # invariant: KL(lo) > epsilon >= KL(hi)
        mid = 0.5 * (lo + hi)
        if kl_at(mid) <= epsilon:
            hi = mid
        else:
            lo = mid
    return float(np.exp(hi))                        # the end that keeps the bound
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q3_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 3: pi_beta = (0.5, 0.5), Q = (0, 1). At lambda = 1 the policy is
# (1 - s, s) with s = 1 / (1 + e^-1), and its KL from pi_beta is s log 2s + (1 - s) log 2(1 - s).
_pb2, _q2 = np.array([0.5, 0.5]), np.array([0.0, 1.0])
_s = 1.0 / (1.0 + np.exp(-1.0))
eps_at_1 = _s * np.log(2 * _s) + (1 - _s) * np.log(2 * (1 - _s))
lam = expect_lambda(lambda_for_epsilon(_pb2, _q2, eps_at_1), "lambda_for_epsilon")
record("q3_visible/lambda_1", lam, rtol=1e-4)
expect_close(lam, 1.0, f"with epsilon = {eps_at_1:.4f}, the KL of the lambda = 1 policy, the answer is "
             "lambda = 1: bisect on log(lambda), a larger lambda gives a smaller KL", rtol=1e-4)
_kl = float(kl_divergence(kl_improvement(_pb2, _q2, lam), _pb2))
record("q3_visible/within_leash", bool(_kl <= eps_at_1))
assert _kl <= eps_at_1, (f"the returned lambda gives KL {_kl:.9f} > epsilon {eps_at_1:.9f}: return the end of "
                         "the bracket that keeps the bound (the larger lambda), not the midpoint or the low end")
lam_small = expect_lambda(lambda_for_epsilon(_pb2, _q2, 0.01), "lambda_for_epsilon")
record("q3_visible/tighter", bool(lam_small > lam))
assert lam_small > lam, "a tighter leash (epsilon = 0.01) needs a larger lambda (a heavier penalty)"
lam = expect_lambda(lambda_for_epsilon(_pb2, _q2, 0.0), "lambda_for_epsilon")
record("q3_visible/epsilon_0", bool(np.isinf(lam)))
assert np.isinf(lam), (f"epsilon = 0: even lam_hi gives a positive KL, so return np.inf (pi = pi_beta); "
                       f"got {lam:g}")
lam = expect_lambda(lambda_for_epsilon(_pb2, _q2, 5.0), "lambda_for_epsilon")
record("q3_visible/loose", lam)
expect_close(lam, 1e-3, "epsilon = 5 is more than any policy over 2 actions can use (at most log 2): "
             "return lam_lo")
print("TODO 3: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q3_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 3 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases, _runs = grading_rng("q3_hidden"), [], []
for _k, (_A, _eps, _kw) in enumerate([(6, 0.3, {}), (6, 1e-3, {}), (9, 1.0, {}), (5, 0.05, {}),
                                      (7, 0.0, {}), (4, 20.0, {}), (8, 0.6, {"lam_lo": 1e-2, "lam_hi": 10.0}),
                                      (6, 0.2, {"tol": 1e-9}), (6, 1e-4, {"lam_lo": 0.5, "lam_hi": 5.0})]):
    _pb = _rng.dirichlet(np.full(_A, 0.8))
    _pb[_rng.integers(_A)] = 0.0                                     # one action never logged
    _pb = _pb / _pb.sum()
    _q = _rng.normal(0.0, 1.5, _A)
    _runs.append((_pb, _q, _eps, _kw))


# TODO 3 on its own: while lambda_for_epsilon runs, the KL and the improvement step it calls are
# the grader's (and so is the KL the leash is checked with below), so a mistake in TODO 1 or 2
# costs their checks, not this one (the student's are put back after).
def _graders_kl(p, q):
    p, q = np.asarray(p, dtype=float), np.asarray(q, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sum(np.where(p > 0, p * np.log(p / q), 0.0), axis=-1)

def _graders_improvement(pi_beta, q, lam):
    pi_beta, q = np.asarray(pi_beta, dtype=float), np.asarray(q, dtype=float)
    with np.errstate(divide="ignore"):
        z = np.log(pi_beta) + q / lam
    w = np.exp(z - z.max(axis=-1, keepdims=True))
    return w / w.sum(axis=-1, keepdims=True)

_theirs = {_k: globals().get(_k) for _k in ("kl_divergence", "kl_improvement")}
kl_divergence, kl_improvement = _graders_kl, _graders_improvement
try:
    _lams = [lambda_for_epsilon(_pb.copy(), _q.copy(), _eps, **_kw) for _pb, _q, _eps, _kw in _runs]
finally:
    globals().update(_theirs)
_lams = [expect_lambda(_lam, "lambda_for_epsilon") for _lam in _lams]
_kls = [float(_graders_kl(_graders_improvement(_pb, _q, _lam), _pb)) for (_pb, _q, _, _), _lam in zip(_runs, _lams)]
del _graders_kl, _graders_improvement
for _k, ((_pb, _q, _eps, _kw), _lam, _kl) in enumerate(zip(_runs, _lams, _kls)):
    _hint = (f"lambda_for_epsilon differs from the reference (epsilon = {_eps:g}, search range and tol "
             f"{_kw or 'default'}), run with a correct kl_improvement and kl_divergence (so it is TODO 3's "
             "own code): the smallest lambda within the leash, bisected on log(lambda), the end "
             "that keeps the bound, lam_lo / np.inf at the two ends")
    record(f"q3_hidden/case{_k}", [bool(np.isinf(_lam)), 0.0 if np.isinf(_lam) else _lam], rtol=1e-4,
           hint=_hint)
    record(f"q3_hidden/case{_k}_within", bool(_kl <= _eps),
           hint=f"lambda_for_epsilon (epsilon = {_eps:g}) returned a lambda whose policy breaks the leash, "
                "measured with a correct kl_improvement and kl_divergence: return the end of the bracket "
                "that keeps KL(pi || pi_beta) <= epsilon")
    _cases.append((_pb, _q, _eps, _kw, _lam))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_kl_of(pb, q, lam):
    used = pb > 0
    z = np.log(pb[used]) + q[used] / lam
    p = np.exp(z - z.max())
    p = p / p.sum()
    kept = p > 0                                                     # underflowed weights: 0 log 0 = 0
    return float(np.sum(p[kept] * np.log(p[kept] / pb[used][kept])))

def _ref_lambda(pb, q, eps, lam_lo=1e-3, lam_hi=1e3, tol=1e-6):
    if _ref_kl_of(pb, q, lam_hi) > eps:
        return np.inf
    if _ref_kl_of(pb, q, lam_lo) <= eps:
        return lam_lo
    lo, hi = np.log(lam_lo), np.log(lam_hi)
    while hi - lo > 1e-9:
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if _ref_kl_of(pb, q, np.exp(mid)) <= eps else (mid, hi)
    return float(np.exp(hi))

for _pb, _q, _eps, _kw, _lam in _cases:
    _want = _ref_lambda(_pb, _q, _eps, **_kw)
    assert np.isinf(_lam) == np.isinf(_want), f"lambda_for_epsilon(epsilon = {_eps:g}): inf in the wrong case"
    if np.isfinite(_want):
        expect_close(_lam, _want, f"lambda_for_epsilon differs from the reference at epsilon = {_eps:g}", rtol=1e-4)
        assert _ref_kl_of(_pb, _q, _lam) <= _eps + 1e-12, "lambda_for_epsilon breaks the leash"
### END HIDDEN TESTS

# %% [markdown]
# The leashed policy of the whole table, one $\lambda$ per state with the same $\epsilon$
# (given, built on your two functions):

# %% nbgrader={"grade": false, "grade_id": "leash_policy", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the KL-leashed policy, per state.
def leash_policy(pi_beta, q, epsilon):
    """The best KL-improvement of pi_beta within KL(pi(.|s) || pi_beta(.|s)) <= epsilon in every state.

    pi_beta, q: (S, A); epsilon: float >= 0; returns (S, A), rows sum to 1.
    """
    lams = [lambda_for_epsilon(pi_beta[s], q[s], epsilon) for s in range(len(pi_beta))]
    return np.stack([kl_improvement(pi_beta[s], q[s], lam) for s, lam in enumerate(lams)])


# %% [markdown]
# ## 5. BCQ: filter the actions, then be greedy
#
# Batch-Constrained Q-learning (Fujimoto et al. 2018) constrains the policy differently:
# no divergence, a filter. In each state it only **considers** the actions the behavior
# policy takes often enough compared with its favourite,
#
# $$\mathcal A_\tau(s) = \Big\{ a : \frac{\pi_\beta(a|s)}{\max_{a'} \pi_\beta(a'|s)} \ge \tau \Big\},$$
#
# and acts greedily on $Q$ among them. The ratio makes the threshold relative: $\tau = 1$
# keeps only the most likely action(s), $\tau \to 0$ keeps everything $\pi_\beta$ ever
# does, and $\tau = 0$ keeps every action (no filter: plain greedy). An action exactly at the
# threshold is kept ($\ge$).
#
# ### TODO 4 — `bcq_filtered_greedy`
# Write `bcq_filtered_greedy(pi_beta, q, threshold)`: a deterministic policy table, one-hot
# on the best allowed action of each state.
# - The ratio uses **each state's own** $\max_{a'} \pi_\beta(a'|s)$, not the raw $\pi_\beta$
#   and not the max over the whole table.
# - Among the allowed actions, the largest $Q$ wins; ties go to the lowest action index
#   (`np.argmax`'s rule).

# %% nbgrader={"grade": false, "grade_id": "q4_bcq_filtered_greedy", "locked": false, "schema_version": 3, "solution": true, "task": false}
def bcq_filtered_greedy(pi_beta, q, threshold):
    """BCQ-style filtered greedy policy.

    pi_beta:   (S, A) float, the behavior policy per state
    q:         (S, A) float, the (learned) Q values
    threshold: float in [0, 1], an action is allowed at s iff
               pi_beta(a|s) / max_a' pi_beta(a'|s) >= threshold
    returns:   (S, A) float, one-hot rows: 1 at the allowed action with the largest q
               (the lowest index among ties)
    """
    ### BEGIN SOLUTION
    pi_beta, q = np.asarray(pi_beta, dtype=float), np.asarray(q, dtype=float)
    ratio = pi_beta / pi_beta.max(axis=-1, keepdims=True)          # (S, A), 1 at each state's mode
    allowed = ratio >= threshold                                    # (S, A), at the threshold: kept
    best = np.argmax(np.where(allowed, q, -np.inf), axis=-1)        # (S,)
    return np.eye(q.shape[-1])[best]                                # (S, A) one-hot
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q4_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 4.
_pb4 = np.array([[0.5, 0.25, 0.125, 0.125]])          # ratios to the max: 1, 0.5, 0.25, 0.25
_q4 = np.array([[0.0, 1.0, 2.0, 3.0]])
pi = bcq_filtered_greedy(_pb4, _q4, 0.5)
record("q4_visible/at_threshold", expect_policy(pi, (1, 4), "bcq_filtered_greedy"))
expect_close(pi, [[0, 1, 0, 0]], "threshold 0.5: action 1's ratio 0.25 / 0.5 is exactly 0.5, so it is allowed "
             "(>=) and its Q = 1 is the best allowed; actions 2 and 3 (ratio 0.25) are filtered out")
pi = bcq_filtered_greedy(np.array([[0.05, 0.04, 0.01, 0.9]]), np.array([[0.0, 1.0, 2.0, -1.0]]), 0.04)
record("q4_visible/ratio_not_raw", expect_policy(pi, (1, 4), "bcq_filtered_greedy"))
expect_close(pi, [[0, 1, 0, 0]], "ratios to the max 0.9 are 0.056, 0.044, 0.011, 1: with threshold 0.04 actions "
             "0, 1 and 3 are allowed and action 1 has the best Q. Compare the ratio, not the raw pi_beta")
pi = bcq_filtered_greedy(np.array([[0.1, 0.1, 0.8], [0.4, 0.3, 0.3]]), np.array([[3.0, 2.0, 1.0], [1.0, 2.0, 3.0]]), 0.6)
record("q4_visible/per_state", expect_policy(pi, (2, 3), "bcq_filtered_greedy"))
expect_close(pi, [[0, 0, 1], [0, 0, 1]], "each state divides by its own max pi_beta: state 0 (max 0.8) allows "
             "only action 2, state 1 (max 0.4) allows all three (ratios 1, 0.75, 0.75) and action 2 has the best Q")
pi = bcq_filtered_greedy(_pb4, _q4, 0.0)
record("q4_visible/no_filter", expect_policy(pi, (1, 4), "bcq_filtered_greedy"))
expect_close(pi, [[0, 0, 0, 1]], "threshold 0 allows every action: plain greedy")
pi = bcq_filtered_greedy(_pb4, _q4, 1.0)
record("q4_visible/mode_only", expect_policy(pi, (1, 4), "bcq_filtered_greedy"))
expect_close(pi, [[1, 0, 0, 0]], "threshold 1 allows only the most likely action")
print("TODO 4: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q4_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 4 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q4_hidden"), []
# Exact ratios (1, 1/2, 1/4, 1/8: dyadic probabilities) so thresholds can sit exactly on them,
# and one state whose max differs from the others'.
_pb = np.stack([_rng.permutation(np.array([16, 16, 8, 8, 4, 4, 4, 2, 2]) / 64.0) for _ in range(6)])
_pb[5] = _rng.permutation(np.array([8, 8, 8, 8, 8, 8, 8, 4, 4]) / 64.0)
_q = _rng.normal(0.0, 1.0, _pb.shape)
for _t in (1.0, 0.5, 0.25, 0.125, 0.3, 0.0):
    _out = expect_policy(bcq_filtered_greedy(_pb.copy(), _q.copy(), _t), _pb.shape, "bcq_filtered_greedy")
    record(f"q4_hidden/exact{_t:g}", _out,
           hint=f"bcq_filtered_greedy differs from the reference at threshold {_t:g} (some ratios sit exactly "
                "on it): allow a iff pi_beta(a|s) / max_a' pi_beta(a'|s) >= threshold, each state with its "
                "own max, then the allowed action with the largest Q")
    _cases.append((_pb, _q, _t, _out))
# Ties on Q among allowed actions (Q in {0, 1}, and a first state where every Q is equal):
# the stated rule, the lowest index among ties, is checked at every seed.
_qt = _rng.integers(0, 2, _pb.shape).astype(float)
_qt[0] = 1.0
for _t in (0.0, 0.25, 0.5):
    _out = expect_policy(bcq_filtered_greedy(_pb.copy(), _qt.copy(), _t), _pb.shape, "bcq_filtered_greedy")
    record(f"q4_hidden/ties{_t:g}", _out,
           hint=f"bcq_filtered_greedy differs from the reference where allowed actions tie on Q (threshold "
                f"{_t:g}): ties go to the lowest action index, as np.argmax picks")
    _cases.append((_pb, _qt, _t, _out))
_pb2 = _rng.dirichlet(np.full(7, 0.5), 8)
_pb2[_rng.random(_pb2.shape) < 0.2] = 0.0
_pb2[:, 3] += 0.01
_pb2 = _pb2 / _pb2.sum(1, keepdims=True)
_q2 = _rng.normal(0.0, 1.0, _pb2.shape)
for _t in (float(_rng.uniform(0.05, 0.3)), float(_rng.uniform(0.3, 0.9)), 0.02):
    _out = expect_policy(bcq_filtered_greedy(_pb2.copy(), _q2.copy(), _t), _pb2.shape, "bcq_filtered_greedy")
    record(f"q4_hidden/random{len(_cases)}", _out,
           hint="bcq_filtered_greedy differs from the reference on a random table: the ratio to each "
                "state's own max pi_beta, kept at the threshold (>=), greedy on Q among the kept actions")
    _cases.append((_pb2, _q2, _t, _out))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
for _pb, _q, _t, _out in _cases:
    _want = np.zeros_like(_q)
    for _s in range(_q.shape[0]):
        _ok = [a for a in range(_q.shape[1]) if _pb[_s, a] >= _t * _pb[_s].max()]
        _want[_s, max(_ok, key=lambda a: (_q[_s, a], -a))] = 1.0
    expect_close(_out, _want, f"bcq_filtered_greedy differs from the reference at threshold {_t:g}")
### END HIDDEN TESTS

# %% [markdown]
# BCQ on the chapter's problem, across thresholds (given): the Q estimate's promise, the
# true return and the OOD mass of the filtered greedy policy.

# %% nbgrader={"grade": false, "grade_id": "bcq_sweep", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: BCQ's threshold, swept, with your bcq_filtered_greedy.
BCQ_THRESHOLDS = [1.0, 0.5, 0.3, 0.1, 0.03, 0.01, 1e-3, 1e-4, 0.0]
bcq_true = None   # filled by your bcq_filtered_greedy below
bcq_rows = []
for t in BCQ_THRESHOLDS:
    pi = bcq_filtered_greedy(pi_beta, q_hat, t)
    bcq_rows.append((t, constraints.policy_return(pi, q_hat), constraints.policy_return(pi, q_true),
                     constraints.ood_mass(pi, pi_beta)))
bcq_true = np.array([row[2] for row in bcq_rows])
print(f"threshold  promised   true   OOD mass      (imitation {imitation_return:.2f})")
for t, promised, true, ood in bcq_rows:
    print(f"{t:9g}  {promised:8.2f} {true:6.2f}   {ood:6.0%}")

# %% [markdown]
# At $\tau = 1$ BCQ only takes each state's favourite action; lower thresholds admit the
# better actions at the edge of the hump, which the log tried often enough for $\hat Q$ to be
# right; a small enough threshold finally admits the glitches, and there BCQ is the greedy
# policy again. The filter is all or nothing per action: BCQ never weighs how rare an action
# is, only whether it passes.
#
# ## 6. The leash table, measured
#
# The lecture's table:
#
# | $\epsilon$ (leash) | Behavior | Failure mode |
# |---|---|---|
# | Too tight | Clings to the data | No improvement — just imitation, no stitching |
# | Just right | Improves within support | (the sweet spot, hard to find) |
# | Too loose | Leaves support | OOD actions leak in → overestimation returns |
#
# Measure it: sweep $\epsilon$ from 0 to a leash long enough for any policy, build the
# leashed policy with your functions, and score each by what the Q estimate promises and
# by its **true** return, which only a toy lets us compute (given).

# %% nbgrader={"grade": false, "grade_id": "leash_sweep", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the epsilon sweep, with your lambda_for_epsilon, kl_improvement and kl_divergence.
EPSILONS = np.array([0.0, 0.01, 0.03, 0.1, 0.2, 0.4, 0.7, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 10.0])
leash_true = leash_promised = leash_ood = leash_kl = None   # filled by your functions below
leash_policies = [leash_policy(pi_beta, q_hat, e) for e in EPSILONS]
leash_true = np.array([constraints.policy_return(p, q_true) for p in leash_policies])
leash_promised = np.array([constraints.policy_return(p, q_hat) for p in leash_policies])
leash_ood = np.array([constraints.ood_mass(p, pi_beta) for p in leash_policies])
leash_kl = np.array([np.mean(kl_divergence(p, pi_beta)) for p in leash_policies])
best = int(np.argmax(leash_true))
greedy_true = constraints.policy_return(greedy, q_true)

print(f"imitation {imitation_return:.2f}; greedy on the learned Q {greedy_true:.2f}")
print("epsilon  mean KL  OOD mass  promised   true   behavior")
for k, e in enumerate(EPSILONS):
    label = constraints.regime(leash_true[k], imitation_return, leash_true[best], leash_ood[k], k == best)
    print(f"{e:7g}  {leash_kl[k]:7.3f}  {leash_ood[k]:7.1%}  {leash_promised[k]:8.2f} {leash_true[k]:6.2f}   {label}")
lams = [lambda_for_epsilon(pi_beta[s], q_hat[s], EPSILONS[best]) for s in range(n_states)]
print(f"at the sweet spot (epsilon = {EPSILONS[best]:g}) each state has its own lambda: "
      + ", ".join(f"{lam:.3f}" for lam in lams))
fig, ax = plt.subplots(figsize=(6.5, 3.6), layout="constrained")
constraints.plot_leash(ax, EPSILONS, leash_true, leash_promised, leash_ood, imitation_return, greedy_true)
ax.set_title("The leash: too tight is imitation, too loose leaks OOD actions")
plt.show()

# %% nbgrader={"grade": true, "grade_id": "q5_leash_table", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Visible checks: the leash table, measured with your functions.
for _name in ("leash_true", "leash_promised", "leash_ood", "leash_kl"):
    expect_array(globals()[_name], (EPSILONS.size,), _name)
    record(f"q5_leash_table/{_name}", globals()[_name], rtol=1e-4, atol=1e-6,
           hint=f"{_name} of the epsilon sweep differs from the reference")
assert np.all(leash_kl <= EPSILONS + 1e-9), "every leashed policy must keep its mean KL within its epsilon"
assert abs(leash_true[0] - imitation_return) < 1e-9, (
    "epsilon = 0 should be exactly imitation (lambda = inf gives pi_beta itself)")
assert 0 < best < EPSILONS.size - 1, (
    f"the best true return should sit strictly inside the sweep, got epsilon = {EPSILONS[best]:g}")
assert leash_true[best] > imitation_return + 0.3, "the sweet spot should clearly beat imitation"
assert leash_true[1] - imitation_return < 0.25 * (leash_true[best] - imitation_return), (
    "a very tight leash (epsilon = 0.01) should stay close to imitation")
assert np.all(np.diff(leash_ood) > 0), "the OOD mass should grow with every loosening of the leash"
assert np.all(np.diff(leash_promised) >= -1e-9), "the Q estimate's promise should never fall as the leash loosens"
assert leash_true[-1] < imitation_return, "a leash long enough for anything should do worse than imitation"
print("The leash table: visible checks passed; hidden checks run when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
_ref_true = []
for _e in EPSILONS:
    _pi = np.stack([_ref_tilt(pi_beta[_s:_s + 1], q_hat[_s:_s + 1], _ref_lambda(pi_beta[_s], q_hat[_s], _e))[0]
                    for _s in range(n_states)])
    _ref_true.append(np.mean(np.sum(_pi * q_true, axis=1)))
expect_close(leash_true, _ref_true, "the epsilon sweep's true returns differ from the reference", rtol=1e-4, atol=1e-6)
### END HIDDEN TESTS

# %% [markdown]
# Read the table top to bottom. At $\epsilon = 0$ the policy **is** $\pi_\beta$: imitation,
# no improvement. Loosening the leash first spends the KL budget on the better actions at
# the edge of the hump, which the log tried often enough for $\hat Q$ to be right there: the
# true return climbs. Past the sweet spot the budget is large enough to buy mass on the
# glitch actions, whose $\hat Q$ is a fantasy: the OOD mass rises and the true return falls,
# all the way down to the greedy policy's collapse. The Q estimate's promise, meanwhile,
# rises **monotonically**: the model cannot tell you where to stop, which is why the leash
# is hard to set. And one $\epsilon$ for every state is crude: each state ends up with its
# own $\lambda$, but not with its own leash (section 9 measures what that costs).
#
# ## 7. The demo: an epsilon slider
#
# Slide the leash. Left: one state's behavior policy $\pi_\beta$ (teal bars), the leashed
# policy $\pi$ (warm bars), the learned $\hat Q$ (warm line) and the true $Q$ (dashed), with
# the out-of-support actions shaded grey. Right: the leash curve over all states, with the
# slider's position marked. Every position is computed once, with your functions, when the
# demo starts.

# %% nbgrader={"grade": false, "grade_id": "demo", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the interactive demo (a static figure is shown where widgets cannot run).
constraints.leash_demo(problem, q_hat, leash_policy, kl_divergence)

# %% [markdown]
# ## 8. The leash in the value target: a multi-step problem
#
# Everything so far was one step: the policy picks an action and the episode ends, so the
# leash only decides what the policy **does**. With more steps it also decides what the value
# model **learns**. Recall the offline TD target of chapter 2, for a logged transition
# $(s, a, r, s', d)$ ($d = 1$ where the episode ends at $s'$):
#
# $$y = r + \gamma\,(1 - d)\,\max_{a'} Q(s', a') .$$
#
# The max ranges over every action at the **next** state $s'$, including the ones the log never
# took there: the leak. The lecture's fix is a leash in the target too: the improved policy
# may only use the actions the data supports, and so may the max that stands for it,
#
# $$y = r + \gamma\,(1 - d)\,\max_{a' \in \mathcal A(s')} Q(s', a'), \qquad
# \mathcal A(s') = \{a' : a' \text{ is inside the leash at } s'\} ,$$
#
# which is BCQ's target (its filter of TODO 4, in the backup). No OOD action enters the
# target, so its over-optimistic value is never bootstrapped in.
#
# The problem: a corridor of 8 cells, the robot moves $-2, -1, 0, +1, +2$ cells per step
# and the dock at the right end (the last cell) pays 1 and ends the episode; every other step
# pays a little, $\gamma = 0.9$, so no value can exceed $r_{\max}/(1 - \gamma) = 10$. In
# most cells the logger tried every move (**broad** support); in 3 **narrow** cells it only
# ever waited or stepped on, and for a reason: every other move there is a hazard. The Q model
# is fitted Q-iteration on the log, tabular on the logged pairs, and for a pair the log never
# holds it extrapolates from the state's own logged values, optimistically (30% above the best
# of them, plus 0.5): the learned-Q picture of sections 1-6, now inside the loop.

# %% nbgrader={"grade": false, "grade_id": "mdp_world", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the corridor, its log and which (cell, move) pairs it holds (the numbers follow the term).
mdp = constraints.make_mdp()
mdp_log = constraints.sample_mdp_log(mdp)
in_data = np.zeros_like(mdp["logged"])
in_data[mdp_log["observations"], mdp_log["actions"]] = True      # (S, A) bool: the log holds (s, a)
print(f"{len(mdp_log['rewards'])} logged transitions; moves {constraints.MOVES.tolist()}; "
      f"narrow cells {np.flatnonzero(mdp['narrow']).tolist()}; the dock is cell {constraints.GOAL}")
for s in range(constraints.MDP_STATES - 1):
    kind = "narrow" if mdp["narrow"][s] else "broad "
    print(f"  cell {s} ({kind}): logged moves " + " ".join(
        f"{m:+d}" if in_data[s, a] else "  ." for a, m in enumerate(constraints.MOVES)))

# %% [markdown]
# ### TODO 5 — `constrained_target`
# Write `constrained_target(batch, q, allowed, gamma)`: the backup target of every transition
# of a batch, where only the actions `allowed` may stand for the next step.
# - Decide whose actions the max may range over: read the equation above, and which state of
#   the transition it bootstraps from.
# - A transition that ends the episode bootstraps from nothing.
# - With every action allowed it must be the naive target of chapter 2 (the cell after the
#   checks uses it that way).

# %% nbgrader={"grade": false, "grade_id": "q8_constrained_target", "locked": false, "schema_version": 3, "solution": true, "task": false}
def constrained_target(batch, q, allowed, gamma):
    """The TD target of every transition of ``batch``, bootstrapping only from allowed actions.

    batch:   dict of D4RL-style arrays, N transitions: "observations" (N,) int states s,
             "actions" (N,) int, "rewards" (N,) float, "next_observations" (N,) int states s',
             "terminals" (N,) bool (True where the episode ends on reaching s')
    q:       (S, A) float, the current Q table
    allowed: (S, A) bool, allowed[s, a] True iff action a may enter a target as the next
             step taken from state s (every row holds at least one True)
    gamma:   float in [0, 1), the discount
    returns: (N,) float, one target per transition: its reward plus the discounted value of
             the best allowed continuation, or the reward alone where the episode ends
    """
    ### BEGIN SOLUTION
    q, allowed = np.asarray(q, dtype=float), np.asarray(allowed, dtype=bool)
    s_next = np.asarray(batch["next_observations"])
    best_next = np.where(allowed[s_next], q[s_next], -np.inf).max(axis=1)      # (N,) over A(s') only
    done = np.asarray(batch["terminals"], dtype=bool)
    return np.asarray(batch["rewards"], dtype=float) + gamma * np.where(done, 0.0, best_next)
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q8_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 5: 3 states, 3 actions. Q(1, .) = (9, 5, 7) is the lecture's example:
# only action 1 is in the data at state 1.
_q8 = np.array([[0.0, 1.0, 2.0], [9.0, 5.0, 7.0], [-1.0, -3.0, -2.0]])
_allowed8 = np.array([[True, True, True], [False, True, False], [True, False, False]])
_batch8 = {"observations": np.array([0, 2, 1]), "actions": np.array([0, 1, 2]),
           "rewards": np.array([0.0, 1.0, 0.5]), "next_observations": np.array([1, 1, 2]),
           "terminals": np.array([False, False, False])}
y = constrained_target(_batch8, _q8, _allowed8, 0.95)
record("q8_visible/lecture", expect_array(y, (3,), "constrained_target"))
expect_close(y[0], 0.95 * 5.0, "transition 0 goes to state 1, where only action 1 (Q = 5) is allowed: "
             "0 + 0.95 * 5 = 4.75 (the lecture's honest target; 8.55 means the max ranged over every action)")
expect_close(y[1], 1.0 + 0.95 * 5.0, "transition 1 starts at state 2 but lands in state 1: the allowed actions "
             "are those of the next state s' (1 + 0.95 * 5 = 5.75)")
expect_close(y[2], 0.5 + 0.95 * -1.0, "transition 2 lands in state 2, where only action 0 is allowed and its Q is "
             "-1: 0.5 - 0.95 = -0.45 (a disallowed action must lose the max even when every Q is negative)")
y = constrained_target(_batch8, _q8, np.ones((3, 3), bool), 0.95)
record("q8_visible/naive", expect_array(y, (3,), "constrained_target"))
expect_close(y, [0.95 * 9.0, 1.0 + 0.95 * 9.0, 0.5 + 0.95 * -1.0],
             "with every action allowed it is the naive target r + gamma max_a' Q(s', a') (8.55 at state 1)")
_batch8_end = {**_batch8, "terminals": np.array([True, False, False])}
y = constrained_target(_batch8_end, _q8, _allowed8, 0.95)
record("q8_visible/terminal", expect_array(y, (3,), "constrained_target"))
expect_close(y, [0.0, 1.0 + 0.95 * 5.0, 0.5 - 0.95], "an episode that ends at s' bootstraps from nothing: "
             "its target is its reward alone")
print("TODO 5: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q8_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 5 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q8_hidden"), []
for _S, _A, _N in [(6, 5, 40), (9, 4, 60), (4, 7, 25)]:
    _q = _rng.normal(0.0, 2.0, (_S, _A))
    _q[1] = -np.abs(_q[1]) - 0.5                                     # a state where every Q is negative
    _allowed = _rng.random((_S, _A)) < 0.4
    _allowed[np.arange(_S), _rng.integers(_A, size=_S)] = True       # at least one allowed per row
    _allowed[0] = True                                               # a state with every action allowed
    _allowed[1] = False
    _allowed[1, int(np.argmin(_q[1]))] = True                        # only its worst action allowed
    _s = _rng.integers(_S, size=_N)
    _s2 = _rng.integers(_S, size=_N)
    _s2[:4] = 1
    _s[:4] = 0                                                       # leave state 0, land in state 1
    _batch = {"observations": _s, "actions": _rng.integers(_A, size=_N), "rewards": _rng.normal(0.0, 1.0, _N),
              "next_observations": _s2, "terminals": _rng.random(_N) < 0.2}
    _batch["terminals"][4] = True
    _gamma = float(_rng.uniform(0.5, 0.99))
    _copy = {k: v.copy() for k, v in _batch.items()}
    _out = expect_array(constrained_target(_copy, _q.copy(), _allowed.copy(), _gamma), (_N,), "constrained_target")
    assert all(np.array_equal(_copy[k], _batch[k]) for k in _batch), "constrained_target must not modify the batch"
    # float32 precision is enough for what TODO 5 teaches (which actions the max may use): a Q table
    # cast to float32 is off by up to ~3e-7 from the float64 reference (measured over 300 seeds)
    record(f"q8_hidden/case{len(_cases)}", _out, rtol=1e-6, atol=1e-6,
           hint="constrained_target differs from the reference on a random batch (with negative Q values, "
                "terminals and states whose allowed actions differ): the max over the actions allowed at each "
                "transition's next state, discounted, added to its reward, nothing bootstrapped at a terminal")
    _cases.append((_batch, _q, _allowed, _gamma, _out))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
for _batch, _q, _allowed, _gamma, _out in _cases:
    _want = []
    for _k in range(len(_batch["rewards"])):
        _row = _batch["next_observations"][_k]
        _best = max(_q[_row, a] for a in range(_q.shape[1]) if _allowed[_row, a])
        _want.append(_batch["rewards"][_k] + (0.0 if _batch["terminals"][_k] else _gamma * _best))
    expect_close(_out, _want, "constrained_target differs from the reference", rtol=1e-6, atol=1e-6)
### END HIDDEN TESTS

# %% [markdown]
# Now run fitted Q-iteration twice on the same log with your target (given): **naive**, with
# every action allowed, and **constrained**, with only the logged pairs allowed ($\mathcal A(s)$
# = the actions the log took at $s$; at the dock the target never looks, so anything goes
# there). Each printed row is one iteration: the largest Q value on a logged pair, and the
# value the model promises from cell 0.

# %% nbgrader={"grade": true, "grade_id": "q9_spiral", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Given and checked: the two backups, iteration by iteration, with your constrained_target.
everything = np.ones_like(in_data)
in_support = in_data.copy()
in_support[constraints.GOAL] = True                              # the dock's row is never bootstrapped
naive_q = constraints.run_fqi(mdp_log, constrained_target, everything)      # (iterations + 1, S, A)
constrained_q = constraints.run_fqi(mdp_log, constrained_target, in_support)
naive_curve = np.where(in_data, naive_q, -np.inf).max(axis=(1, 2))           # largest logged-pair value
constrained_curve = np.where(in_data, constrained_q, -np.inf).max(axis=(1, 2))
v_bound = 1.0 / (1.0 - constraints.MDP_GAMMA)                    # r_max / (1 - gamma), r_max = 1
print(f"iteration   naive max Q   constrained max Q     (no true value exceeds {v_bound:g})")
for k in [1, 2, 3, 5, 10, 15, 20, 25, 30, 35, 40]:
    print(f"{k:9d}  {naive_curve[k]:12.2f}  {constrained_curve[k]:12.2f}")
naive_policy = np.argmax(naive_q[-1], axis=1)                    # greedy on every action
constrained_policy = np.argmax(np.where(in_support, constrained_q[-1], -np.inf), axis=1)
naive_true = constraints.mdp_true_values(mdp, naive_policy)[0]
constrained_true = constraints.mdp_true_values(mdp, constrained_policy)[0]
print(f"from cell 0: naive promises {naive_q[-1][0].max():.2f}, its greedy policy earns {naive_true:.2f}; "
      f"constrained promises {constrained_q[-1][0, constrained_policy[0]]:.2f} and earns {constrained_true:.2f}")
# rtol 1e-5: a constrained_target computed in float32 drifts by up to ~1.5e-6 (relative) over the
# 40 iterations of the growing naive curve (measured over 31 terms)
record("q9_spiral/curves", [naive_curve, constrained_curve], rtol=1e-5, atol=1e-9,
       hint="the naive or the constrained backup's values differ from the reference: check constrained_target")
assert naive_curve[-1] > v_bound and np.all(np.diff(naive_curve[2:]) > 0), (
    "the naive backup should spiral: above r_max / (1 - gamma) at the end and growing at every iteration")
assert np.all(constrained_curve <= v_bound), (
    "the constrained backup should stay under r_max / (1 - gamma): does your target use only allowed actions?")
print("The two backups: visible checks passed; hidden checks run when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_fqi(allowed):
    _S, _A = mdp["logged"].shape
    _cnt = np.zeros((_S, _A))
    np.add.at(_cnt, (mdp_log["observations"], mdp_log["actions"]), 1.0)
    _q = constraints.extrapolate(np.zeros((_S, _A)), _cnt > 0)
    _curve = [np.max(_q[_cnt > 0])]
    for _ in range(constraints.FQI_ITERS):
        _v = np.array([max(_q[s, a] for a in range(_A) if allowed[s, a]) for s in range(_S)])
        _y = mdp_log["rewards"] + constraints.MDP_GAMMA * np.where(mdp_log["terminals"], 0.0,
                                                                   _v[mdp_log["next_observations"]])
        _sum = np.zeros((_S, _A))
        np.add.at(_sum, (mdp_log["observations"], mdp_log["actions"]), _y)
        _q = constraints.extrapolate(np.where(_cnt > 0, _sum / np.maximum(_cnt, 1.0), 0.0), _cnt > 0)
        _curve.append(np.max(_q[_cnt > 0]))
    return np.array(_curve)

expect_close(naive_curve, _ref_fqi(everything), "the naive backup's values differ from the reference", rtol=1e-5)
expect_close(constrained_curve, _ref_fqi(in_support), "the constrained backup's values differ from the reference",
             rtol=1e-5)
### END HIDDEN TESTS

# %% [markdown]
# The naive backup is the death spiral of chapter 2, in a table this time: in a narrow cell the
# max picks a move the log never made, whose guessed value is 30% above the best logged one; that
# guess is bootstrapped into the cell's own waiting move and the move into it, the next guess is
# 30% above **that**, and with $\gamma \cdot 1.3 > 1$ each iteration multiplies the error: the
# values pass the bound $r_{\max}/(1-\gamma)$ within ten iterations and never stop growing
# (read the column). Its greedy policy takes a hazard and earns less than nothing. The
# constrained backup is the same loop with one decision changed, which actions may stand for the
# next step, and it converges under the bound, to a promise its policy keeps (compare the last
# line's two numbers). The leak is sealed at the source: the target never reads a value the data
# could not correct.
#
# ## 9. One leash for every state is crude
#
# The lecture's warning: "in well-covered states you could safely roam, while in thinly-covered
# states even a small step is OOD". Measure it on a second bandit with two kinds of state.
# In the **broad** states (0, 2, 4) the logger spread its actions over the whole axis and acted
# 3000 times; the best action is far from its favourite, rarely taken, but logged often enough
# that $\hat Q$ is right there. In the **narrow** states (1, 3, 5) it kept to a tight hump
# and acted only 40 times: a step off the hump is an action logged a handful of times or never, where $\hat Q$
# leans on the approximator's optimism, and past the hump the true value falls off a cliff.
#
# A rule stated before any result: let the leash follow the data. A state logged $n(s)$ times
# holds about $n(s)\,\pi_\beta(a|s)$ examples of action $a$, so the more often a state was
# logged, the rarer the actions its log has tried often enough to trust, and the longer its leash
# may be. The rule: $\epsilon(s) = \log\big(n(s)/m\big)$ (0 if negative), with $m = 20$ (why
# this form, and what $m$ counts, is left for after Question 2). It needs only the counts, not the
# true values. The given cell compares it with every
# global $\epsilon$ of the sweep, each state's own best $\epsilon$ (which only a toy can know),
# and imitation, all with your `leash_policy`.

# %% nbgrader={"grade": false, "grade_id": "mixed_sweep", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: one epsilon for every state, or one per state, with your leash_policy.
mixed = constraints.make_mixed_problem()
mixed_log = constraints.sample_mixed_log(mixed)
mixed_q, mixed_counts = constraints.fit_q(mixed, mixed_log)
mixed_pb, mixed_true_q = mixed["pi_beta"], mixed["q_true"]
M_COUNT = 20
per_state_true = np.array([np.sum(leash_policy(mixed_pb, mixed_q, e) * mixed_true_q, axis=1)
                           for e in EPSILONS])                                 # (E, S) true value per state
global_true = per_state_true.mean(axis=1)                                       # (E,) mean over states
best_global = int(np.argmax(global_true))
best_eps_per_state = EPSILONS[np.argmax(per_state_true, axis=0)]                # (S,)
rule_eps = np.maximum(0.0, np.log(mixed["n"] / M_COUNT))                        # (S,) stated before the results
rule_policy = np.concatenate([leash_policy(mixed_pb[s:s + 1], mixed_q[s:s + 1], rule_eps[s])
                              for s in range(len(mixed_pb))])
rule_true = constraints.policy_return(rule_policy, mixed_true_q)
mixed_imitation = constraints.policy_return(mixed_pb, mixed_true_q)
print("state  kind    logged  best epsilon  rule epsilon")
for s in range(len(mixed_pb)):
    print(f"{s:5d}  {'broad ' if mixed['broad'][s] else 'narrow'}  {mixed['n'][s]:6d}  "
          f"{best_eps_per_state[s]:12g}  {rule_eps[s]:12.2f}")
print(f"imitation:                                  true return {mixed_imitation:.3f}")
print(f"the best global epsilon ({EPSILONS[best_global]:g}, chosen on the true values): true return "
      f"{global_true[best_global]:.3f}")
print(f"the per-state rule epsilon(s) = log(n(s) / {M_COUNT}):      true return {rule_true:.3f}")
print(f"each state's own best epsilon (an oracle):  true return {per_state_true.max(axis=0).mean():.3f}")

# %% [markdown]
# Read the table. The broad states' best leash is long, the narrow states' short (compare the two
# kinds in the "best epsilon" column): no single $\epsilon$ is right for both. The best global
# $\epsilon$ is a compromise, too short to reach the good rare actions of the broad states and,
# in most narrow states, already long enough to leak into the thin actions, and that is with the
# compromise chosen on the true values, which no offline method has. The rule that matches the
# leash to the local data, computed from the counts alone, earns more than the best global
# $\epsilon$ (the last lines), close to the per-state oracle. Matching the leash to the data
# density is what the next two families do more gracefully: CQL pushes down exactly where the
# data is thin, IQL never leaves the logged actions.

# %% [markdown]
# ## 10. Check your understanding
#
# **Question 1.** How does a policy-constraint method (BCQ, BRAC) prevent the OOD
# overestimation death spiral? Set `answer_constraint` to the letter of your answer.

# %% nbgrader={"grade": false, "grade_id": "q6_options", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the options (their order changes from term to term).
Q_CONSTRAINT = Choices("ch04-q6", {
    "restrict": "It keeps the improved policy near the behavior policy, so the policy (and with it the "
                "action the target bootstraps from) only uses actions the data supports: no OOD "
                "action's over-optimistic value is ever backed up.",
    "penalise": "It lowers the learned Q-values of the actions the log never took, so that the max "
                "avoids them on its own.",
    "expectile": "It never evaluates Q at an action outside the data: it fits an upper expectile of "
                 "the logged values instead of taking a max.",
    "collect": "It collects a few new interactions for the actions the policy wants, until they are "
               "in the data and can be checked.",
})
Q_CONSTRAINT.show()

# %% nbgrader={"grade": false, "grade_id": "q6_answer", "locked": false, "schema_version": 3, "solution": true, "task": false}
answer_constraint = None   # a letter, e.g. "A"
### BEGIN SOLUTION
answer_constraint = Q_CONSTRAINT.letter("restrict")
### END SOLUTION

# %% nbgrader={"grade": true, "grade_id": "q6_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
record("q6", expect_choice(answer_constraint, Q_CONSTRAINT.letters, "answer_constraint"),
       hint="not quite: which step of the death spiral does a policy constraint forbid, and how?")
print("Question 1: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert answer_constraint == Q_CONSTRAINT.letter("restrict"), (
    "not quite: a policy constraint forbids step 1 of the spiral, the max picking an OOD action")
### END HIDDEN TESTS

# %% [markdown]
# **Question 2.** In state 0 the greedy policy on the learned Q puts all its mass on one
# action. How long a leash would that policy need: what is
# $\mathrm{KL}(\pi_{\text{greedy}}(\cdot|0)\,\|\,\pi_\beta(\cdot|0))$ for this lab's problem? Set
# `answer_greedy_kl` to a float (compute it with your functions, or by hand from the
# numbers printed in section 1 and `pi_beta`).

# %% nbgrader={"grade": false, "grade_id": "q7_answer", "locked": false, "schema_version": 3, "solution": true, "task": false}
answer_greedy_kl = None   # a float
### BEGIN SOLUTION
answer_greedy_kl = float(kl_divergence(greedy[0], pi_beta[0]))
### END SOLUTION

# %% nbgrader={"grade": true, "grade_id": "q7_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
record("q7", expect_float(answer_greedy_kl, "answer_greedy_kl"), rtol=1e-6,
       hint="not quite: a one-hot policy keeps a single term of the KL sum")
print("Question 2: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
expect_close(answer_greedy_kl, -np.log(pi_beta[0, np.argmax(q_hat[0])]),
             "answer_greedy_kl: the one-hot policy's KL is -log pi_beta(a*|0)", rtol=1e-6)
### END HIDDEN TESTS

# %% [markdown]
# ## What to remember
# - A policy constraint changes the improvement step, not the value model:
#   $\max_\pi \mathbb E_\pi[Q]$ subject to $\mathrm{KL}(\pi\,\|\,\pi_\beta) \le \epsilon$ in every state.
#   Its solution is $\pi \propto \pi_\beta\, e^{Q/\lambda}$: actions $\pi_\beta$ never takes get
#   nothing, whatever $Q$ claims.
# - $\lambda$ and $\epsilon$ are two names for one knob: the KL falls as $\lambda$ grows, so the
#   leash's $\lambda$ is found by bisection, and the answer must keep the bound.
# - A deterministic choice of action $a$ costs $\mathrm{KL} = -\log\pi_\beta(a|s)$: a rare
#   action needs a long leash, which is why a short leash keeps the glitches out, and a long
#   one lets them back in.
# - BCQ filters instead: greedy among the actions with
#   $\pi_\beta(a|s) / \max_{a'}\pi_\beta(a'|s) \ge \tau$.
# - With more than one step the leash belongs in the value target too:
#   $y = r + \gamma (1 - d) \max_{a' \in \mathcal A(s')} Q(s', a')$, the max over the actions
#   allowed at the **next** state. The naive max bootstraps the approximator's guesses and
#   spirals past $r_{\max}/(1-\gamma)$; the constrained one stays under it.
# - One global $\epsilon$ is crude: broad, well-logged states want a long leash, thin ones a
#   short one, and a leash set from the local counts beats the best single $\epsilon$. Section
#   9's rule is Question 2's fact at work: committing to $a$ costs $-\log\pi_\beta(a|s)$ and the
#   log holds about $n(s)\,\pi_\beta(a|s)$ examples of it, so $\epsilon(s) = \log\big(n(s)/m\big)$
#   lets the policy commit to exactly the actions logged about $m$ times or more.
# - Too tight is imitation; too loose lets the OOD actions, and their overestimated values,
#   back in; the sweet spot is in between, and the Q estimate cannot find it for you. The
#   value model itself stays as over-optimistic off-support as ever: the next chapter
#   attacks it directly.

# %% [markdown]
# ## Before you submit
# Save the notebook (Ctrl+S), then press **Check my notebook**: it runs the saved file from
# the top in a fresh kernel, as grading will, and lists every graded cell by its heading.
# Hidden checks run only when your notebook is graded, so a clean report is not full marks.

# %% nbgrader={"grade": false, "grade_id": "self_check", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the course's own check of your saved notebook (the report of `python -m labkit.validate`).
from labkit.validate import self_check
self_check("ch04_policy_constraints.ipynb")
