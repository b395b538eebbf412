# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Chapter 1 — Offline RL is not imitation
#
# *Offline Reinforcement Learning, lecture 17 — code lab 1.*
#
# The cheapest thing you can do with a log of demonstrations is copy them.
# Behavioral cloning (BC), supervised learning of "in this state, do what the log
# did", is the simplest offline method. So if all we have is a fixed dataset and no
# interaction, isn't offline RL just imitation with extra steps? No. Imitation can only
# reproduce the average behavior in the log. Offline RL aims to produce a policy that is
# **better than anything in the log**, by recombining good fragments of different
# trajectories: *stitching*. In this lab you build both and watch the difference.
#
# **You will**
# 1. write tabular behavioral cloning from a log (per-state action counts);
# 2. write offline value iteration that backs up only over logged transitions;
# 3. write rollouts of a policy in a Gymnasium environment;
# 4. show on the lecture's four waypoints that BC from A ends at D while the
#    value-based policy stitches A → B → C;
# 5. measure the same effect as a success rate on a larger gridworld whose logged
#    trajectories cross but never go from start to goal.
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

from labkit import support_mask
from labkit.checks import expect_array, expect_choice, expect_close, expect_float, grading_rng, record
from labkit.term import Choices, term_int
from labkit import stitching
from labkit.stitching import (A, B, C, D, LEFT, DOWN, RIGHT, UP, ACTION_NAMES, NAMES,
                              CrossingGridEnv, WaypointEnv, crossing_dataset, expect_path,
                              expect_q_table, path_names, waypoint_dataset)

# %% [markdown]
# ## 1. Same input, different goal
#
# Imitation and offline RL share the input, a fixed log of transitions
# $(s, a, r, s')$, and the rule that no new data may be collected. They do not share
# the goal.
#
# - **Imitation matches the data.** BC learns $\pi(a \mid s)$ from the actions the log
#   took. It never looks at a reward, so it cannot tell a good demonstration from a bad
#   one, and it can never be better than the behavior it copies.
# - **Offline RL tries to beat the data.** It learns values from the rewards and
#   improves on the logged behavior, by recombining good fragments of different
#   trajectories.
#
# > **Misconception to kill: "offline RL = imitation."** They share the input but not
# > the goal. The price of beating the data is the danger this whole lecture is about:
# > to improve over the data you must reason about actions the data does not contain,
# > and that is exactly where overestimation strikes. Imitation is safe because it never
# > leaves the data; offline RL is powerful and dangerous because it must.
#
# ## 2. The stitching example
#
# The lecture's log holds two mediocre trajectories through four waypoints A, B, C, D:
#
# ```
#            C (goal)
#            |
#     A ---- B ---- D          trajectory 1: A -> B -> D
#                              trajectory 2: D -> B -> C
# ```
#
# No single logged trajectory goes from A to the goal C. Here it is as a tiny
# Gymnasium environment: the state is the waypoint (A = 0, B = 1, C = 2, D = 3), the
# actions are the moves `left, down, right, up` (a move toward no waypoint bumps and
# stays put), and entering C pays 1 and ends the episode. The log is a D4RL-style
# dict of arrays: `observations, actions, rewards, next_observations, terminals,
# timeouts`. Trajectory 1 did not end at D: the logger just stopped recording, so its
# last transition is a *timeout*, not a terminal.

# %% nbgrader={"grade": false, "grade_id": "waypoint_data", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the lecture's environment and its two-trajectory log.
env = WaypointEnv()
data = waypoint_dataset()
n_states, n_actions = env.observation_space.n, env.action_space.n
GAMMA = 0.9
print(" s  action   r   s'  terminal  timeout")
for s, a, r, s2, term, tout in zip(*(data[k] for k in ("observations", "actions", "rewards",
                                                      "next_observations", "terminals", "timeouts"))):
    print(f" {NAMES[s]}  {ACTION_NAMES[a]:<6} {r:4.1f}   {NAMES[s2]}   {str(term):<8}  {tout}")
fig, ax = plt.subplots(figsize=(4.5, 2.8))
stitching.draw_waypoints(ax, title="The log: two trajectories, neither from A to C")
plt.show()

# %% [markdown]
# ### TODO 1 — behavioral cloning
# Tabular BC is classification with a lookup table: in each state, the policy is the
# distribution of the actions the log took there.
# - Count how often each action was logged in each state (`np.add.at` is handy), then
#   normalise each visited row to sum to 1.
# - A state the log never visits has no data at all: return the uniform distribution
#   there (BC has no idea what to do).

# %% nbgrader={"grade": false, "grade_id": "q1_behavioural_cloning", "locked": false, "schema_version": 3, "solution": true, "task": false}
def behavioural_cloning(observations, actions, n_states, n_actions):
    """Tabular behavioral cloning: pi(a | s) = fraction of the logged actions at s that are a.

    observations: (N,) int, the logged states s_i
    actions:      (N,) int, the logged actions a_i
    n_states, n_actions: ints
    returns:      (n_states, n_actions) float; every row sums to 1. At a state the log
                  never visits, BC has no data: that row is uniform, 1 / n_actions.
    """
    ### BEGIN SOLUTION
    counts = np.zeros((n_states, n_actions))
    np.add.at(counts, (np.asarray(observations), np.asarray(actions)), 1.0)      # (S, A)
    visits = counts.sum(axis=1, keepdims=True)                                    # (S, 1)
    return np.where(visits > 0, counts / np.maximum(visits, 1.0), 1.0 / n_actions)
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q1_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 1: the lecture's log (actions: left, down, right, up).
pi = behavioural_cloning(data["observations"], data["actions"], n_states, n_actions)
record("q1_visible/waypoints", pi)
expect_array(pi, (4, 4), "behavioural_cloning")
expect_close(pi.sum(axis=1), np.ones(4), "every row of the policy is a distribution over actions: it must sum to 1")
expect_close(pi[A], [0, 0, 1, 0], "at A the log only ever went right")
expect_close(pi[D], [1, 0, 0, 0], "at D the log only ever went left (trajectory 2's first step)")
expect_close(pi[B], [0, 0, 0.5, 0.5], "at B the log went right once (trajectory 1) and up once "
             "(trajectory 2): count every logged action, not just the first one")
expect_close(pi[C], [0.25] * 4, "the log never acts at C: BC has no data there, so that row is uniform")
pi = behavioural_cloning(np.array([0, 0, 0, 1]), np.array([1, 1, 0, 2]), 3, 3)
record("q1_visible/counts", pi)
expect_close(pi, [[1 / 3, 2 / 3, 0], [0, 0, 1], [1 / 3, 1 / 3, 1 / 3]],
             "state 0 logged actions 1, 1, 0: pi(. | 0) = (1/3, 2/3, 0); divide counts by visits")
print("TODO 1: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q1_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 1 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q1_hidden"), []
for _S, _A, _N in [(6, 3, 20), (12, 4, 60), (9, 5, 35)]:
    _visited = _rng.permutation(_S)[: _S - 2]                     # two states are never visited
    _obs = _rng.choice(_visited, size=_N)
    _prefs = _rng.dirichlet(np.ones(_A) * 0.7, size=_S)           # a skewed logger per state
    _act = np.array([_rng.choice(_A, p=_prefs[s]) for s in _obs])
    _pi = expect_array(behavioural_cloning(_obs.copy(), _act.copy(), _S, _A), (_S, _A), "behavioural_cloning")
    record(f"q1_hidden/log{len(_cases)}", _pi,
           hint="behavioural_cloning differs from the per-state action frequencies on a random log: "
                "count every logged action, normalise per state, uniform where the log never visits")
    _cases.append((_obs, _act, _S, _A, _pi))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_bc(obs, act, S, A):
    n = np.zeros((S, A))
    np.add.at(n, (obs, act), 1.0)
    tot = n.sum(1, keepdims=True)
    return np.where(tot > 0, n / np.where(tot > 0, tot, 1.0), 1.0 / A)

for _obs, _act, _S, _A, _pi in _cases:
    expect_close(_pi, _ref_bc(_obs, _act, _S, _A), "behavioural_cloning differs from the reference on a random log")
### END HIDDEN TESTS

# %% [markdown]
# To *act*, BC takes the most frequent logged action: `pi.argmax(axis=1)`. At B the
# log is split one to one, right (trajectory 1) and up (trajectory 2). BC has no reason
# to prefer either: it never looks at the reward. `argmax` breaks the tie toward the
# lower action index, right. A coin flip at B would go up half the time, by luck, not
# because anything told it that up is better. In the gridworld at the end counts can tie
# too, and the same rule sends BC right.
#
# ## 3. Offline value iteration: the Bellman backup on the log
#
# A value-based offline method learns $Q(s,a)$ from the rewards. With a table and only
# the log, value iteration backs up **only over logged transitions**:
#
# $$Q(s,a) \leftarrow \operatorname{mean}_{(s,a,r,s') \in \mathcal D}
#   \Big[\, r + \gamma \max_{a' \text{ logged at } s'} Q(s', a') \Big]
#   \quad\text{for every logged pair } (s,a).$$
#
# A pair $(s,a)$ the log never took has no evidence at all: we store $-\infty$ there,
# so it can never win a max. This is the power of the backup: the value of C flows
# backward through B and on to A, along transitions that *happened*, even though no
# single trajectory went from A to C.
#
# ### TODO 2 — offline value iteration
# Start from $Q = 0$ on every logged pair and apply the backup `n_iters` times.
# - The max at $s'$ is only over actions logged at $s'$; a next state with **no**
#   logged action bootstraps 0. A terminal transition does not bootstrap at all.
# - A pair logged several times (possibly with different $r, s'$) gets the **mean** of
#   its targets. Return $-\infty$ at every unlogged pair.

# %% nbgrader={"grade": false, "grade_id": "q2_offline_value_iteration", "locked": false, "schema_version": 3, "solution": true, "task": false}
def offline_value_iteration(observations, actions, rewards, next_observations, terminals,
                            n_states, n_actions, gamma, n_iters):
    """Tabular value iteration that backs up only over the logged transitions.

    observations, actions, next_observations: (N,) int; rewards: (N,) float
    terminals:  (N,) bool, True where s'_i is terminal (no bootstrap)
    n_states, n_actions, n_iters: ints; gamma: float discount
    returns:    (n_states, n_actions) float Q after n_iters backups, starting from 0 on
                every logged (s, a) pair; -inf at every pair the log never took.
    """
    ### BEGIN SOLUTION
    obs, act = np.asarray(observations), np.asarray(actions)
    nxt, rewards = np.asarray(next_observations), np.asarray(rewards, dtype=float)
    support = np.zeros((n_states, n_actions), dtype=bool)
    support[obs, act] = True                                            # (S, A) logged pairs
    counts = np.zeros((n_states, n_actions))
    np.add.at(counts, (obs, act), 1.0)
    q = np.zeros((n_states, n_actions))
    for _sweep in range(n_iters):
        v = np.where(support, q, -np.inf).max(axis=1)                   # (S,) max over logged a'
        v = np.where(support.any(axis=1), v, 0.0)                       # nothing logged: 0
        y = rewards + gamma * np.where(terminals, 0.0, v[nxt])          # (N,) targets
        total = np.zeros((n_states, n_actions))
        np.add.at(total, (obs, act), y)
        q = total / np.maximum(counts, 1.0)                             # mean target per pair
    return np.where(support, q, -np.inf)
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q2_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 2: the lecture's log with gamma = 0.9.
logged = support_mask(data["observations"], data["actions"], n_states, n_actions)
log_args = [data[k] for k in ("observations", "actions", "rewards", "next_observations", "terminals")]
q = expect_q_table(offline_value_iteration(*log_args, n_states, n_actions, GAMMA, 1), logged,
                   "offline_value_iteration")
record("q2_visible/one_backup", q[logged])
expect_close(q[logged], [0.0, 0.0, 1.0, 0.0], "after one backup from Q = 0 only (B, up) has a value, "
             "its reward 1 (logged pairs in order: (A, right), (B, right), (B, up), (D, left))")
q = expect_q_table(offline_value_iteration(*log_args, n_states, n_actions, GAMMA, 10), logged,
                   "offline_value_iteration")
record("q2_visible/converged", q[logged])
expect_close(q[B, UP], 1.0, "Q(B, up) = 1: the step into C pays 1 and C is terminal")
expect_close(q[A, RIGHT], 0.9, "Q(A, right) = 0 + 0.9 * max over logged actions at B = 0.9")
expect_close(q[D, LEFT], 0.9, "Q(D, left) = 0.9, like A: D also leads to B")
expect_close(q[B, RIGHT], 0.81, "Q(B, right) = 0 + 0.9 * Q(D, left) = 0.81: B -> D is a timeout, "
             "not a terminal, so it bootstraps from D; did you forget gamma?")
# Every step costs 1: 0 -> 1 -> 2 (terminal). Action 1 was never logged anywhere.
q = offline_value_iteration(np.array([0, 1]), np.array([0, 0]), np.array([-1.0, -1.0]), np.array([1, 2]),
                            np.array([False, True]), 3, 2, 0.5, 5)
expect_q_table(q, [[True, False], [True, False], [False, False]], "offline_value_iteration")
record("q2_visible/costs", q[:2, 0])
expect_close(q[:2, 0], [-1.5, -1.0], "Q(1, 0) = -1 and Q(0, 0) = -1 + 0.5 * (-1) = -1.5: an unlogged action "
             "must not enter the max (it is not worth 0: the log says nothing about it)")
print("TODO 2: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q2_hidden", "locked": true, "points": 3, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 2 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases, _logs = grading_rng("q2_hidden"), [], []
for _S, _A, _N, _K in [(6, 3, 25, 8), (10, 4, 60, 20), (8, 2, 40, 3)]:
    _obs = _rng.integers(0, _S - 1, size=_N)                     # state S-1 never acts
    _act = _rng.integers(0, _A, size=_N)
    _obs[: _N // 4], _act[: _N // 4] = _obs[0], _act[0]          # one pair logged many times
    _nxt = _rng.integers(0, _S, size=_N)                         # stochastic: different s' per pair
    _rew = _rng.normal(-0.5, 1.0, size=_N)                       # many values below 0
    _term = _rng.random(_N) < 0.25
    _term[-2:] = True, False   # at every seed a terminal and a non-terminal transition
    _logs.append((_obs, _act, _rew, _nxt, _term, _S, _A, float(_rng.uniform(0.5, 0.95)), _K))
# and at every seed a state whose only logged action is worth less than 0 (-2) while its other
# action was never logged: a max over all actions backs up the unlogged 0 into Q(0, 0)
_logs.append((np.array([0, 1]), np.array([0, 1]), np.array([-1.0, -2.0]), np.array([1, 2]),
              np.array([False, True]), 3, 2, 0.9, 3))
for _case in _logs:
    _sup = support_mask(_case[0], _case[1], _case[5], _case[6])
    _q = expect_q_table(offline_value_iteration(*_case), _sup, "offline_value_iteration")
    _hint = ("offline_value_iteration differs from the reference on a random stochastic log: check the "
             "max over logged actions only, the mean over repeated pairs, terminals, gamma and n_iters")
    record(f"q2_hidden/log{len(_cases)}", _q[_sup], hint=_hint)
    record(f"q2_hidden/unlogged{len(_cases)}", np.isinf(_q).astype(float), hint=_hint)
    _cases.append((_case, _q))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_vi(obs, act, rew, nxt, term, S, A, g, K):
    m = support_mask(obs, act, S, A)
    n = np.zeros((S, A), dtype=float)
    np.add.at(n, (obs, act), 1.0)
    Q = np.zeros_like(n)
    for _it in range(K):
        V = np.where(m.any(1), np.where(m, Q, -np.inf).max(1), 0.0)
        s = np.zeros_like(n)
        np.add.at(s, (obs, act), rew + g * np.where(term, 0.0, V[nxt]))
        Q = np.where(m, s / np.where(m, n, 1.0), 0.0)
    return np.where(m, Q, -np.inf)

for _case, _q in _cases:
    _m = support_mask(_case[0], _case[1], _case[5], _case[6])
    expect_close(_q[_m], _ref_vi(*_case)[_m], "offline_value_iteration differs from the reference on a random log")
### END HIDDEN TESTS

# %% [markdown]
# The greedy policy takes the best *logged* action in each state,
# `q.argmax(axis=1)`: the $-\infty$ entries never win.
#
# ## 4. Rolling a policy out
#
# Both methods produce a table policy: an action for every state. To see where a
# policy goes, run it in the environment with the Gymnasium API:
# `obs, info = env.reset(options={"start": s})`, then repeatedly
# `obs, reward, terminated, truncated, info = env.step(action)`.
#
# ### TODO 3 — rollouts
# Roll `policy` out from `start` and return the visited states and the total reward.
# - The path starts with the start state and gets one entry per step.
# - Stop when the episode ends (`terminated` **or** `truncated`) or after `max_steps`
#   steps, whichever comes first: stepping past a terminal state is not part of the
#   episode.

# %% nbgrader={"grade": false, "grade_id": "q3_rollout", "locked": false, "schema_version": 3, "solution": true, "task": false}
def rollout(env, policy, start, max_steps):
    """Run a deterministic table policy in a Gymnasium env from a given start state.

    env:       a Gymnasium env with Discrete states; reset(options={"start": start})
    policy:    (S,) int, the action to take in each state
    start:     int, the start state
    max_steps: int, the most steps to take
    returns:   (path, total_reward): path (T + 1,) int array of visited states,
               path[0] = start, T <= max_steps steps; total_reward a float
    """
    ### BEGIN SOLUTION
    obs, _ = env.reset(options={"start": int(start)})
    visited, total_reward = [int(obs)], 0.0
    for _step in range(int(max_steps)):
        obs, reward, terminated, truncated, _ = env.step(int(policy[obs]))
        visited.append(int(obs))
        total_reward += float(reward)
        if truncated or terminated:
            break
    return np.array(visited, dtype=int), total_reward
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q3_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 3 on the waypoints (A = 0, B = 1, C = 2, D = 3).
to_goal = np.array([RIGHT, UP, DOWN, LEFT])          # A -> B -> C; at C "down" would leave the goal
res = rollout(WaypointEnv(), to_goal, A, 10)
assert isinstance(res, tuple) and len(res) == 2, "rollout should return (path, total_reward)"
path = expect_path(res[0], "path", 4)
ret = expect_float(res[1], "total_reward")
record("q3_visible/to_goal", [path.astype(float), ret])
expect_close(path[0], A, "the path starts with the start state")
assert len(path) == 3, (f"A -> B -> C is 2 steps, so the path has 3 states, got {path_names(path)}: "
                        "stop as soon as the env says terminated")
expect_close(path, [A, B, C], "right from A reaches B, up from B reaches C")
expect_close(ret, 1.0, "entering C pays 1")
shuttle = np.array([RIGHT, RIGHT, DOWN, LEFT])        # A -> B -> D -> B -> D ...
path, ret = rollout(WaypointEnv(), shuttle, A, 3)
record("q3_visible/max_steps", [expect_path(path, "path", 4).astype(float), expect_float(ret, "total_reward")])
expect_close(len(path), 4, "max_steps = 3 gives 3 steps, so 4 states")
expect_close(path, [A, B, D, B], "right, right, then left from D")
path, ret = rollout(WaypointEnv(max_steps=4), shuttle, D, 100)
record("q3_visible/truncated", [expect_path(path, "path", 4).astype(float), expect_float(ret, "total_reward")])
expect_close(path, [D, B, D, B, D], "the env truncates the episode after its own max_steps = 4: stop there too")
expect_close(ret, 0.0, "the shuttle never enters C")
print("TODO 3: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q3_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 3 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q3_hidden"), []
for _k in range(7):
    _W, _H = int(_rng.integers(3, 7)), int(_rng.integers(2, 6))
    _env = CrossingGridEnv(width=_W, height=_H, goal_x=int(_rng.integers(_W)), band=(0,),
                           max_steps=int(_rng.integers(6, 20)))
    _gx, _gy = _env.cell_of(_env.goal)
    _pol = np.array([RIGHT if x < _gx else LEFT if x > _gx else UP for x, y in _env.cells])  # seeks the goal
    _flip = _rng.random(_pol.size) < 0.3
    _pol[_flip] = _rng.integers(0, 4, size=int(_flip.sum()))     # ... with some random detours
    _start = int(_rng.choice([s for s in range(_env.n_states) if s != _env.goal]))
    _max = int(_rng.integers(2, 30))
    if _k == 6:   # every seed: a walk that only max_steps can stop (pushing against the left wall)
        _env = CrossingGridEnv(width=4, height=3, goal_x=3, band=(0,), max_steps=50)
        _pol = np.full(_env.n_states, LEFT)
        _start = next(i for i, (x, y) in enumerate(_env.cells) if x == 0 and i != _env.goal)
        _max = int(_rng.integers(2, 6))
    _res = rollout(_env, _pol.copy(), _start, _max)
    assert isinstance(_res, tuple) and len(_res) == 2, "rollout should return (path, total_reward)"
    _path = expect_path(_res[0], "path", _env.n_states)
    _ret = expect_float(_res[1], "total_reward")
    _hint = ("rollout differs from the reference on a random gridworld: start the path with the start "
             "state, stop at terminated, truncated or max_steps, and sum the rewards")
    record(f"q3_hidden/path{_k}", _path.astype(float), hint=_hint)
    record(f"q3_hidden/return{_k}", _ret, hint=_hint)
    _cases.append((_env, _pol, _start, _max, _path, _ret))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_rollout(env, pol, s0, max_steps):
    s, _ = env.reset(options={"start": s0})
    _seen, tot = [s], 0.0
    for _t in range(max_steps):
        s, r, te, tr, _ = env.step(pol[s])
        _seen.append(s)
        tot += r
        if te or tr:
            break
    return np.array(_seen), tot

for _env, _pol, _start, _max, _path, _ret in _cases:
    _p, _r = _ref_rollout(_env, _pol, _start, _max)
    assert _path.shape == _p.shape, f"rollout path has {len(_path)} states, expected {len(_p)}"
    expect_close(_path, _p, "rollout visits different states than the reference")
    expect_close(_ret, _r, "rollout's total reward differs from the reference")
### END HIDDEN TESTS

# %% [markdown]
# ## 5. Stitching, by hand
#
# Now start both policies at A (given). An imitator starting at A follows trajectory 1
# to D, then shuttles between D and B (at D the log says left, at B right): it never
# reaches C, because no demonstration did from A. But both trajectories pass
# through B. Value iteration learns that B has high value, because from B you can reach
# C (trajectory 2 shows it), and therefore *stitches*: A → B from trajectory 1, then
# B → C from trajectory 2. The result, A → B → C, is better than any trajectory in the
# data.

# %% nbgrader={"grade": false, "grade_id": "waypoint_run", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: BC and offline value iteration on the lecture's log, both rolled out from A.
bc_pi = bc_policy = q_table = rl_policy = None          # filled by your functions below
bc_path = bc_return = rl_path = rl_return = None
bc_pi = behavioural_cloning(data["observations"], data["actions"], n_states, n_actions)
bc_policy = bc_pi.argmax(axis=1)
q_table = offline_value_iteration(*log_args, n_states, n_actions, GAMMA, 20)
rl_policy = q_table.argmax(axis=1)
bc_path, bc_return = rollout(env, bc_policy, A, 10)
rl_path, rl_return = rollout(env, rl_policy, A, 10)
values = {s: float(q_table[s].max()) for s in range(n_states) if np.isfinite(q_table[s].max())}

print("V(s) = max over logged a of Q(s, a): " + ", ".join(f"V({NAMES[s]}) = {v:.2f}" for s, v in values.items()))
print(f"behavioral cloning from A: {path_names(bc_path)}   (return {bc_return:g})")
print(f"offline RL from A:         {path_names(rl_path)}   (return {rl_return:g})")
fig, axes = plt.subplots(1, 2, figsize=(9, 2.8))
stitching.draw_waypoints(axes[0], bc_path, stitching.WARM, title="Behavioral cloning from A")
stitching.draw_waypoints(axes[1], rl_path, stitching.GREEN, values=values, title="Offline RL from A: stitched")
plt.show()

# %% nbgrader={"grade": true, "grade_id": "q4_stitch", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Visible checks: the lecture's stitching, computed with your three functions.
expect_path(bc_path, "bc_path", n_states)
expect_path(rl_path, "rl_path", n_states)
record("q4_stitch/bc_path", bc_path.astype(float), hint="BC rolled out from A differs from the reference")
record("q4_stitch/rl_path", rl_path.astype(float), hint="the offline RL policy from A differs from the reference")
record("q4_stitch/returns", [expect_float(bc_return, "bc_return"), expect_float(rl_return, "rl_return")])
assert list(bc_path[:3]) == [A, B, D], (
    f"BC from A should copy trajectory 1, A -> B -> D, got {path_names(bc_path[:3])}")
assert C not in bc_path and bc_path[-1] == D, (
    f"BC should never reach C and end at D (it shuttles D -> B -> D), got {path_names(bc_path)}")
assert list(rl_path) == [A, B, C], f"offline RL should stitch A -> B -> C, got {path_names(rl_path)}"
expect_close([bc_return, rl_return], [0.0, 1.0], "only the stitched path earns the goal's reward")
print("Stitching: visible checks passed; hidden checks run when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
_p, _r = _ref_rollout(env, _ref_bc(data["observations"], data["actions"], 4, 4).argmax(1), A, 10)
expect_close(bc_path, _p, "BC rolled out from A differs from the reference")
_p, _r = _ref_rollout(env, _ref_vi(*log_args, 4, 4, GAMMA, 20).argmax(1), A, 10)
expect_close(rl_path, _p, "offline RL rolled out from A differs from the reference")
### END HIDDEN TESTS

# %% [markdown]
# ### Power and peril, same mechanism
#
# The machinery that made stitching possible is multi-step dynamic programming: the
# Bellman backup propagated the value of C backward through B and on to A. It is the
# same value bootstrapping you learned for Q-learning, and it is also exactly what
# drags in unseen actions and overestimation. Above, the max only ranged over logged
# actions, so every value was backed by something that happened. Now suppose a
# function approximator, generalising from B's high value, guesses that going *up*
# from A (never logged) is worth 1.0, "toward C" on the map (given):

# %% nbgrader={"grade": false, "grade_id": "peril", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: one fantasy value at an action the log never took.
q_fantasy = offline_value_iteration(*log_args, n_states, n_actions, GAMMA, 20)
q_fantasy[A, UP] = 1.0                                   # a guess, not data: (A, up) was never logged
fantasy_path, fantasy_return = rollout(env, q_fantasy.argmax(axis=1), A, 10)
print(f"Q(A, up) = {q_fantasy[A, UP]:.2f} (a guess) vs Q(A, right) = {q_fantasy[A, RIGHT]:.2f} (from the log)")
print(f"greedy policy from A: {path_names(fantasy_path)}   (return {fantasy_return:g})")
print("Up from A bumps into nothing and stays at A, forever: the log holds no evidence about")
print("(A, up), so offline nothing ever corrects the guess. That is Chapter 2's death spiral in miniature.")

# %% [markdown]
# ## 6. A larger example: trajectories that cross
#
# The same story on a grid. A robot starts in one of the teal cells on the left; the
# goal is the star in the top row. The log holds two kinds of trajectories:
#
# - **east-bound** (like A → B → D): from a start cell to the right edge, where the
#   logger stopped, no reward;
# - **north-bound** (like D → B → C): from the bottom row up to the goal.
#
# No logged trajectory goes from a start to the goal, but the two kinds cross. The log
# is generated by a deterministic logger from a seed (given).

# %% nbgrader={"grade": false, "grade_id": "grid_data", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the crossing gridworld and its log.
grid_env = CrossingGridEnv()
GRID_SEED = term_int("ch01-grid", 0, 0, 10_000)     # the log's seed: one per term
GRID_SEEDS, GRID_ITERS, GRID_STEPS = range(GRID_SEED, GRID_SEED + 10), 100, 40
grid_data = crossing_dataset(seed=GRID_SEED)
starts = list(grid_env.starts)
ends = np.flatnonzero(grid_data["terminals"] | grid_data["timeouts"])      # last step of each trajectory
begins = np.r_[0, ends[:-1] + 1]
from_start = [bool(grid_data["terminals"][e]) for b, e in zip(begins, ends) if grid_data["observations"][b] in starts]
print(f"{grid_env.width} x {grid_env.height} grid, {len(grid_data['actions'])} logged transitions, "
      f"{len(begins)} trajectories, {int(grid_data['terminals'].sum())} of them reach the goal")
print(f"{len(from_start)} trajectories begin at a start cell; {sum(from_start)} of those reach the goal")
fig, ax = plt.subplots(figsize=(4.5, 3.4))
stitching.draw_grid(ax, grid_env, grid_data, title="The log: east-bound and north-bound trajectories")
plt.show()

# %% [markdown]
# Run BC and offline value iteration on the log, roll both greedy policies out from
# every start cell, and count how often they reach the goal. Then repeat for ten
# logs drawn with different seeds (given).

# %% nbgrader={"grade": false, "grade_id": "grid_run", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: success rates of BC and offline RL over 10 logs x 3 start cells.
bc_success = rl_success = None                          # filled by your functions below
grid_paths = {"bc": [], "rl": []}
S_grid = grid_env.n_states


def grid_policies(log):
    """The greedy BC and offline-RL policies of one gridworld log."""
    cols = [log[k] for k in ("observations", "actions", "rewards", "next_observations", "terminals")]
    bc = behavioural_cloning(log["observations"], log["actions"], S_grid, 4).argmax(axis=1)
    rl = offline_value_iteration(*cols, S_grid, 4, GAMMA, GRID_ITERS).argmax(axis=1)
    return bc, rl


_bc, _rl = np.zeros((len(GRID_SEEDS), len(starts))), np.zeros((len(GRID_SEEDS), len(starts)))
for i, seed in enumerate(GRID_SEEDS):
    policies = grid_policies(crossing_dataset(seed=seed))
    for j, s0 in enumerate(starts):
        for table, name, policy in ((_bc, "bc", policies[0]), (_rl, "rl", policies[1])):
            path, _ = rollout(grid_env, policy, s0, GRID_STEPS)
            table[i, j] = float(path[-1] == grid_env.goal)
            if seed == GRID_SEED:
                grid_paths[name].append(path)
bc_success, rl_success = _bc, _rl
print(f"success rate over {len(GRID_SEEDS)} logs x {len(starts)} start cells:")
print(f"  behavioral cloning: {bc_success.mean():.2f}")
print(f"  offline RL:         {rl_success.mean():.2f}")
fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
stitching.draw_grid(axes[0], grid_env, grid_data, grid_paths["bc"], stitching.WARM,
                    title=f"BC from every start (log seed {GRID_SEED})")
stitching.draw_grid(axes[1], grid_env, grid_data, grid_paths["rl"], stitching.GREEN,
                    title=f"Offline RL from every start (log seed {GRID_SEED})")
plt.show()

# %% nbgrader={"grade": true, "grade_id": "q5_grid", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Visible checks: stitching on the gridworld, measured with your functions.
expect_array(bc_success, (len(GRID_SEEDS), len(starts)), "bc_success")
expect_array(rl_success, (len(GRID_SEEDS), len(starts)), "rl_success")
record("q5_grid/bc_success", bc_success, hint="BC's successes on the gridworld logs differ from the reference")
record("q5_grid/rl_success", rl_success, hint="offline RL's successes on the gridworld logs differ from the reference")
record("q5_grid/rates", [float(bc_success.mean()), float(rl_success.mean())])
assert rl_success.mean() >= 0.9, (
    f"offline RL should reach the goal from (almost) every start, got {rl_success.mean():.2f}: "
    "does value iteration run long enough to carry the goal's value back to the starts?")
assert bc_success.mean() <= 0.2, f"BC should (almost) never reach the goal, got {bc_success.mean():.2f}"
assert rl_success.mean() > bc_success.mean(), "offline RL should beat BC on this log"
print(f"Gridworld: offline RL {rl_success.mean():.2f} vs BC {bc_success.mean():.2f}; "
      "hidden checks run when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
for _i, _seed in enumerate(GRID_SEEDS):
    _log = crossing_dataset(seed=_seed)
    _cols = [_log[k] for k in ("observations", "actions", "rewards", "next_observations", "terminals")]
    _pols = (_ref_bc(_log["observations"], _log["actions"], S_grid, 4).argmax(1),
             _ref_vi(*_cols, S_grid, 4, GAMMA, GRID_ITERS).argmax(1))
    for _j, _s0 in enumerate(starts):
        for _table, _pol in zip((bc_success, rl_success), _pols):
            _p, _ = _ref_rollout(grid_env, _pol, _s0, GRID_STEPS)
            expect_close(_table[_i, _j], float(_p[-1] == grid_env.goal),
                         f"success from start {_s0} on log seed {_seed} differs from the reference")
### END HIDDEN TESTS

# %% [markdown]
# BC copies the majority, and the log is mostly east-bound (three times as many
# trajectories run east as north; where a crossing's counts tie, `argmax` picks right):
# on the plotted log BC reaches the goal from no start. Value iteration carries the
# goal's value down the north-bound paths and along the east-bound ones, and the greedy
# policy turns up at a crossing.
#
# ## 7. The demo: Imitate or stitch
#
# The two faint paths are the logged trajectories (A→B→D and D→B→C). Press
# **Imitate**: a cloning policy from A follows the data to D, and the goal C is never
# reached. Press **Stitch**: value propagation marks B as the high-value junction, and
# the offline RL policy composes A→B (path 1) with B→C (path 2) to reach the goal.
# Green is the stitched, better-than-data path.

# %% nbgrader={"grade": false, "grade_id": "demo", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the interactive demo (a static figure is shown where widgets cannot run).
stitching.stitching_demo()

# %% [markdown]
# ## 8. Check your understanding
#
# **Question 1.** A log contains A→B→D and D→B→C but no trajectory from A to the goal
# C. What can offline RL do that behavioral cloning cannot?
#
# The options are shown by the cell below (their order changes from term to term).
#
# Set `answer_stitching_question` to the letter of your answer.

# %% nbgrader={"grade": false, "grade_id": "q6_options", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the question's options.
Q6 = Choices("ch01-q6", {
    "collect_more": r"Collect a new trajectory from A to C to fill the gap in the log.",
    "stitch": (r"Propagate C's value back through B with the Bellman backup and stitch A→B (from "
          r"trajectory 1) with B→C (from trajectory 2), a path better than any in the log."),
    "copy_best": r"Copy trajectory 2 more faithfully, because it is the one that reaches the goal.",
    "impossible": (r"Nothing: with no trajectory from A to C in the log, no offline method can reach "
          r"C from A.")})
Q6.show()

# %% nbgrader={"grade": false, "grade_id": "q6_answer", "locked": false, "schema_version": 3, "solution": true, "task": false}
answer_stitching_question = None   # a letter shown above, e.g. "A"
### BEGIN SOLUTION
answer_stitching_question = Q6.letter("stitch")
### END SOLUTION

# %% nbgrader={"grade": true, "grade_id": "q6_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
record("q6", expect_choice(answer_stitching_question, Q6.letters, "answer_stitching_question"),
       hint="not quite: reread what the Bellman backup does with the junction B")
print("Question 1: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert answer_stitching_question == Q6.letter("stitch"), (
    "not quite: offline RL cannot collect data, and copying is what BC does; the backup carries "
    "C's value back through B, so the policy can stitch fragments of the two trajectories")
### END HIDDEN TESTS

# %% [markdown]
# ## What to remember
# - Imitation and offline RL share the input, a fixed log, but not the goal: imitation
#   matches the data, offline RL tries to beat it.
# - BC never looks at rewards. At a junction it copies the majority (or a tie), so it
#   can never do better than the behavior it copies.
# - The Bellman backup over logged transitions carries the goal's value backward
#   through shared states, so the greedy policy stitches fragments of different
#   trajectories into a path better than any in the log.
# - Power and peril, same mechanism: a max over an action the log never took trusts a
#   value nothing can check. The next chapter finds the exact line where that happens.

# %% [markdown]
# ## Before you submit
# Save the notebook (Ctrl+S), then press **Check my notebook**: it runs the saved file from
# the top in a fresh kernel, as grading will, and lists every graded cell by its heading.
# Hidden checks run only when your notebook is graded, so a clean report is not full marks.

# %% nbgrader={"grade": false, "grade_id": "self_check", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the course's own check of your saved notebook (the report of `python -m labkit.validate`).
from labkit.validate import self_check
self_check("ch01_stitching.ipynb")
