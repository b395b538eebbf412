# ---
# jupyter:
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Chapter 8 — Diffuser: planning by denoising trajectories
#
# *Offline Reinforcement Learning, lecture 17 — code lab 8.*
#
# Everything so far has been value-based: learn a Q or V, extract a policy. There is a
# completely different way to use a fixed log, and it sidesteps the OOD problem from
# another angle. **Diffuser** (Janner, Du, Tenenbaum, Levine, 2022) treats offline
# decision-making as conditional trajectory generation with a diffusion model: it learns
# the distribution of whole trajectories in the log, and plans by *sampling* one, with
# the start and the goal held fixed.
#
# **You will**
# 1. watch the textbook recipe fail: a one-step dynamics model fitted to the log, handed
#    to a trajectory optimiser, yields a "best" plan straight through a wall;
# 2. write the forward (noising) process $q(x_t \mid x_0)$ of a whole trajectory;
# 3. write one reverse (denoising) step with a given noise-prediction network;
# 4. write the sampler that holds the start and the goal fixed after every step
#    (inpainting), and a guided step that nudges a plan up a return's gradient;
# 5. measure: plans sampled from a small trained denoiser reach the goal and stay in free
#    space far more often than the optimiser's; then press **Denoise**.
#
# **How this lab works.** Cells marked *TODO* are yours: replace
# `raise NotImplementedError()` with your code. The cell after each TODO runs
# *visible checks* on tiny cases you can verify by hand. When your notebook is
# graded, *hidden checks* also compare your code with the reference on random
# inputs, so passing the visible checks is necessary, not sufficient.
# Cells marked *Given* are provided code: run them, read them, do not edit them
# (they are restored when grading).

# %% nbgrader={"grade": false, "grade_id": "setup", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: imports, the course's support package, the chapter's log and trained denoiser.
import numpy as np
import matplotlib.pyplot as plt

from labkit import diffuser
from labkit.checks import expect_array, expect_choice, expect_close, expect_float, grading_rng, record
from labkit.datasets import load_dataset
from labkit.demos import GREY, TEAL, WARM
from labkit.term import Choices, term_rng

checkpoint = load_dataset("ch08_denoiser")             # the log and the network trained on it
trajectories = checkpoint["trajectories"].astype(float)  # (N, H, 2): the logged trips
log = diffuser.transitions(trajectories)                # the same log as (s, a, s') rows
START, GOAL, H = diffuser.START, diffuser.GOAL, diffuser.HORIZON
print(f"{len(trajectories)} logged trips of {H} points each ({len(log['actions'])} transitions); "
      f"start {START}, goal {GOAL}")
near = lambda q: (np.linalg.norm(trajectories - q, axis=2) < diffuser.NEAR).any(axis=1)
print(f"trips that pass near the start: {int(near(START).sum())}, near the goal: {int(near(GOAL).sum())}, "
      f"near both: {int((near(START) & near(GOAL)).sum())}")
fig, ax = plt.subplots(figsize=(4.6, 4.6), layout="constrained")
diffuser.draw_maze(ax, "The log: trips along the corridors, none from start to goal")
diffuser.draw_paths(ax, trajectories[:60], TEAL, alpha=0.35)
ax.legend(loc="center", fontsize=8)
plt.show()

# %% [markdown]
# ## 1. Why classical model-based planning fails offline
#
# The world is a 2-D **U-maze**: the square $[-1, 1]^2$ with a wall attached to its left
# edge. The start is in the bottom corridor, the goal in the top one; the only way
# between them goes round the wall on the right. A state is a position $s \in \mathbb
# R^2$, an action a move $a$ (at most `MAX_STEP` per axis); walls stop the robot.
#
# The log is a robot's trips along the corridors (each $H = 32$ points). None of them goes
# from the start to the goal: none even passes near both.
#
# The textbook recipe is: fit a one-step dynamics model from the log, then hand it to a
# trajectory optimiser that searches for the best plan. Here the model is least squares
# $s' = [s, a, 1]\,W$ and the optimiser minimises the model's predicted distance to the
# goal (given code, `diffuser.fit_dynamics` and `diffuser.optimise_plan`). Every logged
# move went through free space, so the model learned "you go where you push" and has never
# seen a wall stop anyone. The optimiser finds exactly that.

# %% nbgrader={"grade": false, "grade_id": "optimiser", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the model-based recipe, and what its plan does in the real maze.
W = diffuser.fit_dynamics(log)                                  # (5, 2) one-step model
N_OPT = 10
optimiser_plans = np.array([diffuser.optimise_plan(W, seed=s) for s in range(N_OPT)])   # (N_OPT, H, 2)
plan = optimiser_plans[0]
driven = diffuser.follow_plan(plan)                             # what the robot really does
print(f"the model predicts the plan ends {np.linalg.norm(plan[-1] - GOAL):.3f} from the goal; followed in the "
      f"real maze it ends {np.linalg.norm(driven[-1] - GOAL):.3f} from it")
print(f"{diffuser.wall_fraction(plan):.0%} of the plan's points are inside the wall; over {N_OPT} restarts of "
      f"the optimiser: {np.mean([diffuser.wall_fraction(p) for p in optimiser_plans]):.0%}")
fig, ax = plt.subplots(figsize=(4.6, 4.6), layout="constrained")
diffuser.draw_maze(ax, "The optimiser's plan exploits the model")
diffuser.draw_paths(ax, plan, WARM, alpha=0.9, dots=True, label="optimiser's plan")
diffuser.draw_paths(ax, driven, "black", alpha=0.9, lw=2, label="the robot, following it")
ax.legend(loc="center", fontsize=8)
plt.show()

# %% [markdown]
# The plan is an adversarial example for the model, exactly as the max of chapter 2 was
# for a Q-function: a sequence the model wrongly predicts is great. The fix of this
# chapter is not a better optimiser but no optimiser: a model whose *sampling* is the
# planner, and which only produces trajectories that look like the log.
#
# ## 2. A diffusion model over whole trajectories
#
# Diffuser's unit of data is a whole trajectory: a 2-D array $x \in \mathbb R^{H \times
# D}$ (here $H = 32$ time steps, $D = 2$ coordinates). A diffusion model defines a
# **forward process** that adds Gaussian noise in $T$ steps with variances $\beta_0,
# \dots, \beta_{T-1}$ (the schedule), until nothing of the trajectory is left. With
# $\alpha_t = 1 - \beta_t$ and $\bar\alpha_t = \prod_{s \le t} \alpha_s$, the noisy
# trajectory after step $t$ can be drawn in one go:
#
# $$q(x_t \mid x_0) = \mathcal N\big(\sqrt{\bar\alpha_t}\, x_0,\; (1 - \bar\alpha_t) I\big)
# \quad\Leftrightarrow\quad x_t = \sqrt{\bar\alpha_t}\, x_0 + \sqrt{1 - \bar\alpha_t}\,
# \varepsilon, \quad \varepsilon \sim \mathcal N(0, I).$$
#
# Note the square roots: $\bar\alpha_t$ is a *variance* fraction, so the signal is scaled
# by its square root and the two variances add up to 1. The lab's schedule has $T = 20$
# steps (steps are numbered $t = 0, \dots, T-1$).
#
# ### TODO 1 — the forward process
# Write `q_sample`: the noisy trajectory $x_t$ from a clean one, its step $t$ and given
# standard normal draws (passed in, so the result is reproducible).
# - One formula for the whole (H, D) array: every point and coordinate is noised alike.
# - $\bar\alpha_t$ is `alpha_bar[t]`: the schedule is already accumulated.

# %% nbgrader={"grade": false, "grade_id": "q1_q_sample", "locked": false, "schema_version": 3, "solution": true, "task": false}
def q_sample(x0, t, alpha_bar, noise):
    """A draw of q(x_t | x_0) for a whole trajectory.

    x0:        (H, D) float, a clean trajectory
    t:         int in 0 ... T-1, the diffusion step
    alpha_bar: (T,) float, alpha_bar[t] = prod_{s <= t} (1 - beta_s)
    noise:     (H, D) float, standard normal draws epsilon
    returns:   (H, D) float, the noisy trajectory x_t made from x0 with these draws
    """
    ### BEGIN SOLUTION
    signal = np.sqrt(alpha_bar[t])                             # a variance fraction: take its root
    spread = np.sqrt(1.0 - alpha_bar[t])
    return signal * np.asarray(x0, dtype=float) + spread * np.asarray(noise, dtype=float)
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q1_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 1 with a two-step schedule: alpha_bar = (0.64, 0.36).
toy_alpha_bar = np.array([0.64, 0.36])
x = q_sample(np.ones((3, 2)), 0, toy_alpha_bar, np.zeros((3, 2)))
record("q1_visible/signal", x)
expect_array(x, (3, 2), "q_sample")
expect_close(x, 0.8, "without noise x_t = sqrt(alpha_bar_t) x0 = sqrt(0.64) = 0.8 (not 0.64: alpha_bar is a "
             "variance fraction, the signal is scaled by its square root)")
x = q_sample(np.zeros((3, 2)), 0, toy_alpha_bar, np.ones((3, 2)))
record("q1_visible/noise", x)
expect_close(x, 0.6, "from x0 = 0 and epsilon = 1: x_t = sqrt(1 - 0.64) = 0.6 (the noise's standard deviation, "
             "not its variance 0.36)")
x = q_sample(np.array([[1.0, 2.0]]), 1, toy_alpha_bar, np.array([[-1.0, 1.0]]))
record("q1_visible/step1", x)
expect_array(x, (1, 2), "q_sample")
expect_close(x, [[0.6 - 0.8, 1.2 + 0.8]], "at t = 1 use alpha_bar[1] = 0.36: x_t = 0.6 x0 + 0.8 epsilon")
print("TODO 1: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q1_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 1 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("ch08-q1_hidden"), []
for _T, _H, _D in [(20, 32, 2), (7, 5, 3), (50, 11, 1)]:
    _betas = np.sort(_rng.uniform(1e-3, 0.4, _T))
    _ab = np.cumprod(1.0 - _betas)
    for _t in (0, int(_rng.integers(1, _T - 1)), _T - 1):
        _x0, _eps = 1.0 + 2.0 * _rng.normal(size=(_H, _D)), _rng.normal(size=(_H, _D))
        _out = expect_array(q_sample(_x0.copy(), _t, _ab.copy(), _eps.copy()), (_H, _D), "q_sample")
        record(f"q1_hidden/T{_T}_t{_t}", _out, rtol=1e-6, atol=1e-9,
               hint="q_sample differs from the reference on a random schedule and trajectory: scale x0 by "
                    "the square root of alpha_bar[t] and the noise by the square root of 1 - alpha_bar[t]")
        _cases.append((_x0, _t, _betas, _eps, _out))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_q_sample(x0, t, betas, eps):
    log_keep = np.sum(np.log1p(-betas[:t + 1]))                 # log alpha_bar_t from the betas
    return np.exp(0.5 * log_keep) * x0 + np.sqrt(-np.expm1(log_keep)) * eps

for _x0, _t, _betas, _eps, _out in _cases:
    expect_close(_out, _ref_q_sample(_x0, _t, _betas, _eps), "q_sample differs from the reference",
                 rtol=1e-6, atol=1e-9)
### END HIDDEN TESTS

# %% [markdown]
# What the forward process does to a logged trip (given, with your `q_sample`): by the
# middle of the schedule the trip is a scribble, and at $t = T - 1$ only noise is left.

# %% nbgrader={"grade": false, "grade_id": "noising_plot", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the diffusion schedule and a logged trip noised with your q_sample.
betas, alpha_bar = diffuser.cosine_schedule()                  # (T,), (T,)
T = len(betas)
print(f"T = {T} steps; alpha_bar from {alpha_bar[0]:.3f} (t = 0) to {alpha_bar[-1]:.3f} (t = {T - 1})")
shown = [0, 4, 9, 14, T - 1]
x0 = trajectories[7]
_noise = np.random.default_rng(1).normal(size=x0.shape)
frames = None   # filled by your q_sample below
frames = [q_sample(x0, t, alpha_bar, _noise) for t in shown]
fig = plt.figure(figsize=(11, 2.6))
diffuser.plot_noising(fig, x0, frames, shown)
plt.show()

# %% [markdown]
# ## 3. One reverse step
#
# Planning runs the process backwards: from pure noise $x_{T-1}$ to a clean trajectory,
# one step at a time. A network $\varepsilon_\theta(x_t, t)$ trained on the log predicts
# the noise in a noisy trajectory (given: `eps_model(x, t)`, a small 1-D convolution
# network over the time axis, trained on the log with the loss
# $\lVert \varepsilon - \varepsilon_\theta(x_t, t) \rVert^2$). DDPM's reverse step
# (Ho et al. 2020) removes the predicted noise and adds a little fresh noise:
#
# $$\mu_t = \frac{1}{\sqrt{\alpha_t}}\Big(x_t - \frac{\beta_t}{\sqrt{1 - \bar\alpha_t}}\,
# \varepsilon_\theta(x_t, t)\Big), \qquad
# \sigma_t^2 = \beta_t\,\frac{1 - \bar\alpha_{t-1}}{1 - \bar\alpha_t}, \qquad
# x_{t-1} = \mu_t + \sigma_t z,$$
#
# with $z \sim \mathcal N(0, I)$ and $\bar\alpha_{-1} = 1$, so the last step ($t = 0$)
# adds no noise: its result is the plan.
#
# ### TODO 2 — one reverse step
# Write `reverse_step`: $x_{t-1}$ from $x_t$, with the network's noise estimate and the
# given draw $z$.
# - Three different quantities: $\alpha_t = 1 - \beta_t$ (this step), $\bar\alpha_t$ (all
#   steps so far) and $\bar\alpha_{t-1}$ (1 when $t = 0$).
# - Ask the network about the step you are at: `eps_model(x_t, t)`.
# - $z$ is scaled by the standard deviation $\sigma_t$, not the variance.

# %% nbgrader={"grade": false, "grade_id": "q2_reverse_step", "locked": false, "schema_version": 3, "solution": true, "task": false}
def reverse_step(x_t, t, eps_model, betas, alpha_bar, z):
    """One DDPM reverse step x_t -> x_{t-1} for a whole trajectory.

    x_t:       (H, D) float, the noisy trajectory at step t
    t:         int in 0 ... T-1
    eps_model: (x (H, D), t int) -> (H, D) float, the predicted noise
    betas:     (T,) float; alpha_bar: (T,) float, the cumulative products of 1 - betas
    z:         (H, D) float, standard normal draws
    returns:   (H, D) float, mu_t + sigma_t z with mu_t and sigma_t^2 as above
    """
    ### BEGIN SOLUTION
    x_t = np.asarray(x_t, dtype=float)
    eps_hat = eps_model(x_t, t)                                           # the network's guess
    mean = (x_t - betas[t] / np.sqrt(1.0 - alpha_bar[t]) * eps_hat) / np.sqrt(1.0 - betas[t])
    alpha_bar_prev = alpha_bar[t - 1] if t > 0 else 1.0
    var = betas[t] * (1.0 - alpha_bar_prev) / (1.0 - alpha_bar[t])       # 0 at t = 0: no noise at the end
    return mean + np.sqrt(var) * np.asarray(z, dtype=float)
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q2_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 2. The toy schedule again: betas = (0.36, 0.4375), so alpha = (0.64, 0.5625)
# and alpha_bar = (0.64, 0.36). A "network" that always predicts noise 0.5.
toy_betas = np.array([0.36, 0.4375])
half = lambda x, t: np.full(np.shape(x), 0.5)
x = reverse_step(np.ones((4, 2)), 0, half, toy_betas, toy_alpha_bar, np.zeros((4, 2)))
record("q2_visible/t0", x)
expect_array(x, (4, 2), "reverse_step")
expect_close(x, (1 - 0.36 / 0.6 * 0.5) / 0.8, "at t = 0: mu = (x - beta_0 / sqrt(1 - alpha_bar_0) eps) / "
             "sqrt(alpha_0) = (1 - 0.36 / 0.6 x 0.5) / 0.8 = 0.875")
x = reverse_step(np.ones((4, 2)), 0, half, toy_betas, toy_alpha_bar, np.ones((4, 2)))
record("q2_visible/t0_noise", x)
expect_close(x, 0.875, "at t = 0 sigma_0 = 0 (alpha_bar_{-1} = 1): the last step adds no noise, whatever z is")
x = reverse_step(np.ones((4, 2)), 1, half, toy_betas, toy_alpha_bar, np.zeros((4, 2)))
record("q2_visible/t1", x)
expect_close(x, (1 - 0.4375 / 0.8 * 0.5) / 0.75, "at t = 1: divide by sqrt(alpha_1) = sqrt(1 - 0.4375) = 0.75 "
             "(this step's alpha, not alpha_bar), and the noise's coefficient is beta_1 / sqrt(1 - alpha_bar_1) "
             "= 0.4375 / 0.8")
x = reverse_step(np.ones((4, 2)), 1, half, toy_betas, toy_alpha_bar, np.ones((4, 2)))
record("q2_visible/t1_noise", x)
expect_close(x, 0.96875 + np.sqrt(0.4375 * 0.36 / 0.64), "at t = 1 add sigma_1 z with sigma_1 = sqrt(beta_1 "
             "(1 - alpha_bar_0) / (1 - alpha_bar_1)), about 0.496: the standard deviation, not the variance")
x = reverse_step(np.ones((4, 2)), 1, lambda x, t: np.full(np.shape(x), 0.5 * (t + 1)), toy_betas, toy_alpha_bar,
                 np.zeros((4, 2)))
record("q2_visible/asks_t", x)
expect_close(x, (1 - 0.4375 / 0.8 * 1.0) / 0.75, "call eps_model(x_t, t) with the step t you are at (this "
             "network predicts 0.5 (t + 1))")
print("TODO 2: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q2_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 2 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("ch08-q2_hidden"), []
for _T, _H, _D in [(20, 32, 2), (9, 6, 3), (40, 13, 1)]:
    _betas = np.sort(_rng.uniform(1e-3, 0.5, _T))
    _ab = np.cumprod(1.0 - _betas)
    _M, _c = _rng.normal(size=(_D, _D)), _rng.normal(size=(_T, _D))
    _net = lambda x, t, M=_M, c=_c: np.tanh(np.asarray(x) @ M + c[t])        # depends on x and on t
    # the boundary steps always (t = 0: no noise, alpha_bar_prev = 1; t = 1: the first to use
    # alpha_bar[0]; T - 1: the first step) beside one random step between
    for _t in sorted({0, 1, int(_rng.integers(2, _T - 1)), _T - 1}):
        _x, _z = _rng.normal(size=(_H, _D)), _rng.normal(size=(_H, _D))
        _out = expect_array(reverse_step(_x.copy(), _t, _net, _betas.copy(), _ab.copy(), _z.copy()), (_H, _D),
                            "reverse_step")
        record(f"q2_hidden/T{_T}_t{_t}", _out, rtol=1e-6, atol=1e-9,
               hint="reverse_step differs from the reference on a random schedule and network: check the "
                    "noise coefficient beta_t / sqrt(1 - alpha_bar_t), the division by sqrt(alpha_t), "
                    "eps_model(x_t, t) and sigma_t (zero at t = 0)")
        _cases.append((_x, _t, _net, _betas, _z, _out))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_reverse(x, t, net, betas, z):
    ab = np.cumprod(1.0 - betas)
    ab_prev = 1.0 if t == 0 else ab[t - 1]
    x0_hat = (x - np.sqrt(1.0 - ab[t]) * net(x, t)) / np.sqrt(ab[t])          # the posterior mean's
    mean = (np.sqrt(ab_prev) * betas[t] * x0_hat + np.sqrt(1.0 - betas[t]) * (1.0 - ab_prev) * x) / (1.0 - ab[t])
    return mean + np.sqrt(betas[t] * (1.0 - ab_prev) / (1.0 - ab[t])) * z       # x0-form (Ho et al. eq. 7)

for _x, _t, _net, _betas, _z, _out in _cases:
    expect_close(_out, _ref_reverse(_x, _t, _net, _betas, _z), "reverse_step differs from the reference",
                 rtol=1e-6, atol=1e-9)
### END HIDDEN TESTS

# %% [markdown]
# ## 4. Planning: inpaint the start and the goal
#
# A sample from the model is *some* trajectory like the log's. A plan must start here and
# end at the goal. Diffuser conditions by **inpainting**, as image models fill in a
# missing patch: after every reverse step, overwrite the first state with the start and
# the last with the goal. The network then denoises everything else *around* those fixed
# points, and the trajectory it converges to is one that fits them (the network was
# trained the same way: the endpoints it saw were clean). Inpainting only at the end
# would bolt the endpoints onto a trajectory that was denoised without them.
#
# ### TODO 3 — the sampler with inpainting
# Write `sample_plan`: run the reverse process from $x_{T-1}$ = `x_T` down to the plan,
# and return the whole chain.
# - Set the first point to `start` and the last to `goal` in the noise itself (frame 0)
#   and again after **every** step. Work on a copy: do not change the caller's `x_T`.
# - The steps run $t = T-1, T-2, \dots, 0$: frame $k$ is `step(frame k-1, T - k)`, inpainted.

# %% nbgrader={"grade": false, "grade_id": "q3_sample_plan", "locked": false, "schema_version": 3, "solution": true, "task": false}
def sample_plan(step, x_T, start, goal, n_steps):
    """The reverse process from noise to a plan, with start and goal inpainted.

    step:    (x (H, D), t int) -> (H, D), one reverse step x_t -> x_{t-1} (its noise included)
    x_T:     (H, D) float, the noise the process starts from (left unchanged)
    start:   (D,) float; goal: (D,) float
    n_steps: int T, the number of reverse steps
    returns: (T + 1, H, D) float, the chain: frame 0 is x_T with its first point set to start
             and its last to goal; frame k is step(frame k-1, T - k), its endpoints set again
    """
    ### BEGIN SOLUTION
    x = np.array(x_T, dtype=float)                       # a copy: the caller's noise stays as it was
    x[0], x[-1] = start, goal
    chain = [x]
    for t in range(n_steps - 1, -1, -1):
        x = np.array(step(chain[-1], t), dtype=float)
        x[0], x[-1] = start, goal                        # inpaint after every step
        chain.append(x)
    return np.stack(chain)                               # (T + 1, H, D)
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q3_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 3 with a toy "reverse step" x -> 0.5 x + t on a 1-D trajectory of 4 points.
toy_step = lambda x, t: 0.5 * np.asarray(x) + t
toy_noise = np.ones((4, 1))
chain = sample_plan(toy_step, toy_noise, np.array([-1.0]), np.array([3.0]), 2)
record("q3_visible/chain", chain)
expect_array(chain, (3, 4, 1), "sample_plan (T + 1 frames: the inpainted noise, then one per step)")
expect_close(chain[0, :, 0], [-1, 1, 1, 3], "frame 0 is the noise with its endpoints set to start (-1) and goal (3)")
expect_close(chain[1, :, 0], [-1, 1.5, 1.5, 3], "frame 1: the step at t = T - 1 = 1 gives 0.5 x + 1, then set "
             "the endpoints again (inpaint after every step, not before it and not only at the end)")
expect_close(chain[2, :, 0], [-1, 0.75, 0.75, 3], "frame 2: the step at t = 0 gives 0.5 x, then the endpoints "
             "again; the steps run t = T-1, ..., 0")
expect_close(toy_noise, 1.0, "sample_plan changed the x_T it was given: work on a copy")
print("TODO 3: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q3_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 3 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("ch08-q3_hidden"), []
for _T, _H, _D in [(20, 32, 2), (6, 9, 3), (3, 5, 1)]:
    _a, _b = _rng.uniform(0.5, 1.0, _T), _rng.normal(size=(_T, _D))
    _M = _rng.normal(size=(_D, _D))
    # like the real network, the step mixes neighbouring time points (np.roll along H), so
    # endpoints that are not inpainted before the next step change every point of the plan
    _step = lambda x, t, a=_a, b=_b, M=_M: (a[t] * np.asarray(x) + b[t] + 0.3 * np.sin(np.asarray(x) @ M)
                                            + 0.2 * np.roll(np.asarray(x), 1, axis=0))
    _xT, _s, _g = _rng.normal(size=(_H, _D)), _rng.normal(size=_D), _rng.normal(size=_D)
    _given = _xT.copy()
    _out = expect_array(sample_plan(_step, _given, _s.copy(), _g.copy(), _T), (_T + 1, _H, _D), "sample_plan")
    record(f"q3_hidden/T{_T}", _out, rtol=1e-6, atol=1e-9,
           hint="sample_plan differs from the reference with a random step function: set start and goal in "
                "the noise and after every step, and run the steps t = T-1 down to 0")
    record(f"q3_hidden/T{_T}_noise_kept", bool(np.array_equal(_given, _xT)),
           hint="sample_plan changed the noise array it was given: work on a copy of x_T")
    _cases.append((_step, _xT, _s, _g, _T, _out, _given))
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_sample(step, xT, s, g, T):
    ends = np.zeros(xT.shape[0], dtype=bool)
    ends[[0, -1]] = True
    fixed = np.where(np.arange(xT.shape[0])[:, None] == 0, s, g)            # start row, then goal rows
    frames = [np.where(ends[:, None], fixed, xT)]
    for k in range(1, T + 1):
        frames.append(np.where(ends[:, None], fixed, step(frames[-1], T - k)))
    return np.array(frames)

for _step, _xT, _s, _g, _T, _out, _given in _cases:
    expect_close(_out, _ref_sample(_step, _xT, _s, _g, _T), "sample_plan differs from the reference",
                 rtol=1e-6, atol=1e-9)
    assert np.array_equal(_given, _xT), "sample_plan changed the noise array it was given: work on a copy"
### END HIDDEN TESTS

# %% [markdown]
# ## 5. Guidance: nudge the plan up a return
#
# Inpainting fixes *where* a plan starts and ends. To prefer *better* plans, Diffuser
# guides every reverse step with the gradient of a return estimate $J(x)$: the step's
# mean moves uphill, by an amount that shrinks with the step's noise,
#
# $$x_{t-1} = \mu_t + s\,\sigma_t^2\, \nabla J(\mu_t) + \sigma_t z,$$
#
# with a guide scale $s \ge 0$ ($s = 0$ is the plain reverse step). Here $J(x) = -\sum_h
# \lVert x_h - \text{goal} \rVert^2$, which prefers plans that get near the goal early
# (given: `diffuser.goal_return_grad(x)`). Note what it is: a small optimiser inside the
# sampler, pushing the plan wherever $J$ rises.
#
# ### TODO 4 — a guided reverse step
# Write `guided_step`.
# - Your `reverse_step` with $z = 0$ returns $\mu_t$; with $z$ it returns $\mu_t + \sigma_t z$.
# - $\sigma_t^2$ as in TODO 2. The gradient is taken at the mean $\mu_t$, and it is
#   *added*: guidance climbs the return.

# %% nbgrader={"grade": false, "grade_id": "q4_guided_step", "locked": false, "schema_version": 3, "solution": true, "task": false}
def guided_step(x_t, t, eps_model, betas, alpha_bar, z, return_grad, scale):
    """One reverse step guided by the gradient of a return estimate.

    x_t, t, eps_model, betas, alpha_bar, z: as in reverse_step
    return_grad: (x (H, D)) -> (H, D) float, the gradient of J at x
    scale:       float s >= 0, the guide scale
    returns:     (H, D) float, x_{t-1}: the reverse step's draw (with this z) after the
                 guide has moved its mean uphill on J; scale 0 is reverse_step itself
    """
    ### BEGIN SOLUTION
    mean = reverse_step(x_t, t, eps_model, betas, alpha_bar, np.zeros(np.shape(x_t)))   # z = 0: mu_t
    noisy = reverse_step(x_t, t, eps_model, betas, alpha_bar, z)                         # mu_t + sigma_t z
    var = betas[t] * (1.0 - (alpha_bar[t - 1] if t > 0 else 1.0)) / (1.0 - alpha_bar[t])
    return noisy + scale * var * return_grad(mean)
    ### END SOLUTION


# %% nbgrader={"grade": true, "grade_id": "q4_visible", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
# Visible checks for TODO 4 on the toy schedule, with a network that predicts no noise (mu = x / sqrt(alpha_t))
# and the return J(x) = -0.5 ||x - 2||^2, whose gradient is 2 - x.
nothing = lambda x, t: np.zeros(np.shape(x))
toward_2 = lambda x: 2.0 - np.asarray(x)
var_1 = 0.4375 * 0.36 / 0.64                                  # sigma_1^2
x = guided_step(np.ones((3, 2)), 1, nothing, toy_betas, toy_alpha_bar, np.zeros((3, 2)), toward_2, 2.0)
record("q4_visible/t1", x)
expect_array(x, (3, 2), "guided_step")
expect_close(x, 1 / 0.75 + 2.0 * var_1 * (2 - 1 / 0.75), "at t = 1: mu = 1 / 0.75; add s sigma_1^2 grad J(mu) "
             "with the gradient at the mean mu (2 - mu), not at x_t, scaled by the variance sigma_1^2 = 0.246")
x = guided_step(np.ones((3, 2)), 1, nothing, toy_betas, toy_alpha_bar, np.ones((3, 2)), toward_2, 0.0)
record("q4_visible/no_guide", x)
expect_close(x, 1 / 0.75 + np.sqrt(var_1), "with scale 0 the guided step is the plain reverse step (noise "
             "sigma_1 z included)")
x = guided_step(np.ones((3, 2)), 0, nothing, toy_betas, toy_alpha_bar, np.ones((3, 2)), toward_2, 5.0)
record("q4_visible/t0", x)
expect_close(x, 1 / 0.8, "at t = 0 sigma_0 = 0: neither noise nor guidance moves the final step")
x = guided_step(np.full((3, 2), 3.0), 1, nothing, toy_betas, toy_alpha_bar, np.zeros((3, 2)), toward_2, 1.0)
record("q4_visible/uphill", x)
expect_close(x, 4.0 + var_1 * (2 - 4.0), "from x_t = 3 the mean is 4, above the return's peak at 2: guidance "
             "moves it down toward 2 (add the gradient, do not subtract it)")
print("TODO 4: visible checks passed; hidden checks run when your notebook is graded.")

# %% nbgrader={"grade": true, "grade_id": "q4_hidden", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Hidden checks for TODO 4 run here when your notebook is graded.
### BEGIN HIDDEN TESTS
_rng, _cases = grading_rng("ch08-q4_hidden"), []
for _T, _H, _D in [(20, 32, 2), (8, 7, 3), (30, 10, 1)]:
    _betas = np.sort(_rng.uniform(1e-3, 0.5, _T))
    _ab = np.cumprod(1.0 - _betas)
    _M, _c = _rng.normal(size=(_D, _D)), _rng.normal(size=(_T, _D))
    _net = lambda x, t, M=_M, c=_c: np.tanh(np.asarray(x) @ M + c[t])
    _peak, _w = _rng.normal(size=_D), _rng.uniform(0.5, 2.0, _D)
    _grad = lambda x, p=_peak, w=_w: -w * (np.asarray(x) - p) + 0.3 * np.cos(np.asarray(x))   # not linear
    for _t in (int(_rng.integers(1, _T - 1)), _T - 1):
        _x, _z, _s = _rng.normal(size=(_H, _D)), _rng.normal(size=(_H, _D)), float(_rng.uniform(0.5, 5.0))
        _cases.append((_x, _t, _net, _betas, _ab, _z, _grad, _s))


# TODO 4 on its own: while guided_step runs, the reverse step it calls is the grader's, so a mistake
# in TODO 2 costs its checks, not this one (the student's reverse_step is put back after).
def _graders_reverse(x_t, t, eps_model, betas, alpha_bar, z):
    x_t = np.asarray(x_t, dtype=float)
    mean = (x_t - betas[t] / np.sqrt(1.0 - alpha_bar[t]) * eps_model(x_t, t)) / np.sqrt(1.0 - betas[t])
    var = betas[t] * (1.0 - (alpha_bar[t - 1] if t > 0 else 1.0)) / (1.0 - alpha_bar[t])
    return mean + np.sqrt(var) * np.asarray(z, dtype=float)

_theirs = {_k: globals().get(_k) for _k in ("reverse_step",)}
reverse_step = _graders_reverse
try:
    _raw = [guided_step(_x.copy(), _t, _net, _betas.copy(), _ab.copy(), _z.copy(), _grad, _s)
            for _x, _t, _net, _betas, _ab, _z, _grad, _s in _cases]
finally:
    globals().update(_theirs)
del _graders_reverse
_outs = []
for (_x, _t, _net, _betas, _ab, _z, _grad, _s), _out in zip(_cases, _raw):
    _out = expect_array(_out, _x.shape, "guided_step")
    record(f"q4_hidden/T{len(_betas)}_t{_t}", _out, rtol=1e-6, atol=1e-9,
           hint="guided_step differs from the reference on a random network and return, computed with a "
                "correct reverse_step (so it is TODO 4's own code): add scale x sigma_t^2 x the gradient "
                "taken at the mean mu_t to mu_t + sigma_t z")
    _outs.append(_out)
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_guided(x, t, net, betas, z, grad, s):
    ab = np.cumprod(1.0 - betas)
    ab_prev = 1.0 if t == 0 else ab[t - 1]
    x0_hat = (x - np.sqrt(1.0 - ab[t]) * net(x, t)) / np.sqrt(ab[t])
    mean = (np.sqrt(ab_prev) * betas[t] * x0_hat + np.sqrt(1.0 - betas[t]) * (1.0 - ab_prev) * x) / (1.0 - ab[t])
    var = betas[t] * (1.0 - ab_prev) / (1.0 - ab[t])
    return mean + s * var * grad(mean) + np.sqrt(var) * z

for (_x, _t, _net, _betas, _ab, _z, _grad, _s), _out in zip(_cases, _outs):
    expect_close(_out, _ref_guided(_x, _t, _net, _betas, _z, _grad, _s), "guided_step differs from the reference",
                 rtol=1e-6, atol=1e-9)
### END HIDDEN TESTS

# %% [markdown]
# ## 6. Plans from the trained denoiser, against the optimiser's
#
# Now the real thing (given, with your functions): `N_PLANS` plans, each from its own
# noise, sampled with the trained network, start and goal inpainted, no guidance. Each
# plan is then *followed* in the real maze (`diffuser.follow_plan`: the robot heads for
# the plan's next point each step, and walls stop it). Two rates per planner: the
# fraction of plans that **reach the goal** when followed, and the fraction that **stay in
# free space** (no point and no segment inside a wall). The optimiser's restarts are
# scored the same way.

# %% nbgrader={"grade": false, "grade_id": "plans_run", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: sample the plans with your sample_plan and reverse_step, score both planners.
eps_model = diffuser.load_denoiser(checkpoint)                   # the trained network, numpy in and out
N_PLANS = 40
_rng = term_rng("ch08-plans")
noise_T = _rng.normal(size=(N_PLANS, H, 2))                      # x_T of every plan
noise_z = _rng.normal(size=(N_PLANS, T, H, 2))                   # z of every step of every plan


def plan_chain(i, scale=0.0):
    """The reverse chain (T + 1, H, 2) of plan i, guided with the given scale (0: plain steps)."""
    if scale == 0.0:
        step = lambda x, t: reverse_step(x, t, eps_model, betas, alpha_bar, noise_z[i, t])
    else:
        step = lambda x, t: guided_step(x, t, eps_model, betas, alpha_bar, noise_z[i, t],
                                        diffuser.goal_return_grad, scale)
    return sample_plan(step, noise_T[i], START, GOAL, T)


chains = plans = rates = None   # filled by your functions below
chains = np.array([plan_chain(i) for i in range(N_PLANS)])     # (N_PLANS, T + 1, H, 2)
plans = chains[:, -1]                                           # (N_PLANS, H, 2)
rates = {"diffuser": diffuser.score_plans(plans), "optimiser": diffuser.score_plans(optimiser_plans)}
for name, r in rates.items():
    print(f"{name:9s}  reach the goal {r['reach']:5.0%}   stay in free space {r['free']:5.0%}   "
          f"plan points inside walls {r['in_wall']:5.1%}")
fig, axes = plt.subplots(1, 2, figsize=(9, 4.6), layout="constrained")
diffuser.draw_maze(axes[0], f"Trajectory optimiser ({N_OPT} restarts)")
diffuser.draw_paths(axes[0], optimiser_plans, WARM, alpha=0.6, dots=True)
diffuser.draw_maze(axes[1], f"Diffuser, start and goal inpainted ({N_PLANS} plans)")
diffuser.draw_paths(axes[1], plans, TEAL, alpha=0.5, dots=True)
plt.show()

# %% nbgrader={"grade": true, "grade_id": "q5_rates", "locked": true, "points": 2, "schema_version": 3, "solution": false, "task": false}
# Visible checks: the chapter's claim, measured with your functions.
expect_array(chains, (N_PLANS, T + 1, H, 2), "chains")
record("q5_rates/plans", plans, rtol=1e-4, atol=1e-5, hint="the sampled plans differ from the reference's")
record("q5_rates/diffuser", [rates["diffuser"][k] for k in ("reach", "free", "in_wall")], rtol=1e-6, atol=1e-9,
       hint="the diffuser's rates differ from the reference's")
assert np.allclose(plans[:, 0], START) and np.allclose(plans[:, -1], GOAL), (
    "every plan should start at START and end at GOAL: does sample_plan inpaint after the last step?")
assert rates["diffuser"]["free"] >= rates["optimiser"]["free"] + 0.5, (
    f"only {rates['diffuser']['free']:.0%} of the sampled plans stay in free space: check reverse_step "
    "(a wrong coefficient gives scribbles, not plans) and that sample_plan inpaints after every step")
assert rates["diffuser"]["reach"] >= rates["optimiser"]["reach"] + 0.5, (
    f"only {rates['diffuser']['reach']:.0%} of the sampled plans reach the goal when followed")
print(f"Diffuser: {rates['diffuser']['reach']:.0%} reach the goal, {rates['diffuser']['free']:.0%} stay in free "
      f"space; the optimiser: {rates['optimiser']['reach']:.0%} and {rates['optimiser']['free']:.0%}. "
      "Hidden checks run when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
def _ref_plan(i):
    x = noise_T[i].copy()
    x[0], x[-1] = START, GOAL
    for t in range(T - 1, -1, -1):
        ab_prev = 1.0 if t == 0 else alpha_bar[t - 1]
        mean = (x - betas[t] / np.sqrt(1 - alpha_bar[t]) * eps_model(x, t)) / np.sqrt(1 - betas[t])
        x = mean + np.sqrt(betas[t] * (1 - ab_prev) / (1 - alpha_bar[t])) * noise_z[i, t]
        x[0], x[-1] = START, GOAL
    return x

for _i in range(0, N_PLANS, 8):
    expect_close(plans[_i], _ref_plan(_i), f"plan {_i} differs from the reference", rtol=1e-4, atol=1e-5)
### END HIDDEN TESTS

# %% [markdown]
# The plans go round the wall although no logged trip goes from the start to the goal:
# the network learned what trips through this maze look like, piece by piece, and
# inpainting asked it for one with these two ends. Its plans are, by construction, drawn
# from the distribution of the log's trajectories. That is the chapter's point: Diffuser
# never asks a model about a move the data never showed (no optimiser searches it for a
# gap), for the same structural reason IQL never evaluates an unseen action.
#
# ## 7. The Denoise demo
#
# Press **Denoise** to step the reverse process: the trajectory starts as pure noise (a
# scribble) and is refined into a smooth, goal-reaching plan, with the start and the goal
# held fixed. It denoises the whole path at once, not one step of the path at a time.
# **New noise** starts again from another draw; the **guide** menu switches to chains
# guided by the goal return of section 5 (red crosses: points inside a wall).

# %% nbgrader={"grade": false, "grade_id": "guided_run", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: guided chains for the demo and the guide's effect, with your guided_step.
GUIDES = {"gentle guide": 0.05, "strong guide": 2.0}
N_GUIDED = 12
guided = guide_rates = None   # filled by your functions below
guided = {name: np.array([plan_chain(i, s) for i in range(N_GUIDED)]) for name, s in GUIDES.items()}
guide_rates = {"no guide": diffuser.score_plans(plans[:N_GUIDED])}
guide_rates.update({name: diffuser.score_plans(c[:, -1]) for name, c in guided.items()})
mean_return = {"no guide": np.mean([diffuser.goal_return(p) for p in plans[:N_GUIDED]])}
mean_return.update({name: np.mean([diffuser.goal_return(p) for p in c[:, -1]]) for name, c in guided.items()})
print(f"the same {N_GUIDED} noise draws, three ways:")
for name, r in guide_rates.items():
    print(f"{name:13s} (scale {GUIDES.get(name, 0.0):4.2f}): return J {mean_return[name]:7.2f}   reach {r['reach']:4.0%}"
          f"   free space {r['free']:4.0%}   points in walls {r['in_wall']:5.1%}")

# %% nbgrader={"grade": false, "grade_id": "demo", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the interactive demo (a static figure is shown where widgets cannot run).
if chains is None or guided is None:
    raise NotImplementedError("the demo replays the chains of your sampler: finish TODOs 3 and 4 first")
diffuser.denoise_demo({"no guide": chains[:6], **{k: v[:6] for k, v in guided.items()}})

# %% [markdown]
# ## 8. Check your understanding
#
# **Question 1.** Diffuser avoids the offline overestimation problem differently from
# CQL and IQL. What is its core mechanism? The options are shown by the cell below (their
# order changes from term to term). Set `answer_mechanism` to the letter of your answer.

# %% nbgrader={"grade": false, "grade_id": "q6_options", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the question's options.
Q6 = Choices("ch08-q6", {
    "manifold": ("It learns a generative model of whole trajectories and plans by sampling from it, so plans "
                 "stay on the data manifold by construction; no separate optimiser searches a model for "
                 "errors to exploit."),
    "penalty": ("It pushes down the values of trajectories the log does not contain, so that the planner's "
                "max cannot pick them."),
    "expectile": ("It fits an upper expectile of the logged returns, so it never has to evaluate an action "
                  "outside the data."),
    "dynamics": ("It learns a more accurate one-step dynamics model, which the trajectory optimiser can no "
                 "longer exploit.")})
Q6.show()

# %% nbgrader={"grade": false, "grade_id": "q6_answer", "locked": false, "schema_version": 3, "solution": true, "task": false}
answer_mechanism = None   # a letter shown above, e.g. "A"
### BEGIN SOLUTION
answer_mechanism = Q6.letter("manifold")
### END SOLUTION

# %% nbgrader={"grade": true, "grade_id": "q6_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
record("q6", expect_choice(answer_mechanism, Q6.letters, "answer_mechanism"),
       hint="not quite: Diffuser has no value function to push down or fit; ask what its planner does instead")
print("Question 1: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert answer_mechanism == Q6.letter("manifold"), (
    "not quite: Diffuser samples whole trajectories from a model of the log, so its plans look like the data; "
    "there is no optimiser searching a model for its errors")
### END HIDDEN TESTS

# %% [markdown]
# **Question 2.** With the strong guide, plans cut into the wall again, although every
# reverse step still uses the same trained network. Why?

# %% nbgrader={"grade": false, "grade_id": "q7_options", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the question's options.
Q7 = Choices("ch08-q7", {
    "optimiser": ("The guide is an optimiser inside the sampler: a large scale lets the return's gradient "
                  "(which knows nothing about walls) outweigh the denoiser's pull toward trajectories like the "
                  "log's, and the plan leaves the data manifold, as the optimiser's did."),
    "noise": ("A large scale adds more random noise to every step, and the extra noise scatters the points into "
              "the wall."),
    "inpainting": ("Guidance switches inpainting off, so the plan no longer has to start at the start and end at "
                   "the goal."),
    "network": ("The network was trained with guidance switched off, so it predicts wrong noise whenever the "
                "guide is on.")})
Q7.show()

# %% nbgrader={"grade": false, "grade_id": "q7_answer", "locked": false, "schema_version": 3, "solution": true, "task": false}
answer_strong_guide = None   # a letter shown above, e.g. "A"
### BEGIN SOLUTION
answer_strong_guide = Q7.letter("optimiser")
### END SOLUTION

# %% nbgrader={"grade": true, "grade_id": "q7_check", "locked": true, "points": 1, "schema_version": 3, "solution": false, "task": false}
record("q7", expect_choice(answer_strong_guide, Q7.letters, "answer_strong_guide"),
       hint="not quite: look at what the guide term adds to each step, and what it knows about the maze")
print("Question 2: your answer is recorded; it is checked when your notebook is graded.")
### BEGIN HIDDEN TESTS
### REFERENCE (in-kernel check for plain nbgrader; the course grader compares the records)
assert answer_strong_guide == Q7.letter("optimiser"), (
    "not quite: the guide's gradient pushes every step toward the goal in a straight line; at a large scale it "
    "wins over the denoiser, which is what kept plans like the log's")
### END HIDDEN TESTS

# %% [markdown]
# ## What to remember
# - A learned dynamics model plus a powerful optimiser finds the model's errors: offline,
#   the "best" plan is an adversarial example (here: straight through a wall).
# - Diffuser learns a diffusion model of whole trajectories. Forward:
#   $x_t = \sqrt{\bar\alpha_t}\,x_0 + \sqrt{1-\bar\alpha_t}\,\varepsilon$; reverse:
#   $x_{t-1} = \mu_t + \sigma_t z$ with the network's noise estimate.
# - Sampling *is* planning: inpaint the start and the goal after every step, and the
#   plan is a trajectory like the log's with those two ends, stitched from pieces the log
#   did contain.
# - Guidance adds a return's gradient to every step: a gentle guide prefers better plans,
#   a strong one becomes an optimiser again and leaves the data manifold.
# - Different machinery, same principle as CQL and IQL: do not trust regions the data
#   never covered.

# %% [markdown]
# ## Before you submit
# Save the notebook (Ctrl+S), then press **Check my notebook**: it runs the saved file from
# the top in a fresh kernel, as grading will, and lists every graded cell by its heading.
# Hidden checks run only when your notebook is graded, so a clean report is not full marks.

# %% nbgrader={"grade": false, "grade_id": "self_check", "locked": true, "schema_version": 3, "solution": false, "task": false}
# Given: the course's own check of your saved notebook (the report of `python -m labkit.validate`).
from labkit.validate import self_check
self_check("ch08_diffuser.ipynb")
