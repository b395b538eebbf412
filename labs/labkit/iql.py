"""Chapter 6: in-sample learning (IQL). A Q table that remembers what it was asked, a
gridworld with a mediocre dock and a real goal, its log, pictures, and the "expectile tau
slider" demo (given code).

Nothing here computes an expectile, a value step, a Q step, a one-network expectile
backup or advantage weights: those are the TODOs. The demo is handed the student's ``expectile`` function and shows it.
"""
from __future__ import annotations

import io

import ipywidgets as widgets
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.image import imsave
from matplotlib.lines import Line2D

from labkit.checks import _exists
from labkit.demos import DEVICE_DPI, GREY, TEAL, WARM, StaticFallbackBox, figure_image, figure_png
from labkit.stitching import DOWN, LEFT, MOVES, RIGHT, UP, NavigationEnv, _log, draw_grid
from labkit.term import term_rng

GREEN = "#2ca02c"
# The IQL paper's settings for its maze tasks: expectile 0.9, temperature beta = 10, and the
# authors' code clips the advantage weights exp(beta * A) at 100.
TAU, BETA, W_MAX = 0.9, 10.0, 100.0


# --- A Q table that records every lookup ----------------------------------------------

_REFUSAL = ("q is a RecordingQ: read its values by indexing, q[states, actions] (it records which "
            "pairs you read); {what} would read every pair. Its shape reads nothing: q.shape, "
            "np.shape(q), np.zeros_like(q)")
# numpy functions whose result depends on the shape and dtype of their first argument only
_SHAPE_ONLY = frozenset((np.shape, np.ndim, np.size, np.zeros_like, np.ones_like, np.empty_like,
                         np.full_like))


class RecordingQ:
    """A read-only (S, A) Q table that remembers every (s, a) pair it is asked about.

    Read it by indexing, exactly like a numpy array: ``q[s, a]``, ``q[states, actions]``,
    ``q[s]`` (a whole row: every action at s), ``q[:, a]``. Each lookup marks the pairs it
    touched in ``touched`` and adds their number to ``lookups``. Converting the whole table
    (``np.asarray(q)``, ``np.max(q, axis=1)``) is refused: it would read every pair. Its
    shape is no value and reads nothing: ``q.shape``, ``len(q)``, ``np.shape(q)``, and a new
    table shaped like it, ``np.zeros_like(q)`` (``ones_like``, ``full_like``, ``empty_like``).
    """

    def __init__(self, table):
        self._table = np.array(table, dtype=float)                        # (S, A) a private copy
        if self._table.ndim != 2:
            raise ValueError(f"a Q table is (S, A), got shape {self._table.shape}")
        self._table.setflags(write=False)
        self._ids = np.arange(self._table.size).reshape(self._table.shape)  # (S, A) pair ids
        self.touched = np.zeros(self._table.shape, dtype=bool)              # (S, A)
        self.lookups = 0

    @property
    def shape(self) -> tuple[int, int]:
        return self._table.shape

    @property
    def ndim(self) -> int:
        return 2

    @property
    def size(self) -> int:
        return int(self._table.size)

    @property
    def dtype(self):
        return self._table.dtype

    def __len__(self) -> int:
        return self._table.shape[0]

    def __getitem__(self, key):
        ids = np.asarray(self._ids[key])           # the same index applied to the pair ids
        self.touched.flat[ids.ravel()] = True
        self.lookups += int(ids.size)
        return self._table[key]

    def __array__(self, *args, **kwargs):
        raise TypeError(_REFUSAL.format(what="converting it to an array"))

    def __array_function__(self, func, types, args, kwargs):
        """numpy functions on q: those that use only its shape (np.shape, np.zeros_like, ...)
        get a stand-in of the same shape and dtype and read nothing; any other reads values
        and is refused, like np.asarray(q)."""
        others = [a for a in (*args[1:], *kwargs.values()) if isinstance(a, RecordingQ)]
        if func in _SHAPE_ONLY and args and args[0] is self and not others:
            return func(np.zeros(self._table.shape, dtype=self._table.dtype), *args[1:], **kwargs)
        raise TypeError(_REFUSAL.format(what=f"passing it to np.{getattr(func, '__name__', 'function')}"))

    def outside(self, logged) -> int:
        """How many distinct (s, a) pairs were read that ``logged`` (S, A) bool does not hold."""
        return int(np.sum(self.touched & ~np.asarray(logged, dtype=bool)))

    def __repr__(self) -> str:
        return f"RecordingQ(shape={self.shape}, lookups={self.lookups}, pairs read={int(self.touched.sum())})"


def fantasy_table(n_states: int, n_actions: int, seed: int, low: float = 1.5, high: float = 3.0):
    """(S, A) optimistic guesses, what a function approximator might extrapolate off the data.

    Every value is above any return the chapter's worlds can pay (at most 1), so a backup
    that reads one of them is visibly inflated.
    """
    return np.random.default_rng(seed).uniform(low, high, size=(n_states, n_actions))


def max_backup_value(q, n_states: int):
    """Chapter 2's leak, for comparison: V(s) = max over *every* action of Q(s, .).

    Reads the whole row of each state, including actions the log never took there.
    """
    return np.array([np.max(q[s]) for s in range(n_states)])                # (S,)


# --- The world: a grid with a mediocre dock and a real goal ---------------------------
#
#   y=5  . . . . . G . .        G: the goal, pays 1 (top row)
#   y=4  . . . . . . . D        D: the dock, the whole right column, pays DOCK_REWARD
#   y=3  S > > > > > > D        S: the start cells (left column, rows 1-3)
#   y=2  S > > > > > > D        east-bound trajectories: a start to the dock
#   y=1  S > > > > > > D        north-bound trajectories: the bottom row to the goal
#   y=0  . . . . ^ ^ ^ D
DOCK_REWARD = 0.4


class DockGridEnv(NavigationEnv):
    """A ``width`` x ``height`` grid; state ``s = y * width + x``; moves left, down, right, up.

    Entering the goal (top row, column ``goal_x``) pays 1; entering any cell of the right
    column (the dock) pays ``dock_reward``. Both end the episode. The starts are the
    left-column cells of the rows ``band``. Episodes are truncated after ``max_steps``.
    """

    def __init__(self, width: int = 8, height: int = 6, goal_x: int = 5, band=(1, 2, 3),
                 dock_reward: float = DOCK_REWARD, max_steps: int = 40):
        self.width, self.height, self.band = int(width), int(height), tuple(int(y) for y in band)
        if not 0 <= goal_x < width - 1:
            raise ValueError("the goal must be left of the dock column")
        cells = [(x, y) for y in range(self.height) for x in range(self.width)]
        super().__init__(cells, goal=self.state_of(goal_x, self.height - 1),
                         starts=[self.state_of(0, y) for y in self.band], max_steps=max_steps)
        self.dock_reward = float(dock_reward)
        self.docks = tuple(self.state_of(self.width - 1, y) for y in range(self.height))

    def state_of(self, x: int, y: int) -> int:
        return int(y) * self.width + int(x)

    def cell_of(self, s: int) -> tuple[int, int]:
        return self.cells[int(s)]

    def step(self, action):
        state, reward, terminated, truncated, info = super().step(action)
        if state in self.docks:
            reward, terminated, truncated = self.dock_reward, True, False
        return state, reward, terminated, truncated, info


def dock_grid_dataset(seed: int = 0, n_east: int = 18, n_north: int = 4, jitter: float = 0.2,
                      dock_reward: float = DOCK_REWARD) -> dict:
    """The log of a dock-loving logger; no trajectory goes from a start to the goal.

    East-bound trajectories (most of the log): from a start cell (the rows of the band take
    turns), step right, now and then up or down inside the band, until the dock pays its
    mediocre reward. North-bound ones: from the bottom row near the goal's column, step up,
    now and then sideways, and walk to the goal along the top row. Both kinds cross inside
    the band, where most logged actions go right. Same seed, same log (D4RL-style keys).
    """
    env = DockGridEnv(dock_reward=dock_reward)
    rng = np.random.default_rng(seed)
    gx = env.cell_of(env.goal)[0]
    lo, hi = min(env.band), max(env.band)
    episodes = []
    for k in range(n_east):
        x, y = 0, env.band[k % len(env.band)]
        first, moves = env.state_of(x, y), []
        while x < env.width - 1:
            move = RIGHT
            if rng.random() < jitter:
                move = UP if rng.random() < 0.5 else DOWN
                if not lo <= y + MOVES[move][1] <= hi:
                    move = RIGHT                         # stay inside the band
            x, y = x + MOVES[move][0], y + MOVES[move][1]
            moves.append(move)
        episodes.append((first, tuple(moves)))
    for _ in range(n_north):
        x, y = int(np.clip(gx + rng.integers(-1, 2), 0, env.width - 2)), 0
        first, moves = env.state_of(x, y), []
        while (x, y) != (gx, env.height - 1):
            if y == env.height - 1:
                move = RIGHT if x < gx else LEFT
            elif rng.random() < jitter:
                move = RIGHT if rng.random() < 0.5 else LEFT
                if abs(x + MOVES[move][0] - gx) > 1:
                    move = UP                            # stay near the goal's column
            else:
                move = UP
            x, y = x + MOVES[move][0], y + MOVES[move][1]
            moves.append(move)
        episodes.append((first, tuple(moves)))
    return _log(env, episodes)


def draw_dock_grid(ax, env: DockGridEnv, data: dict, paths=(), color=GREEN, title=""):
    """The grid, its log (faint), the dock column, starts, goal, and ``paths`` on top."""
    draw_grid(ax, env, data, paths, color, title)
    ax.axvspan(env.width - 1.5, env.width - 0.5, color=WARM, alpha=0.12, zorder=0)
    ax.text(env.width - 1, -0.45, f"dock {env.dock_reward:g}", ha="center", va="bottom",
            fontsize=7, color=WARM)
    gx, gy = env.cell_of(env.goal)
    ax.text(gx, gy - 0.42, "goal 1", ha="center", va="bottom", fontsize=7, color=GREEN)


def plot_tau_sweep(ax, taus, success, bc_success) -> None:
    """Success rate of IQL against tau, with behavioral cloning as a line."""
    taus, success = np.asarray(taus, float), np.asarray(success, float)
    ax.plot(taus, success, "o-", color=GREEN, label="IQL (AWR policy)")
    ax.axhline(bc_success, color=WARM, ls="--", label="behavioral cloning")
    ax.set(xlabel=r"expectile $\tau$", ylabel="share of runs that reach the goal",
           ylim=(-0.05, 1.05), title=r"From SARSA-style ($\tau = 0.5$) to IQL")
    ax.legend(fontsize=8, loc="lower right")


def plot_loss(ax, loss_fn, taus=(0.5, 0.9)) -> None:
    """The asymmetric loss L2_tau(u) of ``loss_fn`` (called one residual at a time)."""
    u = np.linspace(-2.0, 2.0, 201)
    for tau, color in zip(taus, (GREY, TEAL, WARM)):
        ax.plot(u, [loss_fn(np.array([x]), tau) for x in u], color=color, lw=2, label=rf"$\tau$ = {tau:g}")
    ax.axvline(0.0, color="black", lw=0.6)
    ax.set(xlabel=r"residual $u = Q(s,a) - V(s)$", ylabel=r"$L_2^\tau(u)$",
           title="Residuals above the estimate cost more when τ > 0.5")
    ax.legend(fontsize=8)


# --- The lucky-transition trap: one action whose outcome is a coin flip ---------------
#
#   start --safe----> steady  --cash--> end   pays STEADY_REWARD (always)
#   start --gamble--> jackpot --cash--> end   pays 1   (with probability P_LUCKY)
#                 \-> ditch   --cash--> end   pays 0   (otherwise)
#
# The gamble is worse in expectation (P_LUCKY * 1 < STEADY_REWARD), but some of its logged
# transitions are lucky. Every reward is paid on the cash-out step, which ends the episode.
LUCKY_START, LUCKY_STEADY, LUCKY_JACKPOT, LUCKY_DITCH, LUCKY_END = range(5)
LUCKY_NAMES = ("start", "steady", "jackpot", "ditch", "end")
SAFE, GAMBLE, CASH = 0, 1, 0            # the start's two actions; the one action of the middle states
STEADY_REWARD, JACKPOT_REWARD, P_LUCKY = 0.5, 1.0, 0.25
LUCKY_STATES, LUCKY_ACTIONS = 5, 2


def lucky_dataset(seed: int = 0, n_each: int = 30, p_lucky: float = P_LUCKY) -> dict:
    """The log of a logger that tried both actions at the start, ``n_each`` episodes each
    (safe ones first), then cashed out. Whether a gamble lands in the jackpot is drawn with
    probability ``p_lucky`` (same seed, same log). D4RL-style keys plus ``next_actions``: the
    action the log took at s' (CASH after a start transition; at a terminal transition
    nothing is taken next, and the entry is 0, a placeholder).
    """
    rng = np.random.default_rng(seed)
    rows = []
    for k in range(2 * int(n_each)):
        action = SAFE if k < n_each else GAMBLE
        middle = LUCKY_STEADY if action == SAFE else (LUCKY_JACKPOT if rng.random() < p_lucky else LUCKY_DITCH)
        paid = {LUCKY_STEADY: STEADY_REWARD, LUCKY_JACKPOT: JACKPOT_REWARD, LUCKY_DITCH: 0.0}[middle]
        rows.append((LUCKY_START, action, 0.0, middle, False, CASH))
        rows.append((middle, CASH, paid, LUCKY_END, True, 0))
    cols = list(zip(*rows))
    keys = ("observations", "actions", "rewards", "next_observations", "terminals", "next_actions")
    dtypes = (np.int64, np.int64, np.float64, np.int64, bool, np.int64)
    data = {k: np.asarray(c, dtype=t) for k, c, t in zip(keys, cols, dtypes)}
    data["timeouts"] = np.zeros(len(rows), dtype=bool)
    return data


def plot_lucky_trap(ax, taus, one_network, iql_q, true_q) -> None:
    """Q(start, safe) and Q(start, gamble) against tau: the one-network expectile backup
    (``one_network`` (T, 2)), IQL (``iql_q`` (T, 2)) and the true expected values (2,)."""
    taus = np.asarray(taus, float)
    one_network, iql_q = np.asarray(one_network, float), np.asarray(iql_q, float)
    for a, (name, color) in enumerate((("safe", TEAL), ("gamble", WARM))):
        ax.plot(taus, one_network[:, a], "o--", color=color, label=f"one network: Q(start, {name})")
        ax.plot(taus, iql_q[:, a], "s-", color=color, alpha=0.6, label=f"IQL: Q(start, {name})")
        ax.axhline(true_q[a], color=color, ls=":", lw=1, label=f"true expected Q(start, {name})")
    ax.set(xlabel=r"expectile $\tau$", ylabel="Q(start, a)", title="A lucky transition is not a good action")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)


# --- The demo: slide tau from the mean to (almost) the max -----------------------------

SLIDER_MIN, SLIDER_MAX, SLIDER_STEP = 0.5, 0.99, 0.01
DEMO_N = 30


def demo_cloud(seed: int | None = None):
    """The values Q(s, a) of the actions the log took at one state: (actions (N,), q (N,)).

    A noisy cloud: most logged actions are mediocre, a few are good. From the term's seed.
    """
    rng = term_rng("ch06-demo-cloud") if seed is None else np.random.default_rng(seed)
    actions = np.clip(rng.normal(0.0, 0.4, DEMO_N), -1.0, 1.0)
    q = 1.0 + 0.6 * np.sin(2.5 * actions + 0.8) + 0.15 * rng.standard_normal(DEMO_N)
    return actions, q


def tau_status(tau: float, v: float, mean: float, top: float) -> str:
    """The sentence the demo shows under the figure."""
    if abs(tau - 0.5) < 1e-9:
        return "τ = 0.50 — the mean (ordinary MSE)."
    share = (v - mean) / (top - mean) if top > mean else 0.0
    if tau >= 0.95:
        return (f"τ = {tau:.2f} — V = {v:.2f}, {share:.0%} of the way from the mean to the in-support "
                f"max {top:.2f}; as τ → 1 it reaches the max, still from logged actions only.")
    return (f"τ = {tau:.2f} — V = {v:.2f}: residuals above get weight {tau:.2f}, below {1 - tau:.2f}, "
            f"so the fit climbs from the mean {mean:.2f} toward the in-support max {top:.2f}.")


def draw_expectile(ax, actions, q, tau: float, v: float, legend: bool = True, animated: bool = False):
    """The cloud, the fitted expectile line V(s), the dashed in-support max, the mean.

    The frame (limits, labels, max, mean, legend) does not depend on tau; the dots, the V
    line and its label do. Returns those three artists for ``move_expectile``; with
    ``animated`` they are left out of a full draw, so a demo can blit them onto a saved
    background.
    """
    ax.axhline(q.max(), color="black", ls="--", lw=1.2)
    ax.axhline(q.mean(), color=GREY, ls=":", lw=1)
    ax.set_xlim(-1.05, 1.05)
    pad = 0.15 * (q.max() - q.min())
    ax.set_ylim(q.min() - pad, q.max() + 2.2 * pad)
    ax.set(xlabel="logged action a at this state", ylabel="Q(s, a)")
    if legend:   # proxies with fixed labels: the numbers that move are on the plot
        handles = [Line2D([], [], ls="", marker="o", color=TEAL, label="logged, above V: weight τ"),
                   Line2D([], [], ls="", marker="o", color=GREY, label="logged, below V: weight 1 − τ"),
                   Line2D([], [], color=WARM, lw=2.5, label="expectile V(s)"),
                   Line2D([], [], color="black", ls="--", lw=1.2, label=f"in-support max {q.max():.2f}"),
                   Line2D([], [], color=GREY, ls=":", lw=1, label=f"mean {q.mean():.2f}")]
        ax.legend(handles=handles, fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), frameon=False)
    dots = ax.scatter(actions, q, zorder=3, animated=animated)
    line = ax.axhline(v, color=WARM, lw=2.5, animated=animated)
    label = ax.text(-1.0, v, "", color=WARM, fontsize=8, va="bottom", animated=animated)   # left of the cloud
    artists = (dots, line, label)
    move_expectile(artists, q, tau, v)
    return artists


def move_expectile(artists, q, tau: float, v: float) -> None:
    """Put the tau-dependent artists of ``draw_expectile`` at expectile ``v``."""
    dots, line, label = artists
    above = q > v
    dots.set_facecolors(np.where(above, TEAL, GREY))
    dots.set_edgecolors("none")
    dots.set_sizes(np.where(above, tau, 1.0 - tau) * 60 + 6)     # dot area follows the weight
    line.set_ydata([v, v])
    label.set_y(v)
    label.set_text(f"V(s) = {v:.2f}")


class ExpectileView:
    """The demo's figure: the frame is drawn once, a slider move blits only what tau moves
    (the dots, the V line, its label) onto the saved frame: no axes, ticks or legend redrawn."""

    def __init__(self, actions, q, figsize=(7.4, 3.4), dpi=DEVICE_DPI):
        self.fig = Figure(figsize=figsize, dpi=dpi)
        self.canvas = FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_subplot()
        self.q = q
        self.artists = draw_expectile(self.ax, actions, q, 0.5, float(q.mean()), animated=True)
        self.fig.tight_layout()
        self.canvas.draw()                                      # everything but the animated artists
        self.frame = self.canvas.copy_from_bbox(self.fig.bbox)

    def png(self, tau: float, v: float) -> bytes:
        move_expectile(self.artists, self.q, tau, v)
        self.canvas.restore_region(self.frame)
        for artist in self.artists:
            self.ax.draw_artist(artist)
        buf = io.BytesIO()
        imsave(buf, np.asarray(self.canvas.buffer_rgba()), format="png", metadata={"Software": None},
               pil_kwargs={"compress_level": 1})           # a fast PNG: the widget shows it once
        return buf.getvalue()


def expectile_demo(expectile_fn, cloud=None) -> StaticFallbackBox:
    """The lecture's "Expectile regression — slide tau from mean to (almost) max" demo.

    expectile_fn: (x (N,), tau) -> float, the lab's expectile; called once per slider
    position when the demo is built (precomputed: a move is a table lookup and one blit).
    """
    actions, q = demo_cloud() if cloud is None else (np.asarray(cloud[0], float), np.asarray(cloud[1], float))
    taus = np.round(np.arange(SLIDER_MIN, SLIDER_MAX + SLIDER_STEP / 2, SLIDER_STEP), 2)
    values = {float(t): float(expectile_fn(q.copy(), float(t))) for t in taus}
    mean, top = float(q.mean()), float(q.max())
    statuses = {t: tau_status(t, v, mean, top) for t, v in values.items()}
    view = ExpectileView(actions, q)
    image = figure_image(view.fig)
    status = widgets.Label()
    slider = widgets.FloatSlider(value=SLIDER_MIN, min=SLIDER_MIN, max=SLIDER_MAX, step=SLIDER_STEP,
                                 readout_format=".2f", description="expectile τ",
                                 style={"description_width": "initial"},
                                 layout=widgets.Layout(width="420px"))
    state: dict = {"mean": mean, "max": top}
    pngs: dict = {}

    def show(value):
        key = float(np.round(np.clip(value, SLIDER_MIN, SLIDER_MAX), 2))
        if key not in pngs:
            pngs[key] = view.png(key, values[key])
        image.value = pngs[key]
        state.update(tau=key, v=values[key])
        status.value = statuses[key]

    slider.observe(lambda change: show(change["new"]), names="value")
    show(SLIDER_MIN)
    box = StaticFallbackBox([slider, image, status], snapshot=lambda: _expectile_snapshot(actions, q, values))
    box.controls = {"tau": slider}   # for tests
    box.status = status
    box.state = state
    return box


def _expectile_snapshot(actions, q, values) -> bytes:
    """Static story for kernel-less viewers: tau = 0.5, 0.9 and 0.99."""
    fig = Figure(figsize=(13.0, 3.4))
    for i, tau in enumerate((0.5, 0.9, 0.99)):
        ax = fig.add_subplot(1, 3, i + 1)
        draw_expectile(ax, actions, q, tau, values[tau], legend=(i == 2))
        ax.set_title(f"τ = {tau:.2f}", fontsize=9)
    fig.tight_layout()
    return figure_png(fig)


# --- Checks specific to this lab (same ladder as labkit.checks) ------------------------

def expect_policy(value, shape, name: str) -> np.ndarray:
    """Assert ``value`` is a float (S, A) array of distributions (rows >= 0 summing to 1)."""
    _exists(value, name)
    assert isinstance(value, np.ndarray), f"{name} should return a numpy array, got {type(value).__name__}"
    assert value.shape == tuple(shape), f"{name} should have shape {tuple(shape)} (states, actions), got {value.shape}"
    assert np.issubdtype(value.dtype, np.floating), f"{name} should hold floats, got dtype {value.dtype}"
    assert np.all(np.isfinite(value)), f"{name} holds inf or nan: a state with no data must not divide 0 by 0"
    assert np.all(value >= 0) and np.allclose(value.sum(axis=1), 1.0), (
        f"every row of {name} is a distribution over actions: entries >= 0 summing to 1")
    return value
