# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Chapter 9 — Cheat sheet & connections, and the capstone benchmark
#
# *Offline Reinforcement Learning, lecture 17 — code lab 9.*
#
# You arrived able to run Q-learning on any stream of transitions. You leave knowing why
# that fails on a frozen log, and three structurally different ways to make it work,
# plus a generative model that sidesteps the problem. This lab puts the whole lecture on
# one page, then tests its benchmark claim yourself: on a maze whose log never goes from
# the start to the goal, is it **imitation < policy constraint < conservative / in-sample**?
#
# **You will**
# 1. match each method of the cheat sheet to how it blocks the out-of-distribution (OOD)
#    leak and to its catch;
# 2. write the D4RL normalised score $100\,(R - R_{\text{random}}) / (R_{\text{expert}} - R_{\text{random}})$;
# 3. write the evaluation loop that rolls a policy out in a Gymnasium environment for
#    many episodes, reproducibly;
# 4. write the results table: mean and standard deviation over seeds;
# 5. re-enter your chapter 5 CQL(H) regulariser and your chapter 6 advantage-weighted
#    extraction, which the capstone's CQL and IQL run on;
# 6. run BC, naive fitted Q iteration, a policy constraint, CQL and IQL on a stitching
#    maze over several seeds, see which orderings are robust and which depend on a
#    setting, and compare them with the published D4RL AntMaze results;
# 7. read the frontier (Cal-QL, DR3) and answer a question on it.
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

from labkit import capstone
from labkit.capstone import MazeEnv, TablePolicy, expect_match
from labkit.checks import expect_array, expect_choice, expect_close, expect_float, grading_rng, record
from labkit.cql import expect_scalar_tensor
from labkit.datasets import load_dataset, support_mask
from labkit.iql import RecordingQ, expect_policy
from labkit.term import Choices, term_int

torch.set_num_threads(1)   # the tensors here are tiny: one thread is fastest (and fair on a shared machine)

# %% [markdown]
# ## 1. The one failure, three fixes: the cheat sheet
#
# Every method of the lecture is an answer to one failure: the bootstrap target
# $r + \gamma \max_{a'} Q(s', a')$ evaluates $Q$ at actions the log never took, the max
# picks the most over-valued of them, and offline nothing ever corrects it.
#
# | Idea | What it does | How it blocks the OOD leak | Cost / catch |
# |---|---|---|---|
# | Naive offline Q | FQI on the log | It doesn't: max queries OOD actions | Death spiral; diverges |
# | Behavioral cloning | Copy the data | Never leaves the data | Can't beat the data (no stitching) |
# | Policy constraint (BCQ, BRAC) | Keep $\pi$ near $\pi_\beta$ | Policy can't pick OOD actions, so max can't either | Leash $\varepsilon$ hard to set; too tight = imitation |
# | Conservatism (CQL) | Push down OOD Q-values | OOD actions can't out-score the data, so max avoids them | Can be over-conservative; un-learns when fine-tuning (Cal-QL fixes) |
# | In-sample (IQL) | Upper expectile of in-data values | Never evaluates an OOD action at all | Expectile $\tau$ is a knob; needs separate $V$, $Q$ nets |
# | Diffuser | Denoise whole trajectories | Samples stay on the data manifold by construction | Generative + slow sampling; not value-based |
#
# Read it as the lecture's throughline: Lecture 8 gave you the off-policy max and
# called it a superpower (you can learn from any data). This lecture shows the catch:
# any data is fine only if your policy stays where the data actually is. Policy
# constraints keep the *policy* there, conservatism makes the *values* honest where the
# data is not, in-sample learning never *asks* about anything else, and Diffuser only
# ever *generates* things that look like the data.
#
# ### Check your understanding: the cumulative quiz
#
# Cover the table above (no peeking) and match each of the six methods with how it
# blocks the OOD leak and with its catch. Each list has one option that fits no
# method. The options are shown by the cell below (their order changes from term to
# term).

# %% nbgrader={"grade": false, "grade_id": "quiz_options", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the quiz's two lists of options.
LEAK = Choices("ch09-leak", {
    "none": "It doesn't: the max in the target still queries actions the log never took.",
    "copy": "It never leaves the data: it only reproduces the logged actions and never bootstraps.",
    "constraint": ("The learned policy may only use actions the logger used, so the max in the target "
                   "cannot reach any others either."),
    "pushdown": ("The values of out-of-distribution actions are pushed down until they cannot "
                 "out-score the data, so the max avoids them on its own."),
    "in_sample": ("It never evaluates an out-of-distribution action at all: every value it learns "
                  "comes from logged (state, action) pairs."),
    "manifold": ("It generates whole trajectories that look like the log, so its plans stay on the "
                 "data manifold by construction."),
    "more_data": "It keeps adding data of the same kind until the unseen actions are covered.",
})
CATCH = Choices("ch09-catch", {
    "spiral": "Death spiral: its values diverge and its policy chases actions it never saw succeed.",
    "no_stitch": "It cannot beat the data: it never stitches pieces of trajectories into a better path.",
    "leash": "Its leash is hard to set: too tight and it is just imitation, too loose and OOD actions leak back.",
    "conservative": ("It can be over-conservative, and its mis-scaled values un-learn when fine-tuning "
                     "online begins (what Cal-QL fixes)."),
    "knob": "Its expectile is a knob to tune, and it needs separate V and Q networks.",
    "slow": "It is generative and slow to sample, and it is not value-based.",
    "exact_pi_beta": "It needs the exact probabilities of the behavior policy, which no log provides.",
})
print("How it blocks the OOD leak:")
LEAK.show()
print("Its catch:")
CATCH.show()

# %% [markdown]
# Fill in `matches`: for every method, the pair (letter of how it blocks the leak,
# letter of its catch), e.g. `("A", "C")`. Each method is graded on its own.

# %% nbgrader={"grade": false, "grade_id": "quiz_answer", "locked": false, "schema_version": 3, "solution": true, "task": false}
matches = {method: (None, None) for method in
           ("naive offline Q", "behavioral cloning", "policy constraint", "CQL", "IQL", "Diffuser")}
### BEGIN SOLUTION
matches = {
    "naive offline Q": (LEAK.letter("none"), CATCH.letter("spiral")),
    "behavioral cloning": (LEAK.letter("copy"), CATCH.letter("no_stitch")),
    "policy constraint": (LEAK.letter("constraint"), CATCH.letter("leash")),
    "CQL": (LEAK.letter("pushdown"), CATCH.letter("conservative")),
    "IQL": (LEAK.letter("in_sample"), CATCH.letter("knob")),
    "Diffuser": (LEAK.letter("manifold"), CATCH.letter("slow")),
}
### END SOLUTION

# %% nbgrader={"grade": true, "grade_id": "qnaive_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Quiz: naive offline Q.
_pair = expect_match(matches, "naive offline Q", LEAK.letters, CATCH.letters)
record("qnaive", list(_pair), hint="not quite: reread the naive offline Q row (what does the max in its target do?)")
print("Naive offline Q: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert tuple(_pair) == (LEAK.letter("none"), CATCH.letter("spiral")), (
    "not quite: naive offline Q does nothing against the leak, and its values spiral upward")
### END HIDDEN TESTS

# %% nbgrader={"grade": true, "grade_id": "qbc_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Quiz: behavioral cloning.
_pair = expect_match(matches, "behavioral cloning", LEAK.letters, CATCH.letters)
record("qbc", list(_pair), hint="not quite: reread the behavioral cloning row (chapter 1: imitation is not offline RL)")
print("Behavioral cloning: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert tuple(_pair) == (LEAK.letter("copy"), CATCH.letter("no_stitch")), (
    "not quite: BC never leaves the data, and so it can never stitch a better path")
### END HIDDEN TESTS

# %% nbgrader={"grade": true, "grade_id": "qpc_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Quiz: policy constraint.
_pair = expect_match(matches, "policy constraint", LEAK.letters, CATCH.letters)
record("qpc", list(_pair), hint="not quite: reread the policy constraint row (chapter 4: the leash)")
print("Policy constraint: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert tuple(_pair) == (LEAK.letter("constraint"), CATCH.letter("leash")), (
    "not quite: a constrained policy can't pick OOD actions, and its leash is hard to set")
### END HIDDEN TESTS

# %% nbgrader={"grade": true, "grade_id": "qcql_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Quiz: CQL.
_pair = expect_match(matches, "CQL", LEAK.letters, CATCH.letters)
record("qcql", list(_pair), hint="not quite: reread the conservatism row (chapter 5: which values does CQL change?)")
print("CQL: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert tuple(_pair) == (LEAK.letter("pushdown"), CATCH.letter("conservative")), (
    "not quite: CQL pushes OOD values down, and can be over-conservative when fine-tuning")
### END HIDDEN TESTS

# %% nbgrader={"grade": true, "grade_id": "qiql_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Quiz: IQL.
_pair = expect_match(matches, "IQL", LEAK.letters, CATCH.letters)
record("qiql", list(_pair), hint="not quite: reread the in-sample row (chapter 6: what does IQL never do?)")
print("IQL: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert tuple(_pair) == (LEAK.letter("in_sample"), CATCH.letter("knob")), (
    "not quite: IQL never evaluates an OOD action, and pays with the expectile knob and two nets")
### END HIDDEN TESTS

# %% nbgrader={"grade": true, "grade_id": "qdiffuser_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Quiz: Diffuser.
_pair = expect_match(matches, "Diffuser", LEAK.letters, CATCH.letters)
record("qdiffuser", list(_pair), hint="not quite: reread the Diffuser row (chapter 8: a different paradigm)")
print("Diffuser: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert tuple(_pair) == (LEAK.letter("manifold"), CATCH.letter("slow")), (
    "not quite: Diffuser's samples stay on the data manifold, and it pays with slow generative sampling")
### END HIDDEN TESTS

# %% [markdown]
# ## 2. The capstone: a stitching maze
#
# The lecture's benchmark plot (D4RL) shows the same ranking at scale as the showcase of
# chapter 7: imitation < policy-constraint methods < conservative / in-sample methods,
# *especially on the "stitching" maze tasks*. In D4RL's AntMaze, a robot ant learns to
# walk a maze from logs of an ant driving between other places; the "play" and "diverse"
# logs never drive from the task's start to its goal, so a good policy has to stitch
# pieces of different trajectories together (chapter 1). We rebuild that test small
# enough to run in seconds.
#
# **The world.** A discrete maze (below): the robot starts in **S** and must reach the
# goal **G**. The four actions move up, right, down, left (a move into a wall stays put);
# a move fails with probability 0.15 (the wheels slip and the robot stays where it is).
# Every step costs $-1$, so the return of an episode is minus the number of steps it
# took; entering G ends the episode (`terminated`), and after 100 steps without
# reaching it the episode is cut off (`truncated`), with return $-100$. `MazeEnv` has
# the Gymnasium API; stepping an episode after it ended raises an error.
#
# **The log** (`data/ch09_maze.npz`, D4RL keys). A navigator drove between landmarks,
# taking a random action now and then: 16 times from S to the dead end **D**, 8 times
# from D to G, and 8 times from G back to S. No trajectory goes from S to G. All three
# pieces pass the junction **J**, where a value-based method can stitch S → J (from the
# first piece) with J → G (from the second). At J the log turns towards D more often
# than towards G (the cell below counts the turns: how many depends on the term's log).

# %% nbgrader={"grade": false, "grade_id": "maze_world", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the maze, its log and a picture of both.
data = load_dataset("ch09_maze")
traj = capstone.trajectory_ids(data)
print(f"{data['actions'].size} logged transitions in {traj.max() + 1} trajectories; "
      f"{int(data['terminals'].sum())} of them end in G; none starts in S and reaches G")
print(f"the shortest path from S to G has {capstone.distances_to(capstone.GOAL)[capstone.START]} moves")
_turns = capstone.LogTables.from_log(data).counts[capstone.JUNCTION]
print(f"at J the log turns towards D {int(_turns[capstone.shortest_path_actions(capstone.DEAD_END)[capstone.JUNCTION]])} "
      f"times, towards G {int(_turns[capstone.shortest_path_actions(capstone.GOAL)[capstone.JUNCTION]])} times")
fig, ax = plt.subplots(figsize=(6.5, 3.6), layout="constrained")
capstone.draw_log(ax, data)
plt.show()

# %% [markdown]
# ## 3. The D4RL normalised score
#
# Raw returns do not compare across tasks: $-40$ is excellent in a big maze and poor in
# a small one. D4RL (Fu et al., 2020) reports every result as a **normalised score**
# against two reference policies on the same task, a random one and an expert:
#
# $$\text{score}(R) = 100 \cdot \frac{R - R_{\text{random}}}{R_{\text{expert}} - R_{\text{random}}}.$$
#
# A policy that does no better than random scores 0, one that matches the expert scores
# 100. Nothing clips it: a policy worse than random scores below 0, one that beats the
# reference expert scores above 100.
#
# ### TODO 1 — the normalised score
# Write `normalised_score` for an array of returns of any shape.
# - Subtract the *random* reference, then divide by the gap from random to expert.
# - Return a float array of the same shape as `returns`; do not clip.

# %% nbgrader={"grade": false, "grade_id": "q1_normalised_score", "locked": false, "schema_version": 3, "solution": true, "task": false}
def normalised_score(returns, r_random, r_expert):
    """The D4RL normalised score of each return.

    returns:  array-like of returns, any shape
    r_random: float, the random policy's mean return on the task (the 0 of the scale)
    r_expert: float, the expert's mean return (the 100 of the scale), r_expert != r_random
    returns:  np.ndarray of floats, the same shape as ``returns``:
              100 * (returns - r_random) / (r_expert - r_random), not clipped
    """
    ### BEGIN SOLUTION
    gap = float(r_expert) - float(r_random)                      # from "random" to "expert"
    return 100.0 * (np.asarray(returns, dtype=float) - float(r_random)) / gap
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q1_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 1: a maze where random takes 100 steps and the expert 28.
s = normalised_score(np.array([-100.0, -28.0, -64.0]), -100.0, -28.0)
record("q1_visible/maze", s)
expect_array(s, (3,), "normalised_score")
expect_close(s[0], 0.0, "a return equal to the random reference scores 0: subtract r_random first")
expect_close(s[1], 100.0, "a return equal to the expert reference scores 100: divide by (r_expert - r_random)")
expect_close(s[2], 50.0, "-64 is halfway from -100 (random) to -28 (expert): it scores 50")
s = normalised_score(np.array([[-120.0, -10.0]]), -100.0, -28.0)
record("q1_visible/unclipped", s)
expect_array(s, (1, 2), "normalised_score")
expect_close(s, [[-20 / 72 * 100, 90 / 72 * 100]], "worse than random is below 0, better than the expert "
             "above 100: do not clip, and keep the shape of returns")
s = normalised_score(np.array([2.0, 5.0]), 2.0, 6.0)
record("q1_visible/positive", s)
expect_close(s, [0.0, 75.0], "with r_random = 2 and r_expert = 6, the return 5 is 3/4 of the way: 75")
print("TODO 1: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q1_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 1 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q1_hidden"), []
for _k, _shape in enumerate([(7,), (3, 4), (2, 3, 5), (1,)]):
    _r_random = float(_rng.uniform(-200.0, 50.0))                   # never 0: the baseline matters
    # the last case always has expert below random (a negative gap: the sign must be kept,
    # so |expert - random| is caught at every seed); the others at random
    _sign = -1 if _k == 3 or _rng.random() < 0.2 else 1
    _r_expert = _r_random + float(_rng.uniform(5.0, 150.0)) * _sign
    _returns = _r_random + (_r_expert - _r_random) * _rng.uniform(-0.5, 1.5, _shape)   # some below random
    _s = expect_array(normalised_score(_returns.copy(), _r_random, _r_expert), _shape, "normalised_score")
    record(f"q1_hidden/case{len(_cases)}", _s,
           hint="normalised_score differs from the reference on random returns and references: subtract the "
                "random reference, divide by (expert - random), multiply by 100, keep the shape, do not clip")
    _cases.append((_returns, _r_random, _r_expert, _s))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_score(R, lo, hi):
    return 100.0 * (np.asarray(R, float) - lo) / (hi - lo)

for _returns, _r_random, _r_expert, _s in _cases:
    expect_close(_s, _ref_score(_returns, _r_random, _r_expert),
                 "normalised_score differs from the reference on random returns and references")
### END HIDDEN TESTS

# %% [markdown]
# ## 4. The evaluation loop
#
# A score is only as good as the returns behind it. An offline RL paper evaluates each
# trained policy by rolling it out in the real environment for many episodes, and it must
# do so *reproducibly*: the same seed gives the same numbers, different episodes see
# different randomness (slips, here), and each episode stops exactly where the
# environment says it ends.
#
# With the Gymnasium API an episode is `obs, info = env.reset(...)`, then repeatedly
# `obs, reward, terminated, truncated, info = env.step(action)` until `terminated`
# (the task ended: the goal was reached) **or** `truncated` (the time limit cut it off).
# Seed the environment once, on the first reset: `env.reset(seed=seed)` starts one
# random stream, and every later `env.reset()` (without a seed) continues it, so the
# episodes differ from each other and the whole evaluation repeats exactly.
#
# A policy here is a callable `policy(obs) -> action`; `TablePolicy(table, seed)` turns
# a table of action probabilities into one, with its own seeded generator for the
# actions of stochastic rows.
#
# ### TODO 2 — evaluate a policy
# Write `evaluate`: the (undiscounted) return of each of `n_episodes` episodes.
# - Episode 0 starts with `env.reset(seed=seed)`, every later one with `env.reset()`.
# - Stop an episode at `terminated` or `truncated`, whichever comes first; the
#   environment decides, not a step count of yours (`MazeEnv` raises if you step on).
# - The return is the plain sum of the episode's rewards (no discount: D4RL scores
#   undiscounted returns).

# %% nbgrader={"grade": false, "grade_id": "q2_evaluate", "locked": false, "schema_version": 3, "solution": true, "task": false}
def evaluate(env, policy, n_episodes, seed):
    """Roll ``policy`` out in ``env`` for ``n_episodes`` episodes, reproducibly.

    env:        a Gymnasium env (reset(seed=...) / step(action) -> obs, reward,
                terminated, truncated, info)
    policy:     callable obs -> action
    n_episodes: int >= 1
    seed:       int, seeds the environment's random stream on the first reset only
    returns:    (n_episodes,) float array, the undiscounted return of each episode
    """
    ### BEGIN SOLUTION
    returns = np.zeros(int(n_episodes))
    for episode in range(int(n_episodes)):
        obs, _ = env.reset(seed=int(seed)) if episode == 0 else env.reset()   # one seeded stream
        done = False
        while not done:
            obs, reward, terminated, truncated, _ = env.step(policy(obs))
            returns[episode] += float(reward)
            done = terminated or truncated
    return returns
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q2_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 2.
expert = TablePolicy(capstone.expert_table())
# Without slips the expert walks the 24-move shortest path from S to G in every episode.
R = evaluate(MazeEnv(slip=0.0), expert, 3, seed=0)
record("q2_visible/no_slip", R)
expect_array(R, (3,), "evaluate")
expect_close(R, [-24.0] * 3, "without slips the expert reaches G in 24 steps: each episode returns -24 "
             "(the sum of the -1 rewards up to and including the step into G)")
# A policy that pushes against the wall above S forever: only the time limit ends it.
stuck = TablePolicy(np.eye(4)[np.zeros(capstone.N_STATES, int)])
R = evaluate(MazeEnv(slip=0.0, max_steps=7), stuck, 2, seed=0)
record("q2_visible/truncated", R)
expect_close(R, [-7.0, -7.0], "a policy that never arrives is truncated after max_steps = 7 steps: return -7")
# With slips, the episodes must differ from each other and the whole evaluation must repeat.
R1 = evaluate(MazeEnv(slip=0.5), expert, 6, seed=3)
R2 = evaluate(MazeEnv(slip=0.5), expert, 6, seed=3)
R3 = evaluate(MazeEnv(slip=0.5), expert, 6, seed=4)
record("q2_visible/slips", np.stack([R1, R2, R3]))
expect_array(R1, (6,), "evaluate")
assert np.all(R1 <= -24) and np.all(R1 >= -100), f"every episode takes at least 24 and at most 100 steps, got {R1}"
assert np.unique(R1).size > 1, (f"all 6 episodes returned {R1[0]}: with slips they should differ. Seed only the "
                                "first reset; reset(seed=seed) on every episode replays the same randomness")
expect_close(R2, R1, "the same seed should give the same returns: seed the first reset with `seed`")
assert not np.array_equal(R1, R3), "a different seed should give different returns"
print("TODO 2: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q2_hidden", "locked": true, "points": 3, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 2 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
import gymnasium as _gym
_rng, _cases = grading_rng("q2_hidden"), []
for _k in range(6):
    _slip, _max = float(_rng.uniform(0.1, 0.6)), int(_rng.integers(20, 80))
    _table = _rng.dirichlet(np.ones(4) * 0.5, size=capstone.N_STATES)          # a stochastic policy
    if _k % 2 == 0:
        _table = 0.2 * _table + 0.8 * capstone.expert_table()                  # ... that often arrives
    _limit = int(_rng.integers(8, _max)) if _k >= 4 else None                  # a time limit the env hides
    _seed, _n = int(_rng.integers(0, 2**31)), int(_rng.integers(1, 12))
    _make = lambda s=_slip, m=_max, l=_limit: (MazeEnv(slip=s, max_steps=m) if l is None else
                                               _gym.wrappers.TimeLimit(MazeEnv(slip=s, max_steps=m), l))
    _R = expect_array(evaluate(_make(), TablePolicy(_table, seed=_k), _n, _seed), (_n,), "evaluate")
    record(f"q2_hidden/case{_k}", _R,
           hint="evaluate differs from the reference on a random slippery maze with a stochastic policy: seed "
                "only the first reset, stop at terminated or truncated (the env's, or a wrapper's time limit), "
                "and sum the undiscounted rewards of each episode")
    _cases.append((_make, _table, _k, _n, _seed, _R))
# Every seed: the expert on a very slippery maze, 8 episodes (they differ unless seeds are reused).
_seed = int(_rng.integers(0, 2**31))
_R_expert = expect_array(evaluate(MazeEnv(slip=0.6), TablePolicy(capstone.expert_table()), 8, _seed), (8,),
                         "evaluate")
record("q2_hidden/expert", _R_expert, hint="evaluate differs from the reference for the expert on a slippery maze: "
                                    "seed only the first reset, every later episode continues that stream")
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_evaluate(env, pol, n, seed):
    out = np.zeros(n)
    for i in range(n):
        o, _ = env.reset(seed=seed) if i == 0 else env.reset()
        total, end = 0.0, False
        while not end:
            o, r, te, tr, _ = env.step(pol(o))
            total, end = total + r, te or tr
        out[i] = total
    return out

for _make, _table, _k, _n, _s, _R in _cases:
    expect_close(_R, _ref_evaluate(_make(), TablePolicy(_table, seed=_k), _n, _s),
                 "evaluate differs from the reference on a random slippery maze")
expect_close(_R_expert, _ref_evaluate(MazeEnv(slip=0.6), TablePolicy(capstone.expert_table()), 8, _seed),
             "evaluate differs from the reference for the expert on a slippery maze")
### END HIDDEN TESTS

# %% [markdown]
# The two reference policies of the normalised score, measured with your `evaluate`
# (given): the random policy (every action with probability 1/4) and the expert (the
# shortest path to G, computed from the maze itself, which no offline method sees).

# %% nbgrader={"grade": false, "grade_id": "references", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the D4RL-style reference returns of this task.
SEED = term_int("ch09-seed", 0, 0, 10**6)      # the first seed of this term's benchmark
N_REFERENCE_EPISODES = 200
env = MazeEnv()
r_random = r_expert = None   # filled by your evaluate below
r_random = float(evaluate(env, TablePolicy(capstone.random_table(), seed=SEED), N_REFERENCE_EPISODES,
                          seed=SEED).mean())
r_expert = float(evaluate(env, TablePolicy(capstone.expert_table(), seed=SEED), N_REFERENCE_EPISODES,
                          seed=SEED + 1).mean())
print(f"random reference: mean return {r_random:.1f}; expert reference: mean return {r_expert:.1f}")

# %% [markdown]
# The random policy never finds G within the time limit: its return is the time limit
# itself. The expert needs a few more steps than the 24 moves of the shortest path,
# because some of its moves slip.
#
# ## 5. The results table
#
# D4RL papers report each method as a mean $\pm$ a standard deviation **over training
# seeds**: every seed trains the method again and evaluates it on many episodes, the
# seed's score is the mean over its episodes, and the spread that matters is how much
# that score changes from one training run to the next, not how much single episodes
# differ (a long evaluation averages those out).
#
# ### TODO 3 — mean and standard deviation over seeds
# Write `results_table` for per-episode normalised scores of shape
# (methods, seeds, episodes).
# - First average each seed's episodes; then take the mean and the standard deviation
#   of those per-seed scores over the seeds.
# - Use the population standard deviation (`np.std`'s default, `ddof=0`).

# %% nbgrader={"grade": false, "grade_id": "q3_results_table", "locked": false, "schema_version": 3, "solution": true, "task": false}
def results_table(scores):
    """Mean and standard deviation over seeds of each method's normalised score.

    scores:  (M, K, E) float, the normalised score of episode e of seed k of method m
    returns: (mean, std), two (M,) float arrays: over the K per-seed scores
             (each the mean over that seed's E episodes), their mean and their std (ddof=0)
    """
    ### BEGIN SOLUTION
    per_seed = np.asarray(scores, dtype=float).mean(axis=2)        # (M, K): one score per training run
    return per_seed.mean(axis=1), per_seed.std(axis=1)             # (M,), (M,) over the seeds
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q3_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 3: 2 methods, 2 seeds, 2 episodes per seed.
toy_scores = np.array([[[10.0, 30.0], [50.0, 70.0]],      # method 0: seed means 20 and 60
                       [[0.0, 100.0], [100.0, 0.0]]])     # method 1: seed means 50 and 50
res = results_table(toy_scores)
assert isinstance(res, tuple) and len(res) == 2, "results_table should return (mean, std)"
mean, std = expect_array(res[0], (2,), "mean"), expect_array(res[1], (2,), "std")
record("q3_visible/toy", np.stack([mean, std]))
expect_close(mean, [40.0, 50.0], "the mean over seeds of the per-seed means: (20 + 60) / 2 and (50 + 50) / 2")
expect_close(std[1], 0.0, "method 1 scores 50 on both seeds: its std over seeds is 0, however much its "
             "single episodes differ (average the episodes before taking the std)")
expect_close(std[0], 20.0, "method 0's seed scores are 20 and 60: their std (ddof=0) is 20")
# Three seeds and one episode each: the std is over the seeds, not over the methods.
res = results_table(np.array([[[1.0], [2.0], [3.0]]]))
record("q3_visible/three_seeds", np.concatenate([np.ravel(r) for r in res]))
expect_array(res[1], (1,), "std")
expect_close(res[1], [np.sqrt(2 / 3)], "seed scores 1, 2, 3: population std sqrt(2/3) (ddof=0)")
print("TODO 3: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q3_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 3 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q3_hidden"), []
for _M, _K, _E in [(5, 3, 7), (2, 6, 4), (4, 2, 9)]:                    # M, K, E all different
    _scores = _rng.normal(50.0, 30.0, (_M, _K, _E)) + _rng.normal(0.0, 20.0, (_M, _K, 1))
    _res = results_table(_scores.copy())
    assert isinstance(_res, tuple) and len(_res) == 2, "results_table should return (mean, std)"
    _mean, _std = expect_array(_res[0], (_M,), "mean"), expect_array(_res[1], (_M,), "std")
    record(f"q3_hidden/case{len(_cases)}", np.stack([_mean, _std]),
           hint="results_table differs from the reference on random scores: average each seed's episodes, "
                "then the mean and the population std (ddof=0) over the seeds")
    _cases.append((_scores, _mean, _std))
# Episodes that differ wildly while every seed's mean is the same: the std over seeds is 0.
_scores = np.repeat(_rng.normal(0.0, 40.0, (3, 1, 8)), 4, axis=1)[:, :, _rng.permutation(8)]
_res = results_table(_scores.copy())
_mean, _std = expect_array(_res[0], (3,), "mean"), expect_array(_res[1], (3,), "std")
record("q3_hidden/equal_seeds", np.stack([_mean, _std]), atol=1e-6,
       hint="results_table: when every seed has the same mean score, the std over seeds is 0")
_cases.append((_scores, _mean, _std))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_table(sc):
    seeds = sc.mean(axis=2)
    return seeds.mean(axis=1), seeds.std(axis=1)

for _scores, _mean, _std in _cases:
    _m, _s = _ref_table(_scores)
    expect_close(_mean, _m, "results_table's mean differs from the reference")
    expect_close(_std, _s, "results_table's std differs from the reference", atol=1e-6)
### END HIDDEN TESTS

# %% [markdown]
# ## 6. The five methods
#
# `labkit.capstone` gives the loops of every method (read them: `capstone.cql_q??` and
# so on); the two pieces that make CQL and IQL what they are, you write again below, as
# you wrote them in chapters 5 and 6, and the loops call yours.
#
# - **BC** (chapter 1): the most frequently logged action in each cell (D4RL evaluates
#   a BC policy by its most likely action). It never looks at a reward.
# - **Naive FQI** (chapter 2): fitted Q iteration with $\max_{a'}$ over *every* action.
#   A table regresses each logged pair on its targets; a pair the log never took keeps
#   its initial value 0, and nothing ever corrects it. With $-1$ per step every real
#   value is negative, so that 0 claims "this action reaches the goal at once": the
#   tabular form of the optimistic extrapolation of chapter 2, and the max finds it.
# - **Policy constraint** (chapter 4): a *total-variation* leash instead of chapter 4's
#   KL leash or BCQ filter. The policy may move at most $\varepsilon$ of probability
#   away from the logged action frequencies $\hat\pi_\beta$, and only onto logged
#   actions; the best policy within that leash is the mixture
#   $(1-\varepsilon)\,\hat\pi_\beta + \varepsilon \cdot$ (best logged action). Its Q
#   backs up that same leashed policy (SARSA-style), so no unlogged action enters a
#   target.
# - **CQL** (chapter 5): the same fitted Q iteration as naive FQI, from the same
#   optimistic table of zeros and with the same max over every action in the target,
#   but each fit minimises the Bellman error **plus the CQL(H) regulariser**
#   $\alpha\,\big(\log\sum_a e^{Q(s,a)} - Q(s, a_{\text{data}})\big)$ averaged over the
#   log, by gradient steps on the table: your `cql_penalty` (TODO 4), differentiated by
#   autograd. Every unlogged action is pushed down by its softmax weight, the logged ones
#   are pulled up, and the max stops finding the fantasies.
# - **IQL** (chapter 6): $V$ and $Q$ take turns, as IQL's two networks do.
#   $Q(s,a) = \bar r + \gamma\,\mathbb E[V(s')]$ over the logged transitions, and $V(s)$
#   takes plain gradient steps on the expectile loss ($\tau = 0.9$) of the residuals
#   $Q(s,a) - V(s)$ of the logged actions at $s$. Where both stop moving, $V(s)$ is the
#   upper expectile of the logged actions' values; $Q$ is only ever defined on logged
#   pairs. The policy is extracted by **advantage-weighted regression** with
#   temperature $\beta = 10$: your `awr_weights` and `awr_policy` (TODO 5).
#
# **Each method's knob is fixed before any result**, by a rule, not by the benchmark:
# IQL uses the paper's AntMaze settings ($\tau = 0.9$, $\beta = 10$, weights clipped at
# 100, as in chapter 6); CQL uses $\alpha = 1$, the middle of chapter 5's range; the
# leash is $\varepsilon = 0.5$, half-way between imitation ($\varepsilon = 0$) and the
# greedy in-sample policy ($\varepsilon = 1$). Section 8 then sweeps the leash and
# $\alpha$ and reports the whole sweep, so you can see which conclusions depend on them.
#
# ### TODO 4 — the CQL(H) regulariser, again
# Write `cql_penalty` as in chapter 5 (same contract): `q_values[i]` holds
# $Q(s_i, \cdot)$ for every action and `actions[i]` is the logged action $a_i$.
# - The soft max is over **actions** (dim 1); the data term is only the logged action's
#   value. Average over the batch and multiply by `alpha` once.
# - Stay in torch (no `.item()`, numpy or `.detach()`): `capstone.cql_q` differentiates it.
# - Compute it for the whole batch at once, with torch operations on the (B, A) tensor,
#   not a Python loop over its rows: `capstone.cql_q` calls it on the whole log (hundreds of
#   rows) about 5,400 times in this lab (300 iterations in each of 18 trainings), and a
#   loop over rows can make the notebook run longer than grading allows. The visible checks
#   time one call.

# %% nbgrader={"grade": false, "grade_id": "q4_cql_penalty", "locked": false, "schema_version": 3, "solution": true, "task": false}
def cql_penalty(q_values, actions, alpha):
    """The CQL(H) regulariser for a batch.

    q_values: (B, A) float tensor, Q(s_i, a) for every action a
    actions:  (B,) int64 tensor, the logged action a_i of each row
    alpha:    float >= 0, the strength
    returns:  scalar (0-dim) tensor, alpha * mean_i (logsumexp_a Q(s_i, a) - Q(s_i, a_i)),
              differentiable with respect to q_values
    """
    ### BEGIN SOLUTION
    soft_max = torch.logsumexp(q_values, dim=1)                              # (B,) pushes every action down
    data_value = q_values.gather(1, actions.long().view(-1, 1)).squeeze(1)   # (B,) pulls the logged one up
    return alpha * (soft_max - data_value).mean()
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q4_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 4.
# Two equal values, the first logged: log(e^0 + e^0) - 0 = log 2.
out = cql_penalty(torch.zeros(1, 2, dtype=torch.float64, requires_grad=True), torch.tensor([0]), 1.0)
value = expect_scalar_tensor(out, "cql_penalty")
record("q4_visible/two_equal", value)
expect_close(value, np.log(2.0), "cql_penalty of Q = (0, 0) with a0 logged should be log 2 = 0.6931: "
             "log-sum-exp over the actions minus the logged action's value")
# The lecture's s' (Q = 9, 5, 7, a1 logged): log(e^9 + e^5 + e^7) - 5 = 4.1429; alpha scales it.
q = torch.tensor([[9.0, 5.0, 7.0]], dtype=torch.float64)
value = expect_scalar_tensor(cql_penalty(q.clone().requires_grad_(), torch.tensor([1]), 2.0), "cql_penalty")
record("q4_visible/lecture_alpha2", value)
expect_close(value, 2.0 * (np.log(np.exp(9) + np.exp(5) + np.exp(7)) - 5.0),
             "cql_penalty at the lecture's s' with alpha = 2 should be 2 x 4.1429 (alpha multiplies the whole "
             "term, once); with 5 - log(...) the sign is flipped, with 9 - 5 it is a max, not a log-sum-exp",
             atol=1e-5)
# A batch of two rows: the mean of 4.1429 (a1 logged) and 0.1429 (a0 logged).
value = expect_scalar_tensor(cql_penalty(torch.cat([q, q]).requires_grad_(), torch.tensor([1, 0]), 1.0),
                             "cql_penalty")
record("q4_visible/batch", value)
expect_close(value, 2.1429316, "a batch's penalty is the mean over its rows (each row minus its own "
             "logged action), not the sum", atol=1e-5)
# Its gradient at Q = (1, 1, 1) with a0 logged: softmax (1/3 each) minus 1 for a0.
q = torch.ones(1, 3, dtype=torch.float64, requires_grad=True)
out = cql_penalty(q, torch.tensor([0]), 1.0)
expect_scalar_tensor(out, "cql_penalty")
out.backward()
record("q4_visible/gradient", q.grad.numpy())
expect_close(q.grad.numpy(), [[-2 / 3, 1 / 3, 1 / 3]], "the gradient at Q = (1, 1, 1), a0 logged, should "
             "be softmax - onehot = (-2/3, 1/3, 1/3): every action pushed down by its softmax weight, "
             "the logged one pulled up by 1")
# Speed: one call (and its gradient) on a batch the size of the log, timed against a plain
# torch operation on the same batch (the best of 5, so a busy machine does not count).
import time as _time
_B = int(len(data["actions"]))
_qb = torch.as_tensor(np.random.default_rng(0).normal(-30.0, 10.0, (_B, 4)))
_ab = torch.as_tensor(np.random.default_rng(1).integers(0, 4, _B))
_yours = _plain = float("inf")
for _rep in range(6):
    _qt = _qb.clone().requires_grad_(True)
    _t0 = _time.perf_counter()
    ((_qt * _qt).mean()).backward()
    _t1 = _time.perf_counter()
    _qt = _qb.clone().requires_grad_(True)
    cql_penalty(_qt, _ab, 1.0).backward()
    _t2 = _time.perf_counter()
    if _rep > 0:                                              # the first round warms up
        _plain, _yours = min(_plain, _t1 - _t0), min(_yours, _t2 - _t1)
_calls = capstone.CQL_ITERS * capstone.CQL_STEPS * (5 + 1 + 4 * 3)   # 5 seeds, the full log, the alpha sweep
assert not (_yours > 2e-3 and _yours > 50 * _plain), (
    f"cql_penalty is correct but slow: one call and its gradient on a batch of {_B} rows (the log's size) "
    f"took {1e3 * _yours:.1f} ms, {_yours / _plain:.0f} times a plain torch operation on the same batch. This lab "
    f"calls it about {_calls} times, about {_calls * _yours / 60:.1f} min at this speed, and grading stops a "
    "notebook that runs too long. Compute it for the whole batch at once, with torch operations on the (B, A) "
    "tensor, not a Python loop over its rows")
print("TODO 4: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q4_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 4 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q4_hidden"), []
_inputs = []
for _B, _A, _loc, _scale in [(1, 3, 0.0, 3.0), (9, 4, 1.0, 2.0), (32, 4, -60.0, 5.0), (12, 5, 800.0, 3.0)]:
    _q = _rng.normal(_loc, _scale, size=(_B, _A))           # the third batch: values of the maze's size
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
    record(f"q4_hidden/value{len(_cases)}", _value, **_tol, hint=_hint)
    record(f"q4_hidden/grad{len(_cases)}", _grad, **_tol,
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
# ### TODO 5 — advantage weights and the weighted-cloning policy, again
# Write `awr_weights` and `awr_policy` as in chapter 6 (same contracts). The weight of a
# logged transition is $w_i = \min\big(\exp(\beta\,(Q(s_i,a_i) - V(s_i))),\ w_{\max}\big)$,
# and with a table the weighted log-likelihood is maximised per state by weighted counts.
# - Exponentiate $\beta A$ **then** clip at `w_max`; read $Q$ only at the logged pairs
#   (the capstone's IQL has no value anywhere else: its table holds nan there).
# - The policy sums weights per (state, action) and normalises per state; a state the
#   log never visits is uniform.

# %% nbgrader={"grade": false, "grade_id": "q5_awr", "locked": false, "schema_version": 3, "solution": true, "task": false}
W_MAX = capstone.IQL_W_MAX   # 100, the clip of the IQL authors' code (chapter 6)


def awr_weights(q, v, observations, actions, beta, w_max=W_MAX):
    """Clipped advantage weights of the logged transitions.

    q:       (S, A) Q table, indexed like a numpy array (q[s, a]); a RecordingQ in the checks
    v:       (S,) float, the state values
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


# %% nbgrader={"grade": true, "grade_id": "q5_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 5: three logged transitions at state 0 of a 2-state, 3-action table.
_q = RecordingQ([[1.0, 1.1, 9.0], [9.0, 9.0, 9.0]])                   # only (0, 0) and (0, 1) are logged
_obs, _act = np.array([0, 0, 0]), np.array([0, 0, 1])
_w = expect_array(awr_weights(_q, np.array([1.0, 0.0]), _obs, _act, 10.0), (3,), "awr_weights")
record("q5_visible/weights", _w)
assert _q.outside(support_mask(_obs, _act, 2, 3)) == 0, "awr_weights read Q at a pair the log never took"
expect_close(_w, [1.0, 1.0, np.exp(1.0)], "A = Q - V is 0, 0 and 0.1: weights exp(10 * A) = 1, 1, e "
             "(exponentiate beta * A of the advantage Q - V, not of Q alone)")
_w = expect_array(awr_weights(RecordingQ([[1.0, 2.0]]), np.array([1.5]), np.array([0, 0]), np.array([0, 1]), 0.0),
                  (2,), "awr_weights")
expect_close(_w, [1.0, 1.0], "at beta = 0 every weight is exp(0) = 1: AWR is behavioral cloning")
_w = expect_array(awr_weights(RecordingQ([[2.0, 0.5]]), np.array([1.0]), np.array([0, 0, 0]), np.array([0, 1, 1]),
                              10.0, 100.0), (3,), "awr_weights")
record("q5_visible/clip", _w)
expect_close(_w, [100.0, np.exp(-5.0), np.exp(-5.0)], "A = 1 gives exp(10) = 22026, clipped to w_max = 100; "
             "A = -0.5 gives exp(-5) (clip the weight from above, after exponentiating)")
_pi = expect_policy(awr_policy(np.array([1.0, 1.0, 2.0]), _obs, _act, 3, 3), (3, 3), "awr_policy")
record("q5_visible/policy", _pi)
expect_close(_pi[0], [0.5, 0.5, 0.0], "state 0: action 0 carries 1 + 1, action 1 carries 2, out of 4")
expect_close(_pi[1:], np.full((2, 3), 1 / 3), "states 1 and 2 are never visited: uniform")
print("TODO 5: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q5_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 5 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("q5_hidden"), []
for _S, _A, _N, _beta in [(6, 3, 40, 10.0), (9, 4, 100, 3.0), (4, 2, 15, 0.7)]:
    _obs, _act = _rng.integers(0, _S - 2, _N), _rng.integers(0, _A, _N)   # two states never visited
    _table = _rng.normal(-50.0, 3.0, (_S, _A))                            # values of the maze's size
    _v = _table.max(axis=1) - _rng.uniform(0.0, 2.0, _S)
    _big = _rng.permutation(_N)[: _N // 4]                                # some advantages above log(100) / beta
    _table[_obs[_big], _act[_big]] = _v[_obs[_big]] + _rng.uniform(5.0, 9.0, _big.size) / _beta
    _w = expect_array(awr_weights(RecordingQ(_table), _v.copy(), _obs.copy(), _act.copy(), _beta), (_N,),
                      "awr_weights")
    record(f"q5_hidden/w{len(_cases)}", _w, rtol=1e-6, atol=1e-10,
           hint="awr_weights differs from the reference on random advantages (some large): "
                "w = exp(beta * (Q - V)), then clipped from above at w_max")
    _pw = _rng.uniform(0.01, 3.0, _N)
    _pi = expect_policy(awr_policy(_pw.copy(), _obs.copy(), _act.copy(), _S, _A), (_S, _A), "awr_policy")
    record(f"q5_hidden/pi{len(_cases)}", _pi, rtol=1e-6, atol=1e-10,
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
# ## 7. The benchmark
#
# Five seeds. Each seed trains every method on a bootstrap resample of the log (whole
# trajectories, drawn with replacement: for deterministic tabular methods this is the
# stand-in for the randomness of training a network) and evaluates it for 40 episodes
# with your `evaluate`; CQL runs your `cql_penalty`, IQL your `awr_weights` and
# `awr_policy`; your `normalised_score` scores every episode and your `results_table`
# summarises (given).

# %% nbgrader={"grade": false, "grade_id": "benchmark_run", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the capstone benchmark, with your five functions.
scores = score_mean = score_std = None   # filled by your functions below
N_SEEDS, N_EPISODES = 5, 40
NAMES = list(capstone.METHODS)
seeds = SEED + np.arange(N_SEEDS)
returns = np.zeros((len(NAMES), N_SEEDS, N_EPISODES))          # (method, seed, episode)
for j, seed in enumerate(seeds):
    trained = capstone.train_all(capstone.bootstrap(data, int(seed)), cql_penalty, awr_weights, awr_policy)
    for i, name in enumerate(NAMES):
        returns[i, j] = evaluate(env, TablePolicy(trained[name][0], seed=int(seed)), N_EPISODES,
                                 seed=int(seed) + 1000)
scores = normalised_score(returns, r_random, r_expert)         # (method, seed, episode)
score_mean, score_std = results_table(scores)
print(f"| method | normalised score (mean ± std over {N_SEEDS} seeds) | mean return |")
print("|---|---|---|")
for i, name in enumerate(NAMES):
    print(f"| {name} | {score_mean[i]:6.1f} ± {score_std[i]:4.1f} | {returns[i].mean():6.1f} |")
fig, ax = plt.subplots(figsize=(7.0, 3.4), layout="constrained")
capstone.plot_scores(ax, NAMES, score_mean, score_std)
plt.show()

# %% nbgrader={"grade": true, "grade_id": "q6_benchmark", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Visible checks: the benchmark, measured with your five functions.
expect_array(score_mean, (len(NAMES),), "score_mean")
expect_array(score_std, (len(NAMES),), "score_std")
record("q6_benchmark/references", [expect_float(r_random, "r_random"), expect_float(r_expert, "r_expert")],
       rtol=1e-9, hint="the reference returns differ from the reference run: check evaluate")
record("q6_benchmark/mean", score_mean, rtol=1e-6, atol=1e-6, hint="the benchmark's mean scores differ from the reference")
record("q6_benchmark/std", score_std, rtol=1e-6, atol=1e-6, hint="the benchmark's std over seeds differs from the reference")
assert -100.0 <= r_random < r_expert < -24.0, (
    f"the references look wrong (random {r_random:.1f}, expert {r_expert:.1f}): returns lie between -100 (the time "
    "limit) and -24 (the shortest path), and the expert should beat random")
_score = dict(zip(NAMES, score_mean))
_bc, _pc, _cql, _iql = (_score[n] for n in ("BC", "policy constraint", "CQL", "IQL"))
assert min(_cql, _iql) > 90.0, (
    f"CQL ({_cql:.1f}) and IQL ({_iql:.1f}) should both come close to the expert (above 90) on this maze: if only "
    "CQL is low, check cql_penalty (its sign, the log-sum-exp); if only IQL is, check awr_weights and awr_policy")
assert _bc < _pc < min(_cql, _iql), (
    f"with the leash fixed at 0.5, BC ({_bc:.1f}) < policy constraint ({_pc:.1f}) < CQL ({_cql:.1f}) and IQL "
    f"({_iql:.1f}) should hold on the mean over seeds")
assert _bc + 30 < min(_cql, _iql), "BC should score far below CQL and IQL on this stitching maze"
print("Benchmark: visible checks passed; hidden checks run when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_eval(env, pol, n, seed):
    out = np.zeros(n)
    for i in range(n):
        o, _ = env.reset(seed=seed) if i == 0 else env.reset()
        end = False
        while not end:
            o, r, te, tr, _ = env.step(pol(o))
            out[i] += r
            end = te or tr
    return out


def _ref_cql(q, a, alpha):
    return alpha * (torch.logsumexp(q, 1) - q[torch.arange(len(a)), a]).mean()


def _ref_weights(q, v, s, a, beta, w_max=W_MAX):
    return np.minimum(np.exp(beta * (q[s, a] - v[s])), w_max)


def _ref_awr(w, s, a, n_s, n_a):
    m = np.zeros((n_s, n_a))
    np.add.at(m, (s, a), w)
    t = m.sum(1, keepdims=True)
    return np.where(t > 0, m / np.where(t > 0, t, 1.0), 1.0 / n_a)


_env = MazeEnv()
_lo = _ref_eval(_env, TablePolicy(capstone.random_table(), seed=SEED), N_REFERENCE_EPISODES, SEED).mean()
_hi = _ref_eval(_env, TablePolicy(capstone.expert_table(), seed=SEED), N_REFERENCE_EPISODES, SEED + 1).mean()
expect_close([r_random, r_expert], [_lo, _hi], "the reference returns differ from the reference run")
_R = np.zeros((len(NAMES), N_SEEDS, N_EPISODES))
for _j, _seed in enumerate(seeds):
    _trained = capstone.train_all(capstone.bootstrap(data, int(_seed)), _ref_cql, _ref_weights, _ref_awr)
    for _i, _name in enumerate(NAMES):
        _R[_i, _j] = _ref_eval(_env, TablePolicy(_trained[_name][0], seed=int(_seed)), N_EPISODES, int(_seed) + 1000)
_per_seed = (100.0 * (_R - _lo) / (_hi - _lo)).mean(axis=2)
expect_close(score_mean, _per_seed.mean(axis=1), "the benchmark's mean scores differ from the reference")
expect_close(score_std, _per_seed.std(axis=1), "the benchmark's std over seeds differs from the reference")
### END HIDDEN TESTS

# %% [markdown]
# ## 8. Reading the results
#
# Which of the lecture's orderings did your table reproduce, and which hold only for a
# setting? Read the numbers off the table above (they depend on the term's log); what
# follows holds for every term's log.
#
# - **Imitation cannot stitch.** BC follows the majority of the log. At J the log mostly
#   turns towards the dead end D (the first piece, S → D, is the most common), and near D
#   the log goes both ways, so BC ends up shuttling around D until the time limit. It
#   scores about as well as the random policy: nothing in imitation can prefer the rarer
#   turn towards G.
# - **Naive FQI never even leaves the start area**: its untouched, optimistic zeros make
#   it push into walls that the log never tried, convinced it is about to arrive.
# - **CQL and IQL stitch** S → J → G and come close to the expert, from a log in which
#   no trajectory did it. CQL starts from the very same optimistic zeros as naive FQI and
#   keeps the same max over every action in its target: the regulariser alone makes the
#   difference.
# - **CQL versus IQL: a tie.** Both reach the expert's level, within a few points of
#   each other; this small maze has no room to separate them. (Over other terms' logs we
#   measured that CQL at $\alpha = 1$ can lose a whole seed on a resample where the turn
#   towards G at J is rare, while IQL does not: CQL sits closer to the cliff of its knob,
#   the sweep below.)
# - **The policy constraint lands in between, because of its leash.** With half of its
#   probability still on the logged frequencies, it takes the wrong turn at J and the
#   backward steps of the G → S piece often enough to lose time. That it lands *between*
#   imitation and the value methods is a property of $\varepsilon = 0.5$, not of policy
#   constraints: the sweep below shows it.
#
# The cell below compares what each value method *believes* the start is worth with what
# its episodes are actually worth.

# %% nbgrader={"grade": false, "grade_id": "beliefs", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: what each value method believes the start is worth, and what it gets (full log).
trained_full = None   # filled by your functions below
trained_full = capstone.train_all(data, cql_penalty, awr_weights, awr_policy)
gamma = capstone.GAMMA
print("method                   believes Q(S, its action)   its episodes are worth (discounted)")
for name in NAMES:
    policy, q = trained_full[name]
    a = int(policy[capstone.START].argmax())
    believed = "        -" if np.isnan(q[capstone.START, a]) else f"{q[capstone.START, a]:9.1f}"
    steps = -evaluate(env, TablePolicy(policy, seed=SEED), N_EPISODES, seed=SEED + 2000)   # (E,) steps taken
    # every step pays -1, so an episode of T steps is worth -(1 - gamma^T) / (1 - gamma), discounted
    worth = np.mean(-(1 - gamma ** steps) / (1 - gamma))
    print(f"{name:24s}  {believed}                  {worth:7.1f}")

# %% [markdown]
# Naive FQI believes the start is worth almost nothing lost (it is "about to arrive")
# while its episodes are worth close to the worst there is: chapter 2's overestimation,
# on a maze. CQL believes *less* than it gets: the regulariser keeps its Q below the
# value of its own policy, pessimism by construction (chapter 5). IQL's upper expectile
# sits between the average and the best of the logged actions' values, so it too
# under-promises.
#
# **The knobs, swept** (given). Each sweep trains on the bootstrap resamples of the
# first 3 seeds and keeps every other setting as in the benchmark.
#
# *The leash.* $\varepsilon = 0$ is the logged action frequencies themselves
# (stochastic imitation), $\varepsilon = 1$ the greedy in-sample policy. In this small
# table the support is known exactly, so even the loosest leash is safe here, and at
# $\varepsilon = 1$ the constraint scores as well as CQL and IQL: "policy constraint <
# conservative / in-sample" holds for a moderate leash, not for every leash. With a
# function approximator and an estimated $\pi_\beta$, loosening it lets OOD actions back
# in (chapter 4), which is why real constraint methods keep it moderate.
#
# *CQL's strength.* $\alpha = 0$ is naive FQI. A small $\alpha$ is enough to push the
# fantasies below the data; a large one makes CQL **over-conservative**: the regulariser
# then dominates the Bellman error, every logged action is valued by how often the log
# took it as much as by where it leads, and CQL takes the log's favourite turn at J,
# towards D, like BC.

# %% nbgrader={"grade": false, "grade_id": "leash_sweep", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the policy constraint's score as the leash loosens, and CQL's as alpha grows (3 seeds, your functions).
def sweep_score(train):
    """Mean and std over the first 3 seeds of the score of train(bootstrap resample) -> policy table."""
    per_episode = np.zeros((1, 3, N_EPISODES))
    for j, seed in enumerate(seeds[:3]):
        policy = train(capstone.bootstrap(data, int(seed)))
        per_episode[0, j] = normalised_score(evaluate(env, TablePolicy(policy, seed=int(seed)), N_EPISODES,
                                                      seed=int(seed) + 1000), r_random, r_expert)
    m, s = results_table(per_episode)
    return m[0], s[0]


LEASHES, ALPHAS = (0.0, 0.25, 0.5, 0.75, 1.0), (0.0, 0.1, 1.0, 10.0)
leash_scores = [sweep_score(lambda d: capstone.leashed_policy(capstone.LogTables.from_log(d), eps)[0])
                for eps in LEASHES]
alpha_scores = [sweep_score(lambda d: capstone.cql_q(d, cql_penalty, alpha)[0]) for alpha in ALPHAS]
print("policy constraint            CQL")
print("  eps   score (3 seeds)      alpha   score (3 seeds)")
for k in range(len(LEASHES)):
    right = f"   {ALPHAS[k]:5.1f}  {alpha_scores[k][0]:6.1f} ± {alpha_scores[k][1]:4.1f}" if k < len(ALPHAS) else ""
    print(f"  {LEASHES[k]:4.2f}  {leash_scores[k][0]:6.1f} ± {leash_scores[k][1]:4.1f}" + right)

# %% [markdown]
# **Against the published numbers.** CORL's reimplementations (Tarasov et al., 2022),
# averaged over the six D4RL AntMaze tasks, give BC 17.2 < CQL 50.7 < IQL 57.2: imitation
# far below the conservative and in-sample methods, with IQL a little ahead of CQL. Our
# maze agrees on the robust part (imitation cannot stitch, conservative and in-sample
# value learning can) and does not reproduce the fine one: CQL and IQL tie here, and
# where the policy constraint lands depends on a leash we fixed in advance. In the IQL
# paper's AntMaze table (Kostrikov, Nair and Levine, 2021) a policy-constraint method
# such as TD3+BC, run with the one leash its authors used for every D4RL task, barely
# gets off the ground on the larger mazes: the lecture's "too tight and you have
# re-invented imitation", at scale.
#
# ### Demo: watch them drive
#
# Pick a method and step through its episodes in the maze (trained on the whole log).
# The arrows are each method's most likely action per cell; the black line is one
# episode. Watch BC take the turn to D at J, naive FQI push into a wall at S or next to it, and
# CQL and IQL stitch the pieces.

# %% nbgrader={"grade": false, "grade_id": "demo", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the interactive demo, with your evaluate (a static figure is shown where widgets cannot run).
if trained_full is None:
    raise NotImplementedError("the demo drives the methods trained in the cell that compares beliefs with "
                              "returns: finish TODOs 2, 4 and 5, then run the notebook from the top")
capstone.drive_demo(trained_full, evaluate,
                    None if score_mean is None else dict(zip(NAMES, zip(score_mean, score_std))))

# %% [markdown]
# ## 9. The frontier (reading)
#
# *From the lecture.* Offline RL is a means, not an end: its real payoff is a strong
# initialization you then improve with a little online interaction. But naive CQL
# un-learns right when fine-tuning begins: its conservative Q-values are mis-scaled, so
# the first online updates waste samples re-calibrating. **Cal-QL** fixes this by never
# pushing a Q-value below a reference policy's value, so the pre-trained Q is calibrated
# and online fine-tuning takes off immediately. Scaling offline RL to large models is
# its own battle: implicit regularization that helps supervised learning hurts offline RL
# (it blows up feature norms), which **DR3** corrects, enabling CQL to train large models
# that finally surpass the data (40-game Atari).
#
# You saw the first half of that in this lab: the conservative method's belief about the
# start sat *below* what it actually achieved. Online, those too-low values are what the
# first updates would spend their samples correcting.
#
# **Question.** Which statement matches the frontier paragraph? The options are shown by
# the cell below (their order changes from term to term). Set `answer_frontier` to the
# letter of your answer.

# %% nbgrader={"grade": false, "grade_id": "q7_options", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the question's options.
Q7 = Choices("ch09-q5", {
    "calibrated": ("Cal-QL keeps CQL's pessimism but never lets a Q-value fall below a reference policy's value, so "
          "the pre-trained values are calibrated and online fine-tuning improves at once; DR3 counters the "
          "implicit regularization that blows up feature norms, so CQL can train large models."),
    "more_penalty": ("Cal-QL raises CQL's penalty during fine-tuning so the values stay pessimistic online; DR3 removes "
          "the penalty for large networks, which no longer over-estimate."),
    "monte_carlo": ("Cal-QL replaces the Bellman backup with Monte Carlo returns, so there is nothing to calibrate; "
          "DR3 keeps networks small so their feature norms cannot grow."),
    "stronger_pushdown": ("Both fix over-optimism: CQL's values are still too high after pre-training, so Cal-QL and DR3 "
          "each add a stronger push-down on out-of-distribution actions."),
})
Q7.show()

# %% nbgrader={"grade": false, "grade_id": "q7_answer", "locked": false, "schema_version": 3, "solution": true, "task": false}
answer_frontier = None   # a letter shown above, e.g. "A"
### BEGIN SOLUTION
answer_frontier = Q7.letter("calibrated")
### END SOLUTION

# %% nbgrader={"grade": true, "grade_id": "q7_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
record("q7", expect_choice(answer_frontier, Q7.letters, "answer_frontier"),
       hint="not quite: reread which way CQL's values are mis-scaled after pre-training, and what DR3 corrects")
print("Question: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert answer_frontier == Q7.letter("calibrated"), (
    "not quite: CQL's values are too low (mis-scaled) when fine-tuning starts; Cal-QL bounds them below by a "
    "reference policy's value, and DR3 corrects the implicit regularization that blows up feature norms")
### END HIDDEN TESTS

# %% [markdown]
# ## What to remember
# - One failure, three fixes and a different paradigm: the max of the bootstrap target
#   queries actions the log never took. Policy constraints keep the policy in the data,
#   conservatism makes unseen actions unable to out-score the data, in-sample learning
#   never asks about them, and Diffuser only generates what looks like the data.
# - Report offline RL results the D4RL way: normalised against a random and an expert
#   reference ($0$ and $100$), from reproducible rollouts that stop where the
#   environment says, as a mean $\pm$ std over training seeds.
# - On a maze whose log never goes from start to goal, imitation cannot stitch, and
#   conservative (CQL's regulariser) or in-sample (IQL's expectile and AWR) value learning
#   stitches the pieces into a path better than anything in the log, as in D4RL's
#   AntMaze. Where a policy constraint lands depends on its leash, and CQL turns into
#   imitation when its alpha is too large: fix each knob by a rule before looking at the
#   results, and report the sweep.
# - "The values of actions that are too different from those in the data are unlikely
#   to be estimated accurately." Taken seriously, that one sentence from the IQL paper
#   generates every algorithm in this lecture.

# %% [markdown]
# ## Before you submit
# Save the notebook (Ctrl+S), then press **Check my notebook**: it runs the saved file from
# the top in a fresh kernel, as grading will, and lists every graded cell by its heading.
# Hidden checks run only when your notebook is graded, so a clean report is not full marks.

# %% nbgrader={"grade": false, "grade_id": "self_check", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the course's own check of your saved notebook (the report of `python -m labkit.validate`).
from labkit.validate import self_check
self_check("ch09_capstone.ipynb")
