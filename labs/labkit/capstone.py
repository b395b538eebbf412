"""Chapter 9's capstone: a stitching maze, its offline log, and five compact offline methods.

Given code for the lab `ch09_capstone`:

- ``MazeEnv``: a small discrete maze with the Gymnasium ``Env`` API. The robot starts
  in S and must reach the goal G; every step costs -1, a move fails (the wheels slip
  and the robot stays put) with probability ``SLIP``, and an episode is truncated after
  ``MAX_STEPS`` steps. Stepping an episode that has ended raises an error.
- ``maze_dataset``: a "play" log in the style of D4RL's AntMaze datasets: a noisy
  navigator drove between landmarks, S -> dead end, dead end -> G and G -> S, but never
  from S to G. Reaching G from S needs the pieces stitched at the junction J.
- ``LogTables``: the counts, mean rewards and next-state frequencies of a log.
- The five offline methods' loops: ``bc_mode`` (ch. 1), ``naive_fqi`` (ch. 2),
  ``leashed_policy`` (ch. 4: a total-variation leash, not a KL one or a support filter),
  ``cql_q`` (ch. 5: fitted Q iteration whose fits take gradient steps on the Bellman error
  plus the CQL(H) regulariser, the lab's own ``cql_penalty``) and ``iql_awr`` (ch. 6: V by
  gradient steps on the expectile loss taken in turn with the Q backups, as IQL's two
  networks train, not the reweighted means of chapter 6; then advantage-weighted
  extraction with the lab's own ``awr_weights`` and ``awr_policy``). The maths of every
  TODO of the course stays in the lab: CQL and IQL take the student's functions as
  arguments.
- ``TablePolicy`` (a seeded actor for a table of action probabilities), pictures and the
  "Watch them drive" demo.

Nothing here is an answer to a TODO.
"""
from __future__ import annotations

import functools
from collections import deque
from dataclasses import dataclass

import gymnasium as gym
import ipywidgets as widgets
import numpy as np
from gymnasium import spaces
from matplotlib.figure import Figure

from labkit.demos import GREY, TEAL, WARM, FigureView, StaticFallbackBox, figure_png

GREEN, PURPLE, BLUE = "#2ca02c", "#7b3294", "#3b6fb6"
# D4RL keys, as in labkit.datasets (not imported from there: datasets imports this module).
KEYS = ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")

# --- The maze ------------------------------------------------------------------------
#
# S: start, G: goal, J: the junction where the logged pieces meet, D: a dead end.
MAZE = (
    "#############",
    "#S....#.....#",
    "#####.#.###.#",
    "#.....#.#G#.#",
    "#.###J..#.#.#",
    "#.#D..#.#...#",
    "#############",
)
UP, RIGHT, DOWN, LEFT = 0, 1, 2, 3
ACTION_NAMES = ("up", "right", "down", "left")
MOVES = ((0, -1), (1, 0), (0, 1), (-1, 0))       # (dx, dy) per action; y points down
SLIP = 0.15          # probability that a move fails and the robot stays where it is
MAX_STEPS = 100      # the time limit of an evaluation episode
STEP_REWARD = -1.0   # every step costs 1: the return is minus the time to the goal
GAMMA = 0.99
N_ITERS = 400        # at most this many sweeps of the tabular backups ...
IQL_SWEEPS = 4000    # ... (IQL's V moves by gradient steps: more, smaller sweeps) ...
TOL = 1e-9           # ... stopping once no value moves by more than this
LEASH = 0.5          # the policy constraint's eps, fixed before any result: half-way (see leashed_policy)
CQL_ALPHA = 1.0      # CQL: the regulariser's strength ...
CQL_ITERS, CQL_STEPS, CQL_LR = 300, 1, 1.0   # ... fitted Q iterations, gradient steps per fit, step size
IQL_TAU, IQL_BETA, IQL_W_MAX = 0.9, 10.0, 100.0   # IQL: expectile, AWR temperature, weight clip (ch. 6)
# The log: (from, to, number of trajectories). No piece goes from S to G.
PIECES = (("S", "D", 16), ("D", "G", 8), ("G", "S", 8))
LOGGER_NOISE = 0.1   # the navigator takes a uniformly random action this often
LOGGER_MAX_LEN = 40  # a logged trajectory stops after this many steps (a timeout)

CELLS = tuple((x, y) for y, row in enumerate(MAZE) for x, ch in enumerate(row) if ch != "#")
INDEX = {c: s for s, c in enumerate(CELLS)}
N_STATES, N_ACTIONS = len(CELLS), len(MOVES)
LANDMARKS = {MAZE[y][x]: INDEX[(x, y)] for x, y in CELLS if MAZE[y][x] not in ".#"}
START, GOAL, JUNCTION, DEAD_END = (LANDMARKS[k] for k in "SGJD")
NEXT_STATE = np.array([[INDEX.get((x + dx, y + dy), s) for dx, dy in MOVES]
                       for s, (x, y) in enumerate(CELLS)])                  # (S, A) without slips


class MazeEnv(gym.Env):
    """The capstone maze with the Gymnasium API.

    Observations are cell indices (``CELLS[s]`` is the (x, y) position of state s), the
    four actions are moves ``up, right, down, left`` (a move into a wall stays put).
    With probability ``slip`` a move fails and the robot stays where it is. Every step
    pays ``STEP_REWARD`` = -1; entering the goal ends the episode (``terminated``); after
    ``max_steps`` steps without reaching it the episode is ``truncated``. Every episode
    starts in S. Calling ``step`` after the episode ended raises RuntimeError: call
    ``reset`` first.
    """

    metadata = {"render_modes": []}

    def __init__(self, slip: float = SLIP, max_steps: int = MAX_STEPS):
        self.slip, self.max_steps = float(slip), int(max_steps)
        self.observation_space = spaces.Discrete(N_STATES)
        self.action_space = spaces.Discrete(N_ACTIONS)
        self.start, self.goal = START, GOAL
        self._state, self._t, self._done = START, 0, True

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._state, self._t, self._done = self.start, 0, False
        return self._state, {}

    def step(self, action):
        if self._done:
            raise RuntimeError("MazeEnv.step() was called after the episode ended (terminated or "
                               "truncated): stop the episode there and call reset() for the next one")
        if self.np_random.random() >= self.slip:                  # the move works
            self._state = int(NEXT_STATE[self._state, int(action)])
        self._t += 1
        terminated = self._state == self.goal
        truncated = (not terminated) and self._t >= self.max_steps
        self._done = terminated or truncated
        return self._state, STEP_REWARD, terminated, truncated, {}


def distances_to(target: int) -> np.ndarray:
    """(S,) number of moves from every cell to ``target`` (breadth-first search, no slips)."""
    dist = np.full(N_STATES, np.iinfo(np.int64).max // 2)
    dist[target], frontier = 0, deque([target])
    while frontier:
        s = frontier.popleft()
        for s_prev in np.flatnonzero((NEXT_STATE == s).any(axis=1)):   # cells one move from s
            if dist[s_prev] > dist[s] + 1:
                dist[s_prev] = dist[s] + 1
                frontier.append(s_prev)
    return dist


def shortest_path_actions(target: int) -> np.ndarray:
    """(S,) int: in every cell, the first move of a shortest path to ``target``."""
    return distances_to(target)[NEXT_STATE].argmin(axis=1)


def expert_table() -> np.ndarray:
    """The D4RL-style expert reference: the shortest-path policy to G, an (S, A) one-hot table."""
    return np.eye(N_ACTIONS)[shortest_path_actions(GOAL)]


def random_table() -> np.ndarray:
    """The random reference: every action with probability 1/4 in every cell, (S, A)."""
    return np.full((N_STATES, N_ACTIONS), 1.0 / N_ACTIONS)


# --- The log ---------------------------------------------------------------------------

def maze_dataset(seed: int = 0, pieces=PIECES, logger_noise: float = LOGGER_NOISE,
                 slip: float = SLIP, max_len: int = LOGGER_MAX_LEN) -> dict:
    """The capstone's offline log (D4RL keys), a navigator driving between landmarks.

    For every (from, to, count) in ``pieces`` the navigator drives ``count`` times from
    landmark ``from`` towards ``to`` along a shortest path, taking a uniformly random
    action with probability ``logger_noise``; moves slip as in ``MazeEnv``. A trajectory
    stops when it reaches ``to`` (``timeouts`` True: the logger stopped, the world did
    not end) or after ``max_len`` steps; entering G is ``terminals`` True (the task's
    goal). Rewards are the task's: -1 per step. No trajectory goes from S to G.
    """
    rng = np.random.default_rng(seed)
    rows = {k: [] for k in KEYS}
    for origin, target, count in pieces:
        towards = shortest_path_actions(LANDMARKS[target])
        for _ in range(int(count)):
            s = LANDMARKS[origin]
            for t in range(int(max_len)):
                a = int(rng.integers(N_ACTIONS)) if rng.random() < logger_noise else int(towards[s])
                s_next = int(NEXT_STATE[s, a]) if rng.random() >= slip else s
                terminal = s_next == GOAL
                arrived = s_next == LANDMARKS[target]
                timeout = (arrived or t == max_len - 1) and not terminal
                for key, value in zip(KEYS, (s, a, STEP_REWARD, s_next, terminal, timeout)):
                    rows[key].append(value)
                s = s_next
                if arrived or terminal:
                    break
    dtypes = (np.int64, np.int64, np.float64, np.int64, bool, bool)
    return {k: np.asarray(rows[k], dtype=t) for k, t in zip(KEYS, dtypes)}


def trajectory_ids(data: dict) -> np.ndarray:
    """(N,) int: which logged trajectory each transition belongs to (D4RL: an episode ends
    at a transition whose ``terminals`` or ``timeouts`` is True)."""
    ends = np.asarray(data["terminals"], bool) | np.asarray(data["timeouts"], bool)
    return np.concatenate([[0], np.cumsum(ends)[:-1]]).astype(int)


def bootstrap(data: dict, seed: int) -> dict:
    """The log resampled by whole trajectories, with replacement (as many as it holds).

    The tabular methods are deterministic given their data, so a "training seed" here is
    a bootstrap resample of the log: the stand-in for the randomness of training a
    network on minibatches of it.
    """
    traj = trajectory_ids(data)
    n_traj = int(traj.max()) + 1
    picks = np.random.default_rng(seed).integers(0, n_traj, n_traj)
    rows = np.concatenate([np.flatnonzero(traj == k) for k in picks])
    return {k: np.asarray(v)[rows] for k, v in data.items()}


@dataclass(frozen=True)
class LogTables:
    """What a table learns from a log: per (s, a) counts, mean rewards, next-state frequencies.

    counts (S, A); reward (S, A) mean logged reward (0 where unlogged); next_prob (S, A, S)
    the fraction of the logged (s, a) transitions that went on to each s' and did not
    end the task (a transition into the goal is terminal: it contributes no mass, so a
    backup through it adds no future value).
    """
    counts: np.ndarray
    reward: np.ndarray
    next_prob: np.ndarray

    @property
    def logged(self) -> np.ndarray:
        """(S, A) bool: True where the log took action a in state s."""
        return self.counts > 0

    @property
    def visited(self) -> np.ndarray:
        """(S,) bool: True where the log took any action."""
        return self.counts.sum(axis=1) > 0

    def backup(self, v_next: np.ndarray) -> np.ndarray:
        """(S, A): mean reward + GAMMA * expected v_next(s') over the logged transitions."""
        return self.reward + GAMMA * self.next_prob @ v_next

    @classmethod
    def from_log(cls, data: dict) -> "LogTables":
        s, a = np.asarray(data["observations"]), np.asarray(data["actions"])
        s2, done = np.asarray(data["next_observations"]), np.asarray(data["terminals"], bool)
        counts = np.zeros((N_STATES, N_ACTIONS))
        np.add.at(counts, (s, a), 1.0)
        reward = np.zeros((N_STATES, N_ACTIONS))
        np.add.at(reward, (s, a), np.asarray(data["rewards"], float))
        flows = np.zeros((N_STATES, N_ACTIONS, N_STATES))
        np.add.at(flows, (s[~done], a[~done], s2[~done]), 1.0)
        per_pair = np.maximum(counts, 1.0)
        return cls(counts, reward / per_pair, flows / per_pair[..., None])


# --- Five compact offline methods ----------------------------------------------------
# Each returns (policy, q): policy an (S, A) table of action probabilities, q the method's
# own value table (S, A) (nan where the method never defines a value). They are written
# as fixed points of one "sweep" each, so that none of them is the loop of an earlier
# chapter's TODO (those run a given number of backups on transition arrays).

WORST_VALUE = STEP_REWARD / (1.0 - GAMMA)   # -100: the value of never arriving


def _one_hot(actions) -> np.ndarray:
    return np.eye(N_ACTIONS)[np.asarray(actions, int)]


def _fixed_point(sweep, start: np.ndarray, max_sweeps: int) -> np.ndarray:
    """Apply ``sweep`` from ``start`` until no value moves by more than TOL (nan entries,
    undefined on both sides, do not count), or ``max_sweeps`` times at most."""
    value = start
    for _ in range(int(max_sweeps)):
        value, before = sweep(value), value
        with np.errstate(invalid="ignore"):
            moved = np.abs(value - before)
        if not (moved > TOL).any():                       # nan > TOL is False
            break
    return value


def bc_mode(tables: LogTables):
    """Behavioral cloning (ch. 1), evaluated by its mode: the most logged action per cell.

    D4RL evaluates a BC policy by its most likely action; a cell the log never acted
    in gets the uniform random policy (BC knows nothing there). It never looks at a reward.
    """
    policy = random_table()
    policy[tables.visited] = _one_hot(tables.counts[tables.visited].argmax(axis=1))
    return policy, np.full((N_STATES, N_ACTIONS), np.nan)


def naive_fqi(tables: LogTables, n_iters: int = N_ITERS):
    """Naive offline Q (ch. 2): fitted Q iteration on the log, max over *every* action.

    A table regresses each logged pair on its targets; a pair the log never took keeps
    its initial value 0, and no data ever corrects it. With -1 per step every real value
    is negative, so that untouched 0 says "this action reaches the goal at once": the
    tabular version of the optimistic extrapolation of chapter 2, and the max finds it.
    """
    def sweep(q):
        return np.where(tables.logged, tables.backup(q.max(axis=1)), q)   # unlogged: never corrected
    q = _fixed_point(sweep, np.zeros((N_STATES, N_ACTIONS)), n_iters)
    return _one_hot(q.argmax(axis=1)), q


def leashed_policy(tables: LogTables, eps: float = 0.5, n_iters: int = N_ITERS):
    """A policy constraint (ch. 4) with a total-variation leash of length ``eps``.

    The improved policy may move at most ``eps`` of probability away from the logged
    frequencies pi_beta_hat, and only onto a logged action: the policy that maximises Q
    within that leash is the mixture (1 - eps) pi_beta_hat + eps * (best logged action).
    Its Q is evaluated on logged pairs only, backing up the expected value of the same
    leashed policy at s' (SARSA-style), so no unlogged action ever enters a target.
    eps = 0 is pi_beta_hat itself; eps = 1 is the greedy in-sample policy. A cell where
    the log never acted has nothing to leash to: uniform there, worth the worst value.
    """
    seen = tables.visited
    anchor = tables.counts[seen] / tables.counts[seen].sum(axis=1, keepdims=True)   # (V, A) pi_beta_hat

    def leashed(q):                                      # q (S, A), nan off the log -> policy (S, A)
        policy = random_table()
        policy[seen] = (1.0 - eps) * anchor + eps * _one_hot(np.nanargmax(q[seen], axis=1))
        return policy

    def sweep(q):
        v = np.full(N_STATES, WORST_VALUE)
        v[seen] = np.nansum(leashed(q)[seen] * q[seen], axis=1)          # 0 * nan off the log: skipped
        return np.where(tables.logged, tables.backup(v), np.nan)
    q = _fixed_point(sweep, np.where(tables.logged, 0.0, np.nan), n_iters)
    return leashed(q), q


def tabular_iql(tables: LogTables, tau: float = IQL_TAU, n_iters: int = IQL_SWEEPS, with_v: bool = False):
    """In-sample learning (ch. 6): IQL on a table; Q is only ever defined on logged pairs.

    As IQL trains its two networks, V and Q take turns: Q(s, a) backs up V(s') over the
    logged transitions, and V(s) takes one plain gradient step (step size 1, per logged
    transition at s) on the expectile loss of the residuals Q(s, a) - V(s), weighted tau
    above V and 1 - tau below. Where they stop moving, V(s) is the tau-expectile of Q over
    the actions logged at s (weighted by how often each was). A cell where the log never
    acted has nothing to take an expectile of: it counts as a dead end (the worst value).
    The policy takes the best logged action (the large-temperature limit of the
    advantage-weighted policy; the capstone's IQL row uses the advantage-weighted one,
    ``iql_awr``). Returns (policy, q), and V too with ``with_v``.
    """
    seen, counts = tables.visited, tables.counts
    visits = counts.sum(axis=1)                                            # (S,)

    def q_of(v):
        return np.where(tables.logged, tables.backup(v), np.nan)

    def sweep(v):
        u = np.where(tables.logged, q_of(v) - v[:, None], 0.0)             # (S, A) residuals, logged only
        pull = np.where(u > 0, tau, 1.0 - tau) * counts * u                # asymmetric, per transition
        return np.where(seen, v + pull.sum(axis=1) / np.maximum(visits, 1.0), WORST_VALUE)
    v = _fixed_point(sweep, np.where(seen, 0.0, WORST_VALUE), n_iters)
    q = q_of(v)
    policy = random_table()
    policy[seen] = _one_hot(np.nanargmax(q[seen], axis=1))
    return (policy, q, v) if with_v else (policy, q)


def cql_q(data: dict, penalty, alpha: float = CQL_ALPHA, n_iters: int = CQL_ITERS,
          n_steps: int = CQL_STEPS, lr: float = CQL_LR):
    """Conservatism (ch. 5): Q-learning with the CQL(H) regulariser, on a table.

    penalty: the lab's ``cql_penalty(q_values (B, A) tensor, actions (B,), alpha)``, the
    CQL(H) regulariser of a batch (chapter 5's TODO 1, re-entered in this lab); this loop
    only calls it. Fitted Q iteration on the whole log as one batch: every iteration fixes
    the targets r + gamma * max over *all* actions of Q(s', .) (0 after the goal), then
    takes ``n_steps`` gradient steps on  mean (Q(s, a) - target)^2 / 2 + penalty(Q[s], a, alpha).
    The table starts at 0 everywhere, so at first the max finds the unlogged zeros, as
    naive FQI's does; only the regulariser pushes them down. Each entry's gradient is
    divided by a bound on the loss's curvature there (a per-entry step size, so rare pairs
    learn as fast as common ones; it changes no fixed point). A cell the log never acted
    in has no gradient: its policy is uniform.
    """
    import torch
    obs, act = np.asarray(data["observations"], int), np.asarray(data["actions"], int)
    s, a = torch.as_tensor(obs), torch.as_tensor(act)
    r = torch.as_tensor(np.asarray(data["rewards"], dtype=float))
    s2 = torch.as_tensor(np.asarray(data["next_observations"], int))
    cont = torch.as_tensor((~np.asarray(data["terminals"], bool)).astype(float))
    pairs = np.zeros((N_STATES, N_ACTIONS))
    np.add.at(pairs, (obs, act), 1.0)
    visits = pairs.sum(axis=1)
    # A diagonal step size: the loss's curvature at (s, a) is at most (n(s, a) + alpha n(s) / 2) / N
    # (the Bellman term's and the log-sum-exp's), so one step of size 1 / curvature never overshoots.
    step = torch.as_tensor(lr * len(obs) / np.maximum(pairs + 0.5 * alpha * visits[:, None], 1e-9))
    q = torch.zeros((N_STATES, N_ACTIONS), dtype=torch.float64)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)               # a 168-entry table: extra threads only cost time
    try:
        for _ in range(int(n_iters)):
            target = r + GAMMA * cont * q[s2].max(dim=1).values                  # fixed during the fit
            for _ in range(int(n_steps)):
                q.requires_grad_(True)
                objective = 0.5 * ((q[s, a] - target) ** 2).mean() + penalty(q[s], a, alpha)
                q = (q - step * torch.autograd.grad(objective, q)[0]).detach()
    finally:
        torch.set_num_threads(threads)
    q = q.numpy()
    policy = random_table()
    seen = visits > 0
    policy[seen] = _one_hot(q[seen].argmax(axis=1))
    return policy, q


def iql_awr(data: dict, weights_of, policy_of, tau: float = IQL_TAU, beta: float = IQL_BETA,
            w_max: float = IQL_W_MAX, n_iters: int = IQL_SWEEPS):
    """In-sample learning (ch. 6): IQL on a table, then advantage-weighted extraction.

    V and Q as in ``tabular_iql`` (V by gradient steps on the expectile loss, Q backing up
    V over the logged transitions; Q is defined on logged pairs only). The policy is
    chapter 6's advantage-weighted regression, from the lab's re-entered TODO functions:
    ``weights_of(q, v, observations, actions, beta, w_max)`` (the clipped weights of the
    logged transitions) and ``policy_of(weights, observations, actions, N_STATES,
    N_ACTIONS)`` (weighted cloning). Returns (policy, q).
    """
    _, q, v = tabular_iql(LogTables.from_log(data), tau, n_iters, with_v=True)
    obs, act = np.asarray(data["observations"], int), np.asarray(data["actions"], int)
    weights = np.asarray(weights_of(q, v, obs, act, beta, w_max), dtype=float)
    return np.asarray(policy_of(weights, obs, act, N_STATES, N_ACTIONS), dtype=float), q


METHODS = ("BC", "naive FQI", "policy constraint", "CQL", "IQL")
COLOURS = {"BC": GREY, "naive FQI": WARM, "policy constraint": BLUE, "CQL": TEAL, "IQL": PURPLE}


def train_all(data: dict, cql_penalty, awr_weights, awr_policy) -> dict:
    """Every method of ``METHODS`` trained on ``data``: {name: (policy (S, A), q (S, A))}.

    cql_penalty, awr_weights, awr_policy: the lab's TODO functions (chapter 5's CQL(H)
    regulariser, chapter 6's advantage weights and weighted cloning), which CQL and IQL use.
    The policy constraint's leash is ``LEASH`` (fixed before any result: see ``leashed_policy``).
    """
    tables = LogTables.from_log(data)
    return {"BC": bc_mode(tables), "naive FQI": naive_fqi(tables),
            "policy constraint": leashed_policy(tables, LEASH),
            "CQL": cql_q(data, cql_penalty),
            "IQL": iql_awr(data, awr_weights, awr_policy)}


class TablePolicy:
    """A seeded actor for a table of action probabilities: ``policy(obs) -> action``.

    table (S, A), each row a distribution; a one-hot row always gives its action. The
    actor's own generator (seeded by ``seed``) draws the actions of stochastic rows.
    """

    def __init__(self, table, seed: int = 0):
        self.table = np.asarray(table, dtype=float)
        self._cdf = np.cumsum(self.table, axis=1)
        self._cdf[:, -1] = 1.0
        self._rng = np.random.default_rng(seed)
        # one-hot rows act without a random draw (plain ints: this runs at every step)
        self._fixed = [int(row.argmax()) if row.max() == 1.0 else None for row in self.table]

    def __call__(self, obs) -> int:
        action = self._fixed[int(obs)]
        if action is not None:
            return action
        return int(np.searchsorted(self._cdf[int(obs)], self._rng.random(), side="right"))


# --- Pictures --------------------------------------------------------------------------

def _walls(ax) -> None:
    grid = np.array([[1.0 if ch == "#" else 0.0 for ch in row] for row in MAZE])
    ax.imshow(grid, cmap="Greys", vmin=0, vmax=1.6, origin="upper")
    for name, s in LANDMARKS.items():
        x, y = CELLS[s]
        colour = {"S": BLUE, "G": GREEN, "J": "black", "D": WARM}[name]
        ax.text(x, y, name, ha="center", va="center", fontsize=10, color=colour, fontweight="bold")
    ax.set_xticks([])
    ax.set_yticks([])


def draw_log(ax, data: dict, title: str = "") -> None:
    """The maze with the logged actions: one arrow per (cell, action), thicker = logged more."""
    _walls(ax)
    counts = LogTables.from_log(data).counts
    top = counts.max()
    for s, (x, y) in enumerate(CELLS):
        for a, (dx, dy) in enumerate(MOVES):
            if counts[s, a] > 0:
                ax.annotate("", xy=(x + 0.42 * dx, y + 0.42 * dy), xytext=(x, y),
                            arrowprops=dict(arrowstyle="->", color=TEAL,
                                            lw=0.5 + 2.5 * counts[s, a] / top, alpha=0.8))
    ax.set_title(title or "The log: S -> D, D -> G, G -> S (never S -> G)", fontsize=9)


def draw_policy(ax, policy, path=None, title: str = "", colour: str = WARM) -> None:
    """The maze with a policy's most likely action per cell and, optionally, one episode's path."""
    _walls(ax)
    policy = np.asarray(policy, float)
    for s, (x, y) in enumerate(CELLS):
        if s == GOAL or policy[s].max() <= 1.0 / N_ACTIONS + 1e-9:
            continue                                        # the goal, and cells with no preference
        dx, dy = MOVES[int(policy[s].argmax())]
        ax.annotate("", xy=(x + 0.38 * dx, y + 0.38 * dy), xytext=(x - 0.1 * dx, y - 0.1 * dy),
                    arrowprops=dict(arrowstyle="-|>", color=colour, lw=1.2, alpha=0.35 + 0.65 * policy[s].max()))
    if path is not None and len(path) > 1:
        xy = np.array([CELLS[s] for s in path], float)
        jitter = np.random.default_rng(0).normal(0.0, 0.06, xy.shape)   # so revisits show
        ax.plot(*(xy + jitter).T, color="black", lw=1.0, alpha=0.7)
    if title:
        ax.set_title(title, fontsize=9)


def plot_scores(ax, names, mean, std, published=None) -> None:
    """The capstone's bar chart: mean normalised score per method with a +-1 std error bar."""
    x = np.arange(len(names))
    ax.bar(x, mean, yerr=std, capsize=4, color=[COLOURS.get(n, GREY) for n in names], alpha=0.85)
    for xi, m, s in zip(x, mean, std):          # the number on every bar (a score of 0 has no bar)
        ax.text(xi, max(float(m), 0.0) + float(s) + 1.5, f"{m:.1f}", ha="center", va="bottom", fontsize=8)
    ax.axhline(0.0, color="black", lw=0.8)
    ax.axhline(100.0, color=GREEN, lw=0.8, ls=":")
    ax.text(-0.45, 101, "expert", color=GREEN, fontsize=8, ha="left", va="bottom")
    ax.set_xticks(x, [n.replace(" (", "\n(") for n in names], fontsize=8)
    ax.set_ylabel("D4RL normalised score")
    ax.set_ylim(min(-10.0, float(np.min(mean)) - 10), 120)
    ax.set_title("The capstone benchmark (D4RL normalised score, mean ± std over seeds)", fontsize=9)


class PathRecorder(gym.Wrapper):
    """Remembers the cells of every episode run through it: ``paths[k]`` is episode k's
    list of visited cells, its start included (for pictures)."""

    def __init__(self, env):
        super().__init__(env)
        self.paths: list = []

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.paths.append([int(obs)])
        return obs, info

    def step(self, action):
        result = self.env.step(action)
        self.paths[-1].append(int(result[0]))
        return result


# --- The demo: watch them drive ---------------------------------------------------------

def drive_demo(trained: dict, evaluate, scores: dict | None = None, n_episodes: int = 6) -> StaticFallbackBox:
    """The "Watch them drive" demo: pick a method, step through its episodes in the maze.

    trained: {name: (policy table (S, A), q)} (e.g. ``train_all`` on the log);
    evaluate: the lab's evaluation loop ``evaluate(env, policy, n_episodes, seed)``, which
    rolls every method's episodes out once, up front (so a click only swaps a picture);
    scores: optional {name: (mean, std)} normalised scores shown in the status line.
    """
    names = list(trained)
    episodes = {}
    for name in names:
        recorder = PathRecorder(MazeEnv())
        evaluate(recorder, TablePolicy(trained[name][0], seed=0), n_episodes, 10_000)
        episodes[name] = recorder.paths
    view = FigureView(figsize=(5.2, 3.2))
    status = widgets.Label()
    method = widgets.ToggleButtons(options=names, value=names[-1], description="Method",
                                   style={"button_width": "auto"})
    nxt = widgets.Button(description="Next episode")
    state: dict = {}
    pngs: dict = {}

    def show(name, k):
        path = episodes[name][k]
        key = (name, k)
        if key not in pngs:
            view.redraw(lambda fig: draw_policy(fig.add_subplot(), trained[name][0], path,
                                                f"{name}: episode {k + 1} of {n_episodes}",
                                                COLOURS.get(name, WARM)))
            pngs[key] = view.image.value
        else:
            view.image.value = pngs[key]
        arrived = path[-1] == GOAL
        steps = len(path) - 1
        state.update(method=name, episode=k, path=list(path), arrived=arrived, steps=steps)
        score = "" if not scores or name not in scores else \
            f" Normalised score over all seeds: {scores[name][0]:.1f} ± {scores[name][1]:.1f}."
        status.value = (f"{name}: reached G in {steps} steps (return {-steps})." if arrived else
                        f"{name}: never reached G; truncated after {steps} steps (return {-steps}).") + score

    method.observe(lambda change: show(change["new"], 0), names="value")
    nxt.on_click(lambda _: show(state["method"], (state["episode"] + 1) % n_episodes))
    show(method.value, 0)
    box = StaticFallbackBox([widgets.HBox([method, nxt]), view.image, status],
                            snapshot=functools.partial(_drive_snapshot, trained, episodes))
    box.controls = {"method": method, "next": nxt}   # for tests
    box.status = status
    box.state = state
    return box


def _drive_snapshot(trained: dict, episodes: dict) -> bytes:
    """Static story for kernel-less viewers: every method's policy and first episode."""
    names = list(trained)
    fig = Figure(figsize=(3.0 * len(names), 2.3))
    for i, name in enumerate(names):
        path = episodes[name][0]
        verdict = f"reached G in {len(path) - 1}" if path[-1] == GOAL else "never reached G"
        draw_policy(fig.add_subplot(1, len(names), i + 1), trained[name][0], path,
                    f"{name}: {verdict}", COLOURS.get(name, WARM))
    fig.tight_layout()
    return figure_png(fig)


# --- A check helper for the quiz (the ladder of labkit.checks) ---------------------------

def expect_match(matches, method: str, leak_letters, catch_letters):
    """Assert ``matches[method]`` is a pair (leak letter, catch letter); return it.

    A pair still holding None (the quiz not done yet) raises NotImplementedError.
    """
    from labkit.checks import expect_choice
    assert isinstance(matches, dict), f"matches should be a dict (method -> pair of letters), got {type(matches).__name__}"
    assert method in matches, f"matches has no entry {method!r}: keep the keys of the given dict"
    pair = matches[method]
    assert isinstance(pair, (tuple, list)) and len(pair) == 2, (
        f"matches[{method!r}] should be a pair (how it blocks the leak, its catch), e.g. ('A', 'C'); got {pair!r}")
    return (expect_choice(pair[0], tuple(leak_letters), f"matches[{method!r}][0] (how it blocks the leak)"),
            expect_choice(pair[1], tuple(catch_letters), f"matches[{method!r}][1] (its catch)"))
