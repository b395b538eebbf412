# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Chapter 5 — Fix 2: Conservatism. CQL pushes down OOD values
#
# *Offline Reinforcement Learning, lecture 17 — code lab 5.*
#
# Policy constraints (Chapter 4) attack step 1 of the death spiral: do not let the
# policy pick OOD actions. Conservatism attacks the value model itself: make sure it
# never over-estimates an action the log does not contain. If the unseen actions are
# valued low, the max avoids them on its own. This is the idea behind **Conservative
# Q-Learning** (CQL; Kumar, Zhou, Tucker, Levine, NeurIPS 2020). In this lab you write
# its regulariser and its loss in torch (autograd computes the gradients), clamp the
# lecture's three-action state with them, and run CQL on a small gridworld log against
# naive fitted Q-iteration and behaviour cloning.
#
# **You will**
# 1. write the CQL(H) regulariser $\alpha\,(\log\sum_a e^{Q(s,a)} - Q(s,a_{\text{data}}))$ for
#    a batch, and read what its gradient does to each action;
# 2. write the full CQL loss: the Bellman regression to a fixed target plus the regulariser;
# 3. take gradient steps on it at the lecture's state $s'$ ($Q = 9, 5, 7$) and watch the
#    **CQL clamp**: both OOD values end below the in-data value and the backed-up target
#    is $0.95 \times 5 = 4.75$ instead of the naive $8.55$;
# 4. run tabular CQL on a gridworld log: pessimistic on unseen actions, a better greedy
#    policy than naive FQI, and an $\alpha$ sweep from the naive failure ($\alpha = 0$) to
#    imitation (very large $\alpha$).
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
import torch

from labkit import cql
from labkit.checks import expect_array, expect_choice, expect_close, expect_float, grading_rng, record
from labkit.cql import expect_scalar_tensor
from labkit.term import Choices, term_rng

torch.set_num_threads(1)   # the tensors here are tiny: one thread is fastest (and fair on a shared machine)

# %% [markdown]
# ## 1. Which value models do not hurt?
#
# The lecture frames CQL as a question: which value models do not hurt? Answer: ones that
# are pessimistic about actions they have not seen. CQL adds one term to the standard
# Bellman regression:
#
# $$L_{\text{CQL}}(\theta) = \alpha\Big(\mathbb E_{s\sim\mathcal D,\,a\sim\mu}\big[Q_\theta(s,a)\big]
#   - \mathbb E_{(s,a)\sim\mathcal D}\big[Q_\theta(s,a)\big]\Big) + L_{\text{Bellman}}(\theta).$$
#
# The first expectation pushes **down** the values of actions drawn from a broad
# distribution $\mu$; the second pulls **up** the values of the actions actually in the
# data. The coefficient $\alpha$ sets the strength.
#
# **Which $\mu$?** The lecture's recipe: (1) find the high-value unseen actions, the ones
# the current model over-values, (2) push their values down. CQL(H) makes step (1) exact
# by letting $\mu$ be the adversary: the distribution that maximises
# $\mathbb E_{a\sim\mu}[Q(s,a)]$ plus its entropy $\mathcal H(\mu)$. That maximiser is the
# softmax $\mu(a|s) \propto e^{Q(s,a)}$, and the maximum it reaches is the **log-sum-exp**
# $\log\sum_a e^{Q(s,a)}$, a soft maximum of $Q(s,\cdot)$. So for a batch of $B$ logged
# pairs $(s_i, a_i)$ the regulariser is
#
# $$R(Q) = \alpha \cdot \frac1B\sum_{i=1}^{B}\Big(\log\sum_a e^{Q(s_i,a)} - Q(s_i,a_i)\Big).$$
#
# It is never negative ($\log\sum_a e^{Q(s,a)} \ge \max_a Q(s,a) \ge Q(s,a_i)$). Its gradient
# says exactly what it does to each action:
#
# $$\frac{\partial R}{\partial Q(s_i,a)} = \frac{\alpha}{B}\Big(\underbrace{\mathrm{softmax}_a Q(s_i,\cdot)}_{\text{push down}}
#   - \underbrace{\mathbb 1[a = a_i]}_{\text{pull up}}\Big).$$
#
# Every action is pushed down in proportion to its softmax weight, so the **most
# over-valued** action is pushed hardest, and the logged action is pulled up. You will not
# write that gradient: write $R$ in torch and autograd finds it.
#
# Computing $\log\sum_a e^{Q}$ literally overflows as soon as a value passes about 710
# (float64) or 88 (float32); `torch.logsumexp` subtracts the max first and never does.

# %% [markdown]
# ### TODO 1 — the CQL(H) regulariser
# Write `cql_penalty` for a batch: `q_values[i]` holds $Q(s_i, \cdot)$ for every action and
# `actions[i]` is the logged action $a_i$.
# - The soft max is over **actions** (dim 1); the data term is only the logged action's value
#   (`q_values.gather(1, ...)` or index with `torch.arange(B)`).
# - Average over the batch, multiply by `alpha` once, and stay in torch (no `.item()`, numpy
#   or `.detach()`), so the result can be differentiated.

# %% nbgrader={"grade": false, "grade_id": "q1_cql_penalty", "locked": false, "schema_version": 3, "solution": true, "task": false}
def cql_penalty(q_values, actions, alpha):
    """The CQL(H) regulariser for a batch.

    q_values: (B, A) float tensor, Q(s_i, a) for every action a
    actions:  (B,) int64 tensor, the logged action a_i of each row
    alpha:    float >= 0, the strength
    returns:  scalar (0-dim) tensor, alpha * mean_i (logsumexp_a Q(s_i, a) - Q(s_i, a_i)),
              differentiable with respect to q_values
    """
    ### BEGIN SOLUTION
    soft_max = torch.logsumexp(q_values, dim=1)                          # (B,) pushes every action down
    data_value = q_values.gather(1, actions.long().view(-1, 1)).squeeze(1)   # (B,) pulls the logged one up
    return alpha * (soft_max - data_value).mean()
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q1_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 1.
# Two equal values, the first logged: log(e^0 + e^0) - 0 = log 2.
out = cql_penalty(torch.zeros(1, 2, dtype=torch.float64, requires_grad=True), torch.tensor([0]), 1.0)
value = expect_scalar_tensor(out, "cql_penalty")
record("q1_visible/two_equal", value)
expect_close(value, np.log(2.0), "cql_penalty of Q = (0, 0) with a0 logged should be log 2 = 0.6931: "
             "log-sum-exp over the actions minus the logged action's value")
# The lecture's s' (Q = 9, 5, 7, a1 logged): log(e^9 + e^5 + e^7) - 5 = 4.1429; alpha scales it.
q = torch.tensor([[9.0, 5.0, 7.0]], dtype=torch.float64)
for _alpha in (1.0, 2.0):
    value = expect_scalar_tensor(cql_penalty(q.clone().requires_grad_(), torch.tensor([1]), _alpha), "cql_penalty")
    record(f"q1_visible/lecture_alpha{_alpha:g}", value)
    expect_close(value, _alpha * (np.log(np.exp(9) + np.exp(5) + np.exp(7)) - 5.0),
                 f"cql_penalty at the lecture's s' with alpha = {_alpha:g} should be {_alpha:g} x 4.1429 "
                 "(alpha multiplies the whole term, once)", atol=1e-5)
# A batch of two rows: the mean of 4.1429 (a1 logged) and 0.1429 (a0 logged).
value = expect_scalar_tensor(cql_penalty(torch.cat([q, q]).requires_grad_(), torch.tensor([1, 0]), 1.0), "cql_penalty")
record("q1_visible/batch", value)
expect_close(value, 2.1429316, "a batch's penalty is the mean over its rows (each row minus its own "
             "logged action), not the sum", atol=1e-5)
# Its gradient at Q = (1, 1, 1) with a0 logged: softmax (1/3 each) minus 1 for a0.
q = torch.ones(1, 3, dtype=torch.float64, requires_grad=True)
out = cql_penalty(q, torch.tensor([0]), 1.0)
expect_scalar_tensor(out, "cql_penalty")
out.backward()
record("q1_visible/gradient", q.grad.numpy())
expect_close(q.grad.numpy(), [[-2 / 3, 1 / 3, 1 / 3]], "the gradient at Q = (1, 1, 1), a0 logged, should "
             "be softmax - onehot = (-2/3, 1/3, 1/3): every action pushed down by its softmax weight, "
             "the logged one pulled up by 1")
print("TODO 1: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q1_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 1 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q1_hidden"), []
_inputs = []
for _B, _A, _loc, _scale in [(1, 3, 0.0, 3.0), (9, 4, 1.0, 2.0), (32, 6, -2.0, 5.0), (12, 5, 800.0, 3.0)]:
    _q = _rng.normal(_loc, _scale, size=(_B, _A))           # the last batch: values near 800
    _a = _rng.integers(0, _A, size=_B)
    _a[0] = int(np.argmax(_q[0]))                           # a row whose logged action is its max
    _a[-1] = int(np.argmin(_q[-1]))                         # and one whose logged action is its min
    _inputs.append((_q, _a, float(_rng.uniform(0.2, 3.0)), torch.float64))
_q = _rng.normal(0.0, 2.0, size=(8, 3))
_inputs.append((_q, _rng.integers(0, 3, size=8), float(_rng.uniform(0.2, 3.0)), torch.float32))
for _q, _a, _alpha, _dtype in _inputs:
    _qt = torch.tensor(_q, dtype=_dtype, requires_grad=True)
    _out = cql_penalty(_qt, torch.tensor(_a), _alpha)
    _value = expect_scalar_tensor(_out, "cql_penalty")
    _out.backward()
    assert _qt.grad is not None, "cql_penalty's result does not depend on q_values"
    _grad = _qt.grad.double().numpy()
    assert np.array_equal(_qt.detach().double().numpy(), _q.astype(np.float32 if _dtype == torch.float32 else float)), (
        "cql_penalty must not modify q_values in place")
    _tol = dict(rtol=1e-5, atol=1e-6) if _dtype == torch.float32 else dict(rtol=1e-9, atol=1e-9)
    _hint = ("cql_penalty differs from the reference on a random batch: log-sum-exp over the actions (stable "
             "for large values), minus the logged action's value only, averaged over the batch, times alpha once")
    record(f"q1_hidden/value{len(_cases)}", _value, **_tol, hint=_hint)
    record(f"q1_hidden/grad{len(_cases)}", _grad, **_tol,
           hint="the gradient of cql_penalty differs from the reference: build the result from torch "
                "operations on q_values, with nothing detached")
    _cases.append((_q, _a, _alpha, _value, _grad, _tol))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_penalty(q, a, alpha):
    m = q.max(axis=1, keepdims=True)
    w = np.exp(q - m)
    lse = m[:, 0] + np.log(w.sum(axis=1))
    rows = np.arange(len(a))
    value = alpha * np.mean(lse - q[rows, a])
    grad = w / w.sum(axis=1, keepdims=True)
    grad[rows, a] -= 1.0
    return value, alpha * grad / len(a)

for _q, _a, _alpha, _value, _grad, _tol in _cases:
    _want_value, _want_grad = _ref_penalty(_q, _a, _alpha)
    expect_close(_value, _want_value, "cql_penalty differs from the reference on a random batch", **_tol)
    expect_close(_grad, _want_grad, "the gradient of cql_penalty differs from the reference", **_tol)
### END HIDDEN TESTS

# %% [markdown]
# ## 2. The full loss: Bellman regression plus the regulariser
#
# The Bellman term is the regression of Chapter 2: each logged pair's value
# $Q(s_i, a_i)$ is fitted to its TD target $y_i = r_i + \gamma \max_{a'} Q_{\hat\theta}(s'_i, a')$,
#
# $$L_{\text{Bellman}} = \frac1B\sum_{i=1}^B \big(Q(s_i, a_i) - y_i\big)^2 ,
#   \qquad L_{\text{CQL}} = L_{\text{Bellman}} + R(Q).$$
#
# The target is a **label**, computed from a frozen copy of the model ($\hat\theta$), not
# something to train: no gradient may flow into it. If it did, every step would also move
# $Q(s', \cdot)$ to make the target agree with the prediction, a different algorithm (a
# residual gradient) that is not fitted Q-iteration. In torch, `.detach()` the target.
#
# ### TODO 2 — the CQL loss
# Write `cql_loss`: the mean squared error between the **logged** actions' values and the
# (detached) targets, plus your `cql_penalty`.
# - Only $Q(s_i, a_i)$ is regressed: the actions the log never took have no target.
# - A plain mean of squares (no factor 1/2).

# %% nbgrader={"grade": false, "grade_id": "q2_cql_loss", "locked": false, "schema_version": 3, "solution": true, "task": false}
def cql_loss(q_values, actions, targets, alpha):
    """The CQL loss of a batch: Bellman regression plus the CQL(H) regulariser.

    q_values: (B, A) float tensor, Q(s_i, a) for every action
    actions:  (B,) int64 tensor, the logged actions
    targets:  (B,) float tensor, the TD targets y_i (treated as constants: no gradient flows into them)
    alpha:    float >= 0
    returns:  scalar tensor, mean_i (Q(s_i, a_i) - y_i)^2 + cql_penalty(q_values, actions, alpha)
    """
    ### BEGIN SOLUTION
    predicted = q_values.gather(1, actions.long().view(-1, 1)).squeeze(1)   # (B,) the logged pairs only
    bellman = ((predicted - targets.detach()) ** 2).mean()                 # the target is a label
    return bellman + cql_penalty(q_values, actions, alpha)
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q2_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 2 at the lecture's s' (Q = 9, 5, 7, a1 logged).
q = torch.tensor([[9.0, 5.0, 7.0]], dtype=torch.float64)
a1 = torch.tensor([1])
value = expect_scalar_tensor(cql_loss(q.clone().requires_grad_(), a1, torch.tensor([5.0], dtype=torch.float64), 0.0),
                             "cql_loss")
record("q2_visible/on_target", value)
expect_close(value, 0.0, "with alpha = 0 and the target equal to Q(s', a1) = 5 the loss should be 0: only "
             "the logged action is regressed (a0 and a2 have no target)")
value = expect_scalar_tensor(cql_loss(q.clone().requires_grad_(), a1, torch.tensor([3.0], dtype=torch.float64), 0.0),
                             "cql_loss")
record("q2_visible/off_target", value)
expect_close(value, 4.0, "target 3, Q(s', a1) = 5: the loss is (5 - 3)^2 = 4 (a plain mean of squares)")
value = expect_scalar_tensor(cql_loss(q.clone().requires_grad_(), a1, torch.tensor([3.0], dtype=torch.float64), 1.0),
                             "cql_loss")
record("q2_visible/with_penalty", value)
expect_close(value, 4.0 + 4.1429316, "with alpha = 1 add the penalty 4.1429", atol=1e-5)
# The naive target computed from the model itself: 0.95 max(9, 5, 7) = 8.55. It is a label:
# the gradient reaches Q(s', a1) (2 (5 - 8.55) = -7.1) and nothing else.
q = torch.tensor([[9.0, 5.0, 7.0]], dtype=torch.float64, requires_grad=True)
cql_loss(q, a1, 0.95 * q.max(dim=1).values, 0.0).backward()
record("q2_visible/detached", q.grad.numpy())
expect_close(q.grad.numpy(), [[0.0, -7.1, 0.0]], "the gradient should be 2 (5 - 8.55) = -7.1 on Q(s', a1) and 0 "
             "on a0: detach the target, no gradient may flow into it")
print("TODO 2: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q2_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 2 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _inputs, _cases = grading_rng("q2_hidden"), [], []
for _B, _A in [(1, 3), (10, 4), (40, 5)]:
    _q = _rng.normal(1.0, 2.0, size=(_B, _A))
    _a = _rng.integers(0, _A, size=_B)
    _r = _rng.normal(size=_B)
    _nxt = _rng.permutation(_B)                             # the next state of row i is row _nxt[i]
    _alpha = float(_rng.uniform(0.2, 3.0))
    _gamma = float(_rng.uniform(0.5, 0.99))
    _qt = torch.tensor(_q, requires_grad=True)
    _y = torch.tensor(_r) + _gamma * _qt[_nxt].max(dim=1).values   # a target built from the model itself
    _inputs.append((_q, _a, _alpha, _qt, _y))


# TODO 2 on its own: while cql_loss runs, the cql_penalty it calls is the grader's, so a
# mistake in TODO 1 costs TODO 1's checks, not this one (the student's is put back after).
def _graders_penalty(q_values, actions, alpha):
    data_value = q_values.gather(1, actions.long().view(-1, 1)).squeeze(1)
    return alpha * (torch.logsumexp(q_values, dim=1) - data_value).mean()

_theirs = {_k: globals().get(_k) for _k in ("cql_penalty",)}
cql_penalty = _graders_penalty
try:
    _outs = [cql_loss(_qt, torch.tensor(_a), _y, _alpha) for _q, _a, _alpha, _qt, _y in _inputs]
finally:
    globals().update(_theirs)
del _graders_penalty
for (_q, _a, _alpha, _qt, _y), _out in zip(_inputs, _outs):
    _value = expect_scalar_tensor(_out, "cql_loss")
    _out.backward()
    assert _qt.grad is not None, "cql_loss's result does not depend on q_values"
    _hint = ("cql_loss differs from the reference on a random batch, computed with a correct cql_penalty (so it "
             "is TODO 2's own code): the mean of (Q(s_i, a_i) - y_i)^2 over the logged actions only, plus "
             "cql_penalty with alpha applied once")
    record(f"q2_hidden/value{len(_cases)}", _value, rtol=1e-9, atol=1e-9, hint=_hint)
    record(f"q2_hidden/grad{len(_cases)}", _qt.grad.numpy(), rtol=1e-9, atol=1e-9,
           hint="the gradient of cql_loss differs from the reference (computed with a correct cql_penalty): "
                "the target is a label (detach it), the prediction and the penalty carry the gradient")
    _cases.append((_q, _a, _y.detach().numpy(), _alpha, _value, _qt.grad.numpy().copy()))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_loss(q, a, y, alpha):
    rows = np.arange(len(a))
    m = q.max(axis=1, keepdims=True)
    w = np.exp(q - m)
    value = np.mean((q[rows, a] - y) ** 2) + alpha * np.mean(m[:, 0] + np.log(w.sum(axis=1)) - q[rows, a])
    grad = alpha * w / w.sum(axis=1, keepdims=True)
    grad[rows, a] += 2.0 * (q[rows, a] - y) - alpha
    return value, grad / len(a)

for _q, _a, _y, _alpha, _value, _grad in _cases:
    _want_value, _want_grad = _ref_loss(_q, _a, _y, _alpha)
    expect_close(_value, _want_value, "cql_loss differs from the reference on a random batch", rtol=1e-9, atol=1e-9)
    expect_close(_grad, _want_grad, "the gradient of cql_loss differs from the reference (is the target "
                 "detached?)", rtol=1e-9, atol=1e-9)
### END HIDDEN TESTS

# %% [markdown]
# ## 3. The CQL clamp
#
# Back to the three actions at $s'$ from Chapter 2: the log only ever took $a_1$, whose
# true value is 5; the approximator extrapolates the others to fantasies,
# $Q(s',a_0) = 9$, $Q(s',a_1) = 5$, $Q(s',a_2) = 7$. With $\gamma = 0.95$ the naive backed-up
# target is $0.95 \times 9 = 8.55$, the honest one $0.95 \times 5 = 4.75$.
#
# Treat the three values as a table $Q(s', \cdot)$ and train it on the log, which holds one
# pair, $(s', a_1)$, with Bellman target $5$. With $\alpha = 0$ that is the naive loss
# $(Q(s',a_1) - 5)^2$: nothing in it touches $a_0$ or $a_2$, so the fantasies stay and the max
# keeps trusting $a_0$. With $\alpha > 0$ the regulariser pushes them down. Take plain
# gradient steps, $Q \leftarrow Q - \eta\,\nabla_Q L_{\text{CQL}}$, and see where the max lands.
#
# ### TODO 3 — gradient steps on the conservative loss
# Write `conservative_steps` for a whole table $Q$ (one row per state): at every step
# evaluate your `cql_loss` on the rows of the logged states, `Q[states]`, with the logged
# actions and the (fixed) targets, and take one plain gradient-descent step of size `lr`.
# Return the table before the first step and after every step.
# - A leaf tensor `q = torch.tensor(q_init, dtype=torch.float64, requires_grad=True)`;
#   `torch.autograd.grad(loss, q)` gives this step's gradient. Step to a fresh leaf,
#   `(q - lr * grad).detach().requires_grad_()`, or update `q` in place inside
#   `torch.no_grad()`. (With `loss.backward()`, zero `q.grad` every step: it accumulates.
#   `torch.optim.SGD` also works, but its first use imports for seconds.)
# - Store **copies** (`q.detach().clone()`): `q.detach().numpy()` shares memory with `q`.
# - Do not modify `q_init`.

# %% nbgrader={"grade": false, "grade_id": "q3_conservative_steps", "locked": false, "schema_version": 3, "solution": true, "task": false}
def conservative_steps(q_init, states, actions, targets, alpha, lr, n_steps):
    """Plain gradient descent on cql_loss for a table of Q-values.

    q_init:  (S, A) float numpy array, the table before training (not modified)
    states:  (B,) int numpy array, the state (row of the table) of each logged transition
    actions: (B,) int numpy array, the logged actions
    targets: (B,) float numpy array, their TD targets (held fixed)
    alpha:   float >= 0; lr: float > 0, the step size; n_steps: int >= 0
    returns: (n_steps + 1, S, A) float numpy array: the table before the first step and
             after every step of Q <- Q - lr * grad_Q cql_loss(Q[states], actions, targets, alpha)
    """
    ### BEGIN SOLUTION
    q = torch.tensor(np.asarray(q_init, dtype=float), requires_grad=True)    # (S, A) the parameter
    rows = torch.as_tensor(np.asarray(states), dtype=torch.long)             # (B,)
    acts = torch.as_tensor(np.asarray(actions), dtype=torch.long)            # (B,)
    labels = torch.as_tensor(np.asarray(targets, dtype=float))               # (B,) fixed during the fit
    path = [q.detach().clone()]
    for _ in range(n_steps):
        loss = cql_loss(q[rows], acts, labels, alpha)
        (grad,) = torch.autograd.grad(loss, q)         # this step's gradient only (nothing accumulates)
        q = (q - lr * grad).detach().requires_grad_()   # plain gradient descent, a fresh leaf
        path.append(q.detach().clone())                # a copy, not a view of the parameter
    return torch.stack(path).numpy()
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q3_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 3.
# alpha = 0: only the logged a1 moves, halfway to its target 5 each step (lr 0.25, gradient
# 2 (Q - 5)): 3 -> 4 -> 4.5. The unlogged 9 and 7 never move: the naive loss cannot see them.
path = conservative_steps(np.array([[9.0, 3.0, 7.0]]), np.array([0]), np.array([1]), np.array([5.0]),
                          alpha=0.0, lr=0.25, n_steps=2)
record("q3_visible/naive", path)
expect_array(path, (3, 1, 3), "conservative_steps")
expect_close(path[:, 0, :], [[9, 3, 7], [9, 4, 7], [9, 4.5, 7]],
             "with alpha = 0, lr = 0.25 the path should be (9, 3, 7), (9, 4, 7), (9, 4.5, 7): the table "
             "before the first step, then after each step (store copies, not views of the parameter)")
# alpha = 1, one step of lr 0.1 from the lecture's s': each value moves by -0.1 x its gradient
# (softmax(9, 5, 7) = 0.8668, 0.0159, 0.1173; a1 also gets 2 (5 - 5) - 1).
path = conservative_steps(np.array([[9.0, 5.0, 7.0]]), np.array([0]), np.array([1]), np.array([5.0]),
                          alpha=1.0, lr=0.1, n_steps=1)
record("q3_visible/one_step", path)
expect_close(path[1, 0], [8.913319, 5.098410, 6.988271], "one step with alpha = 1, lr = 0.1 should give "
             "(8.9133, 5.0984, 6.9883): a0 pushed down hardest, a1 pulled up", atol=1e-5)
# Two states, only state 0 logged: state 1's row has no loss at all and stays put.
_q0 = np.array([[1.0, 2.0], [3.0, 4.0]])
path = conservative_steps(_q0, np.array([0, 0]), np.array([0, 1]), np.array([1.0, 1.0]), 0.5, 0.1, 3)
record("q3_visible/two_states", path)
expect_array(path, (4, 2, 2), "conservative_steps")
expect_close(path[:, 1], np.tile([3.0, 4.0], (4, 1)), "a state that is never logged gets no gradient: its row "
             "should not change")
assert np.array_equal(_q0, [[1.0, 2.0], [3.0, 4.0]]), "conservative_steps must not modify q_init"
print("TODO 3: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q3_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 3 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _inputs, _cases = grading_rng("q3_hidden"), [], []
for _S, _A, _B, _n in [(1, 3, 1, 7), (4, 3, 12, 5), (6, 4, 30, 25)]:
    _q0 = _rng.normal(1.0, 2.0, size=(_S, _A))
    _states = _rng.integers(0, max(_S - 1, 1), size=_B)     # the last state is never logged (if S > 1)
    _acts = _rng.integers(0, _A, size=_B)
    _y = _rng.normal(1.0, 1.0, size=_B)
    _alpha, _lr = float(_rng.uniform(0.2, 2.0)), float(_rng.uniform(0.05, 0.4))
    _inputs.append((_q0, _states, _acts, _y, _alpha, _lr, _n, _q0.copy()))


# TODO 3 on its own: while conservative_steps runs, the cql_loss and cql_penalty it calls are
# the grader's, so a mistake in TODO 1 or 2 costs their checks, not this one (the student's
# are put back after).
def _graders_penalty(q_values, actions, alpha):
    data_value = q_values.gather(1, actions.long().view(-1, 1)).squeeze(1)
    return alpha * (torch.logsumexp(q_values, dim=1) - data_value).mean()

def _graders_loss(q_values, actions, targets, alpha):
    data_value = q_values.gather(1, actions.long().view(-1, 1)).squeeze(1)
    bellman = ((data_value - targets.detach()) ** 2).mean()
    return bellman + alpha * (torch.logsumexp(q_values, dim=1) - data_value).mean()

_theirs = {_k: globals().get(_k) for _k in ("cql_penalty", "cql_loss")}
cql_penalty, cql_loss = _graders_penalty, _graders_loss
try:
    _paths = [conservative_steps(_q0, _states.copy(), _acts.copy(), _y.copy(), _alpha, _lr, _n)
              for _q0, _states, _acts, _y, _alpha, _lr, _n, _before in _inputs]
finally:
    globals().update(_theirs)
del _graders_penalty, _graders_loss
for (_q0, _states, _acts, _y, _alpha, _lr, _n, _before), _path in zip(_inputs, _paths):
    _S, _A = _q0.shape
    expect_array(_path, (_n + 1, _S, _A), "conservative_steps")
    assert np.array_equal(_q0, _before), "conservative_steps must not modify q_init"
    record(f"q3_hidden/path{len(_cases)}", _path, rtol=1e-5, atol=1e-6,
           hint="conservative_steps differs from the reference on a random table, computed with a correct "
                "cql_loss (so it is TODO 3's own code): start from q_init, one plain gradient step of size lr "
                "per step on cql_loss(Q[states], ...), gradients zeroed every step, a copy of the table "
                "stored before the first step and after each step")
    _cases.append((_q0, _states, _acts, _y, _alpha, _lr, _n, _path))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_steps(q0, states, acts, y, alpha, lr, n):
    q, out = q0.copy(), [q0.copy()]
    B = len(acts)
    for _ in range(n):
        rows = q[states]                                                   # (B, A)
        w = np.exp(rows - rows.max(axis=1, keepdims=True))
        g_rows = alpha * w / w.sum(axis=1, keepdims=True)
        g_rows[np.arange(B), acts] += 2.0 * (rows[np.arange(B), acts] - y) - alpha
        g = np.zeros_like(q)
        np.add.at(g, states, g_rows / B)
        q = q - lr * g
        out.append(q.copy())
    return np.stack(out)

for _q0, _states, _acts, _y, _alpha, _lr, _n, _path in _cases:
    expect_close(_path, _ref_steps(_q0, _states, _acts, _y, _alpha, _lr, _n),
                 "conservative_steps differs from the reference on a random table", rtol=1e-5, atol=1e-6)
### END HIDDEN TESTS

# %% [markdown]
# Now the clamp itself (given): the lecture's $s'$, its one logged pair $(s', a_1)$ with
# target 5, $\alpha = 1$, 1000 steps of size 0.2. The same steps with $\alpha = 0$ are the
# naive loss, for comparison.

# %% nbgrader={"grade": false, "grade_id": "clamp_run", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the CQL clamp at the lecture's s', with your conservative_steps.
CLAMP_ALPHA, CLAMP_LR, CLAMP_STEPS = 1.0, 0.2, 1000
clamp_path = naive_path = clamp_target = None   # filled by your conservative_steps below
_log = (cql.LECTURE_Q[None, :], np.array([0]), np.array([cql.IN_DATA]), np.array([cql.TRUE_VALUE]))
clamp_path = conservative_steps(*_log, CLAMP_ALPHA, CLAMP_LR, CLAMP_STEPS)[:, 0, :]     # (1001, 3)
naive_path = conservative_steps(*_log, 0.0, CLAMP_LR, CLAMP_STEPS)[:, 0, :]             # (1001, 3)
clamp_target = cql.LECTURE_GAMMA * clamp_path[-1].max()
first_on_data = int(np.argmax(clamp_path.argmax(axis=1) == cql.IN_DATA))   # the first step the max lands on a1

print(f"start:        Q(s', .) = {np.round(clamp_path[0], 3)}   target 0.95 x max = {0.95 * clamp_path[0].max():.4f}")
print(f"alpha = 0:    Q(s', .) = {np.round(naive_path[-1], 3)}   target {0.95 * naive_path[-1].max():.4f} (naive)")
print(f"alpha = {CLAMP_ALPHA:g}:    Q(s', .) = {np.round(clamp_path[-1], 3)}   target {clamp_target:.4f} "
      f"(honest 0.95 x 5 = {cql.HONEST_TARGET:.2f})")
print(f"the max first lands on a1 after {first_on_data} steps, at Q(s', .) = {np.round(clamp_path[first_on_data], 2)}; "
      f"a1 peaks at {clamp_path[:, 1].max():.3f}")
fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), layout="constrained")
cql.plot_clamp(axes[0], naive_path, title=r"$\alpha = 0$ (the naive loss): a0 and a2 never move")
cql.plot_clamp(axes[1], clamp_path, title=rf"$\alpha = {CLAMP_ALPHA:g}$: the CQL clamp")
plt.show()

# %% nbgrader={"grade": true, "grade_id": "q4_clamp", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Visible checks: the clamp, measured with your conservative_steps.
expect_array(clamp_path, (CLAMP_STEPS + 1, 3), "clamp_path")
expect_array(naive_path, (CLAMP_STEPS + 1, 3), "naive_path")
record("q4_clamp/path", clamp_path[::50], rtol=1e-5, atol=1e-6, hint="the clamp at the lecture's s' differs from the reference")
record("q4_clamp/naive", naive_path[-1], rtol=1e-5, atol=1e-6, hint="the alpha = 0 run at s' differs from the reference")
record("q4_clamp/target", float(clamp_target), rtol=1e-5, atol=1e-6, hint="the clamped target differs from the reference")
expect_close(naive_path[-1], [9.0, 5.0, 7.0], "with alpha = 0 the OOD values should never move and a1 should stay at "
             "its target 5: the naive loss only sees the logged pair")
_final = clamp_path[-1]
assert _final[0] < _final[1] and _final[2] < _final[1], (
    f"after the clamp both OOD values should be below the in-data value; got Q(s', .) = {np.round(_final, 3)}")
assert abs(clamp_target - 4.75) < 1e-2, (
    f"the backed-up target 0.95 x max Q should be 0.95 x 5 = 4.75 (to 1e-2); got {clamp_target:.4f}")
print("The clamp: visible checks passed; hidden checks run when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_clamp(alpha, lr, n):
    """Gradient descent at s' in closed form: grad = 2 (Q(a1) - 5) e_1 + alpha (softmax(Q) - e_1)."""
    q, out, e1 = cql.LECTURE_Q.copy(), [cql.LECTURE_Q.copy()], np.eye(3)[cql.IN_DATA]
    for _ in range(n):
        w = np.exp(q - q.max())
        q = q - lr * (alpha * (w / w.sum() - e1) + 2.0 * (q[cql.IN_DATA] - cql.TRUE_VALUE) * e1)
        out.append(q.copy())
    return np.array(out)

_want = _ref_clamp(CLAMP_ALPHA, CLAMP_LR, CLAMP_STEPS)
expect_close(clamp_path, _want, "the clamp at the lecture's s' differs from the reference", rtol=1e-5, atol=1e-6)
expect_close(clamp_target, 0.95 * _want[-1].max(), "the clamped target differs from the reference", rtol=1e-6)
### END HIDDEN TESTS

# %% [markdown]
# Read the curves.
#
# - **$\alpha = 0$ is the death spiral's starting point.** The naive loss only contains the
#   logged pair, so $a_0$ and $a_2$ keep their fantasies forever and the target stays at
#   $8.55$: nothing in the data can ever correct them.
# - **The most over-valued action is pushed hardest.** Each step lowers $Q(s',a)$ by
#   $\eta\alpha\,\mathrm{softmax}_a Q(s',\cdot)$: at the start $a_0$ holds 87% of the softmax
#   weight, so it falls fastest, until it has caught up with $a_2$ and the two sink together.
# - **The in-data value is held up, then handed back to the truth.** Early on the penalty's
#   data term pulls $Q(s',a_1)$ *above* 5 (it wins the max after a few dozen steps, a little
#   above its true value); once the OOD values are far below, their softmax weight is
#   tiny, the pull fades and the Bellman term brings $a_1$ back to 5. The target settles at
#   $0.95 \times 5 = 4.75$: the max has become a truth-seeker.
# - **No floor.** The OOD values keep sinking, ever more slowly (like $-\log t$): CQL learns a
#   *lower bound* for the actions it has not seen, not their value. The lecture's numbers
#   after the penalty, $4.2$ and $4.6$, were an illustration of "pushed below the in-data
#   value"; the real gradient keeps going. That is the "can be over-conservative" entry of
#   the cheat sheet.
#
# ## 4. The demo: the conservative backup, with $\alpha$ adjustable
#
# The teal bar $a_1$ is in the data; the grey OOD bars $a_0, a_2$ start at the lecture's
# fantasies. Press **Conservative backup** (25 more gradient steps on the CQL loss) or drag
# the steps slider, and change $\alpha$: at $\alpha = 0$ nothing pushes the OOD bars down and
# the target stays at $8.55$; the larger $\alpha$, the faster the max settles on $a_1$ and the
# target on $4.75$, but also the higher $a_1$ is pulled above its true value on the way.
# What you see is your `conservative_steps` at $s'$ (run once for each $\alpha$ you pick, the
# first time you pick it).

# %% nbgrader={"grade": false, "grade_id": "demo", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the interactive demo, drawn from your conservative_steps (a static figure is shown where
# widgets cannot run).
cql.conservative_backup_demo(conservative_steps)

# %% [markdown]
# ## 5. CQL on a gridworld log
#
# The lecture notes a sharper danger in the full, multi-step case: an over-valued OOD
# action does not just mislead one decision, it poisons every backup that bootstraps
# through it. So run CQL where values bootstrap.
#
# **The world.** A $4 \times 6$ grid. Start S bottom-left, goal G bottom-right (+1, ends the
# episode), lava between them (−1, ends it), walls all around (bumping into one leaves
# you where you are); $\gamma = 0.9$. Actions up, right, down, left.
#
# **The log.** A cautious logger drove 40 episodes from S: up to the junction J above S,
# then usually (60%) the long way round over the top row, sometimes (40%) the shortcut
# along the lava. It never stepped left, never stepped down towards the lava, never
# bumped into a wall: at every cell most actions are **unseen**. The shortcut reaches G in
# 7 steps (return $0.9^6 = 0.53$, the optimum), the long way in 11 ($0.9^{10} = 0.35$).
#
# **The model.** A table $Q(s, a)$, started where an untrained network would be: arbitrary
# guesses, uniform on $[0, 2]$, numbers of the size of the rewards. A table cannot
# extrapolate, so these guesses stand in for a network's extrapolation: under the naive
# loss an unseen pair has no Bellman term and keeps its guess forever, exactly the
# uncorrected fantasy of Chapter 2.
#
# **Three learners.** *Naive FQI* (Chapter 2's algorithm, given: regress each logged pair
# on $r + \gamma\max_{a'}Q(s',a')$, max over all actions). *Behaviour cloning* (given: the most
# logged action in each cell). *CQL*: the same fitted Q-iteration, but every fit is a few
# gradient steps on **your** `cql_loss`, through your `conservative_steps`. Every learner is
# scored by the true discounted return its greedy policy earns from S, which we can compute
# because this is a toy. Five logs (and five tables of guesses) make the comparison less
# of a coin toss; their seeds change from term to term.

# %% nbgrader={"grade": false, "grade_id": "grid_logs", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the logs, the guesses, and the two baselines.
N_LOGS = 5
_seeds = term_rng("ch05-gridworld-logs").integers(0, 2**31, size=(N_LOGS, 2))
logs = [cql.gridworld_dataset(seed=int(s)) for s, _ in _seeds]
guesses = [cql.initial_guesses(seed=int(g)) for _, g in _seeds]
seen = [cql.logged_pairs(d) for d in logs]                                 # (S, A) bool per log
naive_q = [cql.naive_fqi(d, g) for d, g in zip(logs, guesses)]
naive_returns = np.array([cql.greedy_return(q) for q in naive_q])
bc_returns = np.array([cql.true_return(cql.bc_policy(d)) for d in logs])
optimal_return = cql.greedy_return(cql.optimal_q())
logger_return = cql.behaviour_return()
_first = logs[0]
print(f"{N_LOGS} logs of {[len(d['actions']) for d in logs]} transitions; log 0 takes the shortcut at J "
      f"{int(np.sum((_first['observations'] == cql.JUNCTION) & (_first['actions'] == cql.RIGHT)))} times in "
      f"{int(np.sum(_first['observations'] == cql.JUNCTION))}")
print(f"logged (cell, action) pairs: {int(seen[0].sum())} of {int((~cql.TERMINAL).sum()) * cql.N_ACTIONS} in log 0")
print(f"true return of the greedy policy: naive FQI {np.round(naive_returns, 3)}, behaviour cloning "
      f"{np.round(bc_returns, 3)}; the logger itself {logger_return:.3f}, optimal {optimal_return:.3f}")

# %% [markdown]
# Naive FQI never reaches the goal: its max keeps finding an unseen action whose guess
# beats every honest value, and the greedy policy walks into a wall (forever, return 0) or
# into the lava (−1). Now CQL. The loop below is fitted Q-iteration: each iteration fixes
# the targets from the current table, then fits the table to them with a few gradient
# steps on your loss. The step size is scaled by $N / \max_s n(s)$, because the batch mean
# gives a pair logged $n(s,a)$ times a gradient weight $n(s,a)/N$, and divided by $1 + \alpha$
# so that the regulariser's steps stay stable when $\alpha$ is large. The five logs are
# trained at once, as five copies of the world stacked into one table (`cql.stack`): their
# rows never meet, so each copy learns from its own log.

# %% nbgrader={"grade": false, "grade_id": "grid_cql", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: tabular CQL by fitted Q-iteration, with your conservative_steps, and an alpha sweep.
N_ITERS, INNER_STEPS, LR_SCALE = 50, 6, 0.8
ALPHAS = np.array([0.0, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 100.0])
ALPHA_CQL = 0.3                                   # the alpha we call "CQL" below


def cql_fqi(data, q_init, alpha):
    """Fitted Q-iteration whose every fit is INNER_STEPS gradient steps on cql_loss. Returns the table."""
    obs = data["observations"]
    lr = LR_SCALE * len(obs) / np.bincount(obs).max() / (1.0 + alpha)
    q = np.array(q_init, dtype=float)
    for _ in range(N_ITERS):
        v_next = np.where(data["terminals"], 0.0, q.max(axis=1)[data["next_observations"]])   # (N,)
        targets = data["rewards"] + cql.GAMMA * v_next                                        # fixed for this fit
        q = conservative_steps(q, obs, data["actions"], targets, alpha, lr, INNER_STEPS)[-1]
    return q


sweep_q = sweep_returns = cql_q = cql_returns = None   # filled by your conservative_steps below
_log, _guess = cql.stack(logs, guesses)
sweep_q = np.stack([cql.unstack(cql_fqi(_log, _guess, a), N_LOGS) for a in ALPHAS])          # (n_alphas, N_LOGS, S, A)
sweep_returns = np.array([[cql.greedy_return(q) for q in qs] for qs in sweep_q])   # (n_alphas, N_LOGS)
cql_q = sweep_q[list(ALPHAS).index(ALPHA_CQL)]
cql_returns = sweep_returns[list(ALPHAS).index(ALPHA_CQL)]

print("alpha     true return on each log              mean")
for a, r in zip(ALPHAS, sweep_returns):
    print(f"{a:6g}   " + " ".join(f"{x:6.3f}" for x in r) + f"   {r.mean():6.3f}")
print(f"naive    " + " ".join(f"{x:6.3f}" for x in naive_returns) + f"   {naive_returns.mean():6.3f}")
print(f"BC       " + " ".join(f"{x:6.3f}" for x in bc_returns) + f"   {bc_returns.mean():6.3f}")
fig, ax = plt.subplots(figsize=(6.5, 3.6), layout="constrained")
cql.plot_alpha_sweep(ax, ALPHAS, sweep_returns, naive=naive_returns.mean(), bc=bc_returns.mean(),
                     behaviour=logger_return, best=optimal_return)
plt.show()

# %% [markdown]
# **Pessimism, measured.** Compare each learned value of an **unseen** pair (a cell the log
# acted in, an action it never took there) with what that action is truly worth: take it,
# then follow the learner's own greedy policy, $Q^{\pi}(s,a)$ (given, computed from the true
# world).

# %% nbgrader={"grade": false, "grade_id": "grid_pessimism", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: learned minus true value on the unseen pairs, and the clamp at every logged cell.
pessimism = None   # filled from the tables above
expect_array(cql_q, (N_LOGS, cql.N_STATES, cql.N_ACTIONS), "cql_q")
def _unseen_gap(q, data):
    unseen = ~cql.logged_pairs(data) & cql.visited_states(data)[:, None]     # (S, A)
    return float(np.mean((q - cql.greedy_q(q))[unseen]))

def _clamped(q, data):
    """True if at every cell the log acted in, every unseen action is valued below the best logged one."""
    s_seen = cql.logged_pairs(data)
    return all(q[s][~s_seen[s]].max() < q[s][s_seen[s]].max()
               for s in np.flatnonzero(cql.visited_states(data)) if (~s_seen[s]).any())

pessimism = {"naive": np.array([_unseen_gap(q, d) for q, d in zip(naive_q, logs)]),
             "cql": np.array([_unseen_gap(q, d) for q, d in zip(cql_q, logs)]),
             "cql_clamped": np.array([_clamped(q, d) for q, d in zip(cql_q, logs)])}
print(f"unseen pairs, learned - true value: naive {np.round(pessimism['naive'], 2)}, "
      f"CQL (alpha {ALPHA_CQL:g}) {np.round(pessimism['cql'], 2)}")
print(f"CQL values every unseen action below the best logged one in every logged cell: {pessimism['cql_clamped'].tolist()}")
fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), layout="constrained")
cql.draw_policy(axes[0], naive_q[0], seen[0], f"naive FQI (log 0): return {naive_returns[0]:.2f}")
cql.draw_policy(axes[1], cql_q[0], seen[0], rf"CQL, $\alpha = {ALPHA_CQL:g}$ (log 0): return {cql_returns[0]:.2f}")
fig.suptitle("greedy action per cell: teal = logged there, warm = unseen (OOD); the outlined path starts at S",
             fontsize=9)
plt.show()

# %% nbgrader={"grade": true, "grade_id": "q5_gridworld", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Visible checks: CQL on the gridworld, measured with your conservative_steps.
expect_array(sweep_returns, (ALPHAS.size, N_LOGS), "sweep_returns")
expect_array(cql_q, (N_LOGS, cql.N_STATES, cql.N_ACTIONS), "cql_q")
record("q5_gridworld/returns", sweep_returns, atol=1e-9, hint="the alpha sweep's true returns differ from the reference")
record("q5_gridworld/cql_q", cql_q, rtol=1e-5, atol=1e-6, hint="the CQL tables on the gridworld logs differ from the reference")
record("q5_gridworld/alpha0_q", sweep_q[0], rtol=1e-5, atol=1e-6, hint="the alpha = 0 tables differ from the reference")
assert np.all(cql_returns > naive_returns), (
    f"CQL's greedy policy should earn more than naive FQI's on every log; got CQL {np.round(cql_returns, 3)}, "
    f"naive {np.round(naive_returns, 3)}")
assert np.all(cql_returns >= bc_returns - 1e-9) and cql_returns.mean() > bc_returns.mean(), (
    f"CQL should do at least as well as behaviour cloning on every log and better on average; got "
    f"{np.round(cql_returns, 3)} vs {np.round(bc_returns, 3)}")
assert np.all(sweep_returns[0] <= 0.0), (
    f"alpha = 0 is naive FQI: it should never reach the goal (return <= 0); got {np.round(sweep_returns[0], 3)}")
assert abs(sweep_returns[-1].mean() - bc_returns.mean()) < 0.1 < sweep_returns.mean(axis=1).max() - sweep_returns[-1].mean(), (
    f"a very large alpha should collapse to imitation (mean return {sweep_returns[-1].mean():.3f} vs behaviour "
    f"cloning {bc_returns.mean():.3f}), below the sweep's best")
assert np.all(pessimism["cql"] < 0) and np.all(pessimism["naive"] > 0) and pessimism["cql_clamped"].all(), (
    "CQL's values of unseen pairs should be below their true value (naive FQI's above), and below the best "
    "logged action in every logged cell")
print("CQL on the gridworld: visible checks passed; hidden checks run when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_cql_fqi(data, q0, alpha):
    s_log, a_log = data["observations"], data["actions"]
    N = len(s_log)
    n_s = np.bincount(s_log, minlength=q0.shape[0]).astype(float)
    n_sa = np.zeros_like(q0)
    np.add.at(n_sa, (s_log, a_log), 1.0)
    lr = LR_SCALE * N / n_s.max() / (1.0 + alpha)
    q = q0.copy()
    for _ in range(N_ITERS):
        y = data["rewards"] + cql.GAMMA * np.where(data["terminals"], 0.0, q.max(axis=1)[data["next_observations"]])
        y_sum = np.zeros_like(q)
        np.add.at(y_sum, (s_log, a_log), y)
        for _ in range(INNER_STEPS):
            w = np.exp(q - q.max(axis=1, keepdims=True))
            g = 2.0 * (n_sa * q - y_sum) + alpha * (n_s[:, None] * w / w.sum(axis=1, keepdims=True) - n_sa)
            q = q - lr * g / N
    return q

for _i in (0, list(ALPHAS).index(ALPHA_CQL)):
    _want = cql.unstack(_ref_cql_fqi(_log, _guess, ALPHAS[_i]), N_LOGS)
    expect_close(sweep_q[_i], _want, f"tabular CQL with alpha = {ALPHAS[_i]:g} differs from the reference",
                 rtol=1e-5, atol=1e-6)
### END HIDDEN TESTS

# %% [markdown]
# What the sweep shows:
#
# - **$\alpha = 0$ reproduces the naive failure**, return for return: with no regulariser
#   an unseen pair gets no gradient at all, so CQL's loop *is* naive FQI.
# - **A small $\alpha$ is not enough in a finite budget**: the unseen guesses are pushed
#   down, but not yet below the honest values everywhere, and the greedy policy still
#   finds one (often a wall to walk into forever).
# - **The sweet spot** pushes every unseen action below the logged ones (the clamp, in
#   every cell) while the Bellman term still ranks the logged actions by their values:
#   the greedy policy takes the shortcut, better than the logger, better than imitation.
#   That is stitching-style improvement, with a model that never trusts an unseen action.
# - **A very large $\alpha$ collapses to imitation.** The regulariser alone is minimised
#   by $Q(s,\cdot) = \log\hat\pi_\beta(\cdot|s) + $ const (then its softmax *is* the log's action
#   distribution), so its greedy policy is the most logged action: behaviour cloning. At
#   J that is usually the long way round (the logger took it more often; on a log where
#   the shortcut happens to be the majority, cloning takes the shortcut too). Between the two, the penalty's pull on every logged
#   action, $\frac{\alpha}{2}\big(1 - \mathrm{softmax}/\hat\pi_\beta\big)$ at the fixed point,
#   penalises the rarely logged shortcut, and bootstrapping carries that penalty along it.
#
# Too little conservatism, the death spiral; too much, imitation. Like the leash $\varepsilon$ of
# Chapter 4, $\alpha$ is a knob you must set without being able to test it online.
#
# ## 6. Check your understanding
#
# **Question 1.** CQL adds a term that lowers Q-values for actions drawn from a broad
# distribution $\mu$ while raising Q-values for the dataset actions. What does this achieve?
#
# The options are shown by the cell below (their order changes from term to term).
#
# Set `answer_cql_question` to the letter of your answer.

# %% nbgrader={"grade": false, "grade_id": "q6_options", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the question's options.
Q6 = Choices("ch05-q6", {
    "kl_leash": (r"It keeps the learned policy within a KL ball of radius $\varepsilon$ around $\pi_\beta$, "
          r"like BCQ and BRAC."),
    "lower_bound": (r"A value function that is pessimistic about (lower-bounds) the actions the data does not "
          r"contain, so no unseen action out-scores the data and the max in the backup stops "
          r"chasing them, without constraining the policy."),
    "uniform_shift": (r"It lowers every Q-value by the same amount, which leaves the greedy policy unchanged "
          r"but makes the targets smaller."),
    "no_max": (r"It removes the max from the target, so the Q-function is never evaluated at an "
          r"action outside the data.")})
Q6.show()

# %% nbgrader={"grade": false, "grade_id": "q6_answer", "locked": false, "schema_version": 3, "solution": true, "task": false}
answer_cql_question = None   # a letter shown above, e.g. "A"
### BEGIN SOLUTION
answer_cql_question = Q6.letter("lower_bound")
### END SOLUTION

# %% nbgrader={"grade": true, "grade_id": "q6_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
record("q6", expect_choice(answer_cql_question, Q6.letters, "answer_cql_question"),
       hint="not quite: reread which actions the first term pushes down and what that does to the max")
print("Question 1: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert answer_cql_question == Q6.letter("lower_bound"), (
    "not quite: CQL makes the value model pessimistic on unseen actions, so the max avoids them; "
    "it neither constrains the policy nor removes the max")
### END HIDDEN TESTS

# %% [markdown]
# **Question 2.** At the lecture's starting point ($Q(s',\cdot) = 9, 5, 7$, $a_1$ logged,
# $\alpha = 1$, a batch of this one pair), how hard does the regulariser push $Q(s',a_0)$
# down, that is, what is $\partial R / \partial Q(s',a_0)$? Compute it with your
# `cql_penalty` and autograd (or by hand from the formula in section 1).

# %% nbgrader={"grade": false, "grade_id": "q7_answer", "locked": false, "schema_version": 3, "solution": true, "task": false}
answer_push_a0 = None   # a float
### BEGIN SOLUTION
_q = torch.tensor([[9.0, 5.0, 7.0]], dtype=torch.float64, requires_grad=True)
cql_penalty(_q, torch.tensor([1]), 1.0).backward()
answer_push_a0 = float(_q.grad[0, 0])
### END SOLUTION

# %% nbgrader={"grade": true, "grade_id": "q7_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
record("q7", expect_float(answer_push_a0, "answer_push_a0"), atol=1e-4,
       hint="not quite: differentiate the regulariser with respect to Q(s', a0) at the lecture's start")
print("Question 2: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
expect_close(answer_push_a0, np.exp(9) / (np.exp(9) + np.exp(5) + np.exp(7)),
             "answer_push_a0: the softmax weight of a0 at (9, 5, 7)", atol=1e-4)
### END HIDDEN TESTS

# %% [markdown]
# ## What to remember
# - CQL keeps the Bellman regression and adds $\alpha\,(\mathbb E_{a\sim\mu}Q - \mathbb E_{\mathcal D}Q)$; with
#   the entropy-regularised adversary $\mu$ (CQL(H)) the first term is $\log\sum_a e^{Q(s,a)}$.
# - Its gradient pushes each action down by its softmax weight, hardest on the most
#   over-valued one, and pulls the logged action up: the value model becomes pessimistic
#   exactly where the data cannot check it, so the max stops chasing fantasies. The target
#   is a label: detach it.
# - At the lecture's $s'$ the clamp drives both OOD values below the in-data value and the
#   backed-up target from $8.55$ to $0.95 \times 5 = 4.75$.
# - $\alpha$ is a knob with two failure modes: $\alpha = 0$ is naive FQI (the death spiral),
#   a very large $\alpha$ is imitation. In between, CQL beats both on the gridworld log,
#   without ever constraining the policy.

# %% [markdown]
# ## Before you submit
# Save the notebook (Ctrl+S), then press **Check my notebook**: it runs the saved file from
# the top in a fresh kernel, as grading will, and lists every graded cell by its heading.
# Hidden checks run only when your notebook is graded, so a clean report is not full marks.

# %% nbgrader={"grade": false, "grade_id": "self_check", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the course's own check of your saved notebook (the report of `python -m labkit.validate`).
from labkit.validate import self_check
self_check("ch05_cql.ipynb")
