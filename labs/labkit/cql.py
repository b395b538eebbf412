"""Chapter 5's worlds: the lecture's three-action state, and a small gridworld with a log.

Given code for the lab `ch05_cql`:

- the lecture's state s' (Q = 9, 5, 7; only a1 logged, true value 5; gamma = 0.95);
- a 4 x 6 gridworld with lava between the start and the goal, a cautious logger that goes
  the long way round more often than it takes the shortcut, ``gridworld_dataset`` (its
  episodes, with D4RL-style keys), the table an untrained model starts from
  (``initial_guesses``), and the true values and returns to score any table against;
- naive tabular fitted Q-iteration (chapter 2's algorithm) and behaviour cloning, the two
  baselines CQL is compared with;
- pictures, and the lecture's "Conservative backup" demo with alpha adjustable, which shows
  what the student's own ``conservative_steps`` computes (it computes no path of its own).

Nothing here is an answer to a TODO.
"""
from __future__ import annotations

import io

import ipywidgets as widgets
import numpy as np
import PIL.Image
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from labkit.checks import expect_array
from labkit.demos import DEVICE_DPI, GREY, TEAL, WARM, StaticFallbackBox, figure_image, figure_png

# --- The lecture's state s' ----------------------------------------------------------

LECTURE_Q = np.array([9.0, 5.0, 7.0])   # Q(s', a0), Q(s', a1), Q(s', a2)
IN_DATA = 1                             # a1: the only logged action at s'
TRUE_VALUE = 5.0                        # its true value (the Bellman target it is fitted to)
LECTURE_GAMMA = 0.95
NAIVE_TARGET = LECTURE_GAMMA * LECTURE_Q.max()   # 8.55
HONEST_TARGET = LECTURE_GAMMA * TRUE_VALUE       # 4.75


# --- The gridworld -------------------------------------------------------------------
#
#   row 0   .  .  .  .  .  .        the long way round (the logger's favourite)
#   row 1   .  .  .  .  .  .
#   row 2   J  .  .  .  .  .        J: the junction, where the logger sometimes takes the shortcut
#   row 3   S  L  L  L  L  G        S start, L lava (-1, ends the episode), G goal (+1, ends it)

HEIGHT, WIDTH = 4, 6
N_STATES, N_ACTIONS = HEIGHT * WIDTH, 4
ACTION_NAMES = ("up", "right", "down", "left")
MOVES = ((-1, 0), (0, 1), (1, 0), (0, -1))   # (row, column) change of each action
UP, RIGHT, DOWN, LEFT = range(N_ACTIONS)
START = (HEIGHT - 1) * WIDTH
GOAL = (HEIGHT - 1) * WIDTH + WIDTH - 1
LAVA = tuple((HEIGHT - 1) * WIDTH + c for c in range(1, WIDTH - 1))
JUNCTION = (HEIGHT - 2) * WIDTH
GAMMA = 0.9
P_SHORTCUT = 0.4          # the logger takes the shortcut at J with this probability
N_EPISODES = 40           # episodes per log
GUESS_RANGE = (0.0, 2.0)  # an untrained model's outputs: arbitrary numbers of the rewards' size
MAX_STEPS = 50            # evaluation horizon (a policy that walks into a wall never ends)


def _build_world():
    nxt = np.zeros((N_STATES, N_ACTIONS), dtype=np.int64)
    reward = np.zeros((N_STATES, N_ACTIONS))
    for s in range(N_STATES):
        r, c = divmod(s, WIDTH)
        for a, (dr, dc) in enumerate(MOVES):
            rr, cc = r + dr, c + dc
            if not (0 <= rr < HEIGHT and 0 <= cc < WIDTH):
                rr, cc = r, c                    # a wall: stay where you are
            nxt[s, a] = rr * WIDTH + cc
            reward[s, a] = 1.0 if nxt[s, a] == GOAL else (-1.0 if nxt[s, a] in LAVA else 0.0)
    terminal = np.zeros(N_STATES, dtype=bool)
    terminal[[GOAL, *LAVA]] = True
    return nxt, reward, terminal


NEXT_STATE, REWARD, TERMINAL = _build_world()     # (S, A) int, (S, A) float, (S,) bool


def behaviour_policy(p_shortcut: float = P_SHORTCUT) -> np.ndarray:
    """The logger's pi_beta(a|s), (S, A): up from S; at J right (the shortcut along the lava)
    with ``p_shortcut``, else up (the long way round); along row 2 and row 0 right; down the
    last column; up the first column. Terminal rows are zero."""
    pb = np.zeros((N_STATES, N_ACTIONS))
    for s in range(N_STATES):
        if TERMINAL[s]:
            continue
        r, c = divmod(s, WIDTH)
        if s == JUNCTION:
            pb[s, RIGHT], pb[s, UP] = p_shortcut, 1.0 - p_shortcut
        elif c == WIDTH - 1:
            pb[s, DOWN] = 1.0
        elif r in (0, HEIGHT - 2):
            pb[s, RIGHT] = 1.0
        else:
            pb[s, UP] = 1.0
    return pb


def gridworld_dataset(seed: int = 0, n_episodes: int = N_EPISODES, p_shortcut: float = P_SHORTCUT) -> dict:
    """``n_episodes`` episodes of the logger from S, with D4RL-style keys.

    observations, next_observations: (N,) int cells; actions: (N,) int; rewards: (N,)
    float; terminals: (N,) bool (the next cell ends the episode); timeouts: (N,) bool.
    """
    rng = np.random.default_rng(seed)
    pb = behaviour_policy(p_shortcut)
    rows = {k: [] for k in ("observations", "actions", "rewards", "next_observations", "terminals", "timeouts")}
    for _ in range(n_episodes):
        s = START
        for t in range(MAX_STEPS):
            a = int(rng.choice(N_ACTIONS, p=pb[s]))
            s2 = int(NEXT_STATE[s, a])
            for key, value in zip(rows, (s, a, REWARD[s, a], s2, TERMINAL[s2],
                                         (not TERMINAL[s2]) and t == MAX_STEPS - 1)):
                rows[key].append(value)
            if TERMINAL[s2]:
                break
            s = s2
    dtypes = (np.int64, np.int64, np.float64, np.int64, bool, bool)
    return {k: np.asarray(v, dtype=d) for (k, v), d in zip(rows.items(), dtypes)}


def initial_guesses(seed: int = 0) -> np.ndarray:
    """The table an untrained model starts from: (S, A) uniform on ``GUESS_RANGE``.

    A table cannot extrapolate, so these stand in for a network's guesses on inputs it has
    never been trained on: a (state, action) the log never holds keeps its guess unless
    something other than the Bellman term moves it.
    """
    return np.random.default_rng(seed).uniform(*GUESS_RANGE, size=(N_STATES, N_ACTIONS))


def logged_pairs(data: dict, n_states: int = N_STATES) -> np.ndarray:
    """(S, A) bool: True where the log holds that (state, action)."""
    seen = np.zeros((n_states, N_ACTIONS), dtype=bool)
    seen[data["observations"], data["actions"]] = True
    return seen


def visited_states(data: dict, n_states: int = N_STATES) -> np.ndarray:
    """(S,) bool: the states the log ever acted in."""
    return np.bincount(data["observations"], minlength=n_states) > 0


def optimal_q(gamma: float = GAMMA, n_iters: int = 300) -> np.ndarray:
    """The true Q*(s, a) of the gridworld, (S, A), by value iteration."""
    q = np.zeros((N_STATES, N_ACTIONS))
    for _ in range(n_iters):
        q = REWARD + gamma * np.where(TERMINAL, 0.0, q.max(axis=1))[NEXT_STATE]
    return q


def policy_q(policy, gamma: float = GAMMA, n_iters: int = 300) -> np.ndarray:
    """The true Q^pi(s, a) of a deterministic policy (S,) of actions: take a, then follow pi."""
    policy = np.asarray(policy)
    q = np.zeros((N_STATES, N_ACTIONS))
    for _ in range(n_iters):
        q = REWARD + gamma * np.where(TERMINAL, 0.0, q[np.arange(N_STATES), policy])[NEXT_STATE]
    return q


def greedy_return(q, gamma: float = GAMMA, max_steps: int = MAX_STEPS) -> float:
    """The discounted return the greedy policy of ``q`` (S, A) really earns from S (ties go to
    the first action). It takes Q, not a policy: labkit hands out no greedy policy of its own,
    which would be chapter 7's TODO (autograder/answers.py)."""
    return true_return(np.asarray(q).argmax(axis=1), gamma, max_steps)


def greedy_q(q, gamma: float = GAMMA, n_iters: int = 300) -> np.ndarray:
    """The true Q^pi (S, A) of the greedy policy of ``q`` (see ``greedy_return``)."""
    return policy_q(np.asarray(q).argmax(axis=1), gamma, n_iters)


def rollout(policy, max_steps: int = MAX_STEPS) -> list[int]:
    """The cells a deterministic policy visits from S (the world is deterministic)."""
    s, path = START, [START]
    for _ in range(max_steps):
        s = int(NEXT_STATE[s, policy[s]])
        path.append(s)
        if TERMINAL[s]:
            break
    return path


def true_return(policy, gamma: float = GAMMA, max_steps: int = MAX_STEPS) -> float:
    """The discounted return the policy really earns from S (at most ``max_steps`` steps)."""
    s, total, discount = START, 0.0, 1.0
    for _ in range(max_steps):
        a = policy[s]
        total += discount * REWARD[s, a]
        discount *= gamma
        s = NEXT_STATE[s, a]
        if TERMINAL[s]:
            break
    return float(total)


def behaviour_return(p_shortcut: float = P_SHORTCUT, gamma: float = GAMMA) -> float:
    """The logger's own expected return: the shortcut or the long way round."""
    pb = behaviour_policy(p_shortcut)
    short = pb.argmax(axis=1).copy()
    short[JUNCTION] = RIGHT
    long = pb.argmax(axis=1).copy()
    long[JUNCTION] = UP
    return p_shortcut * true_return(short, gamma) + (1 - p_shortcut) * true_return(long, gamma)


def pair_totals(states, actions, weights=None, n_states: int = N_STATES) -> np.ndarray:
    """(S, A): the sum of ``weights`` (N,) over the log's rows at each (state, action), or the
    number of rows there if ``weights`` is None. One flat bincount over s * A + a."""
    flat = np.asarray(states, dtype=np.int64) * N_ACTIONS + np.asarray(actions, dtype=np.int64)
    totals = np.bincount(flat, weights=weights, minlength=n_states * N_ACTIONS)
    return totals.astype(float).reshape(n_states, N_ACTIONS)


def bc_policy(data: dict, n_states: int = N_STATES) -> np.ndarray:
    """Behaviour cloning: the most logged action in each state (S,) (ties: first action)."""
    return pair_totals(data["observations"], data["actions"], None, n_states).argmax(axis=1)


def naive_fqi(data: dict, q_init, gamma: float = GAMMA, n_iters: int = 50) -> np.ndarray:
    """Chapter 2's fitted Q-iteration, for a table: regress every logged (s, a) on the mean
    of its targets r + gamma max_a' Q(s', a') (max over all actions); a pair the log never
    holds has no data and keeps its value. Returns the last table (S, A)."""
    q = np.array(q_init, dtype=float)
    obs, act = data["observations"], data["actions"]
    counts = pair_totals(obs, act, None, q.shape[0])
    for _ in range(n_iters):
        y = data["rewards"] + gamma * np.where(data["terminals"], 0.0, q.max(axis=1)[data["next_observations"]])
        sums = pair_totals(obs, act, y, q.shape[0])
        q = np.where(counts > 0, sums / np.maximum(counts, 1.0), q)
    return q


def stack(datasets, tables):
    """Several logs as one, on a table of stacked copies of the world: log k's cells are
    offset by k * S. Returns (dataset, table (K * S, A)); training the stacked table on the
    stacked log trains each copy on its own log (their rows never meet)."""
    out = {key: np.concatenate([d[key] + (k * N_STATES if key.endswith("observations") else 0)
                                for k, d in enumerate(datasets)]) for key in datasets[0]}
    return out, np.concatenate([np.asarray(t, dtype=float) for t in tables])


def unstack(table, n_copies: int) -> np.ndarray:
    """(K * S, A) -> (K, S, A)."""
    return np.asarray(table).reshape(n_copies, N_STATES, N_ACTIONS)


# --- Pictures -----------------------------------------------------------------------

def plot_clamp(ax, path, gamma: float = LECTURE_GAMMA, title: str = "", step=None, every: int = 1) -> None:
    """The three Q values of s' over gradient steps (path (n+1, 3)) and the target gamma max Q
    (drawn at every ``every``-th step)."""
    path = np.asarray(path, dtype=float)
    steps = np.arange(path.shape[0])[::every]
    path = path[::every]
    for a, (colour, style) in enumerate(((GREY, "-"), (TEAL, "-"), (GREY, "--"))):
        ax.plot(steps, path[:, a], style, color=colour, lw=2, label=f"Q(s', a{a})" + (" (data)" if a == IN_DATA else " (OOD)"))
    ax.plot(steps, gamma * path.max(axis=1), color=WARM, lw=1.5, label=r"target $\gamma \max_a Q$")
    ax.axhline(NAIVE_TARGET, color=WARM, ls=":", lw=1)
    ax.text(steps[-1], NAIVE_TARGET, f"naive {NAIVE_TARGET:.2f}", ha="right", va="bottom", fontsize=7, color=WARM)
    ax.axhline(HONEST_TARGET, color=TEAL, ls=":", lw=1)
    ax.text(steps[-1], HONEST_TARGET, f"honest {HONEST_TARGET:.2f}", ha="right", va="top", fontsize=7, color=TEAL)
    if step is not None:
        ax.axvline(step, color="black", lw=0.8)
    ax.set(xlabel="gradient step", ylabel="Q(s', a)", ylim=(min(-1.0, path.min() - 0.5), 12.5))
    ax.set_title(title or "The CQL clamp at the lecture's s'", fontsize=9)
    ax.legend(fontsize=7, loc="upper center", ncol=2, frameon=False)


_ARROW = {UP: (0, 0.32), RIGHT: (0.32, 0), DOWN: (0, -0.32), LEFT: (-0.32, 0)}


def draw_policy(ax, q, seen, title: str = "") -> None:
    """The gridworld with the greedy action of ``q`` (S, A) in every non-terminal cell:
    a teal arrow where the log holds that action there, a warm one where it does not (OOD).
    Cells are shaded by max_a Q; the greedy path from S is outlined."""
    q = np.asarray(q, dtype=float)
    seen = np.asarray(seen, dtype=bool)
    policy = q.argmax(axis=1)
    v = np.where(TERMINAL, np.nan, q.max(axis=1)).reshape(HEIGHT, WIDTH)
    ax.imshow(v, cmap="Greys", vmin=-1.0, vmax=2.5, alpha=0.35, extent=(-0.5, WIDTH - 0.5, HEIGHT - 0.5, -0.5))
    path = rollout(policy)
    for s in range(N_STATES):
        r, c = divmod(s, WIDTH)
        if s in LAVA:
            ax.add_patch(_square(c, r, "#d9534f"))
            continue
        if s == GOAL:
            ax.add_patch(_square(c, r, "#5cb85c"))
            ax.text(c, r, "G", ha="center", va="center", fontsize=10, weight="bold")
            continue
        dx, dy = _ARROW[int(policy[s])]
        colour = TEAL if seen[s, policy[s]] else WARM
        ax.arrow(c - dx / 2, r + dy / 2, dx, -dy, width=0.05, head_width=0.2, head_length=0.12,
                 length_includes_head=True, color=colour, alpha=1.0 if s in path else 0.45)
        ax.text(c - 0.42, r - 0.3, f"{v[r, c]:.2f}", fontsize=6, color="black")
    ax.text(0 + 0.25, HEIGHT - 1 + 0.35, "S", fontsize=8, weight="bold")
    xs, ys = [p % WIDTH for p in path], [p // WIDTH for p in path]
    ax.plot(xs, ys, color="black", lw=1, alpha=0.5)
    ax.set_xlim(-0.5, WIDTH - 0.5)
    ax.set_ylim(HEIGHT - 0.5, -0.5)
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=9)


def _square(c, r, colour):
    from matplotlib.patches import Rectangle
    return Rectangle((c - 0.5, r - 0.5), 1.0, 1.0, color=colour, alpha=0.6)


def plot_alpha_sweep(ax, alphas, returns, naive=None, bc=None, behaviour=None, best=None) -> None:
    """True return of CQL's greedy policy against alpha (returns (n_alphas, n_logs)): the
    mean and every log; alpha = 0 is drawn at the left edge of the log axis."""
    alphas = np.asarray(alphas, dtype=float)
    returns = np.asarray(returns, dtype=float)
    positive = alphas[alphas > 0]
    x = np.where(alphas > 0, alphas, positive.min() / 10.0)
    for j in range(returns.shape[1]):
        ax.plot(x, returns[:, j], "o", color=TEAL, alpha=0.3, ms=4)
    ax.plot(x, returns.mean(axis=1), "o-", color=TEAL, lw=2, label="CQL (mean over logs)")
    for value, colour, style, label in ((naive, WARM, "--", "naive FQI"), (bc, "black", ":", "behaviour cloning"),
                                        (behaviour, GREY, "-.", "the logger itself"),
                                        (best, "#5cb85c", "-", "optimal")):
        if value is not None:
            ax.axhline(value, color=colour, ls=style, lw=1.2, label=label)
    ax.set_xscale("log")
    ax.set_xticks(x)
    ax.set_xticklabels(["0"] + [f"{a:g}" for a in alphas[1:]] if alphas[0] == 0 else [f"{a:g}" for a in alphas],
                       fontsize=7)
    ax.minorticks_off()
    ax.set(xlabel=r"$\alpha$ (log scale; 0 at the left)", ylabel="true return of the greedy policy",
           ylim=(-1.1, 0.75))
    ax.set_title("Too little conservatism: the naive failure. Too much: imitation", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")


# --- The demo: the conservative backup, alpha adjustable --------------------------------

DEMO_ALPHAS = np.round(np.arange(0.0, 3.0001, 0.1), 1)   # (31,) the alpha slider's grid
DEMO_LR = 0.2
DEMO_STEPS = 1000
DEMO_STEP_SIZE = 25                                     # the steps slider's grid, and one backup
DEMO_EVERY = 5                                          # the curves are drawn at every 5th step


DEMO_YLOW = -2.0                                        # fixed axes (the correct paths stay above -1.4)


class DemoPaths:
    """The demo's paths at the lecture's s', one per alpha of the slider, each computed by the
    lab's ``conservative_steps`` the first time that alpha is shown (one run: about 0.7 s of
    torch steps on 2 cores, so the demo starts fast and a revisited alpha is instant).

    ``paths[i]``: (DEMO_STEPS + 1, 3), the values of a0, a1, a2 for alpha DEMO_ALPHAS[i].
    """

    def __init__(self, steps):
        self.steps = steps
        self.runs: dict[int, np.ndarray] = {}

    def __contains__(self, i: int) -> bool:
        return i in self.runs

    def __getitem__(self, i: int) -> np.ndarray:
        if i not in self.runs:
            log = (LECTURE_Q[None, :], np.array([0]), np.array([IN_DATA]), np.array([TRUE_VALUE]))
            run = self.steps(*log, float(DEMO_ALPHAS[i]), DEMO_LR, DEMO_STEPS)
            self.runs[i] = expect_array(run, (DEMO_STEPS + 1, 1, 3), "conservative_steps")[:, 0, :]
        return self.runs[i]


def clamp_status(alpha: float, step: int, q) -> str:
    """The sentence the demo shows under the figure."""
    q = np.asarray(q, dtype=float)
    leader = int(np.argmax(q))
    target = LECTURE_GAMMA * q.max()
    where = "the in-data action a1" if leader == IN_DATA else f"the OOD action a{leader}"
    if step == 0:
        return (f"Ready (α = {alpha:.1f}). a1 is in the data (true value 5); a0, a2 were never logged. "
                f"Target γ·max Q = {target:.2f}.")
    if alpha == 0:
        return (f"α = 0 (the naive loss): nothing pushes a0 or a2 down; the max stays on a0 and "
                f"the target on {target:.2f} (honest: {HONEST_TARGET:.2f}).")
    return (f"α = {alpha:.1f}, after {step} steps: the max lands on {where}; "
            f"target γ·max Q = {target:.2f} (naive {NAIVE_TARGET:.2f}, honest {HONEST_TARGET:.2f}).")


class _DemoFigure:
    """The demo's figure, built once; a move redraws only what moves (blitting).

    Rendering the axes, ticks and legends (text layout) cost more than the 0.25 s budget
    on a loaded machine. So they are rendered once into a background; a move restores it,
    draws the few "animated" artists (bars, curves, target, step marker, title) onto it
    and encodes the pixels.
    """

    def __init__(self):
        self.fig = Figure(figsize=(9.0, 3.4), dpi=DEVICE_DPI)   # the dpi figure_png renders at
        low = DEMO_YLOW                                    # fixed axes: moves compare by eye
        self.bars_ax, self.path_ax = self.fig.add_subplot(1, 2, 1), self.fig.add_subplot(1, 2, 2)
        ax = self.bars_ax
        colours = [TEAL if i == IN_DATA else GREY for i in range(3)]
        self.bars = ax.bar(["a0 (OOD)", "a1 (data)", "a2 (OOD)"], LECTURE_Q, color=colours)
        self.values = [ax.text(i, 0.0, "", ha="center", va="bottom", fontsize=8) for i in range(3)]
        self.target = ax.axhline(NAIVE_TARGET, color=WARM, lw=2)
        self.target_text = ax.text(2.45, NAIVE_TARGET, "", ha="right", va="bottom", fontsize=8, color=WARM)
        ax.axhline(TRUE_VALUE, color=TEAL, ls=":", lw=1)
        ax.set(ylim=(low, 10.5), ylabel="Q(s', a)")
        ax = self.path_ax
        steps = np.arange(DEMO_STEPS + 1)[::DEMO_EVERY]
        self.lines = [ax.plot(steps, np.zeros(steps.size), style, color=colour, lw=2, label=label)[0]
                      for colour, style, label in ((GREY, "-", "Q(s', a0) OOD"), (TEAL, "-", "Q(s', a1) data"),
                                                   (GREY, "--", "Q(s', a2) OOD"))]
        self.lines.append(ax.plot(steps, np.zeros(steps.size), color=WARM, lw=1.5, label="target γ·max Q")[0])
        for value, colour, label, va in ((NAIVE_TARGET, WARM, "naive", "bottom"), (HONEST_TARGET, TEAL, "honest", "top")):
            ax.axhline(value, color=colour, ls=":", lw=1)
            ax.text(steps[-1], value, f"{label} {value:.2f}", ha="right", va=va, fontsize=7, color=colour)
        self.marker = ax.axvline(0, color="black", lw=0.8)
        ax.set(xlabel="gradient step", ylabel="Q(s', a)", ylim=(low, 12.5), xlim=(0, steps[-1]))
        ax.set_title("the three values over gradient steps", fontsize=9)
        ax.legend(fontsize=7, loc="upper center", ncol=2, frameon=False)
        self.title = self.bars_ax.text(0.5, 1.02, "", transform=self.bars_ax.transAxes, ha="center",
                                       va="bottom", fontsize=9)
        self.fig.subplots_adjust(left=0.07, right=0.98, bottom=0.15, top=0.9, wspace=0.25)
        self.dynamic = [*self.bars, *self.values, self.target, self.target_text, self.title,
                        *self.lines, self.marker]
        for artist in self.dynamic:
            artist.set_animated(True)                      # left out of the background
        self.canvas = FigureCanvasAgg(self.fig)
        self.canvas.draw()
        self.background = self.canvas.copy_from_bbox(self.fig.bbox)
        self.alpha_index = None

    def png(self, paths, i: int, step: int, alpha: float) -> bytes:
        if i != self.alpha_index:                          # the curves change with alpha only
            path = paths[i][::DEMO_EVERY]
            for a, line in enumerate(self.lines[:3]):
                line.set_ydata(path[:, a])
            self.lines[3].set_ydata(LECTURE_GAMMA * path.max(axis=1))
            self.alpha_index = i
        q = paths[i][step]
        for bar, text, v in zip(self.bars, self.values, q):
            bar.set_height(v)
            text.set_position((bar.get_x() + bar.get_width() / 2, max(v, 0.0)))
            text.set_text(f"{v:.2f}")
        target = LECTURE_GAMMA * q.max()
        self.target.set_ydata([target, target])
        self.target_text.set_position((2.45, target))
        self.target_text.set_text(f"target γ·max = {target:.2f}")
        self.title.set_text(f"α = {alpha:.1f}, after {step} gradient steps")
        self.marker.set_xdata([step, step])
        self.canvas.restore_region(self.background)
        for artist in self.dynamic:
            self.fig.draw_artist(artist)
        buffer = io.BytesIO()
        PIL.Image.fromarray(np.asarray(self.canvas.buffer_rgba())).save(buffer, format="png", compress_level=1)
        return buffer.getvalue()


def conservative_backup_demo(conservative_steps) -> StaticFallbackBox:
    """The lecture's "Conservative backup" at s', with the strength alpha on a slider.

    conservative_steps: the lab's TODO 3; the demo draws what it computes.
    A move redraws one state of an alpha's path (computed by ``steps`` when that alpha is
    first shown) on a figure built once; each PNG is kept, so a state seen before is a swap.
    """
    paths = DemoPaths(conservative_steps)
    figure = _DemoFigure()
    image = figure_image(figure.fig)
    status = widgets.Label()
    alpha = widgets.FloatSlider(value=1.0, min=0.0, max=3.0, step=0.1, readout_format=".1f",
                                description="α (conservatism)", style={"description_width": "initial"},
                                layout=widgets.Layout(width="360px"))
    steps = widgets.IntSlider(value=0, min=0, max=DEMO_STEPS, step=DEMO_STEP_SIZE, description="gradient steps",
                              style={"description_width": "initial"}, layout=widgets.Layout(width="420px"))
    backup = widgets.Button(description="Conservative backup", button_style="info",
                            tooltip=f"{DEMO_STEP_SIZE} more gradient steps on the CQL loss")
    reset = widgets.Button(description="Reset")
    state: dict = {}
    pngs: dict = {}

    def show(_=None):
        i = int(np.argmin(np.abs(DEMO_ALPHAS - alpha.value)))
        k = int(round(steps.value / DEMO_STEP_SIZE) * DEMO_STEP_SIZE)
        a = float(DEMO_ALPHAS[i])
        if i not in paths:
            status.value = f"α = {a:.1f}: running your conservative_steps ({DEMO_STEPS} steps) ..."
        q = paths[i][k]
        if (i, k) not in pngs:
            pngs[(i, k)] = figure.png(paths, i, k, a)
        image.value = pngs[(i, k)]
        state.clear()
        state.update(alpha=a, step=k, q=q.copy(), target=float(LECTURE_GAMMA * q.max()), leader=int(np.argmax(q)))
        status.value = clamp_status(a, k, q)

    def on_backup(_):
        steps.value = min(DEMO_STEPS, steps.value + DEMO_STEP_SIZE)   # observe() redraws

    def on_reset(_):
        if steps.value == 0:
            show()
        steps.value = 0

    alpha.observe(show, names="value")
    steps.observe(show, names="value")
    backup.on_click(on_backup)
    reset.on_click(on_reset)
    show()
    box = StaticFallbackBox([widgets.HBox([alpha, backup, reset]), steps, image, status],
                            snapshot=lambda: _demo_snapshot(paths))
    box.controls = {"alpha": alpha, "steps": steps, "backup": backup, "reset": reset}   # for tests
    box.status = status
    box.state = state
    return box


def _demo_snapshot(paths: DemoPaths) -> bytes:
    """Static story for kernel-less viewers: alpha = 0 (naive) and alpha = 1 after 1000 steps."""
    fig = Figure(figsize=(9.0, 3.2))
    for j, a in enumerate((0.0, 1.0)):
        i = int(np.argmin(np.abs(DEMO_ALPHAS - a)))
        plot_clamp(fig.add_subplot(1, 2, j + 1), paths[i],
                   title=f"α = {a:g}: " + ("the naive loss, nothing moves a0, a2" if a == 0
                                           else "the penalty clamps a0, a2 below a1"))
    fig.tight_layout()
    return figure_png(fig)


# --- A check helper for torch scalars (the ladder of labkit.checks) ---------------------

def expect_scalar_tensor(value, name: str, needs_grad: bool = True) -> float:
    """Assert ``value`` is a finite 0-dim float torch tensor (carrying a gradient); return it as a float."""
    if value is None:
        raise NotImplementedError(f"{name} is None: finish its TODO (assign it, or `return` the result)")
    import torch
    assert isinstance(value, torch.Tensor), (
        f"{name} should return a torch tensor (so autograd can differentiate it), got {type(value).__name__}")
    assert value.dim() == 0, (
        f"{name} should return a scalar (0-dim) tensor, got shape {tuple(value.shape)}: average over the batch")
    assert torch.is_floating_point(value), f"{name} should hold a float, got dtype {value.dtype}"
    assert bool(torch.isfinite(value.detach())), (
        f"{name} is {float(value.detach())}: exp of a large value overflows, use torch.logsumexp")
    if needs_grad:
        assert value.requires_grad, (
            f"{name} carries no gradient: build it from torch operations on q_values "
            "(no .item(), numpy or .detach() on the way)")
    return float(value.detach())
