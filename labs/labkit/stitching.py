"""Chapter 1: stitching. The lecture's four waypoints, a crossing gridworld, their logs,
pictures of both, and the "Imitate / Stitch" demo (given code).

Both worlds are deterministic navigation MDPs with the Gymnasium ``Env`` API: the
observation is a state index, the four actions are moves ``left, down, right, up``
(a move off the map bumps and stays put), reaching the goal pays 1 and ends the
episode. Nothing here clones, backs up or rolls out a policy: those are the TODOs.
"""
from __future__ import annotations

import gymnasium as gym
import ipywidgets as widgets
import numpy as np
from gymnasium import spaces
from matplotlib.figure import Figure

from labkit.checks import _exists
from labkit.datasets import KEYS
from labkit.demos import GREY, TEAL, WARM, FigureView, StaticFallbackBox, figure_png

GREEN = "#2ca02c"
LEFT, DOWN, RIGHT, UP = 0, 1, 2, 3
ACTION_NAMES = ("left", "down", "right", "up")
MOVES = ((-1, 0), (0, -1), (1, 0), (0, 1))      # (dx, dy) per action; y points up


class NavigationEnv(gym.Env):
    """A deterministic walk on a set of cells; the base of both worlds of this lab.

    ``cells[s]`` is the (x, y) position of state ``s``. An action moves one cell
    (``MOVES``); a move to a position that is not a cell leaves the state unchanged.
    Entering ``goal`` pays 1 and terminates; every other step pays 0. An episode is
    truncated after ``max_steps`` steps. ``reset(options={"start": s})`` starts in
    ``s``; without it the start is drawn from ``starts`` with the env's seeded RNG.
    """

    metadata = {"render_modes": []}

    def __init__(self, cells, goal: int, starts, max_steps: int):
        self.cells = tuple((int(x), int(y)) for x, y in cells)
        index = {c: s for s, c in enumerate(self.cells)}
        self.next_state = np.array([[index.get((x + dx, y + dy), s) for dx, dy in MOVES]
                                    for s, (x, y) in enumerate(self.cells)])     # (S, 4)
        self.goal, self.starts, self.max_steps = int(goal), tuple(int(s) for s in starts), int(max_steps)
        self.observation_space = spaces.Discrete(len(self.cells))
        self.action_space = spaces.Discrete(len(MOVES))
        self._state, self._t = self.starts[0], 0

    @property
    def n_states(self) -> int:
        return len(self.cells)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        start = (options or {}).get("start")
        if start is None:
            start = self.starts[int(self.np_random.integers(len(self.starts)))]
        if not 0 <= int(start) < self.n_states:
            raise ValueError(f"start must be a state index in [0, {self.n_states}), got {start!r}")
        self._state, self._t = int(start), 0
        return self._state, {}

    def step(self, action):
        self._state = int(self.next_state[self._state, int(action)])
        self._t += 1
        terminated = self._state == self.goal
        truncated = (not terminated) and self._t >= self.max_steps
        return self._state, float(terminated), terminated, truncated, {}


# --- The lecture's four waypoints --------------------------------------------------
#
#            C (goal)
#            |
#     A ---- B ---- D
#
NAMES = ("A", "B", "C", "D")
A, B, C, D = range(4)
WAYPOINT_CELLS = ((0, 0), (1, 0), (1, 1), (2, 0))
# The two logged trajectories as (start, actions): A->B->D and D->B->C.
LOGGED_TRAJECTORIES = ((A, (RIGHT, RIGHT)), (D, (LEFT, UP)))


class WaypointEnv(NavigationEnv):
    """The lecture's waypoints: A, B, D on a road, the goal C just above B. Starts at A."""

    def __init__(self, max_steps: int = 10):
        super().__init__(WAYPOINT_CELLS, goal=C, starts=(A,), max_steps=max_steps)


def _log(env, episodes) -> dict:
    """Roll the given (start, actions) episodes out in ``env`` into a D4RL-style dict.

    The last transition of an episode that did not terminate is a timeout: the
    logger stopped recording, the world did not end.
    """
    rows = {k: [] for k in KEYS}
    for start, actions in episodes:
        obs, _ = env.reset(options={"start": start})
        for i, action in enumerate(actions):
            nxt, reward, terminated, truncated, _ = env.step(action)
            timeout = (truncated or i == len(actions) - 1) and not terminated
            for key, value in zip(KEYS, (obs, action, reward, nxt, terminated, timeout)):
                rows[key].append(value)
            obs = nxt
            if terminated or truncated or timeout:
                break
    dtypes = (np.int64, np.int64, np.float64, np.int64, bool, bool)
    return {k: np.asarray(rows[k], dtype=t) for k, t in zip(KEYS, dtypes)}


def waypoint_dataset() -> dict:
    """The lecture's log: trajectory 1 A->B->D, then trajectory 2 D->B->C (4 transitions)."""
    return _log(WaypointEnv(), LOGGED_TRAJECTORIES)


def path_names(path) -> str:
    """A waypoint path as text, e.g. ``A -> B -> C``."""
    return " -> ".join(NAMES[int(s)] for s in path)


# --- A larger example: a gridworld whose logged trajectories cross -----------------

class CrossingGridEnv(NavigationEnv):
    """A ``width`` x ``height`` grid; state ``s = y * width + x``.

    The starts are the left-column cells of the rows ``band``; the goal is a cell of
    the top row. Episodes are truncated after ``max_steps`` steps.
    """

    def __init__(self, width: int = 8, height: int = 6, goal_x: int = 5, band=(1, 2, 3),
                 max_steps: int = 40):
        self.width, self.height, self.band = int(width), int(height), tuple(int(y) for y in band)
        cells = [(x, y) for y in range(self.height) for x in range(self.width)]
        super().__init__(cells, goal=self.state_of(goal_x, self.height - 1),
                         starts=[self.state_of(0, y) for y in self.band], max_steps=max_steps)

    def state_of(self, x: int, y: int) -> int:
        return int(y) * self.width + int(x)

    def cell_of(self, s: int) -> tuple[int, int]:
        return self.cells[int(s)]


def crossing_dataset(seed: int = 0, n_east: int = 12, n_north: int = 4, jitter: float = 0.2,
                     width: int = 8, height: int = 6, goal_x: int = 5) -> dict:
    """Two kinds of logged trajectories that cross and never go from a start to the goal.

    East-bound (like A->B->D): from a start cell (the rows of ``band`` take turns),
    step right, now and then up or down inside the band, until the right edge,
    where the logger stops (a timeout, no reward). North-bound (like D->B->C): from
    the bottom row near the goal's column, step up, now and then sideways, and walk
    to the goal along the top row. A deterministic logger: same seed, same log.
    """
    env = CrossingGridEnv(width=width, height=height, goal_x=goal_x)
    rng = np.random.default_rng(seed)
    gx = env.cell_of(env.goal)[0]
    lo, hi = min(env.band), max(env.band)
    episodes = []
    for i in range(n_east):
        y, x, actions = env.band[i % len(env.band)], 0, []
        start = env.state_of(0, y)
        while x < env.width - 1:
            a = RIGHT
            if rng.random() < jitter:
                a = UP if rng.random() < 0.5 else DOWN
                if not lo <= y + MOVES[a][1] <= hi:
                    a = RIGHT
            x, y = x + MOVES[a][0], y + MOVES[a][1]
            actions.append(a)
        episodes.append((start, tuple(actions)))
    for _ in range(n_north):
        x, y, actions = int(np.clip(gx + rng.integers(-1, 2), 0, env.width - 1)), 0, []
        start = env.state_of(x, y)
        while (x, y) != (gx, env.height - 1):
            if y == env.height - 1:
                a = RIGHT if x < gx else LEFT
            elif rng.random() < jitter:
                a = RIGHT if rng.random() < 0.5 else LEFT
                if abs(x + MOVES[a][0] - gx) > 1:
                    a = UP
            else:
                a = UP
            x, y = x + MOVES[a][0], y + MOVES[a][1]
            actions.append(a)
        episodes.append((start, tuple(actions)))
    return _log(env, episodes)


# --- Checks specific to this lab (same ladder as labkit.checks) ---------------------

def expect_path(value, name: str, n_states: int) -> np.ndarray:
    """Assert ``value`` is a non-empty 1-D integer array of state indices; return it."""
    _exists(value, name)
    assert isinstance(value, np.ndarray), f"{name} should be a numpy array, got {type(value).__name__}"
    assert value.ndim == 1 and value.size > 0, (
        f"{name} should be a 1-D array of visited states, got shape {value.shape}")
    assert np.issubdtype(value.dtype, np.integer), (
        f"{name} should hold integer state indices, got dtype {value.dtype}")
    assert value.min() >= 0 and value.max() < n_states, (
        f"{name} holds a value outside the state indices 0..{n_states - 1}")
    return value


def expect_q_table(value, support, name: str) -> np.ndarray:
    """Assert ``value`` is a float (S, A) table, finite on ``support`` and -inf off it."""
    _exists(value, name)
    support = np.asarray(support, dtype=bool)
    assert isinstance(value, np.ndarray), f"{name} should be a numpy array, got {type(value).__name__}"
    assert value.shape == support.shape, (
        f"{name} should have shape {support.shape} (states, actions), got {value.shape}")
    assert np.issubdtype(value.dtype, np.floating), f"{name} should hold floats, got dtype {value.dtype}"
    assert np.all(np.isfinite(value[support])), (
        f"{name} holds inf or nan at a logged (s, a) pair: every logged pair has a value")
    assert np.all(value[~support] == -np.inf), (
        f"{name} should be -inf at every (s, a) pair the log never took "
        f"(first one at {np.argwhere(~support & (value != -np.inf))[:1].tolist()})")
    return value


# --- Pictures ------------------------------------------------------------------------

def _arrow(ax, p, q, color, lw, alpha=1.0, offset=(0.0, 0.0), z=2):
    (x0, y0), (x1, y1) = p, q
    ox, oy = offset
    ax.annotate("", xy=(x1 + ox, y1 + oy), xytext=(x0 + ox, y0 + oy), zorder=z,
                arrowprops=dict(arrowstyle="-|>", color=color, lw=lw, alpha=alpha,
                                shrinkA=11, shrinkB=11, mutation_scale=12))


def draw_waypoints(ax, path=None, color=GREEN, values=None, title=""):
    """The four waypoints, the two logged trajectories (faint) and optionally ``path``.

    values: optional {waypoint index: number} written under the nodes (e.g. V(s)).
    """
    pos = np.array(WAYPOINT_CELLS, dtype=float)
    for k, (start, actions) in enumerate(LOGGED_TRAJECTORIES):
        s, off = start, (0.0, -0.07) if k == 0 else (0.0, 0.07)
        for a in actions:
            nxt = WaypointEnv().next_state[s, a]
            _arrow(ax, pos[s], pos[nxt], GREY, 2.0, alpha=0.45,
                   offset=off if a in (LEFT, RIGHT) else (0.07, 0.0), z=1)
            s = nxt
    ax.text(0.5, -0.45, "trajectory 1: A→B→D", color=GREY, fontsize=7, ha="center")
    ax.text(1.55, 0.62, "trajectory 2:\nD→B→C", color=GREY, fontsize=7, ha="left")
    if path is not None:
        path = [int(s) for s in path]
        for s, nxt in zip(path[:-1], path[1:]):
            if s != nxt:
                _arrow(ax, pos[s], pos[nxt], color, 3.0, z=3)
    for s, (x, y) in enumerate(pos):
        goal = s == C
        ax.scatter([x], [y], s=520, color="#f6d55c" if goal else "white",
                   edgecolors=GREEN if goal else "black", linewidths=2 if goal else 1.2, zorder=4)
        ax.text(x, y, NAMES[s], ha="center", va="center", fontsize=11, weight="bold", zorder=5)
        if values is not None and s in values:
            ax.text(x, y - 0.2, f"V={values[s]:.2f}", ha="center", va="top", fontsize=8,
                    color=TEAL, zorder=5)
    ax.text(pos[C, 0], pos[C, 1] + 0.17, "goal", ha="center", fontsize=8, color=GREEN)
    ax.set_xlim(-0.35, 2.35)
    ax.set_ylim(-0.55, 1.35)
    ax.set_aspect("equal")
    ax.axis("off")
    ax.set_title(title, fontsize=9)


def draw_grid(ax, env: CrossingGridEnv, data: dict, paths=(), color=GREEN, title=""):
    """The grid, its logged transitions (faint), starts, goal, and ``paths`` on top."""
    w, h = env.width, env.height
    for x in range(w + 1):
        ax.plot([x - 0.5] * 2, [-0.5, h - 0.5], color="#e6e6e6", lw=0.8, zorder=0)
    for y in range(h + 1):
        ax.plot([-0.5, w - 0.5], [y - 0.5] * 2, color="#e6e6e6", lw=0.8, zorder=0)
    xy = np.array(env.cells, dtype=float)
    for s, nxt in zip(data["observations"], data["next_observations"]):
        ax.plot(*xy[[s, nxt]].T, color=GREY, lw=5, alpha=0.12, solid_capstyle="round", zorder=1)
    for s in env.starts:
        ax.scatter(*xy[s], marker="s", s=90, color=TEAL, zorder=3)
    ax.scatter(*xy[env.goal], marker="*", s=320, color="#f6d55c", edgecolors=GREEN, zorder=3)
    for k, path in enumerate(paths):
        p = xy[np.asarray(path, dtype=int)] + 0.06 * (k - (len(paths) - 1) / 2)
        ax.plot(p[:, 0], p[:, 1], color=color, lw=2, alpha=0.85, zorder=2)
        ax.scatter(*p[-1], color=color, s=25, zorder=4)
    ax.set_xlim(-0.6, w - 0.4)
    ax.set_ylim(-0.6, h - 0.4)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=9)


# --- The demo: Imitate / Stitch on the four waypoints -------------------------------
#
# A scripted picture of what the lab computes (the tests check it agrees with the
# reference): cloning from A follows trajectory 1 to D; value propagation with
# gamma = 0.9 gives V(B) = 1 (one step from C) and V(A) = V(D) = 0.9, so the stitched
# policy goes A -> B -> C.
DEMO_GAMMA = 0.9
IMITATE_PATH = (A, B, D)
STITCH_PATH = (A, B, C)
STITCH_VALUES = {A: DEMO_GAMMA, B: 1.0, D: DEMO_GAMMA}
DEMO_STATUS = {
    "ready": "Two mediocre trajectories. Neither reaches the goal from A.",
    "imitate": "Imitate: the cloning policy copies the data from A: A → B → D. "
               "The goal C is never reached.",
    "stitch": "Stitch: C's value flows back through B (V(B) = 1.00, V(A) = 0.90); the offline RL "
              "policy composes A → B (path 1) with B → C (path 2) and reaches the goal.",
}


def _draw_demo(ax, mode: str) -> None:
    if mode == "imitate":
        draw_waypoints(ax, IMITATE_PATH, WARM, title="Imitate: behavioral cloning from A")
    elif mode == "stitch":
        draw_waypoints(ax, STITCH_PATH, GREEN, values=STITCH_VALUES,
                       title="Stitch: offline RL from A (green = better than the data)")
    else:
        draw_waypoints(ax, title="The log: two trajectories, neither from A to C")


def stitching_demo() -> StaticFallbackBox:
    """The "Imitate / Stitch" demo of the lecture's chapter 1 (clicks swap precomputed frames)."""
    view = FigureView(figsize=(5.0, 3.2))
    frames = {}
    for mode in DEMO_STATUS:
        view.redraw(lambda fig, m=mode: _draw_demo(fig.add_subplot(), m))
        frames[mode] = view.image.value
    state = {"mode": "ready", "path": None}
    status = widgets.Label()

    def show(mode):
        state["mode"] = mode
        state["path"] = {"imitate": IMITATE_PATH, "stitch": STITCH_PATH}.get(mode)
        view.image.value = frames[mode]
        status.value = DEMO_STATUS[mode]

    imitate = widgets.Button(description="Imitate", button_style="warning")
    stitch = widgets.Button(description="Stitch", button_style="success")
    reset = widgets.Button(description="Reset")
    imitate.on_click(lambda _: show("imitate"))
    stitch.on_click(lambda _: show("stitch"))
    reset.on_click(lambda _: show("ready"))
    show("ready")
    box = StaticFallbackBox([widgets.HBox([imitate, stitch, reset]), view.image, status],
                            snapshot=_stitching_snapshot)
    box.controls = {"imitate": imitate, "stitch": stitch, "reset": reset}  # for tests
    box.status = status
    box.state = state
    return box


def _stitching_snapshot() -> bytes:
    """Static story for kernel-less viewers: the log, imitation, stitching."""
    fig = Figure(figsize=(11.0, 2.9))
    for i, mode in enumerate(("ready", "imitate", "stitch")):
        _draw_demo(fig.add_subplot(1, 3, i + 1), mode)
    fig.tight_layout()
    return figure_png(fig)
