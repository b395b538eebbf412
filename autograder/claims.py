"""What each lab claims, as checks a term's world must pass (instructor-side; never shipped).

A lab's text and demos make measurable statements ("the greedy action lies outside the
data", "the conservative pick earns more"). Those hold on the lecture term's data by
construction; a new term draws new data, and a statement can quietly break. Each claim
here names the term parameters (salts, see ``labkit.term``) its world is drawn from and
checks the statement on a term in milliseconds, with reference code of its own (the
labs' TODO answers are not in labkit, so nothing here may move there).

``choose_redraws(term)`` redraws a parameter ("salt/1", "salt/2", ... deterministically
from the term name) until every claim that depends on it holds; ``build --term`` records
the result in data/term.json. ``sweep(n)`` is `python -m autograder terms check --n N`.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Callable

import numpy as np

MAX_REDRAWS = 50


@dataclass(frozen=True)
class Claim:
    lab: str                        # the lab whose text or demo says it
    text: str                       # the statement, as a student reads it
    salts: tuple[str, ...]          # the term parameters its world is drawn from
    holds: Callable[[object], bool]  # term -> True if the statement is true in that term


# --- Chapter 0: the runaway bandit -------------------------------------------------------
# The world exactly as the lab's given cells draw it (cell "the_log": LOG_SEED, n = 50; the
# value model: a cubic with ridge 1e-4; "in the data": a logged action within 0.025).
CH00_DEGREE, CH00_RIDGE, CH00_TOL, CH00_LOG = 3, 1e-4, 0.025, 50


def _ch00_seed(term) -> int:
    from labkit.term import term_int
    return term_int("ch00-log", 0, 0, 10_000, term)


def _ch00_policies(env, log) -> tuple[int, int, np.ndarray]:
    """(naive greedy index, in-support greedy index, model values (A,)) for one log."""
    a = env.actions[log["actions"]]
    P = np.vander(a, CH00_DEGREE + 1, increasing=True)
    w = np.linalg.solve(P.T @ P + CH00_RIDGE * np.eye(CH00_DEGREE + 1), P.T @ log["rewards"])
    q = np.vander(env.actions, CH00_DEGREE + 1, increasing=True) @ w
    ok = np.abs(env.actions[:, None] - a[None, :]).min(axis=1) <= CH00_TOL
    return int(np.argmax(q)), int(np.flatnonzero(ok)[np.argmax(q[ok])]), q


def _ch00_inside(env, log, i) -> bool:
    a = env.actions[log["actions"]]
    return bool(a.min() <= env.actions[i] <= a.max())


def _ch00_lab_log(seed: int):
    from labkit.bandit import RunawayBandit, collect_log
    env = RunawayBandit()
    return env, collect_log(n=CH00_LOG, seed=seed, env=env)


def ch00_naive_leaves(term) -> bool:
    return _ch00_naive_leaves(_ch00_seed(term))


@lru_cache(maxsize=4096)
def _ch00_naive_leaves(seed: int) -> bool:
    env, log = _ch00_lab_log(seed)
    naive, _, q = _ch00_policies(env, log)
    return bool(not _ch00_inside(env, log, naive) and q[naive] > 4 * env.true_reward.max())


def ch00_conservative_wins(term) -> bool:
    return _ch00_conservative_wins(_ch00_seed(term))


@lru_cache(maxsize=4096)
def _ch00_conservative_wins(seed: int) -> bool:
    env, log = _ch00_lab_log(seed)
    naive, cons, _ = _ch00_policies(env, log)
    return bool(env.true_reward[cons] > env.true_reward[naive] + 0.5)


def ch00_twenty_logs(term) -> bool:
    return _ch00_twenty_logs(_ch00_seed(term))


@lru_cache(maxsize=4096)
def _ch00_twenty_logs(seed: int) -> bool:
    """The visible check of q5_showdown: naive leaves the data on >= 18 of the 20 logs
    LOG_SEED ... LOG_SEED + 19, and the conservative policy earns more on every one."""
    from labkit.bandit import RunawayBandit, collect_log
    env, left, wins = RunawayBandit(), 0, True
    for s in range(seed, seed + 20):
        log = collect_log(n=CH00_LOG, seed=s, env=env)
        naive, cons, _ = _ch00_policies(env, log)
        left += not _ch00_inside(env, log, naive)
        wins &= bool(env.true_reward[cons] > env.true_reward[naive])
    return left >= 18 and wins


def ch00_more_data(term) -> bool:
    return _ch00_more_data(_ch00_seed(term))


@lru_cache(maxsize=4096)
def _ch00_more_data(seed: int) -> bool:
    """Cell "more_data": on 50 ... 50,000 episodes the naive action stays off the data."""
    from labkit.bandit import LOGGED_HALF_WIDTH, RunawayBandit, collect_log
    env = RunawayBandit()
    for k, n in enumerate([50, 500, 5_000, 50_000]):
        naive, _, q = _ch00_policies(env, collect_log(n=n, seed=seed + 100 + k, env=env))
        if abs(env.actions[naive]) <= LOGGED_HALF_WIDTH or env.true_reward[naive] >= 0:
            return False
    return True


def ridge_fit(actions, rewards, degree: int, ridge: float) -> np.ndarray:
    """Chapter 0's TODO 1 (fit_value_model) for the demo's claims: ridge regression on the
    features a**0 .. a**degree. Here, not in labkit: nothing shipped answers a TODO."""
    phi = np.vander(np.asarray(actions, dtype=float), degree + 1, increasing=True)
    return np.linalg.solve(phi.T @ phi + ridge * np.eye(degree + 1), phi.T @ np.asarray(rewards, dtype=float))


def ch00_demo(term) -> bool:
    return _ch00_demo(_ch00_seed(term))


@lru_cache(maxsize=4096)
def _ch00_demo(seed: int) -> bool:
    """The demo's end states: fully trained, the naive pick is off the data and its marker
    on the axes; the conservative pick is inside the data."""
    from labkit.bandit import demo_models, demo_ylim
    env, log = _ch00_lab_log(seed)
    models = demo_models(env, log, fit=ridge_fit)
    naive, cons = (int(np.argmax(models[k][-1])) for k in ("naive", "conservative"))
    top = demo_ylim(models)[1]
    return (not _ch00_inside(env, log, naive) and _ch00_inside(env, log, cons)
            and all(float(m.max()) <= top for m in models["naive"]))


# --- Chapter 7: the showcase ------------------------------------------------------------
# The lab's world (labkit.showcase.make_world) must tempt its value model out of the data:
# with an endless log, the model's peak lies at a dose never logged in at least 2 groups.
CH07_MIN_TEMPTED = 2


def ch07_tempted_contexts(world, ridge=None) -> np.ndarray:
    """(X,) bool: where the value model of an endless log would peak outside the data.

    The model fitted to the log's expected content (every (x, a) pair weighted by how often
    the logger produces it, with its true mean reward) is what a long log's model tends to;
    one weighted ridge solve (instructor-side: it is TODO 1's fit, so it is not in labkit)."""
    from labkit import showcase
    ridge = showcase.RIDGE if ridge is None else ridge
    X, A = world.n_contexts, world.n_actions
    c, a = np.meshgrid(np.arange(X), np.arange(A), indexing="ij")
    weight = np.sqrt(showcase.LOG_SIZE * world.context_probs[:, None] * world.behaviour).ravel()  # (X A,)
    phi = showcase.features(c, a).reshape(X * A, -1)                                              # (X A, F)
    gram = (weight[:, None] * phi).T @ (weight[:, None] * phi) + ridge * np.eye(phi.shape[1])
    w = np.linalg.solve(gram, (weight[:, None] * phi).T @ (weight * world.true_reward.ravel()))
    peak = np.argmax((phi @ w).reshape(X, A), axis=1)
    return world.behaviour[np.arange(X), peak] == 0


def ch07_world_tempts(term) -> bool:
    from labkit import showcase
    return int(ch07_tempted_contexts(showcase.make_world(term)).sum()) >= CH07_MIN_TEMPTED


CLAIMS = [
    Claim("ch00_runaway_bandit", "the naive greedy action lies outside the logged actions and "
          "promises over 4x the best true reward", ("ch00-log",), ch00_naive_leaves),
    Claim("ch00_runaway_bandit", "the in-support action earns clearly more true reward (by 0.5) "
          "than the naive one", ("ch00-log",), ch00_conservative_wins),
    Claim("ch00_runaway_bandit", "on 20 logs the naive policy leaves the data (>= 18) and the "
          "conservative one earns more on every log", ("ch00-log",), ch00_twenty_logs),
    Claim("ch00_runaway_bandit", "more data from the same logger (up to 50,000 episodes) leaves "
          "the naive action off the data", ("ch00-log",), ch00_more_data),
    Claim("ch00_runaway_bandit", "the demo's conservative pick lies inside the data, the naive "
          "one outside it and on the axes", ("ch00-log",), ch00_demo),
    Claim("ch07_showcase", "the value model of an endless log peaks at a never-logged dose in at "
          "least 2 groups (the greedy and the constrained policy disagree)", ("ch07-world",), ch07_world_tempts),
]


def failing(term, claims=CLAIMS) -> list[Claim]:
    """The claims that do not hold in ``term``."""
    return [c for c in claims if not c.holds(term)]


def choose_redraws(term, claims=CLAIMS) -> tuple[object, dict]:
    """``term`` with each claimed parameter redrawn the fewest times (0, 1, 2, ...) so that
    every claim depending on it holds; returns (the term, {salt: k} for the redrawn ones).

    Deterministic: the k-th redraw of a salt is a function of the term name only. Raises
    RuntimeError naming the claims if no draw within MAX_REDRAWS satisfies them.
    """
    from labkit.term import with_redraws
    if not term.seed:   # the lecture term's numbers are fixed: its claims are tested, not redrawn
        return term, {}
    chosen = {}
    for salt in sorted({s for c in claims for s in c.salts}):
        group = [c for c in claims if salt in c.salts]
        for k in range(MAX_REDRAWS):
            trial = with_redraws(term, {**chosen, salt: k})
            if not failing(trial, group):
                if k:
                    chosen[salt] = k
                break
        else:
            raise RuntimeError(f"term {term.name}: no draw of {salt} in {MAX_REDRAWS} makes these hold: "
                               + "; ".join(c.text for c in failing(trial, group)))
    return with_redraws(term, chosen), chosen


def sample_terms(n: int) -> list[str]:
    """``n`` term names after the lecture: 2027-spring, 2027-fall, 2028-spring, ..."""
    return [f"{2027 + i // 2}-{('spring', 'fall')[i % 2]}" for i in range(n)]


def sweep(n: int, claims=CLAIMS) -> list[tuple[Claim, int, int]]:
    """For each claim over ``n`` terms: (claim, terms where it holds as first drawn,
    terms where it holds after ``choose_redraws``)."""
    from labkit.term import parse_term
    raw = {id(c): 0 for c in claims}
    fixed = dict(raw)
    for name in sample_terms(n):
        term = parse_term(name)
        redrawn, _ = choose_redraws(term, claims)
        for c in claims:
            raw[id(c)] += c.holds(term)
            fixed[id(c)] += c.holds(redrawn)
    return [(c, raw[id(c)], fixed[id(c)]) for c in claims]
