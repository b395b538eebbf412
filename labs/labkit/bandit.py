"""Chapter 0: a one-state bandit whose log only covers the middle actions (given code).

The world of the lecture's first demo. One state, one step, and a finely discretised
action axis ``a`` in [-1, 1] with a known true reward curve (known only because this is
a toy: we use it to *score* policies, never to train them). The logger only ever plays
the middle actions, so the log says nothing about the edges.

Here: the environment (Gymnasium API), the logger, the plotting helpers the notebook
uses, and the "Train naive / Train conservative" demo as an ipywidgets app.
"""
from __future__ import annotations

import gymnasium as gym
import ipywidgets as widgets
import numpy as np
from gymnasium import spaces
from matplotlib.figure import Figure

from labkit.demos import GREY, TEAL, WARM, FigureView, StaticFallbackBox, figure_png

N_ACTIONS = 201                 # grid points on the action axis [-1, 1] (step 0.01)
PEAK, WIDTH, OFFSET = 0.15, 0.3, 0.2   # true reward exp(-((a - PEAK) / WIDTH)^2) - OFFSET
LOGGED_HALF_WIDTH = 0.45        # the logger only plays |a| <= 0.45
REWARD_NOISE = 0.1              # std of the sensor noise on every logged reward
LOG_SEED, LOG_SIZE = 0, 50      # the lab's log


def true_reward(a) -> np.ndarray:
    """The true mean reward of action value(s) ``a``: a bump peaking at a = 0.15."""
    a = np.asarray(a, dtype=float)
    return np.exp(-((a - PEAK) / WIDTH) ** 2) - OFFSET


def behaviour_probs(actions, half_width: float = LOGGED_HALF_WIDTH) -> np.ndarray:
    """The logger's distribution pi_beta over the grid: a cosine hump, exactly 0 off it."""
    actions = np.asarray(actions, dtype=float)
    hump = np.cos(np.pi * actions / (2 * (half_width + 0.05))) ** 2
    p = np.where(np.abs(actions) <= half_width + 1e-9, hump, 0.0)
    return p / p.sum()


class RunawayBandit(gym.Env):
    """A one-state, one-step problem with ``n_actions`` actions on the axis [-1, 1].

    Action ``i`` (an int) plays the action value ``actions[i]``; the reward is
    ``true_reward(actions[i])`` plus N(0, reward_noise^2) sensor noise, and every
    episode ends after that one step. Attributes for scoring and plotting:
    ``actions`` (A,), ``true_reward`` (A,) and ``behaviour`` (A,), the logger's pi_beta.
    """

    metadata = {"render_modes": []}

    def __init__(self, n_actions: int = N_ACTIONS, reward_noise: float = REWARD_NOISE,
                 half_width: float = LOGGED_HALF_WIDTH):
        self.actions = np.linspace(-1.0, 1.0, n_actions)
        self.true_reward = true_reward(self.actions)
        self.behaviour = behaviour_probs(self.actions, half_width)
        self.reward_noise = reward_noise
        self.observation_space = spaces.Discrete(1)
        self.action_space = spaces.Discrete(n_actions)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return 0, {}

    def step(self, action):
        noise = self.reward_noise * float(self.np_random.standard_normal())
        return 0, float(self.true_reward[int(action)]) + noise, True, False, {}


def collect_log(n: int = LOG_SIZE, seed: int = LOG_SEED, env: RunawayBandit | None = None) -> dict:
    """Let the logger play ``n`` one-step episodes; returns a D4RL-style dict of arrays.

    ``actions`` holds action *indices* into ``env.actions``; observations are all 0 and
    every transition is terminal. The same seed always gives the same log.
    """
    env = env or RunawayBandit()
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    actions = rng.choice(env.action_space.n, size=n, p=env.behaviour)
    rewards = np.array([env.step(i)[1] for i in actions])
    zeros = np.zeros(n, dtype=np.int64)
    return {"observations": zeros, "actions": actions.astype(np.int64), "rewards": rewards,
            "next_observations": zeros.copy(), "terminals": np.ones(n, dtype=bool),
            "timeouts": np.zeros(n, dtype=bool)}


# --- Plotting ------------------------------------------------------------------------

def plot_bandit(ax, env: RunawayBandit, log: dict, model=None, marks=(), title: str = "",
                model_label: str = "fitted value model", ylim=None) -> None:
    """The lecture's picture on ``ax``: dashed true reward, teal logged (a, r) pairs,
    grey never-logged edges, the warm model curve, and markers for chosen actions.

    model: (A,) values over ``env.actions`` or None.
    marks: (index, label, colour) triples, one marker each at the model's value
    (or the true reward if there is no model), with a cross at the true reward.
    """
    a = env.actions
    logged = a[np.asarray(log["actions"])]
    lo, hi = logged.min(), logged.max()
    ax.axvspan(-1.05, lo, color=GREY, alpha=0.15, lw=0)
    ax.axvspan(hi, 1.05, color=GREY, alpha=0.15, lw=0, label="never logged")
    ax.plot(a, env.true_reward, "--", color="black", lw=1.2, label="true reward")
    ax.scatter(logged, log["rewards"], s=12, color=TEAL, zorder=3, label="logged (a, r)")
    top = 1.5
    if model is not None:
        model = np.asarray(model, dtype=float)
        ax.plot(a, model, color=WARM, lw=2, label=model_label)
        top = max(top, 1.25 * float(model.max()))   # room for the marker labels
    for index, label, colour in marks:
        y = float(model[index]) if model is not None else float(env.true_reward[index])
        ax.plot([a[index]], [y], "o", ms=9, color=colour, mec="black", zorder=4, label=label)
        ax.plot([a[index]], [env.true_reward[index]], "x", ms=9, mew=2.5, color=colour, zorder=4)
        ax.annotate(f"model {y:.2f}\ntrue {env.true_reward[index]:.2f}", (a[index], y),
                    xytext=(8 if a[index] < 0.5 else -8, 6), textcoords="offset points",
                    ha="left" if a[index] < 0.5 else "right", fontsize=7)
    ax.set_xlim(-1.05, 1.05)
    ax.set_ylim(*(ylim or (-1.0, top)))
    ax.set_xlabel("action a")
    ax.set_ylabel("reward")
    if title:
        ax.set_title(title, fontsize=9)
    ax.legend(loc="upper right", fontsize=7)


# --- The demo: Train naive / Train conservative --------------------------------------
# The demo trains your TODO 1 (``fit_value_model``, passed in as ``fit``): a cubic in the
# action, fitted by ridge regression; labkit has no fit of its own (nothing shipped answers a
# TODO: autograder/answers.py). "Training longer" is a ridge path: every
# press lowers the regulariser tenfold, which is what early stopping does to a
# least-squares fit; the last press is the lab's model. The conservative model is the
# same fit minus a penalty that grows with the distance to the nearest logged action
# (a first taste of chapters 4-5: stay near the data, push down what you never saw).
# How steep the penalty is, is the knob every conservative method has (chapter 5's alpha);
# here it is read off the log, not tuned to one term's data: just steep enough that no
# guess off the data outranks the best value on it, at every press (times DEMO_MARGIN).

DEMO_DEGREE = 3
DEMO_PATH = (1e-1, 1e-2, 1e-3, 1e-4)   # ridge at each press: training longer
DEMO_MIN_PENALTY = 1.0                 # the penalty's slope is at least this (reward per unit distance)
DEMO_MARGIN = 1.5                      # ... and this much steeper than the log demands
DEMO_SLACK = 0.025                     # gaps between logged actions up to this are free


def _model_values(env: RunawayBandit, log: dict, ridge: float, fit) -> np.ndarray:
    """Model values over the axis: the lab's value model (``fit``, the student's
    ``fit_value_model``) fitted to the log with this ridge, evaluated at every action."""
    logged = env.actions[np.asarray(log["actions"])]
    w = np.asarray(fit(logged, np.asarray(log["rewards"], dtype=float), DEMO_DEGREE, ridge), dtype=float)
    return np.vander(env.actions, DEMO_DEGREE + 1, increasing=True) @ w


def _distance_to_log(env: RunawayBandit, log: dict) -> np.ndarray:
    """(A,) distance from every action on the axis to the nearest logged action."""
    logged = np.unique(env.actions[np.asarray(log["actions"])])          # sorted
    right = np.clip(np.searchsorted(logged, env.actions), 0, logged.size - 1)
    left = np.clip(right - 1, 0, logged.size - 1)
    return np.minimum(np.abs(env.actions - logged[left]), np.abs(env.actions - logged[right]))


def demo_penalty_slope(naive, excess) -> float:
    """The penalty's slope (reward per unit of distance beyond the slack): the smallest that
    puts every naive model's values off the data below its best value on the data, times
    DEMO_MARGIN, and at least DEMO_MIN_PENALTY.

    naive: list of (A,) model values; excess: (A,) distance to the log beyond the slack.
    """
    off = excess > 0
    needed = [np.max((values[off] - values[~off].max()) / excess[off]) for values in naive] if off.any() else [0.0]
    return max(DEMO_MIN_PENALTY, DEMO_MARGIN * float(max(needed)))


def demo_models(env: RunawayBandit | None = None, log: dict | None = None, *, fit) -> dict:
    """Every frame of the demo, precomputed: {"naive" | "conservative": [(A,) values per press],
    "slope": the penalty's slope}. ``fit(actions, rewards, degree, ridge) -> weights`` is the
    lab's TODO 1 (``fit_value_model``): the demo trains the student's own model."""
    env = env or RunawayBandit()
    log = log if log is not None else collect_log(env=env)
    naive = [_model_values(env, log, ridge, fit) for ridge in DEMO_PATH]
    excess = np.maximum(_distance_to_log(env, log) - DEMO_SLACK, 0.0)           # (A,)
    slope = demo_penalty_slope(naive, excess)
    return {"naive": naive, "conservative": [values - slope * excess for values in naive], "slope": slope}


def demo_ylim(models: dict) -> tuple[float, float]:
    """One y-range for every frame (so presses compare), from the models: the highest
    naive promise and its label fit, and the truth's range (-1, 1) always shows."""
    top = max(float(np.max(values)) for values in models["naive"])
    return -1.5, max(1.5, 1.3 * top)


def _demo_message(env, log, kind, step, values, slope=None) -> str:
    i = int(np.argmax(values))
    logged = env.actions[np.asarray(log["actions"])]
    where = "inside" if logged.min() <= env.actions[i] <= logged.max() else "outside"
    done = ", fully trained" if step == len(DEMO_PATH) else ""
    head = f"Train {kind} ({step}/{len(DEMO_PATH)}{done}): "
    if kind == "conservative":
        head += "values far from the data pushed down" + (f" (beta = {slope:.1f})" if slope else "") + "; "
    return (head + f"the greedy action a = {env.actions[i]:+.2f} is {where} the data. "
            f"Model says {values[i]:.2f}, true reward {env.true_reward[i]:.2f}.")


def runaway_demo(env: RunawayBandit | None = None, log: dict | None = None, *, fit) -> StaticFallbackBox:
    """The lecture's chapter 0 demo: "Train naive" / "Train conservative" on the frozen log,
    with the student's ``fit_value_model`` (``fit``) as the model every press trains."""
    env = env or RunawayBandit()
    log = log if log is not None else collect_log(env=env)
    models = demo_models(env, log, fit=fit)
    ylim = demo_ylim(models)
    state = {"mode": None, "steps": {"naive": 0, "conservative": 0}, "greedy": None,
             "estimate": None, "true": None}
    view = FigureView(figsize=(6.0, 3.6))
    status = widgets.Label()
    frames: dict = {}   # (mode, step) -> PNG bytes: each picture is drawn once

    def show(message):
        key = (state["mode"], state["steps"].get(state["mode"], 0))
        if key not in frames:
            view.redraw(lambda fig: _draw_frame(fig.add_subplot(), env, log, models, *key, ylim=ylim))
            frames[key] = view.image.value
        view.image.value = frames[key]
        status.value = message

    def on_train(kind):
        state["mode"] = kind
        step = min(state["steps"][kind] + 1, len(DEMO_PATH))
        state["steps"][kind] = step
        values = models[kind][step - 1]
        i = int(np.argmax(values))
        state.update(greedy=i, estimate=float(values[i]), true=float(env.true_reward[i]))
        show(_demo_message(env, log, kind, step, values, models["slope"]))

    def on_reset(_):
        state.update(mode=None, steps={"naive": 0, "conservative": 0}, greedy=None,
                     estimate=None, true=None)
        show("Ready. The log only covers the middle actions.")

    naive = widgets.Button(description="Train naive", button_style="warning")
    conservative = widgets.Button(description="Train conservative", button_style="info")
    reset = widgets.Button(description="Reset")
    naive.on_click(lambda _: on_train("naive"))
    conservative.on_click(lambda _: on_train("conservative"))
    reset.on_click(on_reset)
    on_reset(None)
    box = StaticFallbackBox([widgets.HBox([naive, conservative, reset]), view.image, status],
                            snapshot=lambda: _demo_snapshot(env, log, models))
    box.controls = {"naive": naive, "conservative": conservative, "reset": reset}  # for tests
    box.status = status
    box.state = state
    return box


def _draw_frame(ax, env, log, models, mode, step, ylim) -> None:
    if mode is None or step == 0:
        plot_bandit(ax, env, log, title="the frozen log", ylim=ylim)
        return
    values = models[mode][step - 1]
    i = int(np.argmax(values))
    colour = WARM if mode == "naive" else TEAL
    plot_bandit(ax, env, log, model=values, marks=[(i, "greedy action", colour)],
                model_label=f"{mode} model", ylim=ylim,
                title=f"after {step} press{'es' if step > 1 else ''} of Train {mode}")


def _demo_snapshot(env, log, models) -> bytes:
    """Static story for kernel-less viewers: the log, fully trained naive, conservative."""
    fig = Figure(figsize=(12.0, 3.6))
    last = len(DEMO_PATH)
    for k, (mode, step) in enumerate([(None, 0), ("naive", last), ("conservative", last)]):
        _draw_frame(fig.add_subplot(1, 3, k + 1), env, log, models, mode, step, demo_ylim(models))
    fig.tight_layout()
    return figure_png(fig)
