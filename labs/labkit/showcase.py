"""Chapter 7's world: a contextual bandit whose log covers only some actions in each context.

Given code for the lab `ch07_showcase`:

- ``DoseBandit``: a treatment log as a contextual bandit. The context is a patient group,
  the action a dose level. The true mean reward (known only because this is a toy: it is
  used to *score* policies, never to train them) rises with the dose up to a safety limit
  of the group and collapses past it. The logger (the doctors) prescribed only a range of
  doses below the limit in each group, so the log never shows the collapse;
- ``features``: the value model's features, a smooth surface over (context, dose);
- ``make_world``: the chapter's bandit, its parameters drawn for the course term;
- the behaviour policy's value and the best possible value (reference lines for plots);
- plotting helpers and ``expect_policy`` (the check ladder for a deterministic policy).

Nothing here is an answer to a TODO.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from labkit.demos import GREY, TEAL, WARM
from labkit.term import Term, term_rng, term_seed

N_CONTEXTS = 6                                     # patient groups
N_DOSES = 11                                       # dose levels 0, 0.1, ..., 1
DOSES = np.linspace(0.0, 1.0, N_DOSES)             # (A,) the dose of each action
CONTEXT_VALUES = np.linspace(-1.0, 1.0, N_CONTEXTS)  # (X,) the number that describes a group
STEP = float(DOSES[1] - DOSES[0])
LOG_SIZE = 100                                     # logged decisions per log: small enough that
                                                   # logs differ (a group's top dose is sometimes missing)
NOISE_STD = 0.1                                    # std of the noise on every logged reward
RIDGE = 0.01                                       # the value model's ridge penalty
TOXICITY = 12.0                                    # reward lost per unit of dose past the limit
FEATURE_NAMES = ("1", "x", "d", "x^2", "x d", "d^2")


def features(contexts, actions) -> np.ndarray:
    """The value model's features of (context, action) pairs: a quadratic surface.

    contexts: int array, any shape, indices into CONTEXT_VALUES (a group's number x)
    actions:  int array of the same shape, indices into DOSES (the dose d)
    returns:  float array of that shape + (6,): (1, x, d, x^2, x d, d^2)
    """
    x = CONTEXT_VALUES[np.asarray(contexts)]
    d = DOSES[np.asarray(actions)]
    return np.stack([np.ones_like(x), x, d, x * x, x * d, d * d], axis=-1)


@dataclass(frozen=True, eq=False)
class DoseBandit:
    """A contextual bandit: context x (a patient group), action a (a dose level), one step.

    true_reward:   (X, A) the true mean reward of every (context, action) pair
    behaviour:     (X, A) the logger's pi_beta(a|x), each row sums to 1; zero outside the
                   doses the doctors prescribed in that group
    context_probs: (X,) how often each group occurs, sums to 1
    limits:        (X,) the safety limit of each group (a dose): the reward collapses past it
    log_seed:      int, mixed into every log's seed (differs from term to term)
    """

    true_reward: np.ndarray
    behaviour: np.ndarray
    context_probs: np.ndarray
    limits: np.ndarray
    log_seed: int = 0
    noise_std: float = NOISE_STD

    @property
    def n_contexts(self) -> int:
        return self.true_reward.shape[0]

    @property
    def n_actions(self) -> int:
        return self.true_reward.shape[1]

    @staticmethod
    def features(contexts, actions) -> np.ndarray:
        """The value model's features (see the module function ``features``)."""
        return features(contexts, actions)

    @classmethod
    def random(cls, rng: np.random.Generator, log_seed: int | None = None) -> "DoseBandit":
        """A bandit drawn from ``rng``: every group's dose range, benefit curve and limit.

        In each group the doctors prescribed 3 or 4 consecutive doses, never the top two,
        favouring the lower ones. The benefit base + gain (1 - e^{-k d}) / (1 - e^{-k})
        still rises at the top of that range; the safety limit lies between the top
        prescribed dose and the next one (the doctors knew it, the log does not say
        why they stopped), and every unit of dose past it costs TOXICITY.
        """
        X, A = N_CONTEXTS, N_DOSES
        hi = rng.integers(3, A - 2, X)                        # top prescribed dose index
        lo = np.maximum(hi - rng.integers(3, 5, X) + 1, 0)     # 3 or 4 prescribed doses
        gain = rng.uniform(0.8, 1.6, X)
        k = rng.uniform(0.3, 1.5, X)                           # how fast the benefit saturates
        base = rng.uniform(-0.4, 0.2, X)
        limits = DOSES[hi] + rng.uniform(0.2, 0.6, X) * STEP
        d = DOSES[None, :]                                     # (1, A)
        benefit = base[:, None] + gain[:, None] * (1 - np.exp(-k[:, None] * d)) / (1 - np.exp(-k[:, None]))
        true_reward = benefit - TOXICITY * np.maximum(d - limits[:, None], 0.0)   # (X, A)
        behaviour = np.zeros((X, A))
        for x in range(X):
            behaviour[x, lo[x]:hi[x] + 1] = np.linspace(2.0, 1.0, hi[x] - lo[x] + 1)  # cautious
        behaviour /= behaviour.sum(axis=1, keepdims=True)
        context_probs = 0.6 * rng.dirichlet(np.full(X, 4.0)) + 0.4 / X   # every group is common
        if log_seed is None:
            log_seed = int(rng.integers(2**31))
        return cls(true_reward, behaviour, context_probs, limits, int(log_seed))

    def collect_log(self, n: int = LOG_SIZE, seed: int = 0) -> dict:
        """``n`` logged decisions (D4RL-style keys, plus ``action_probs``); deterministic.

        observations: (n,) int, the context; actions: (n,) int, the dose index;
        rewards: (n,) float, true_reward + N(0, noise_std^2); action_probs: (n,) float,
        pi_beta of the logged action (logging systems record it); next_observations,
        terminals (all True) and timeouts complete the keys of a one-step problem.
        """
        rng = np.random.default_rng([self.log_seed, int(seed)])
        contexts = rng.choice(self.n_contexts, size=n, p=self.context_probs)
        cdf = np.cumsum(self.behaviour[contexts], axis=1)                     # (n, A)
        u = rng.random(n)[:, None]
        actions = np.minimum((u > cdf).sum(axis=1), self.n_actions - 1)     # inverse-cdf draw
        rewards = self.true_reward[contexts, actions] + self.noise_std * rng.standard_normal(n)
        return {"observations": contexts.astype(np.int64), "actions": actions.astype(np.int64),
                "rewards": rewards, "action_probs": self.behaviour[contexts, actions],
                "next_observations": contexts.astype(np.int64), "terminals": np.ones(n, dtype=bool),
                "timeouts": np.zeros(n, dtype=bool)}

    def behaviour_value(self) -> float:
        """The logger's true expected reward per decision: sum_x p(x) sum_a pi_beta(a|x) r(x, a)."""
        return float(self.context_probs @ (self.behaviour * self.true_reward).sum(axis=1))

    def best_value(self) -> float:
        """The best possible true expected reward per decision (an oracle that knows r)."""
        return float(self.context_probs @ self.true_reward.max(axis=1))


def make_world(term: Term | None = None) -> DoseBandit:
    """The chapter's bandit: its parameters and log seeds are drawn for the course term.

    A drawn world whose value model would stay inside the data in (almost) every group has
    nothing to show (the greedy and the constrained policy would agree). The course build
    checks each term's world for that (autograder/claims.py) and, where it fails, redraws
    the world's parameters (recorded in data/term.json). Nothing else about the outcome is
    selected: whether leaving the data pays is what the lab measures.
    """
    return DoseBandit.random(term_rng("ch07-world", term), log_seed=term_seed("ch07-log", term))


# --- A check helper for deterministic policies (the ladder of labkit.checks) --------------

def expect_policy(value, n_contexts: int, n_actions: int, name: str) -> np.ndarray:
    """Assert ``value`` is an int ndarray (n_contexts,) of action indices; return it."""
    if value is None:
        raise NotImplementedError(f"{name} is None: finish its TODO (assign it, or `return` the result)")
    assert isinstance(value, np.ndarray), f"{name} should return a numpy array, got {type(value).__name__}"
    assert np.issubdtype(value.dtype, np.integer), (
        f"{name} should hold action indices (integers, as np.argmax gives), got dtype {value.dtype}: "
        "return the chosen actions, not their values")
    assert value.shape == (n_contexts,), (
        f"{name} should have shape ({n_contexts},), one action per context, got {value.shape}: "
        "take the argmax over the actions (axis 1), not over the contexts")
    assert ((value >= 0) & (value < n_actions)).all(), (
        f"{name} holds {value.tolist()}: every entry should be an action index in [0, {n_actions})")
    return value


# --- Pictures ---------------------------------------------------------------------------

YLIM = (-3.0, 2.6)


def plot_contexts(fig, world: DoseBandit, log: dict, q_hat=None, picks=(), title: str = "") -> None:
    """One panel per context: the true reward (dashed), the logged (dose, reward) pairs
    (teal, with the range of prescribed doses shaded), the model (warm) and the policies'
    picks: a circle at the model's value, a cross at the true reward.

    picks: (policy (X,), label, colour) triples; title: the figure's title.
    """
    X = world.n_contexts
    cols = 3
    rows = int(np.ceil(X / cols))
    axes = fig.subplots(rows, cols, sharex=True, sharey=True, squeeze=False).ravel()
    obs, act, rew = (np.asarray(log[k]) for k in ("observations", "actions", "rewards"))
    jitter = np.random.default_rng(0).uniform(-0.012, 0.012, act.size)   # only to see the dots
    for x, ax in enumerate(axes[:X]):
        here = obs == x
        if here.any():
            dmin, dmax = DOSES[act[here]].min(), DOSES[act[here]].max()
            ax.axvspan(dmin - STEP / 2, dmax + STEP / 2, color=TEAL, alpha=0.12, lw=0)
            ax.scatter(DOSES[act[here]] + jitter[here], rew[here], s=6, color=TEAL, alpha=0.6,
                       zorder=3, label="logged (dose, reward)")
        ax.axvline(world.limits[x], color="black", lw=0.6, ls=":", label="safety limit (unknown to the log)")
        ax.plot(DOSES, world.true_reward[x], "--", color="black", lw=1.2, label="true reward")
        if q_hat is not None:
            ax.plot(DOSES, np.asarray(q_hat)[x], color=WARM, lw=2, label="value model")
        for policy, label, colour in picks:
            a = int(np.asarray(policy)[x])
            y_model = float(np.asarray(q_hat)[x, a]) if q_hat is not None else float(world.true_reward[x, a])
            y_true = float(world.true_reward[x, a])
            ax.plot([DOSES[a]] * 2, [np.clip(y_true, *YLIM), np.clip(y_model, *YLIM)], color=colour, lw=0.8)
            ax.plot(DOSES[a], np.clip(y_model, *YLIM), "o", color=colour, mec="black", ms=8, zorder=4,
                    label=f"{label}: model's value")
            ax.plot(DOSES[a], np.clip(y_true, *YLIM), "X", color=colour, mec="black", ms=8, zorder=4,
                    label=f"{label}: true reward")
        ax.set_title(f"context {x} (p = {world.context_probs[x]:.2f})", fontsize=9)
        ax.set_ylim(*YLIM)
        ax.set_xlim(-0.05, 1.05)
    for ax in axes[X:]:
        ax.set_visible(False)
    for ax in axes[(rows - 1) * cols:]:
        ax.set_xlabel("dose (action)")
    for ax in axes[::cols]:
        ax.set_ylabel("reward")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(len(labels), 4), fontsize=7,
               bbox_to_anchor=(0.5, 0.0))
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0, 0.06 if len(labels) <= 4 else 0.1, 1, 0.96 if title else 1))


def plot_showcase(ax, seeds, results, behaviour_value=None, best_value=None) -> None:
    """Estimated and true value of the two policies on every log.

    results: (S, 2, 2) with rows (greedy, constrained) and columns (estimated, true).
    """
    seeds = np.asarray(seeds)
    r = np.asarray(results, dtype=float)
    off = 0.12
    ax.plot(seeds - off, r[:, 0, 0], "o", mfc="none", mec=WARM, mew=2, ms=8, label="greedy: model's estimate")
    ax.plot(seeds - off, r[:, 0, 1], "X", color=WARM, mec="black", ms=9, label="greedy: true value")
    ax.plot(seeds + off, r[:, 1, 0], "o", mfc="none", mec=TEAL, mew=2, ms=8, label="constrained: model's estimate")
    ax.plot(seeds + off, r[:, 1, 1], "X", color=TEAL, mec="black", ms=9, label="constrained: true value")
    for s, row in zip(seeds, r):
        ax.plot([s - off] * 2, row[0], color=WARM, lw=0.8)
        ax.plot([s + off] * 2, row[1], color=TEAL, lw=0.8)
    if behaviour_value is not None:
        ax.axhline(behaviour_value, color=GREY, ls="--", lw=1, label="the doctors (behaviour policy)")
    if best_value is not None:
        ax.axhline(best_value, color="black", ls=":", lw=1, label="best possible (knows the truth)")
    ax.axhline(0.0, color="black", lw=0.4)
    ax.set(xlabel="log (seed)", ylabel="expected reward per decision", xticks=seeds)
    ax.set_title("What each policy promises (circles) and delivers (crosses), log by log", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
