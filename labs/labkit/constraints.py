"""Chapter 4's world: a small contextual bandit logged by a cautious controller.

Given code for the lab `ch04_policy_constraints`:

- ``make_problem``: S contexts (states) and A actions on an action axis. In each state
  the logger (the behaviour policy ``pi_beta``, known here) acted in a hump of actions
  and only glitched onto the others, a handful of times in ten thousand. The true value
  Q(s, a) (the expected reward) is better at the edge of the hump than at its centre,
  and collapses far from it;
- ``sample_log``: logged (state, action, noisy reward) triples, D4RL-style keys;
- ``fit_q``: the learned Q: each (s, a)'s sample mean, shrunk towards the approximator's
  optimistic extrapolation where the log has (almost) no data, so it is accurate where
  the log is dense and over-optimistic off-support;
- measures of a policy (true and promised return, out-of-support mass), the leash-table
  picture, and the lecture-style demo "an epsilon slider": the leashed policy against
  pi_beta and the Q estimate.

The policies come from the student's own functions (the demo is handed them); nothing
here is an answer to a TODO.
"""
from __future__ import annotations

import ipywidgets as widgets
import numpy as np
from matplotlib.figure import Figure

from labkit.demos import DEVICE_DPI, GREY, TEAL, WARM, StaticFallbackBox, figure_image
from labkit.term import term_rng

# --- The world ----------------------------------------------------------------------

N_STATES, N_ACTIONS = 6, 9
ACTIONS = np.linspace(-1.0, 1.0, N_ACTIONS)   # (A,) the action axis
LOGGER_RANGE = 0.55        # the logger acts within this distance of its hump's centre
GLITCH_MASS = 1e-3         # total probability of every action outside that range
SUPPORT_THRESHOLD = 0.01   # an action is in support where pi_beta(a|s) >= 1%
CLIFF = 3.0                # how fast the true value collapses beyond the logger's range
LOG_PER_STATE = 200        # logged interactions per state
NOISE_STD = 0.3            # std of the reward noise in the log
PRIOR_WEIGHT = 2.0         # the extrapolation counts as this many pseudo-observations
OPTIMISM, OPTIMISM_SLOPE = 0.5, 0.3   # how far above the data the approximator extrapolates


def make_problem(term=None) -> dict:
    """The chapter's contextual bandit; its numbers follow the term (``labkit.term``).

    Returns {"pi_beta": (S, A), "q_true": (S, A), "centres": (S,), "actions": (A,)}:
    pi_beta[s] a hump of actions within LOGGER_RANGE of centres[s] plus GLITCH_MASS
    spread over the other actions (every entry > 0, each row sums to 1); q_true[s, a]
    the expected reward of a at s.
    """
    rng = term_rng("ch04-problem", term)
    pi_beta, q_true = np.zeros((N_STATES, N_ACTIONS)), np.zeros((N_STATES, N_ACTIONS))
    centres = rng.uniform(-0.35, 0.35, N_STATES)
    for s, c in enumerate(centres):
        width = rng.uniform(0.22, 0.30)
        inside = np.abs(ACTIONS - c) <= LOGGER_RANGE
        hump = np.where(inside, np.exp(-0.5 * ((ACTIONS - c) / width) ** 2), 0.0)
        pi_beta[s] = (1 - GLITCH_MASS) * hump / hump.sum() + GLITCH_MASS * ~inside / (~inside).sum()
        # The best action sits at the edge of the hump: logged, but not often.
        best = c + rng.choice([-1.0, 1.0]) * rng.uniform(0.25, 0.45)
        height, base = rng.uniform(1.5, 2.0), rng.uniform(-0.2, 0.2)
        q_true[s] = (base + height * np.exp(-((ACTIONS - best) / 0.3) ** 2)
                     - CLIFF * np.maximum(0.0, np.abs(ACTIONS - c) - LOGGER_RANGE))
    return {"pi_beta": pi_beta, "q_true": q_true, "centres": centres, "actions": ACTIONS.copy()}


def sample_log(problem: dict, n_per_state: int = LOG_PER_STATE, seed: int | None = None, term=None) -> dict:
    """``n_per_state`` logged interactions in every state (an int, or one per state), actions
    drawn from pi_beta.

    Returns D4RL-style arrays: observations (N,) int states, actions (N,) int, rewards
    (N,) float = q_true + N(0, NOISE_STD^2) noise; N = S * n_per_state. ``seed=None``
    takes the term's log seed.
    """
    seed = int(term_rng("ch04-log", term).integers(2**31)) if seed is None else seed
    rng = np.random.default_rng(seed)
    pi_beta, q_true = problem["pi_beta"], problem["q_true"]
    ns = np.broadcast_to(np.asarray(n_per_state, dtype=int), (len(pi_beta),))   # one count per state
    states = np.repeat(np.arange(len(pi_beta)), ns)
    actions = np.concatenate([rng.choice(pi_beta.shape[1], n, p=row) for n, row in zip(ns, pi_beta)])
    rewards = q_true[states, actions] + NOISE_STD * rng.standard_normal(states.size)
    return {"observations": states, "actions": actions, "rewards": rewards}


def extrapolation(problem: dict, log: dict) -> np.ndarray:
    """What the approximator guesses with no data: above the best well-logged mean, and
    further above the further an action is from the logger's range. (S, A)."""
    S, A = problem["pi_beta"].shape
    counts = np.zeros((S, A))
    sums = np.zeros((S, A))
    np.add.at(counts, (log["observations"], log["actions"]), 1.0)
    np.add.at(sums, (log["observations"], log["actions"]), log["rewards"])
    means = np.where(counts >= 5, sums / np.maximum(counts, 1.0), -np.inf)
    top = means.max(axis=1, keepdims=True)                                  # (S, 1)
    distance = np.abs(problem["actions"][None, :] - problem["centres"][:, None])   # (S, A)
    return top + OPTIMISM + OPTIMISM_SLOPE * np.maximum(0.0, distance - 0.3)


def fit_q(problem: dict, log: dict, prior_weight: float = PRIOR_WEIGHT) -> tuple[np.ndarray, np.ndarray]:
    """The learned Q and the log's counts: ((S, A) Q estimate, (S, A) counts).

    Q_hat(s, a) = (sum of the rewards logged at (s, a) + prior_weight * extrapolation)
                  / (count(s, a) + prior_weight):
    the sample mean where the log is dense, the optimistic extrapolation where it is not.
    """
    S, A = problem["pi_beta"].shape
    counts, sums = np.zeros((S, A)), np.zeros((S, A))
    np.add.at(counts, (log["observations"], log["actions"]), 1.0)
    np.add.at(sums, (log["observations"], log["actions"]), log["rewards"])
    return (sums + prior_weight * extrapolation(problem, log)) / (counts + prior_weight), counts


# --- Rich and thin states: one leash for all? ------------------------------------------

MIXED_N_BROAD, MIXED_N_NARROW = 3000, 40   # logged interactions in a broad and in a narrow state
MIXED_KINDS = np.array([True, False, True, False, True, False])   # True: a broad state


def make_mixed_problem(term=None) -> dict:
    """A contextual bandit whose states are logged differently (numbers follow the term).

    Broad states (``MIXED_KINDS``): the logger spread its actions over the whole axis and
    acted MIXED_N_BROAD times; the best action is far from its favourite, rarely taken but
    logged dozens of times. Narrow states: the logger kept to a tight hump, acted only
    MIXED_N_NARROW times, and the value collapses beyond the hump. Returns the keys of
    ``make_problem`` plus "n" (S,) the logged interactions per state and "broad" (S,) bool.
    """
    rng = term_rng("ch04-mixed", term)
    S, A = MIXED_KINDS.size, N_ACTIONS
    pi_beta, q_true = np.zeros((S, A)), np.zeros((S, A))
    centres = rng.uniform(-0.3, 0.3, S)
    for s, (c, broad) in enumerate(zip(centres, MIXED_KINDS)):
        if broad:
            hump = np.exp(-0.5 * ((ACTIONS - c) / rng.uniform(0.5, 0.6)) ** 2)
            best = c + rng.choice([-1.0, 1.0]) * rng.uniform(0.8, 1.0)
            q_true[s] = rng.uniform(-0.2, 0.2) + rng.uniform(1.5, 2.0) * np.exp(-((ACTIONS - best) / 0.35) ** 2)
        else:
            hump = np.exp(-0.5 * ((ACTIONS - c) / rng.uniform(0.12, 0.16)) ** 2) + 1e-4
            best = c + rng.choice([-1.0, 1.0]) * rng.uniform(0.2, 0.3)
            q_true[s] = (rng.uniform(-0.2, 0.2) + rng.uniform(1.0, 1.5) * np.exp(-((ACTIONS - best) / 0.3) ** 2)
                         - CLIFF * np.maximum(0.0, np.abs(ACTIONS - c) - 0.3))
        pi_beta[s] = hump / hump.sum()
    n = np.where(MIXED_KINDS, MIXED_N_BROAD, MIXED_N_NARROW)
    return {"pi_beta": pi_beta, "q_true": q_true, "centres": centres, "actions": ACTIONS.copy(),
            "n": n, "broad": MIXED_KINDS.copy()}


def sample_mixed_log(problem: dict, term=None) -> dict:
    """The mixed problem's log: problem["n"][s] interactions in state s (``sample_log``)."""
    seed = int(term_rng("ch04-mixed-log", term).integers(2**31))
    return sample_log(problem, problem["n"], seed=seed)


# --- A multi-step problem: the leash in the value target -----------------------------------

MDP_STATES = 8
MOVES = np.array([-2, -1, 0, 1, 2])   # action a moves the robot MOVES[a] cells along the corridor
GOAL = MDP_STATES - 1                 # the dock: entering it ends the episode with reward 1
MDP_GAMMA = 0.9
N_NARROW = 3                          # corridor cells where the logger only waited or stepped on
HAZARD = -1.0                         # the true reward of what the logger never did in those cells
MDP_LOG_SIZE = 400
EXTRA_OPTIMISM, EXTRA_BONUS = 0.3, 0.5   # the approximator's guess for an unlogged pair
FQI_ITERS = 40


def make_mdp(term=None) -> dict:
    """A corridor of MDP_STATES cells; action a moves MOVES[a] cells (clipped at the ends).

    Returns {"next_state": (S, A) int, "reward": (S, A) float, "narrow": (S,) bool,
    "logged": (S, A) bool}: rewards in [0, 0.3], 1 for entering GOAL (terminal). In the
    N_NARROW narrow cells (drawn from the term) the logger only waited (move 0) or stepped
    on (+1), and everything else it could have done there is a hazard (reward HAZARD); in
    the broad cells it tried every action. "logged" marks the pairs the log holds.
    """
    rng = term_rng("ch04-mdp", term)
    S, A = MDP_STATES, MOVES.size
    next_state = np.clip(np.arange(S)[:, None] + MOVES[None, :], 0, GOAL)
    reward = rng.uniform(0.0, 0.3, (S, A))
    reward[next_state == GOAL] = 1.0
    narrow = np.zeros(S, bool)
    narrow[rng.choice(np.arange(1, GOAL), N_NARROW, replace=False)] = True
    logged = np.ones((S, A), bool)
    logged[narrow] = np.isin(MOVES, (0, 1))
    reward[narrow[:, None] & ~logged] = HAZARD
    logged[GOAL] = False                                   # no transition starts at the dock
    return {"next_state": next_state, "reward": reward, "narrow": narrow, "logged": logged}


def sample_mdp_log(mdp: dict, n: int = MDP_LOG_SIZE, term=None) -> dict:
    """``n`` logged transitions, D4RL-style: every logged pair at least once, the rest drawn
    uniformly among them. observations, actions, next_observations (N,) int; rewards (N,)
    float; terminals (N,) bool (True where the transition enters GOAL)."""
    rng = np.random.default_rng(int(term_rng("ch04-mdp-log", term).integers(2**31)))
    pairs = np.argwhere(mdp["logged"])
    k = np.concatenate([np.arange(len(pairs)), rng.integers(len(pairs), size=n - len(pairs))])
    s, a = pairs[k, 0], pairs[k, 1]
    s2 = mdp["next_state"][s, a]
    return {"observations": s, "actions": a, "rewards": mdp["reward"][s, a], "next_observations": s2,
            "terminals": s2 == GOAL}


def extrapolate(q_logged, logged) -> np.ndarray:
    """The approximator's Q table (S, A): the fitted values on logged pairs, and on the others
    its guess from the state's own logged values, optimistic: the best of them plus
    EXTRA_OPTIMISM of its size plus EXTRA_BONUS. GOAL (terminal, never bootstrapped) is 0."""
    q_logged, logged = np.asarray(q_logged, float), np.asarray(logged, bool)
    best = np.where(logged, q_logged, -np.inf).max(axis=1, keepdims=True)      # (S, 1)
    best[~logged.any(axis=1)] = 0.0
    q = np.where(logged, q_logged, best + EXTRA_OPTIMISM * np.abs(best) + EXTRA_BONUS)
    q[GOAL] = 0.0
    return q


def run_fqi(data: dict, target, allowed, gamma: float = MDP_GAMMA, n_iters: int = FQI_ITERS) -> np.ndarray:
    """Fitted Q-iteration on the log with the notebook's ``target(batch, q, allowed, gamma)``.

    Each iteration regresses every logged pair on its transitions' targets (their mean, the
    tabular least-squares fit) and lets the approximator fill in the rest (``extrapolate``).
    Returns the Q tables (n_iters + 1, S, A), the initial one first.
    """
    S, A = MDP_STATES, MOVES.size
    counts = np.zeros((S, A))
    np.add.at(counts, (data["observations"], data["actions"]), 1.0)
    logged = counts > 0
    q = extrapolate(np.zeros((S, A)), logged)
    history = [q]
    for _ in range(n_iters):
        y = np.asarray(target(data, q, allowed, gamma), dtype=float)
        sums = np.zeros((S, A))
        np.add.at(sums, (data["observations"], data["actions"]), y)
        q = extrapolate(np.where(logged, sums / np.maximum(counts, 1.0), 0.0), logged)
        history.append(q)
    return np.array(history)


def mdp_true_values(mdp: dict, policy, gamma: float = MDP_GAMMA) -> np.ndarray:
    """The true discounted return of the deterministic ``policy`` (S,) int from every cell
    (S,), solved exactly on the true corridor (GOAL is worth 0: the episode has ended)."""
    S = MDP_STATES
    policy = np.asarray(policy, int)
    P, r = np.zeros((S, S)), np.zeros(S)
    for s in range(S):
        if s == GOAL:
            continue
        s2 = mdp["next_state"][s, policy[s]]
        r[s] = mdp["reward"][s, policy[s]]
        if s2 != GOAL:
            P[s, s2] = 1.0
    return np.linalg.solve(np.eye(S) - gamma * P, r)


# --- Measuring a policy ---------------------------------------------------------------

def policy_return(pi, q) -> float:
    """Expected value of the policy pi (S, A) under the values q (S, A), states uniform."""
    return float(np.mean(np.sum(np.asarray(pi, float) * np.asarray(q, float), axis=-1)))


def ood_mass(pi, pi_beta, threshold: float = SUPPORT_THRESHOLD) -> float:
    """Probability pi puts on out-of-support actions (pi_beta < threshold), states uniform."""
    return float(np.mean(np.sum(np.where(np.asarray(pi_beta) < threshold, np.asarray(pi, float), 0.0), axis=-1)))


def greedy_policy(q) -> np.ndarray:
    """The unconstrained greedy policy: one-hot argmax_a q(s, a) per state. (S, A)."""
    q = np.asarray(q, dtype=float)
    return np.eye(q.shape[-1])[np.argmax(q, axis=-1)]


def regime(true_return: float, imitation: float, best: float, ood: float, is_best: bool) -> str:
    """The lecture's leash-table label for one row."""
    if is_best:
        return "just right: the sweet spot"
    if ood >= 0.1:
        return "too loose: OOD actions leak in"
    if true_return - imitation < 0.25 * (best - imitation):
        return "too tight: ~ imitation"
    return "improving within support" if ood < 0.03 else "starting to leak"


# --- Pictures -----------------------------------------------------------------------

def _symlog_x(ax, epsilons):
    ax.set_xscale("symlog", linthresh=0.01, linscale=0.5)
    ax.set_xlim(0, float(np.max(epsilons)) * 1.05)
    ax.set_xlabel(r"leash $\epsilon$ (KL budget, symlog scale)")


def plot_leash(ax, epsilons, true_returns, promised, ood, imitation, greedy_true=None, current=None):
    """The leash curve: true and promised return against epsilon, OOD mass on a twin axis.

    With ``current``, a vertical line marks that epsilon; it is returned (else None)."""
    eps = np.asarray(epsilons, float)
    ax.plot(eps, promised, "o-", color=WARM, ms=4, label="promised (Q estimate)")
    ax.plot(eps, true_returns, "o-", color="black", ms=4, label="true return")
    ax.axhline(imitation, color=TEAL, ls="--", lw=1, label=r"imitation ($\pi_\beta$)")
    if greedy_true is not None:
        ax.axhline(greedy_true, color=GREY, ls=":", lw=1, label="greedy on the Q estimate")
    i = int(np.argmax(true_returns))
    ax.plot(eps[i], true_returns[i], "*", color=TEAL, ms=14, mec="black", label="sweet spot")
    marker = ax.axvline(current, color=GREY, lw=1) if current is not None else None
    _symlog_x(ax, eps)
    ax.set_ylabel("return (mean over states)")
    ax2 = ax.twinx()
    ax2.fill_between(eps, ood, color=GREY, alpha=0.2, lw=0)
    ax2.set_ylim(0, 1.05)
    ax2.set_ylabel("OOD mass (grey)", color=GREY)
    ax.set_zorder(ax2.get_zorder() + 1)
    ax.patch.set_visible(False)
    ax.legend(fontsize=7, loc="lower left")
    return marker


def draw_state(ax, problem: dict, q_hat, pi, state: int, title: str = "", legend: bool = True) -> None:
    """One state: pi_beta (teal) and the policy pi (warm) as bars, Q estimate and truth as lines."""
    a = np.arange(problem["pi_beta"].shape[1])
    pb, p = problem["pi_beta"][state], np.asarray(pi, float)
    ood = pb < SUPPORT_THRESHOLD
    for k in a[ood]:
        ax.axvspan(k - 0.5, k + 0.5, color=GREY, alpha=0.12, lw=0)
    ax.bar(a - 0.2, pb, width=0.4, color=TEAL, alpha=0.8, label=r"$\pi_\beta(a|s)$")
    ax.bar(a + 0.2, p, width=0.4, color=WARM, alpha=0.9, label=r"$\pi(a|s)$")
    values = ax.twinx()
    values.plot(a, q_hat[state], "o-", color=WARM, lw=1.2, ms=4, label=r"$\hat Q(s,a)$ (learned)")
    values.plot(a, problem["q_true"][state], "x--", color="black", lw=1, ms=5, label=r"true $Q(s,a)$")
    _state_axes(ax, values, problem, q_hat, legend)
    if title:
        ax.set_title(title, fontsize=9)


def _state_axes(ax, values, problem, q_hat, legend: bool) -> None:
    """Limits, ticks and legend of a state panel: the top band is kept free for the legend."""
    ax.set_ylim(0, 1.45)
    ax.set_yticks([0, 0.25, 0.5, 0.75, 1.0])
    ax.set_xticks(np.arange(len(problem["actions"])), [f"{x:g}" for x in problem["actions"]], fontsize=7)
    ax.set_xlim(-0.5, len(problem["actions"]) - 0.5)
    ax.set_xlabel("action (grey: out of support)", fontsize=8)
    ax.set_ylabel("probability", fontsize=8)
    low = min(float(np.min(q_hat)), float(np.min(problem["q_true"])))
    high = max(float(np.max(q_hat)), float(np.max(problem["q_true"])))
    values.set_ylim(low - 0.1 * (high - low), high + 0.45 * (high - low))
    values.set_ylabel("value", fontsize=8)
    if legend:
        h1, l1 = ax.get_legend_handles_labels()
        h2, l2 = values.get_legend_handles_labels()
        ax.legend(h1 + h2, l1 + l2, fontsize=7, loc="upper center", ncol=2, framealpha=0.9)


# --- The demo: an epsilon slider ---------------------------------------------------------

DEMO_EPSILONS = tuple([0.0] + [float(f"{e:.3g}") for e in np.geomspace(0.01, 10.0, 31)])


def leash_table(problem: dict, q_hat, policies: dict, kl_divergence) -> dict:
    """Measures of each leashed policy: {eps: {"true", "promised", "ood", "kl"}}; kl is
    the mean over states of ``kl_divergence(pi, pi_beta)`` (the notebook's own)."""
    pb = problem["pi_beta"]
    out = {}
    for eps, pi in policies.items():
        pi = np.asarray(pi, float)
        out[eps] = {"true": policy_return(pi, problem["q_true"]), "promised": policy_return(pi, q_hat),
                    "ood": ood_mass(pi, pb), "kl": float(np.mean(kl_divergence(pi, pb)))}
    return out


class _LeashView:
    """The demo's figure, built once and rendered by blitting: the static parts (axes, ticks,
    legends, the leash curve) are drawn once; a move redraws only the bars, the two Q lines,
    the marker and the title on top of that background, then encodes the PNG."""

    def __init__(self, problem, q_hat, eps, curve, imitation):
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        self.problem, self.q_hat = problem, q_hat
        self.fig = Figure(figsize=(10.0, 3.6), dpi=DEVICE_DPI)
        self.canvas = FigureCanvasAgg(self.fig)
        self.image = figure_image(self.fig)
        left, right = self.fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.1, 1.0]})
        a = np.arange(problem["pi_beta"].shape[1])
        self.shade = [left.axvspan(k - 0.5, k + 0.5, color=GREY, alpha=0.12, lw=0) for k in a]
        self.beta_bars = list(left.bar(a - 0.2, problem["pi_beta"][0], width=0.4, color=TEAL, alpha=0.8,
                                       label=r"$\pi_\beta(a|s)$"))
        self.pi_bars = list(left.bar(a + 0.2, problem["pi_beta"][0], width=0.4, color=WARM, alpha=0.9,
                                     label=r"$\pi(a|s)$"))
        values = left.twinx()
        (self.q_line,) = values.plot(a, q_hat[0], "o-", color=WARM, lw=1.2, ms=4, label=r"$\hat Q(s,a)$ (learned)")
        (self.true_line,) = values.plot(a, problem["q_true"][0], "x--", color="black", lw=1, ms=5,
                                        label=r"true $Q(s,a)$")
        _state_axes(left, values, problem, q_hat, legend=True)
        self.title = left.set_title(" ", fontsize=9)
        self.marker = plot_leash(right, eps, curve["true"], curve["promised"], curve["ood"], imitation,
                                 current=eps[0])
        right.set_title("all states: the leash curve", fontsize=9)
        self.fig.subplots_adjust(left=0.06, right=0.94, bottom=0.16, top=0.9, wspace=0.42)
        self.dynamic = [*self.shade, *self.beta_bars, *self.pi_bars, self.q_line, self.true_line,
                        self.marker, self.title]
        for artist in self.dynamic:
            artist.set_animated(True)
        self.canvas.draw()                                   # everything static, once
        self.background = self.canvas.copy_from_bbox(self.fig.bbox)

    def frame(self, e: float, s: int, pi, title: str = "") -> np.ndarray:
        """The figure for epsilon ``e`` and state ``s`` as an (H, W, 4) uint8 RGBA array."""
        pb = self.problem["pi_beta"][s]
        for k, patch in enumerate(self.shade):
            patch.set_visible(bool(pb[k] < SUPPORT_THRESHOLD))
        for bar, h in zip(self.beta_bars, pb):
            bar.set_height(h)
        for bar, h in zip(self.pi_bars, pi):
            bar.set_height(h)
        self.q_line.set_ydata(self.q_hat[s])
        self.true_line.set_ydata(self.problem["q_true"][s])
        self.marker.set_xdata([e, e])
        self.title.set_text(title or f"state {s}: the leashed policy at ε = {e:g}")
        self.canvas.restore_region(self.background)
        for artist in self.dynamic:
            if artist.get_visible():
                self.fig.draw_artist(artist)
        return np.asarray(self.canvas.buffer_rgba()).copy()

    def render(self, e: float, s: int, pi, title: str = "") -> bytes:
        return _png(self.frame(e, s, pi, title))


def _png(rgba: np.ndarray) -> bytes:
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rgba).save(buf, format="png", compress_level=3)
    return buf.getvalue()


def leash_demo(problem: dict, q_hat, leash_policy, kl_divergence,
               epsilons=DEMO_EPSILONS) -> StaticFallbackBox:
    """An epsilon slider redrawing the leashed policy against pi_beta and the Q estimate.

    ``leash_policy(pi_beta, q, epsilon) -> (S, A)`` and ``kl_divergence(p, q)`` are the
    notebook's own (built on the student's functions); every slider position is computed
    once, up front, so a move is a redraw (or a cached picture).
    """
    pb = problem["pi_beta"]
    policies = {float(e): np.asarray(leash_policy(pb, q_hat, float(e)), float) for e in epsilons}
    table = leash_table(problem, q_hat, policies, kl_divergence)
    eps = np.array(sorted(policies))
    curve = {k: np.array([table[e][k] for e in eps]) for k in ("true", "promised", "ood")}
    imitation = policy_return(pb, problem["q_true"])
    best = float(curve["true"].max())
    status = widgets.Label()
    slider = widgets.SelectionSlider(options=[(f"{e:g}", float(e)) for e in eps], value=float(eps[0]),
                                     description="leash ε", continuous_update=True,
                                     layout=widgets.Layout(width="520px"))
    chooser = widgets.Dropdown(options=[(f"state {s}", s) for s in range(pb.shape[0])], value=0,
                               description="show", layout=widgets.Layout(width="180px"))
    view = _LeashView(problem, q_hat, eps, curve, imitation)
    state: dict = {}
    pngs: dict = {}

    def show(*_):
        e, s = float(slider.value), int(chooser.value)
        if (e, s) not in pngs:
            pngs[(e, s)] = view.render(e, s, policies[e][s])
        view.image.value = pngs[(e, s)]
        row = table[e]
        label = regime(row["true"], imitation, best, row["ood"], row["true"] == best)
        state.clear()
        state.update({"epsilon": e, "state": s, "policy": policies[e][s].copy(), "regime": label, **row})
        status.value = (f"ε = {e:g}: KL {row['kl']:.2f}, OOD mass {row['ood']:.1%}, true return "
                        f"{row['true']:.2f} (imitation {imitation:.2f}), the Q estimate promises "
                        f"{row['promised']:.2f}: {label}.")

    slider.observe(show, names="value")
    chooser.observe(show, names="value")
    show()
    box = StaticFallbackBox([widgets.HBox([slider, chooser]), view.image, status],
                            snapshot=lambda: _leash_snapshot(view, policies, eps, curve))
    box.controls = {"epsilon": slider, "state": chooser}   # for tests
    box.status = status
    box.state = state
    return box


def _leash_snapshot(view: _LeashView, policies: dict, eps, curve) -> bytes:
    """Static story for kernel-less viewers: state 0 with the leash too tight, at the sweet
    spot and too loose, each with its place on the leash curve (three demo frames, stacked)."""
    i = int(np.argmax(curve["true"]))
    picks = [(eps[0], "too tight"), (eps[i], "the sweet spot"), (eps[-1], "too loose")]
    frames = [view.frame(float(e), 0, policies[float(e)][0], f"state 0, ε = {e:g}: {name}") for e, name in picks]
    return _png(np.concatenate(frames, axis=0))


# --- A check helper: a policy table (the ladder of labkit.checks) -------------------------

def expect_policy(value, shape, name: str) -> np.ndarray:
    """Assert ``value`` is a finite float ndarray of ``shape`` with nonnegative entries and
    rows summing to 1; return it (None: not implemented)."""
    if value is None:
        raise NotImplementedError(f"{name} is None: finish its TODO (assign it, or `return` the result)")
    assert isinstance(value, np.ndarray), f"{name} should return a numpy array, got {type(value).__name__}"
    assert value.shape == tuple(shape), f"{name} should have shape {tuple(shape)}, got {value.shape}"
    assert np.issubdtype(value.dtype, np.floating), f"{name} should hold floats, got dtype {value.dtype}"
    assert np.all(np.isfinite(value)), (
        f"{name} holds inf or nan: exp of a large Q / lambda overflows; subtract each row's max "
        "(of the log-weights) before exponentiating")
    assert np.all(value >= 0), f"{name} has negative probabilities"
    sums = value.sum(axis=-1)
    assert np.allclose(sums, 1.0, atol=1e-9), (
        f"each row of {name} should sum to 1 (a distribution over actions per state), got sums "
        f"{np.round(sums, 4).ravel().tolist()[:6]}: normalise over the action axis (the last one)")
    return value


def expect_divergence(value, shape, name: str) -> np.ndarray:
    """Assert ``value`` is a real array (or number) of ``shape`` with no nan and nothing below
    0; +inf is allowed (a divergence may be infinite). Returns it as a float ndarray."""
    if value is None:
        raise NotImplementedError(f"{name} is None: finish its TODO (assign it, or `return` the result)")
    assert isinstance(value, (float, int, np.floating, np.integer, np.ndarray)) and not isinstance(value, bool), (
        f"{name} should return a number or a numpy array, got {type(value).__name__}")
    out = np.asarray(value, dtype=float)
    assert out.shape == tuple(shape), (
        f"{name} should have shape {tuple(shape)} (one divergence per row: sum over the last axis), "
        f"got {out.shape}")
    assert not np.isnan(out).any(), (
        f"{name} holds nan: 0 * log 0 gave nan. An action p never uses contributes 0 "
        "(the rule 0 log 0 = 0): leave those terms out of the sum")
    assert np.all(out >= -1e-12), f"{name} is negative ({out.min():.3g}): a KL divergence is >= 0"
    return out


def expect_lambda(value, name: str) -> float:
    """Assert ``value`` is a positive real number (np.inf allowed); return it as a float."""
    if value is None:
        raise NotImplementedError(f"{name} is None: finish its TODO (assign it, or `return` the result)")
    assert isinstance(value, (float, int, np.floating, np.integer)) and not isinstance(value, bool), (
        f"{name} should return a number (a float lambda), got {type(value).__name__}")
    value = float(value)
    assert not np.isnan(value) and value > 0, f"{name} returned {value}: lambda should be > 0 (or np.inf)"
    return value
