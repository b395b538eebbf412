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

import os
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
    trained: str = ""               # the trained artefact (labkit.datasets.TRAINED) it needs, if any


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


# --- Chapter 1: stitching ----------------------------------------------------------------
# The world exactly as the lab's cells "grid_data" and "grid_run" draw it: GRID_SEED from the
# salt "ch01-grid", the ten logs crossing_dataset(seed) for GRID_SEED ... GRID_SEED + 9, the
# greedy BC and offline-value-iteration policies of each (GAMMA 0.9, 100 backups) rolled out
# for 40 steps from every start. BC (TODO 1), the backup over logged transitions (TODO 2) and
# the rollout (TODO 3) are written here again.
CH01_GAMMA, CH01_ITERS, CH01_STEPS, CH01_LOGS = 0.9, 100, 40, 10


def _ch01_seed(term) -> int:
    from labkit.term import term_int
    return term_int("ch01-grid", 0, 0, 10_000, term)


def ch01_policies(log, n_states: int, n_actions: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """(greedy BC policy (S,), greedy offline-VI policy (S,)) of one gridworld log."""
    obs, act, nxt = log["observations"], log["actions"], log["next_observations"]
    counts = np.zeros((n_states, n_actions))
    np.add.at(counts, (obs, act), 1.0)
    visits = counts.sum(axis=1, keepdims=True)
    bc = np.where(visits > 0, counts / np.maximum(visits, 1.0), 1.0 / n_actions)
    logged = counts > 0
    q = np.zeros((n_states, n_actions))
    flat, any_logged = obs * n_actions + act, logged.any(1)
    for _ in range(CH01_ITERS):
        v = np.where(any_logged, np.where(logged, q, -np.inf).max(1), 0.0)
        y = log["rewards"] + CH01_GAMMA * np.where(log["terminals"], 0.0, v[nxt])
        total = np.bincount(flat, weights=y, minlength=n_states * n_actions).reshape(n_states, n_actions)
        q = total / np.maximum(counts, 1.0)
    return bc.argmax(axis=1), np.where(logged, q, -np.inf).argmax(axis=1)


def ch01_reaches(env, policy, start: int, max_steps: int = CH01_STEPS) -> bool:
    """Whether the rollout of a table policy from ``start`` ends at the goal (within the
    env's own truncation and ``max_steps``)."""
    s = int(start)
    for _ in range(min(max_steps, env.max_steps)):
        s = int(env.next_state[s, policy[s]])
        if s == env.goal:
            return True
    return False


@lru_cache(maxsize=4096)
def _ch01_log_success(seed: int) -> tuple[tuple[bool, ...], tuple[bool, ...]]:
    """(BC's, offline RL's) success from each start cell on the log of this seed."""
    from labkit.stitching import CrossingGridEnv, crossing_dataset
    env = CrossingGridEnv()
    bc, rl = ch01_policies(crossing_dataset(seed=seed), env.n_states)
    return (tuple(ch01_reaches(env, bc, s) for s in env.starts),
            tuple(ch01_reaches(env, rl, s) for s in env.starts))


def ch01_success(term) -> tuple[np.ndarray, np.ndarray]:
    """Cell "grid_run"'s (bc_success, rl_success), (10 logs, 3 starts) of 0/1."""
    seed = _ch01_seed(term)
    runs = [_ch01_log_success(s) for s in range(seed, seed + CH01_LOGS)]
    return (np.array([r[0] for r in runs], float), np.array([r[1] for r in runs], float))


def ch01_grid_stitches(term) -> bool:
    """Cell "q5_grid" (visible check): over the ten logs offline RL reaches the goal from at
    least 90% of the starts, BC from at most 20%."""
    bc, rl = ch01_success(term)
    return bool(rl.mean() >= 0.9 and bc.mean() <= 0.2 and rl.mean() > bc.mean())


@lru_cache(maxsize=4096)
def _ch01_own_log(seed: int) -> bool:
    from labkit.stitching import CrossingGridEnv, crossing_dataset
    env, log = CrossingGridEnv(), crossing_dataset(seed=seed)
    ends = np.flatnonzero(log["terminals"] | log["timeouts"])
    begins = np.r_[0, ends[:-1] + 1]
    from_start = [bool(log["terminals"][e]) for b, e in zip(begins, ends) if log["observations"][b] in env.starts]
    bc, rl = _ch01_log_success(seed)
    return bool(from_start and not any(from_start) and log["terminals"].any() and all(rl) and not any(bc))


def ch01_plotted_log(term) -> bool:
    """Section 6 and the plots of cell "grid_run" on the term's own log (GRID_SEED): no
    logged trajectory from a start reaches the goal (some north-bound ones do), yet offline
    RL reaches it from every start and BC from none."""
    return _ch01_own_log(_ch01_seed(term))


# --- Chapter 2: the death spiral ---------------------------------------------------------
# The world exactly as the lab's given cells draw it: the term's corridor log (data/
# ch02_corridor.npz, built by labkit.datasets from the seed of "data:ch02_corridor"), cell
# "fqi_data"'s ReLU features and constants, cell "fqi_run" (feature seed 0) and cell
# "fqi_seeds" (feature seeds 0 ... 19). Fitted Q-iteration is TODO 5 (with TODOs 1 and 2 as
# its targets), so it is written here again.
CH02_GAMMA, CH02_RIDGE, CH02_ITERS, CH02_FEATURES, CH02_SEEDS = 0.9, 0.1, 25, 32, 20
CH02_BOUND = 1.0 / (1.0 - CH02_GAMMA)   # r_max / (1 - gamma): no return is higher


def _ch02_seed(term) -> int:
    from labkit.term import term_seed
    return term_seed("data:ch02_corridor", term) if term.seed else -1   # -1: GENERATORS' own seed


@lru_cache(maxsize=256)
def _ch02_data(seed: int) -> dict:
    from labkit import datasets
    generator, kwargs = datasets.GENERATORS["ch02_corridor"]
    return datasets.resolve(generator)(**(kwargs if seed < 0 else {**kwargs, "seed": seed}))


def _ch02_design(data: dict, feature_seed: int):
    """What every fit of linear FQI on the corridor log reuses (cell "fqi_run"): rewards r (B,),
    terminals (B,), features P of the logged pairs (B, H) and P2 of every next pair (B, A, H),
    the next pairs the log holds (B, A), and the ridge solve y -> w (H, B)."""
    from labkit import CorridorEnv, support_mask
    from labkit.features import random_relu_features
    env = CorridorEnv()
    S, A = env.observation_space.n, env.action_space.n
    moves = np.array(CorridorEnv.MOVES)
    phi = random_relu_features(CH02_FEATURES, feature_seed, S)
    s, a, s2 = data["observations"], data["actions"], data["next_observations"]
    r, done = data["rewards"], np.asarray(data["terminals"], bool)
    P = phi(s, moves[a])                                                       # (B, H)
    P2 = np.stack([phi(s2, np.full(s2.size, m)) for m in moves], 1)            # (B, A, H)
    logged = support_mask(s, a, S, A)[s2]                                      # (B, A)
    fit = np.linalg.solve(P.T @ P + CH02_RIDGE * np.eye(P.shape[1]), P.T)     # (H, B): y -> w
    return r, done, P, P2, logged, fit


def ch02_fqi(data: dict, feature_seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(naive mean targets (n_iters,), in-data mean targets (n_iters,)) of linear fitted
    Q-iteration on the corridor log with the lab's random ReLU features (cell "fqi_run")."""
    r, done, P, P2, logged, fit = _ch02_design(data, feature_seed)
    curves = []
    for in_data in (False, True):
        w, mean = np.zeros(P.shape[1]), np.zeros(CH02_ITERS)
        for k in range(CH02_ITERS):
            q = P2 @ w                                                         # (B, A)
            if in_data:
                v = np.where(logged.any(1), np.where(logged, q, -np.inf).max(1), 0.0)
            else:
                v = q.max(1)
            y = r + CH02_GAMMA * np.where(done, 0.0, v)
            mean[k] = y.mean()
            w = fit @ y
        curves.append(mean)
    return curves[0], curves[1]


@lru_cache(maxsize=256)
def _ch02_runs(seed: int) -> np.ndarray:
    """(CH02_SEEDS, 2, n_iters): the naive and the in-data curve for feature seeds 0 ... 19."""
    data = _ch02_data(seed)
    return np.array([ch02_fqi(data, f) for f in range(CH02_SEEDS)])


def ch02_spiral(term) -> bool:
    """Cell "q6_spiral" (the lab's visible check, and the plot's title "naive values diverge,
    in-data values stay bounded"): on the term's log with feature seed 0, naive FQI ends
    above r_max / (1 - gamma) and keeps growing after iteration 5; in-data FQI never exceeds it."""
    naive, in_data = _ch02_runs(_ch02_seed(term))[0]
    return bool(naive[-1] > CH02_BOUND and np.all(np.diff(naive[5:]) > 0) and in_data.max() <= CH02_BOUND)


def ch02_greedy_trace(data: dict, feature_seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Cell "fqi_greedy": after each naive fit k = 1 ... n_iters, over the non-terminal
    backups, (the fraction whose greedy next action a* = argmax_a Q(s', a) the log never
    took at s', the mean lead max_a Q(s', a) - max over logged a of Q(s', a))."""
    r, done, P, P2, logged, fit = _ch02_design(data, feature_seed)
    live, rows = ~done, np.arange(len(r))
    w, frac, lead = np.zeros(P.shape[1]), np.zeros(CH02_ITERS), np.zeros(CH02_ITERS)
    for k in range(CH02_ITERS):
        w = fit @ (r + CH02_GAMMA * np.where(done, 0.0, (P2 @ w).max(1)))
        q = P2 @ w                                                             # (B, A)
        frac[k] = np.mean(~logged[rows, q.argmax(1)][live])
        lead[k] = np.mean((q.max(1) - np.where(logged, q, -np.inf).max(1))[live])
    return frac, lead


@lru_cache(maxsize=256)
def _ch02_greedy(seed: int) -> np.ndarray:
    """(2, n_iters): ch02_greedy_trace on the term's log with feature seed 0 (cell "fqi_greedy")."""
    return np.array(ch02_greedy_trace(_ch02_data(seed), 0))


def ch02_greedy_prefers_ood(term) -> bool:
    """Cell "fqi_greedy" and visible check q6_spiral (the lecture's step 3, "the greedy policy
    chooses it even more"): on the term's log with feature seed 0, the share of backups whose
    greedy next action lies outside the data is higher after the last fit than after the first,
    and at least 80% from the third fit on; after the fifth fit the greedy pick's lead over the
    best logged action is higher than two fits before (it zig-zags from one fit to the next)."""
    frac, lead = _ch02_greedy(_ch02_seed(term))
    return bool(frac[-1] > frac[0] and frac[2:].min() >= 0.8 and np.all(lead[7:] > lead[5:-2]))


def ch02_not_one_network(term) -> bool:
    """Cell "fqi_seeds" ("Is that one unlucky network?"): naive FQI ends above the bound for
    at least 18 of the 20 random first layers, in-data FQI stays below it for all 20."""
    runs = _ch02_runs(_ch02_seed(term))
    return bool((runs[:, 0, -1] > CH02_BOUND).sum() >= 18 and (runs[:, 1].max(1) <= CH02_BOUND).all())


# --- Chapter 3: support ------------------------------------------------------------------
# The world exactly as the lab's cell "world" draws it: LOG_SEED from the salt "ch03-log", the
# narrow log support.sample_log(2000, "narrow", LOG_SEED), and cell "more_data_run"'s logs
# LOG_SEED ... LOG_SEED + 9 of 100,000 (narrow and wide) with their prefixes. The estimate of
# pi_beta (TODO 1), the support (TODO 2), the OOD mass and KL (TODO 3) and the optimizer's gap
# (TODO 4: a least-squares cubic climbed on the action grid) are written here again.
CH03_LOG, CH03_REPEATS = 2000, 10
CH03_SIZES = np.unique(np.logspace(2, 5, 7).round().astype(int))        # cell "more_data_run"'s SIZES


def _ch03_seed(term) -> int:
    from labkit.term import term_int
    return term_int("ch03-log", 0, 0, 10_000, term)


def ch03_gaps(actions, rewards, sizes=CH03_SIZES) -> np.ndarray:
    """(len(sizes), 3): (pick, promised, true) of the least-squares cubic fitted to each prefix
    of the log, climbed over support.ACTION_GRID (the normal equations of each prefix are the
    previous prefix's plus one block's)."""
    from labkit import support
    d = support.MODEL_DEGREE
    a, r = np.asarray(actions, float), np.asarray(rewards, float)
    X = np.empty((d + 1, a.size))                                              # a^0 ... a^d
    X[0] = 1.0
    for k in range(1, d + 1):
        np.multiply(X[k - 1], a, out=X[k])
    G = support.ACTION_GRID[:, None] ** np.arange(d + 1)                        # (grid, d + 1)
    truth = support.true_reward(support.ACTION_GRID)
    out, gram, xty, done = [], np.zeros((d + 1, d + 1)), np.zeros(d + 1), 0
    for n in sizes:
        block = X[:, done:n]
        gram, xty, done = gram + block @ block.T, xty + block @ r[done:n], n
        m = G @ np.linalg.solve(gram, xty)
        i = int(np.argmax(m))
        out.append((support.ACTION_GRID[i], m[i], truth[i]))
    return np.array(out)


@lru_cache(maxsize=8192)
def _ch03_log_gaps(seed: int, coverage: str) -> np.ndarray:
    """(sizes, 3) for one log of cell "more_data_run" (cached per log: neighbouring terms'
    LOG_SEED ... LOG_SEED + 9 overlap)."""
    from labkit import support
    return ch03_gaps(*support.sample_log(int(CH03_SIZES[-1]), coverage, seed=seed))


def _ch03_medians(seed: int, coverage: str) -> tuple[np.ndarray, np.ndarray]:
    """(picks (sizes, 3), gap (sizes,)): the medians over the 10 logs from LOG_SEED = seed."""
    runs = np.array([_ch03_log_gaps(seed + rep, coverage) for rep in range(CH03_REPEATS)])    # (R, sizes, 3)
    return np.median(runs, axis=0), np.median(runs[:, :, 1] - runs[:, :, 2], axis=0)


def ch03_more_data(term) -> dict:
    """Cell "more_data_run"'s medians in ``term``: narrow_gap, wide_gap (sizes,), narrow_picks,
    wide_picks (sizes, 3)."""
    seed, out = _ch03_seed(term), {}
    for c in ("narrow", "wide"):
        out[f"{c}_picks"], out[f"{c}_gap"] = _ch03_medians(seed, c)
    return out


def ch03_volume_without_coverage(term) -> bool:
    """Cell "q5_more_data" (visible check): from 1000 logged actions on, the narrow log's
    model promises more than 3 above the truth at its peak, the gap does not close (ends at
    >= 80% of where it started), wide coverage closes it (|gap| < 0.3) and its pick earns
    more than 1 above the narrow one. (The narrow half first: it is the one that fails.)"""
    seed, big = _ch03_seed(term), CH03_SIZES >= 1000
    narrow_picks, narrow_gap = _ch03_medians(seed, "narrow")
    if not (np.all(narrow_gap[big] > 3) and narrow_gap[-1] >= 0.8 * narrow_gap[0]):
        return False
    wide_picks, wide_gap = _ch03_medians(seed, "wide")
    return bool(np.all(np.abs(wide_gap[big]) < 0.3) and wide_picks[-1, 2] > narrow_picks[-1, 2] + 1.0)


CH03_ENDLESS = 100_000          # cell "more_data_run"'s endless log


def ch03_endless_gap() -> float:
    """The gap (promised - true) of the cubic fitted to support.endless_log(CH03_ENDLESS)."""
    from labkit import support
    _, promised, true = ch03_gaps(*support.endless_log(CH03_ENDLESS), sizes=[CH03_ENDLESS])[0]
    return float(promised - true)


def ch03_promise_spread(term) -> np.ndarray:
    """Cell "more_data_run"'s promise_spread (sizes,): the std of the narrow log's promise over the ten logs."""
    seed = _ch03_seed(term)
    runs = np.array([_ch03_log_gaps(seed + rep, "narrow") for rep in range(CH03_REPEATS)])    # (R, sizes, 3)
    return runs[:, :, 1].std(axis=0)


def ch03_settles(narrow_gap, promise_spread, endless_gap: float) -> bool:
    """The text after cell "q5_more_data" ("Where this differs from the lecture"): at the
    largest size the narrow log's median gap is within 0.5 of the endless log's gap, and the
    promise's standard deviation over the ten logs shrinks at least five-fold from the
    smallest size to the largest."""
    return bool(abs(narrow_gap[-1] - endless_gap) < 0.5 and promise_spread[-1] * 5 <= promise_spread[0])


def ch03_gap_settles(term) -> bool:
    return ch03_settles(_ch03_medians(_ch03_seed(term), "narrow")[1], ch03_promise_spread(term), ch03_endless_gap())


def ch03_pi_beta(actions) -> np.ndarray:
    """The one-state estimate of pi_beta over support.BIN_EDGES, unsmoothed (K,)."""
    from labkit import support
    counts = np.histogram(np.asarray(actions, float), bins=support.BIN_EDGES)[0].astype(float)
    return counts / counts.sum()


def _ch03_shift(p, pi, threshold) -> tuple[float, float]:
    used = pi > 0
    kl = np.inf if np.any(p[used] == 0) else float(np.sum(pi[used] * np.log(pi[used] / p[used])))
    return float(pi[p < threshold].sum()), kl


@lru_cache(maxsize=4096)
def _ch03_world(seed: int) -> dict:
    from labkit import support
    actions, _ = support.sample_log(CH03_LOG, "narrow", seed=seed)
    p = ch03_pi_beta(actions)
    model = support.learned_model(support.BIN_CENTRES)
    tilted = p * np.exp((model - model.max()) / 0.2)
    policies = {"behavior cloning": p, "cautious improver": tilted / tilted.sum(),
                "greedy on the model": np.eye(p.size)[np.argmax(model)]}
    inside = np.flatnonzero(p >= support.SUPPORT_THRESHOLD)
    return {"pi_beta": p, "support": p >= support.SUPPORT_THRESHOLD,
            "shift": {k: _ch03_shift(p, pi, support.SUPPORT_THRESHOLD) for k, pi in policies.items()},
            "one_hump": bool(inside.size and np.all(np.diff(inside) == 1)
                             and support.BIN_EDGES[inside[0]] <= support.HUMP_MEAN < support.BIN_EDGES[inside[-1] + 1]),
            "greedy_bin_count": int(np.histogram(actions, bins=support.BIN_EDGES)[0][np.argmax(model)])}


def ch03_world(term) -> dict:
    return _ch03_world(_ch03_seed(term))


def ch03_shift_table(term) -> bool:
    """The support plot and the text after cell "shift_policies": the support is one run of
    bins around the hump; cloning has KL 0 and only the thin tails' OOD mass; the cautious
    improver's KL is finite and its OOD mass larger; the greedy policy's OOD mass is 1 and its
    KL infinite (the log holds no action in its bin, cell "smoothing_hides_gap")."""
    w = ch03_world(term)
    (bc_ood, bc_kl), (ci_ood, ci_kl), (g_ood, g_kl) = w["shift"].values()
    return bool(w["one_hump"] and abs(bc_kl) < 1e-12 and 0 < bc_ood < 0.05 and np.isfinite(ci_kl)
                and ci_ood > bc_ood and g_ood == 1.0 and g_kl == np.inf and w["greedy_bin_count"] == 0)


# --- Chapter 4: policy constraints -------------------------------------------------------
# The world exactly as the lab's cell "world" draws it (constraints.make_problem, its
# sample_log and fit_q, from the salts "ch04-problem" and "ch04-log"), measured as cells
# "leash_sweep" (EPSILONS) and "bcq_sweep" do. The KL-leashed policy (TODOs 1-3: the KL, the
# tilt pi_beta e^(Q / lambda), the bisection on log lambda) and BCQ's filter (TODO 4) are
# written here again, the bisection for all states and leashes at once.
CH04_EPSILONS = np.array([0.0, 0.01, 0.03, 0.1, 0.2, 0.4, 0.7, 1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 10.0])
CH04_LAM_LO, CH04_LAM_HI, CH04_TOL = 1e-3, 1e3, 1e-6     # lambda_for_epsilon's defaults
CH04_BCQ = (1.0, 0.5, 0.3, 0.1, 0.03, 0.01, 1e-3, 1e-4, 0.0)


def _ch04_tilt(pi_beta, q, lam) -> np.ndarray:
    """pi proportional to pi_beta e^(q / lam) over the last axis; lam broadcasts, inf -> pi_beta."""
    z = np.log(pi_beta) + np.where(np.isinf(lam), 0.0, q / np.where(np.isinf(lam), 1.0, lam))
    z = np.exp(z - z.max(axis=-1, keepdims=True))
    return z / z.sum(axis=-1, keepdims=True)


def _ch04_kl(p, pi_beta) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(p > 0, p * np.log(p / pi_beta), 0.0).sum(axis=-1)


def ch04_leashed(pi_beta, q, epsilons=CH04_EPSILONS) -> np.ndarray:
    """(E, S, A): in every state the tilted policy with the smallest lambda in [lam_lo, lam_hi]
    (to a bracket of tol in log lambda, the end that keeps the bound) whose KL from pi_beta is
    within epsilon; lam_lo if even that keeps it; pi_beta (lambda = inf) if lam_hi breaks it."""
    eps = np.asarray(epsilons, float)[:, None]                               # (E, 1)
    kl_at = lambda log_lam: _ch04_kl(_ch04_tilt(pi_beta, q, np.exp(log_lam)[..., None]), pi_beta)   # (E, S)
    shape = (eps.size, len(pi_beta))
    lo, hi = np.full(shape, np.log(CH04_LAM_LO)), np.full(shape, np.log(CH04_LAM_HI))
    while hi[0, 0] - lo[0, 0] >= CH04_TOL:             # every bracket halves in step
        mid = 0.5 * (lo + hi)
        keeps = kl_at(mid) <= eps
        hi, lo = np.where(keeps, mid, hi), np.where(keeps, lo, mid)
    lam = np.exp(hi)
    lam = np.where(kl_at(np.full(shape, np.log(CH04_LAM_LO))) <= eps, CH04_LAM_LO, lam)
    lam = np.where(kl_at(np.full(shape, np.log(CH04_LAM_HI))) > eps, np.inf, lam)
    return _ch04_tilt(pi_beta, q, lam[..., None])


def ch04_bcq(pi_beta, q, threshold) -> np.ndarray:
    """BCQ's filtered greedy policy: one-hot on the best action with pi_beta / max pi_beta >= threshold."""
    allowed = pi_beta >= threshold * pi_beta.max(axis=1, keepdims=True)
    return np.eye(q.shape[1])[np.argmax(np.where(allowed, q, -np.inf), axis=1)]


def _ch04_seeds(term) -> tuple[int, int]:
    from labkit.term import term_seed
    return term_seed("ch04-problem", term), term_seed("ch04-log", term)


_CH04_WORLDS: dict = {}


def ch04_world(term) -> dict:
    """The lab's problem, log and learned Q in ``term``, with the sweeps' measures (cached
    per pair of seeds)."""
    key = _ch04_seeds(term)
    if key not in _CH04_WORLDS:
        from labkit import constraints as C
        problem = C.make_problem(term)
        q_hat, _ = C.fit_q(problem, C.sample_log(problem, term=term))
        pb, q_true = problem["pi_beta"], problem["q_true"]
        leash = ch04_leashed(pb, q_hat)
        bcq = [ch04_bcq(pb, q_hat, t) for t in CH04_BCQ]
        greedy = C.greedy_policy(q_hat)
        _CH04_WORLDS[key] = {
            "pi_beta": pb, "q_hat": q_hat, "leash": leash,
            "imitation": C.policy_return(pb, q_true),
            "greedy_true": C.policy_return(greedy, q_true), "greedy_ood": C.ood_mass(greedy, pb),
            "true": np.array([C.policy_return(p, q_true) for p in leash]),
            "promised": np.array([C.policy_return(p, q_hat) for p in leash]),
            "ood": np.array([C.ood_mass(p, pb) for p in leash]),
            "bcq_true": np.array([C.policy_return(p, q_true) for p in bcq]),
            "bcq_ood": np.array([C.ood_mass(p, pb) for p in bcq]),
            "bcq_greedy": [bool(np.array_equal(p, greedy)) for p in bcq]}
        if len(_CH04_WORLDS) > 4096:
            _CH04_WORLDS.clear()
    return _CH04_WORLDS[key]


def ch04_greedy_collapses(term) -> bool:
    """Cell "world" and the text after it: the greedy policy on the learned Q lands on an
    action the log (almost) never tried in every state, and its true return collapses below
    imitation (by more than 1)."""
    w = ch04_world(term)
    return bool(w["greedy_ood"] == 1.0 and w["greedy_true"] < w["imitation"] - 1.0)


def ch04_sweet_spot(term) -> bool:
    """Cell "q5_leash_table" (visible check) and the leash table: the best true return of the
    epsilon sweep lies strictly inside it and beats imitation by more than 0.3, while epsilon =
    0.01 stays close to imitation (under a quarter of the gain)."""
    w = ch04_world(term)
    true, imitation = w["true"], w["imitation"]
    best = int(np.argmax(true))
    return bool(0 < best < true.size - 1 and true[best] > imitation + 0.3
                and true[1] - imitation < 0.25 * (true[best] - imitation))


def ch04_too_loose(term) -> bool:
    """Cell "q5_leash_table" and the text after it: the OOD mass grows with every loosening
    and the Q estimate's promise never falls, while past the sweet spot the true return only
    falls, all the way down to the greedy policy's collapse, below imitation."""
    w = ch04_world(term)
    true, best = w["true"], int(np.argmax(w["true"]))
    return bool(np.all(np.diff(w["ood"]) > 0) and np.all(np.diff(w["promised"]) >= -1e-9)
                and np.all(np.diff(true[best:]) < 0) and true[-1] < w["imitation"]
                and abs(true[-1] - w["greedy_true"]) < 1e-3)


def ch04_bcq_thresholds(term) -> bool:
    """The text after cell "bcq_sweep": lower thresholds than 1 admit better in-support actions
    (at 0.1 BCQ earns more than at 1, with no OOD mass) and a small enough one admits the
    glitches: at 1e-4 BCQ is the greedy policy again."""
    w = ch04_world(term)
    i1, i01, i4 = CH04_BCQ.index(1.0), CH04_BCQ.index(0.1), CH04_BCQ.index(1e-4)
    return bool(w["bcq_true"][i01] > w["bcq_true"][i1] and w["bcq_ood"][i01] == 0.0
                and w["bcq_ood"][i1] == 0.0 and w["bcq_greedy"][i4])


# Chapter 4, section 8: the corridor (constraints.make_mdp, sample_mdp_log from the salts
# "ch04-mdp" and "ch04-mdp-log"), fitted Q-iteration as cell "q9_spiral" runs it with the
# naive target (every action allowed) and the constrained one (TODO 5: the max over the actions
# the log took at the next state), written here again.
def _ch04_target(data, q, allowed, gamma) -> np.ndarray:
    v = np.where(allowed, q, -np.inf).max(axis=1)                          # (S,)
    return data["rewards"] + gamma * np.where(data["terminals"], 0.0, v[data["next_observations"]])


_CH04_MDPS: dict = {}


def ch04_mdp_world(term) -> dict:
    """The corridor's two backups in ``term``: curves of the largest logged-pair Q per iteration,
    the promise from cell 0 and the true return of each final greedy policy."""
    from labkit.term import term_seed
    key = (term_seed("ch04-mdp", term), term_seed("ch04-mdp-log", term))
    if key not in _CH04_MDPS:
        from labkit import constraints as C
        mdp = C.make_mdp(term)
        data = C.sample_mdp_log(mdp, term=term)
        in_data = np.zeros_like(mdp["logged"])
        in_data[data["observations"], data["actions"]] = True
        support = in_data.copy()
        support[C.GOAL] = True
        out = {"in_data": in_data, "narrow": mdp["narrow"]}
        for name, allowed in (("naive", np.ones_like(in_data)), ("constrained", support)):
            qs = C.run_fqi(data, _ch04_target, allowed)
            policy = np.argmax(np.where(allowed, qs[-1], -np.inf), axis=1)
            out[name] = {"curve": np.where(in_data, qs, -np.inf).max(axis=(1, 2)),
                         "promise": float(qs[-1][0, policy[0]]),
                         "true": float(C.mdp_true_values(mdp, policy)[0]),
                         "policy": policy}
        _CH04_MDPS[key] = out
        if len(_CH04_MDPS) > 4096:
            _CH04_MDPS.clear()
    return _CH04_MDPS[key]


def ch04_backup_spirals(term) -> bool:
    """Cell "q9_spiral" (visible check) and the text after it: the naive backup grows at every
    iteration from the second on, passes r_max / (1 - gamma) = 10 within ten iterations and ends
    above it; the constrained backup never exceeds it; the naive greedy policy earns less than 0
    from cell 0, the constrained one keeps its promise (within 0.1) and earns more."""
    from labkit import constraints as C
    w = ch04_mdp_world(term)
    bound = 1.0 / (1.0 - C.MDP_GAMMA)
    naive, cons = w["naive"], w["constrained"]
    return bool(np.all(np.diff(naive["curve"][2:]) > 0) and naive["curve"][10] > bound
                and naive["curve"][-1] > bound and np.all(cons["curve"] <= bound)
                and naive["true"] < 0.0 and abs(cons["promise"] - cons["true"]) < 0.1
                and cons["true"] > naive["true"])


# Chapter 4, section 9: the mixed bandit (constraints.make_mixed_problem, sample_mixed_log
# from "ch04-mixed" and "ch04-mixed-log"), measured as cell "mixed_sweep" does.
CH04_M_COUNT = 20
_CH04_MIXED: dict = {}


def ch04_mixed_world(term) -> dict:
    from labkit.term import term_seed
    key = (term_seed("ch04-mixed", term), term_seed("ch04-mixed-log", term))
    if key not in _CH04_MIXED:
        from labkit import constraints as C
        problem = C.make_mixed_problem(term)
        q_hat, _ = C.fit_q(problem, C.sample_mixed_log(problem, term=term))
        pb, q_true = problem["pi_beta"], problem["q_true"]
        per_state = np.sum(ch04_leashed(pb, q_hat) * q_true[None], axis=-1)        # (E, S)
        rule_eps = np.maximum(0.0, np.log(problem["n"] / CH04_M_COUNT))
        rule = np.concatenate([ch04_leashed(pb[s:s + 1], q_hat[s:s + 1], [rule_eps[s]])[0]
                               for s in range(len(pb))])
        glob = per_state.mean(axis=1)
        _CH04_MIXED[key] = {
            "broad": problem["broad"], "per_state": per_state, "global": glob,
            "best_global": int(np.argmax(glob)), "best_eps": CH04_EPSILONS[np.argmax(per_state, axis=0)],
            "rule": float(np.mean(np.sum(rule * q_true, axis=1))), "oracle": float(per_state.max(axis=0).mean()),
            "imitation": float(np.mean(np.sum(pb * q_true, axis=1)))}
        if len(_CH04_MIXED) > 4096:
            _CH04_MIXED.clear()
    return _CH04_MIXED[key]


def ch04_global_eps_crude(term) -> bool:
    """Cell "mixed_sweep" and the text after it: every broad state's best epsilon is longer
    than every narrow state's and than the best global epsilon, which is longer than the best
    of at least two of the three narrow states; the per-state rule log(n(s) / 20) earns more
    than the best global epsilon (by at least 0.05) and is within 0.1 of the per-state oracle;
    the best global epsilon beats imitation."""
    w = ch04_mixed_world(term)
    g = CH04_EPSILONS[w["best_global"]]
    broad, narrow = w["best_eps"][w["broad"]], np.sort(w["best_eps"][~w["broad"]])
    return bool(broad.min() > narrow.max() and broad.min() > g > narrow[-2]
                and w["rule"] > w["global"][w["best_global"]] + 0.05
                and w["oracle"] - w["rule"] < 0.1 and w["global"][w["best_global"]] > w["imitation"])


# --- Chapter 5: CQL ----------------------------------------------------------------------
# The world exactly as the lab's cell "grid_logs" draws it: N_LOGS = 5 pairs of seeds from
# term_rng("ch05-gridworld-logs"), each a log (cql.gridworld_dataset) and a table of guesses
# (cql.initial_guesses), trained by cell "grid_cql" on the stacked logs for every alpha of
# ALPHAS. Gradient descent on the CQL loss (TODOs 1-3) is written here again in numpy, for all
# alphas at once, with the batch gradient summed per (state, action) pair: for the batch of
# the B logged rows,
#   dL/dQ(s, a) = (2 / B) (n(s, a) Q(s, a) - sum of the targets at (s, a))
#                 + (alpha / B) (n(s) softmax Q(s, .)_a - n(s, a)).
CH05_LOGS, CH05_ITERS, CH05_INNER, CH05_LR_SCALE = 5, 50, 6, 0.8
CH05_ALPHAS = np.array([0.0, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 100.0])
CH05_ALPHA_CQL = 0.3


def _ch05_seeds(term) -> tuple:
    from labkit.term import term_rng
    return tuple(map(tuple, term_rng("ch05-gridworld-logs", term).integers(0, 2**31, size=(CH05_LOGS, 2)).tolist()))


def ch05_cql_fqi(data, q_init, alphas) -> np.ndarray:
    """(len(alphas), S, A): cell "grid_cql"'s cql_fqi for each alpha, on one (stacked) log."""
    from labkit import cql
    obs, act = data["observations"], data["actions"]
    alphas = np.asarray(alphas, float)[:, None, None]                         # (L, 1, 1)
    B, (S, A), L = len(obs), q_init.shape, alphas.shape[0]
    n_sa = cql.pair_totals(obs, act, None, S)                                  # (S, A)
    n_s = n_sa.sum(axis=1, keepdims=True)                                      # (S, 1)
    lr = CH05_LR_SCALE * B / np.bincount(obs).max() / (1.0 + alphas)          # (L, 1, 1)
    q = np.broadcast_to(np.asarray(q_init, float), (L, S, A)).copy()
    keep = np.where(data["terminals"], 0.0, 1.0)
    flat = (np.arange(L)[:, None] * (S * A) + (obs * A + act)[None, :]).ravel()   # (L B,) pair of each row
    rows = np.flatnonzero(n_s[:, 0] > 0)       # only the logged states' rows have a gradient
    n_sa, n_s = n_sa[rows], n_s[rows]
    bellman, push, pull = lr * (2.0 / B), lr * (alphas / B) * n_s, lr * (alphas / B) * n_sa
    for _ in range(CH05_ITERS):
        y = data["rewards"] + cql.GAMMA * keep * q.max(axis=2)[:, data["next_observations"]]   # (L, B)
        y_sum = np.bincount(flat, weights=y.ravel(), minlength=L * S * A).reshape(L, S, A)[:, rows]
        qr = q[:, rows]
        for _ in range(CH05_INNER):
            z = np.exp(qr - qr.max(axis=2, keepdims=True))
            qr = qr - (bellman * (n_sa * qr - y_sum) + push * (z / z.sum(axis=2, keepdims=True)) - pull)
        q[:, rows] = qr
    return q


def _ch05_true_q(policies) -> np.ndarray:
    """cql.policy_q for several policies (P, S) at once: (P, S, A)."""
    from labkit import cql
    policies = np.asarray(policies)
    keep = np.where(cql.TERMINAL, 0.0, 1.0)
    q = np.zeros((len(policies), cql.N_STATES, cql.N_ACTIONS))
    for _ in range(300):
        v = np.take_along_axis(q, policies[:, :, None], 2)[:, :, 0]
        q = cql.REWARD + cql.GAMMA * (keep * v)[:, cql.NEXT_STATE]
    return q


@lru_cache(maxsize=1024)
def _ch05_world(seeds: tuple) -> dict:
    from labkit import cql
    logs = [cql.gridworld_dataset(seed=int(s)) for s, _ in seeds]
    guesses = [cql.initial_guesses(seed=int(g)) for _, g in seeds]
    naive_q = [cql.naive_fqi(d, g) for d, g in zip(logs, guesses)]
    log, guess = cql.stack(logs, guesses)
    sweep_q = np.stack([cql.unstack(q, len(logs)) for q in ch05_cql_fqi(log, guess, CH05_ALPHAS)])
    cql_q = sweep_q[list(CH05_ALPHAS).index(CH05_ALPHA_CQL)]
    tables = np.concatenate([naive_q, cql_q])                                  # (2 K, S, A)
    true_q = _ch05_true_q(tables.argmax(axis=2))
    unseen = [~cql.logged_pairs(d) & cql.visited_states(d)[:, None] for d in logs]
    gaps = np.array([float(np.mean((q - t)[u])) for q, t, u in zip(tables, true_q, unseen + unseen)])

    def clamped(q, d):
        s_seen = cql.logged_pairs(d)
        return all(q[s][~s_seen[s]].max() < q[s][s_seen[s]].max()
                   for s in np.flatnonzero(cql.visited_states(d)) if (~s_seen[s]).any())

    return {"naive_returns": np.array([cql.greedy_return(q) for q in naive_q]),
            "bc_returns": np.array([cql.true_return(cql.bc_policy(d)) for d in logs]),
            "sweep_q": sweep_q, "cql_q": cql_q,
            "sweep_returns": np.array([[cql.greedy_return(q) for q in qs] for qs in sweep_q]),
            "pessimism": {"naive": gaps[:len(logs)], "cql": gaps[len(logs):],
                          "cql_clamped": np.array([clamped(q, d) for q, d in zip(cql_q, logs)])}}


def ch05_world(term) -> dict:
    """Cells "grid_logs", "grid_cql" and "grid_pessimism" in ``term`` (cached per seeds)."""
    return _ch05_world(_ch05_seeds(term))


def ch05_cql_wins(term) -> bool:
    """Cell "q5_gridworld" (visible check) and section 5: naive FQI never reaches the goal;
    CQL (alpha 0.3) earns more than naive FQI on every log and at least as much as behaviour
    cloning, more on average."""
    w = ch05_world(term)
    cql_r, naive, bc = w["sweep_returns"][list(CH05_ALPHAS).index(CH05_ALPHA_CQL)], w["naive_returns"], w["bc_returns"]
    return bool(np.all(naive <= 0) and np.all(cql_r > naive) and np.all(cql_r >= bc - 1e-9)
                and cql_r.mean() > bc.mean())


def ch05_alpha_sweep(term) -> bool:
    """Cell "q5_gridworld" and "What the sweep shows": alpha = 0 is naive FQI (never reaches
    the goal, return for return), a very large alpha is imitation (mean within 0.1 of BC's)
    and lies more than 0.1 below the sweep's best."""
    w = ch05_world(term)
    r = w["sweep_returns"]
    return bool(np.all(r[0] <= 0.0) and np.allclose(r[0], w["naive_returns"])
                and abs(r[-1].mean() - w["bc_returns"].mean()) < 0.1 < r.mean(axis=1).max() - r[-1].mean())


def ch05_pessimism(term) -> bool:
    """Cell "grid_pessimism" and "q5_gridworld": on every log CQL values the unseen pairs
    below their true value, naive FQI above it, and CQL values every unseen action below the
    best logged one in every logged cell (the clamp)."""
    p = ch05_world(term)["pessimism"]
    return bool(np.all(p["cql"] < 0) and np.all(p["naive"] > 0) and p["cql_clamped"].all())


# --- Chapter 6: the expectile (IQL) ------------------------------------------------------
# The clouds exactly as the lab draws them: the demo's (labkit.iql.demo_cloud, from the salt
# "ch06-demo-cloud") and cell "property_run"'s three samples ("ch06-expectile-samples").
# The expectile is TODO 2, so it is solved here again, exactly: on the sorted sample the
# first-order condition tau * sum (x - m)+ = (1 - tau) * sum (m - x)+ is linear in m between
# two neighbouring values.
CH06_DEMO_TAUS = np.round(np.arange(0.5, 0.99 + 0.005, 0.01), 2)     # the demo's slider positions
CH06_PROPERTY_TAUS = np.array([0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99, 0.999, 0.9999])
CH06_DEMO_SHARE = 0.6   # at tau = 0.99 the demo's V has covered this much of the way to the max


def ch06_expectiles(x, taus) -> np.ndarray:
    """(T,) the tau-expectile of the sample x (N,) at each tau of taus (T,)."""
    xs = np.sort(np.asarray(x, float))
    n, taus = xs.size, np.asarray(taus, float)[:, None]                       # (T, 1)
    below = np.cumsum(xs)                                                      # sum of xs[:j + 1]
    j = np.arange(n)
    m = ((taus * (below[-1] - below) + (1 - taus) * below)
         / (taus * (n - j - 1) + (1 - taus) * (j + 1)))                        # (T, N) on piece j
    upper = np.r_[xs[1:], np.inf]
    miss = np.maximum(xs[None, :] - m, 0.0) + np.maximum(m - upper[None, :], 0.0)   # 0 on the right piece
    return m[np.arange(len(taus)), np.argmin(miss, axis=1)]     # (rounding may miss a piece's end by an ulp)


def _ch06_cloud_seed(term) -> int:
    from labkit.term import term_seed
    return term_seed("ch06-demo-cloud", term)


@lru_cache(maxsize=4096)
def _ch06_demo(seed: int) -> bool:
    from labkit import iql
    _, q = iql.demo_cloud(seed)        # term_rng(salt, term) is default_rng(term_seed(salt, term))
    v = ch06_expectiles(q, CH06_DEMO_TAUS)
    share = (v[-1] - q.mean()) / (q.max() - q.mean())
    return bool(abs(v[0] - q.mean()) < 1e-9 and np.all(np.diff(v) > 0) and v[-1] < q.max()
                and share > CH06_DEMO_SHARE)


def ch06_demo_climbs(term) -> bool:
    """Section 9 and the demo: at tau = 0.5 V sits at the cloud's mean; sliding tau up it
    climbs at every step toward the in-support max, and at 0.99 it has covered more than 60% of
    the way (the status line's "x% of the way from the mean to the in-support max")."""
    return _ch06_demo(_ch06_cloud_seed(term))


def ch06_property_samples(term) -> list:
    """Cell "property_run"'s three samples in ``term``."""
    from labkit.term import term_rng
    rng = term_rng("ch06-expectile-samples", term)
    return [rng.normal(1.0, 1.0, 12), rng.exponential(1.0, 30),
            np.r_[0.0, 3.0, np.round(rng.uniform(0.0, 3.0, 3) * 2) / 2]]


def ch06_properties(term) -> bool:
    """Cell "q2b_properties" (visible check) and the text before it: on each sample the curve
    starts at the mean, stays strictly between the mean and the max and climbs, and at tau =
    0.9999 it has covered more than 99% of the way from the mean to the max."""
    for x in ch06_property_samples(term):
        v = ch06_expectiles(x, CH06_PROPERTY_TAUS)
        mean, top = x.mean(), x.max()
        if not (abs(v[0] - mean) <= 1e-9 and np.all((v[1:] > mean) & (v[1:] < top))
                and np.all(np.diff(v) > 0) and (top - v[-1]) / (top - mean) < 0.01):
            return False
    return True


# --- Chapter 6: stitching on the dock grid ----------------------------------------------
# The world exactly as the lab's cells "grid_data" and "grid_run" draw it: GRID_SEEDS, 10
# seeds of term_rng("ch06-grid-seeds").choice(10_000, replace=False), the logs
# iql.dock_grid_dataset(seed), GRID_ITERS = 40 iterations of tabular IQL from Q = 0 (GAMMA 0.9),
# the AWR policy (BETA 10, weights clipped at W_MAX 100) and cloning (the same extraction with
# beta = 0, on the tau = 0.9 run), each rolled out greedily for GRID_STEPS = 40 steps from every
# start (the setup cell's greedy_walk, in DockGridEnv: the goal and the dock end a walk). The
# lab's TODOs 2-4 (expectile, iql_update, awr_weights / awr_policy) are written here again,
# float for float: the value step runs the reference's reweighted-means loop for all states at
# once, each state's sample a row in its own order (rows of one length are summed together, as
# numpy sums one row), so ties in the policy's argmax break as in the notebook.
# The fantasy table of "ch06-fantasy" is not a parameter: IQL never reads Q off the data (the
# lab's q6_instrument shows the result is identical under other fantasies), so it cannot change
# these numbers, and redrawing it could never repair a failing draw.
CH06_GRID_LOGS, CH06_GRID_ITERS, CH06_GRID_STEPS, CH06_GAMMA = 10, 40, 40, 0.9
CH06_TAU, CH06_TAU_SARSA, CH06_BETA, CH06_W_MAX = 0.9, 0.5, 10.0, 100.0   # iql.TAU, BETA, W_MAX
CH06_EXPECTILE_ITERS = 100                                                # expectile's max_iters


def _ch06_grid_seeds(term) -> tuple[int, ...]:
    from labkit.term import term_rng
    rng = term_rng("ch06-grid-seeds", term)
    return tuple(int(s) for s in rng.choice(10_000, size=CH06_GRID_LOGS, replace=False))


@lru_cache(maxsize=4096)
def _ch06_log(seed: int) -> dict:
    """One dock-grid log and what every value step reuses: its logged states as rows of
    transition indices (in log order), the rows sorted by length into blocks."""
    from labkit import iql, support_mask
    env = iql.DockGridEnv()
    data = iql.dock_grid_dataset(seed=seed)
    obs, act = data["observations"], data["actions"]
    S, A = env.n_states, 4
    states = np.unique(obs)
    members = [np.flatnonzero(obs == s) for s in states]                       # the reference's obs == s
    order = sorted(range(len(states)), key=lambda i: len(members[i]))
    lengths = np.array([len(members[i]) for i in order])
    rows = np.zeros((len(order), lengths.max()), dtype=np.int64)
    for r, i in enumerate(order):
        rows[r, :lengths[r]] = members[i]
    edges = np.flatnonzero(np.diff(np.r_[-1, lengths, -1]))
    visits = np.zeros((S, A))
    np.add.at(visits, (obs, act), 1.0)
    return {"data": data, "env": env, "logged": support_mask(obs, act, S, A), "visits": visits,
            "states": states[order], "rows": rows, "pad": np.arange(rows.shape[1]) >= lengths[:, None],
            "blocks": tuple((int(a), int(b), int(lengths[a])) for a, b in zip(edges[:-1], edges[1:]))}


def ch06_row_expectiles(x_rows, pad, blocks, tau: float) -> np.ndarray:
    """(R,) TODO 2's expectile (from the mean, reweighted means until the set above stops
    changing, at most 100 steps) of every row of x_rows (R, L), row r being x_rows[r, :n_r]
    (``pad`` marks the rest); ``blocks``: (first row, end row, n) of the rows of one length.

    A row whose set above returns to the one of two steps before would alternate between two
    means until the last step (it happens on constant samples, where (w x) / w rounds off x
    by an ulp): it ends at once, at the mean the 100th step would give."""
    def row_sums(m):
        return np.concatenate([m[a:b, :n].sum(axis=1) for a, b, n in blocks])

    m = np.concatenate([x_rows[a:b, :n].mean(axis=1) for a, b, n in blocks])
    above, before, active = x_rows > m[:, None], None, np.ones(len(m), dtype=bool)
    for k in range(1, CH06_EXPECTILE_ITERS + 1):
        w = np.where(above, tau, 1.0 - tau)
        m_last, m = m, np.where(active, row_sums(w * x_rows) / row_sums(w), m)
        now = x_rows > m[:, None]
        done = active & np.all((now == above) | pad, axis=1)
        if before is not None:
            cycle = active & ~done & np.all((now == before) | pad, axis=1)
            if (CH06_EXPECTILE_ITERS - k) % 2:
                m = np.where(cycle, m_last, m)
            done |= cycle
        active &= ~done
        if not active.any():
            break
        before, above = above, np.where(active[:, None], now, above)
    return m


def ch06_iql_update(log: dict, q_table, tau: float, gamma: float = CH06_GAMMA):
    """TODO 3 (iql_update): (v (S,), q_new (S, A)), reading q_table at the logged pairs only."""
    data, (S, A) = log["data"], log["visits"].shape
    obs, act = data["observations"], data["actions"]
    q_logged = q_table[obs, act]
    v = np.zeros(S)
    v[log["states"]] = ch06_row_expectiles(q_logged[log["rows"]], log["pad"], log["blocks"], tau)
    bootstrap = np.where(data["terminals"], 0.0, v[data["next_observations"]])
    targets = np.asarray(data["rewards"], dtype=float) + gamma * bootstrap
    sums = np.zeros((S, A))
    np.add.at(sums, (obs, act), targets)
    return v, np.divide(sums, log["visits"], out=np.zeros_like(sums), where=log["visits"] > 0)


def ch06_run_iql(log: dict, tau: float, n_iters: int = CH06_GRID_ITERS):
    """Cell "run_iql": (q_table, v) after n_iters updates from Q = 0 on the logged pairs (Q off
    the data is never read, so 0 stands for any fantasy). A table that no longer changes stops
    the loop early: every later pass would repeat it bit for bit."""
    q_table = np.zeros(log["visits"].shape)
    for it in range(n_iters + 1):
        v, q_new = ch06_iql_update(log, q_table, tau)
        if it == n_iters:
            break
        updated = np.where(log["logged"], q_new, q_table)
        if np.array_equal(updated, q_table):
            break
        q_table = updated
    return q_table, v


def ch06_awr_policy(log: dict, q_table, v, beta: float, w_max: float = CH06_W_MAX) -> np.ndarray:
    """Cell "run_iql"'s iql_policy with TODO 4: the greedy action (S,) of the AWR policy."""
    data, (S, A) = log["data"], log["visits"].shape
    obs, act = data["observations"], data["actions"]
    w = np.minimum(np.exp(beta * (q_table[obs, act] - v[obs])), w_max)
    mass = np.zeros((S, A))
    np.add.at(mass, (obs, act), w)
    total = mass.sum(axis=1, keepdims=True)
    return np.where(total > 0, mass / np.where(total > 0, total, 1.0), 1.0 / A).argmax(axis=1)


def ch06_reaches(env, policy, start: int, max_steps: int = CH06_GRID_STEPS) -> bool:
    """The setup cell's greedy_walk ends at the goal: the walk stops at the goal, at the dock
    (which also ends the episode) or after max_steps (and the env's truncation)."""
    s = int(start)
    for _ in range(min(max_steps, env.max_steps)):
        s = int(env.next_state[s, policy[s]])
        if s == env.goal:
            return True
        if s in env.docks:
            return False
    return False


@lru_cache(maxsize=8192)
def _ch06_run(seed: int, tau: float) -> tuple[np.ndarray, np.ndarray]:
    return ch06_run_iql(_ch06_log(seed), tau)


@lru_cache(maxsize=8192)
def _ch06_log_success(seed: int, tau: float, beta: float = CH06_BETA) -> tuple[bool, ...]:
    """From each start cell: does the AWR policy (temperature ``beta``) of the IQL run at
    ``tau`` reach the goal?"""
    log = _ch06_log(seed)
    policy = ch06_awr_policy(log, *_ch06_run(seed, tau), beta)
    return tuple(ch06_reaches(log["env"], policy, s) for s in log["env"].starts)


def ch06_grid_success(term, taus=(CH06_TAU_SARSA, CH06_TAU)) -> tuple[np.ndarray, np.ndarray]:
    """Cell "grid_run"'s (bc_success (10, 3), iql_success (len(taus), 10, 3)) of 0/1; cloning is
    the beta = 0 extraction of the tau = 0.9 run, as in the cell."""
    seeds = _ch06_grid_seeds(term)
    bc = np.array([_ch06_log_success(s, CH06_TAU, 0.0) for s in seeds], float)
    return bc, np.array([[_ch06_log_success(s, t) for s in seeds] for t in taus], float)


def ch06_q7_grid(bc, iql_high, iql_sarsa) -> bool:
    """The three asserts of cell "q7_grid" on (bc_success, iql_success at tau = 0.9, at 0.5)."""
    return bool(iql_high.mean() >= 0.9 and bc.mean() <= 0.1 and iql_high.mean() > iql_sarsa.mean())


def ch06_grid_stitches(term) -> bool:
    """Cell "q7_grid" (visible check): over the ten dock-grid logs IQL (tau = 0.9) reaches the
    goal from at least 90% of the starts, cloning from at most 10%, and tau = 0.9 beats the
    SARSA-style tau = 0.5."""
    bc, (sarsa, high) = ch06_grid_success(term)
    return ch06_q7_grid(bc, high, sarsa)



def ch06_instrument_log(term) -> bool:
    """Cells "grid_data" and "q6_instrument" on the term's first dock-grid log (GRID_SEEDS[0]),
    as the text describes it: no trajectory from a start cell reaches the goal, the ones that
    do all start on the bottom row, most logged actions in the band of start rows go right,
    and every start cell has an action the log never took (so the visible check's max over
    all actions reads a fantasy, above 1, at every start)."""
    from labkit.stitching import RIGHT
    log = _ch06_log(_ch06_grid_seeds(term)[0])
    data, env = log["data"], log["env"]
    obs, act = data["observations"], data["actions"]
    ends = np.flatnonzero(data["terminals"] | data["timeouts"])
    firsts = obs[np.r_[0, ends[:-1] + 1]]                                      # (N,) each trajectory's start
    to_goal = np.isin(ends, np.flatnonzero(data["next_observations"] == env.goal))
    in_band = np.isin([env.cell_of(s)[1] for s in obs], env.band)
    return bool(not np.isin(firsts[to_goal], env.starts).any() and to_goal.any()
                and all(env.cell_of(s)[1] == 0 for s in firsts[to_goal])
                and np.mean(act[in_band] == RIGHT) > 0.5
                and not log["logged"][list(env.starts)].all(axis=1).any())


def ch06_cloning_docks(term) -> bool:
    """The text after "q7_grid": cloning copies the majority and goes to the dock. Over the ten
    logs at least 90% of cloning's walks from the starts end at the dock (not stuck, not at
    the goal)."""
    docked = []
    for seed in _ch06_grid_seeds(term):
        log = _ch06_log(seed)
        env, policy = log["env"], ch06_awr_policy(log, *_ch06_run(seed, CH06_TAU), 0.0)
        for start in env.starts:
            s = int(start)
            for _ in range(min(CH06_GRID_STEPS, env.max_steps)):
                s = int(env.next_state[s, policy[s]])
                if s == env.goal or s in env.docks:
                    break
            docked.append(s in env.docks)
    return bool(np.mean(docked) >= 0.9)

# --- Chapter 6: the lucky-transition trap ----------------------------------------------
# The coin-flip log exactly as cell "trap_run" draws it: iql.lucky_dataset(seed) with seed =
# term_rng("ch06-lucky-log").integers(2**31). Every middle state has one action and one reward,
# so both backups are solved here in closed form: the one-network expectile of the gamble's
# targets gamma * {1 (lucky), 0} is gamma * tau p / (tau p + (1 - tau)(1 - p)), p the log's
# lucky share; IQL's Q step averages them, gamma * p; Q(start, safe) = gamma * 0.5 for both.
CH06_LUCKY_TAUS = (0.5, 0.6, 0.7, 0.8, 0.9)                 # the cell's LUCKY_TAUS
CH06_LUCKY_MARGIN = 0.02   # every preference the text states holds by this much (no near-ties)


def _ch06_lucky_seed(term) -> int:
    from labkit.term import term_rng
    return int(term_rng("ch06-lucky-log", term).integers(2**31))


@lru_cache(maxsize=4096)
def _ch06_lucky(seed: int) -> dict:
    from labkit import iql
    data = iql.lucky_dataset(seed=seed)
    start = data["observations"] == iql.LUCKY_START
    n_gambles = int(np.sum(start & (data["actions"] == iql.GAMBLE)))
    p = float(np.sum(start & (data["next_observations"] == iql.LUCKY_JACKPOT))) / n_gambles
    taus = np.array(CH06_LUCKY_TAUS)
    safe = CH06_GAMMA * iql.STEADY_REWARD
    one = CH06_GAMMA * taus * p / (taus * p + (1.0 - taus) * (1.0 - p))
    return {"share": p, "safe": safe, "one_network": one, "iql": CH06_GAMMA * p, "taus": taus}


def ch06_lucky_world(term) -> dict:
    """Cell "trap_run"'s numbers in ``term``: the lucky share, Q(start, safe), the one-network
    Q(start, gamble) at each tau (T,), IQL's Q(start, gamble) (the same at every tau)."""
    return _ch06_lucky(_ch06_lucky_seed(term))


def ch06_lucky_trap(term) -> bool:
    """Cell "q11_trap" and the text after it: some gambles were lucky; at tau = 0.5 the
    one-network backup prefers safe, at tau = 0.9 the gamble; IQL's Q(start, gamble) (gamma
    times the log's lucky share) is below Q(start, safe), so it prefers safe at every tau
    (and its AWR pick is safe: both actions are logged equally often). Each by CH06_LUCKY_MARGIN."""
    w = ch06_lucky_world(term)
    hi, lo = CH06_LUCKY_TAUS.index(CH06_TAU), CH06_LUCKY_TAUS.index(CH06_TAU_SARSA)
    return bool(w["share"] > 0 and w["safe"] - w["one_network"][lo] >= CH06_LUCKY_MARGIN
                and w["one_network"][hi] - w["safe"] >= CH06_LUCKY_MARGIN
                and w["safe"] - w["iql"] >= CH06_LUCKY_MARGIN)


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


# --- Chapter 7: the lecture's assertion on ten logs --------------------------------------
# The world exactly as the lab's cells "world" and "seeds_run" draw it: showcase.make_world,
# i.e. DoseBandit.random(term_rng("ch07-world")) with log_seed term_seed("ch07-log"), and its
# logs collect_log(LOG_SIZE, seed) for SEEDS 0 ... 9. The ridge value model (TODO 1), the
# greedy and the support-constrained policy (TODOs 2, 3), the scoring (TODO 4) and
# compare_policies (TODO 5) are written here again, op for op as the reference.
CH07_SEEDS = np.arange(10)      # cell "seeds_run"


def _ch07_seeds(term) -> tuple[int, int]:
    from labkit.term import term_seed
    return term_seed("ch07-world", term), term_seed("ch07-log", term)


def ch07_greedy(q_hat, log) -> np.ndarray:
    """TODO 2: the argmax of the model over all actions (the log is not used)."""
    return np.argmax(q_hat, axis=1)


def ch07_constrained(q_hat, log) -> np.ndarray:
    """TODO 3: the argmax of the model over the actions logged in each context."""
    covered = np.zeros(q_hat.shape, dtype=bool)
    covered[log["observations"], log["actions"]] = True
    return np.argmax(np.where(covered, q_hat, -np.inf), axis=1)


def ch07_compare(log, true_reward, context_probs, ridge, greedy=ch07_greedy) -> np.ndarray:
    """TODO 5 (with TODOs 1 and 4): [[J-hat(greedy), J(greedy)], [J-hat(constrained), J(constrained)]]."""
    from labkit import showcase
    X, A = true_reward.shape
    phi = showcase.features(log["observations"], log["actions"])
    w = np.linalg.solve(phi.T @ phi + ridge * np.eye(phi.shape[1]), phi.T @ np.asarray(log["rewards"], dtype=float))
    contexts, actions = np.meshgrid(np.arange(X), np.arange(A), indexing="ij")
    q_hat = showcase.features(contexts, actions) @ w
    value = lambda pi, table: float(np.sum(context_probs * table[np.arange(len(pi)), pi]))
    return np.array([[value(pi, q_hat), value(pi, true_reward)]
                     for pi in (greedy(q_hat, log), ch07_constrained(q_hat, log))])


@lru_cache(maxsize=4096)
def _ch07_results(world_seed: int, log_seed: int) -> np.ndarray:
    """Cell "seeds_run"'s results (10, 2, 2) for the world of these seeds."""
    from labkit import showcase
    world = showcase.DoseBandit.random(np.random.default_rng(world_seed), log_seed=log_seed)   # = make_world
    return np.array([ch07_compare(world.collect_log(n=showcase.LOG_SIZE, seed=int(s)), world.true_reward,
                                  world.context_probs, showcase.RIDGE) for s in CH07_SEEDS])


def ch07_results(term) -> np.ndarray:
    return _ch07_results(*_ch07_seeds(term))


def ch07_q6_assertion(results) -> bool:
    """The three asserts of cell "q6_assertion" on results (S, 2, 2)."""
    return bool(np.all(results[:, 0, 0] >= results[:, 1, 0] - 1e-9) and np.all(results[:, 0, 0] > results[:, 1, 0])
                and np.all(results[:, 1, 1] > results[:, 0, 1]))


def ch07_ten_logs(term) -> bool:
    """Cell "q6_assertion" (visible check) and section 6: on each of the ten logs the greedy
    policy's estimate is higher than the constrained one's, and its true reward lower."""
    return ch07_q6_assertion(ch07_results(term))



def ch07_differ(results) -> bool:
    """Section 6's text on results (S, 2, 2): the logs differ, and the constrained policy's true
    value is not the same on all ten (a log of LOG_SIZE = 100 sometimes misses a group's
    least-chosen, top dose)."""
    return bool(np.ptp(results[:, 1, 1]) > 1e-9)


def ch07_logs_differ(term) -> bool:
    return ch07_differ(ch07_results(term))


def ch07_promises_and_doctors(results, doctors: float) -> bool:
    """Section 6's closing text and Question 2 on results (S, 2, 2): on every log the constrained
    policy's promise is off by less than half as much as the greedy one's, and it earns more
    true reward than the doctors (``doctors``: world.behaviour_value())."""
    greedy_error = np.abs(results[:, 0, 0] - results[:, 0, 1])
    constrained_error = np.abs(results[:, 1, 0] - results[:, 1, 1])
    return bool(np.all(constrained_error < 0.5 * greedy_error) and np.all(results[:, 1, 1] > doctors))


def ch07_honest_and_better(term) -> bool:
    from labkit import showcase
    world_seed, log_seed = _ch07_seeds(term)
    world = showcase.DoseBandit.random(np.random.default_rng(world_seed), log_seed=log_seed)
    return ch07_promises_and_doctors(ch07_results(term), world.behaviour_value())

# --- Chapter 8: Diffuser ------------------------------------------------------------------
# The world exactly as the lab's given cells draw it: the term's log and denoiser
# (data/ch08_denoiser.npz, trained from the seed of "data:ch08_denoiser"; the lecture term
# keeps TRAINED's own seed), the optimiser's N_OPT restarts (cell "optimiser"), N_PLANS plans
# from the noise of term_rng("ch08-plans") (cell "plans_run"), the first N_GUIDED of them
# guided at GUIDES' scales (cell "guided_run"). The lab's TODOs (reverse step, inpainting
# sampler, guided step) are written here again. The network is trained once per term and
# kept in the term's trained cache, where `build --term` finds it.
CH08_OPT, CH08_PLANS, CH08_GUIDED = 10, 40, 12
CH08_GENTLE, CH08_STRONG = 0.05, 2.0
CH08_MARGIN = 0.5             # q5_rates: the diffuser's rates beat the optimiser's by this much


def _ch08_seed(term) -> int:
    from labkit.datasets import TRAINED
    from labkit.term import term_seed
    return term_seed("data:ch08_denoiser", term) if term.seed else TRAINED["ch08_denoiser"][1]["seed"]


class NotTrained(Exception):
    """A trained claim's network is not built for the term, and training was not asked for."""


TRAIN = True     # False: a trained claim whose network is not built raises NotTrained (see sweep)


def ch08_checkpoint(term) -> dict:
    """The term's trained denoiser checkpoint: data/'s when it was built for this term, seed
    and version (what the labs load), else the term's trained cache's, else trained now
    (about a minute) into that cache by labkit.datasets.write_all."""
    import json
    from autograder.course import DATA
    from autograder.terms import trained_cache
    from labkit import datasets
    name = "ch08_denoiser"
    expected = datasets.expected_entry(name, term)

    def built(folder):
        manifest = folder / "manifest.json"
        return datasets._reusable(name, folder, json.loads(manifest.read_text()) if manifest.exists() else {},
                                  expected)
    folder = next((f for f in (DATA, trained_cache(term)) if built(f)), None)
    if folder is None:
        if not TRAIN:
            raise NotTrained(f"{name} of term {term.name}")
        folder = trained_cache(term)
        datasets.write_all(folder, names=[name], term=term)
    with np.load(folder / f"{name}.npz") as npz:
        return {k: npz[k] for k in npz.files}


def ch08_is_built(term) -> bool:
    """Whether the term's denoiser is there already (data/ or the trained cache)."""
    global TRAIN
    TRAIN, before = False, TRAIN
    try:
        ch08_checkpoint(term)
        return True
    except NotTrained:
        return False
    finally:
        TRAIN = before


def ch08_plans(eps_model, noise_T, noise_z, scale: float = 0.0) -> np.ndarray:
    """(N, H, 2) plans: the DDPM reverse chain from each x_T, start and goal inpainted after
    every step, each step's mean moved by scale * sigma_t^2 * grad J(mu_t) (0: no guidance)."""
    from labkit import diffuser
    betas, alpha_bar = diffuser.cosine_schedule()
    x = np.array(noise_T, dtype=float)                                          # (N, H, 2)
    x[:, 0], x[:, -1] = diffuser.START, diffuser.GOAL
    for t in range(len(betas) - 1, -1, -1):
        ab_prev = 1.0 if t == 0 else alpha_bar[t - 1]
        mean = (x - betas[t] / np.sqrt(1 - alpha_bar[t]) * eps_model(x, np.full(len(x), t))) / np.sqrt(1 - betas[t])
        var = betas[t] * (1 - ab_prev) / (1 - alpha_bar[t])
        if scale:
            mean = mean + scale * var * np.array([diffuser.goal_return_grad(m) for m in mean])
        x = mean + np.sqrt(var) * noise_z[:, t]
        x[:, 0], x[:, -1] = diffuser.START, diffuser.GOAL
    return x


@lru_cache(maxsize=64)
def _ch08_log(seed: int) -> dict:
    """What the log alone decides: trips near both ends, the optimiser's plans and rates."""
    from labkit import diffuser
    trips = diffuser.make_trajectories(seed).astype(np.float32).astype(float)
    near = lambda q: (np.linalg.norm(trips - q, axis=2) < diffuser.NEAR).any(axis=1)
    W = diffuser.fit_dynamics(diffuser.transitions(trips))
    plans = np.array([diffuser.optimise_plan(W, seed=s) for s in range(CH08_OPT)])
    return {"near_both": int((near(diffuser.START) & near(diffuser.GOAL)).sum()), "plans": plans,
            "rates": diffuser.score_plans(plans)}


def ch08_log_fools_the_optimiser(term) -> bool:
    """Cells "setup" and "optimiser": no logged trip passes near both the start and the goal;
    the optimiser's plan has points inside the wall and, followed in the real maze, does not
    reach the goal."""
    from labkit import diffuser
    log = _ch08_log(_ch08_seed(term))
    plan = log["plans"][0]
    return bool(log["near_both"] == 0 and diffuser.wall_fraction(plan) > 0 and not diffuser.reaches_goal(plan))


@lru_cache(maxsize=64)
def ch08_world(term) -> dict:
    """The term's sampled plans, scored (trains the term's denoiser on first use)."""
    from labkit import diffuser
    from labkit.term import term_rng
    eps_model = diffuser.load_denoiser(ch08_checkpoint(term))
    rng = term_rng("ch08-plans", term)
    H, T = diffuser.HORIZON, diffuser.N_DIFFUSION
    noise_T, noise_z = rng.normal(size=(CH08_PLANS, H, 2)), rng.normal(size=(CH08_PLANS, T, H, 2))
    plans = ch08_plans(eps_model, noise_T, noise_z)
    k = CH08_GUIDED
    guided = {s: ch08_plans(eps_model, noise_T[:k], noise_z[:k], s) for s in (CH08_GENTLE, CH08_STRONG)}
    return {"rates": diffuser.score_plans(plans),
            "guide": {0.0: diffuser.score_plans(plans[:k]), **{s: diffuser.score_plans(p) for s, p in guided.items()}},
            "return": {s: float(np.mean([diffuser.goal_return(p) for p in ps]))
                       for s, ps in ((0.0, plans[:k]), *guided.items())}}


def ch08_diffuser_beats_optimiser(term) -> bool:
    """Cell "q5_rates" (visible check): the sampled plans reach the goal and stay in free space
    each at least CH08_MARGIN more often than the optimiser's restarts."""
    mine, theirs = ch08_world(term)["rates"], _ch08_log(_ch08_seed(term))["rates"]
    return all(mine[k] >= theirs[k] + CH08_MARGIN for k in ("reach", "free"))


def ch08_guides(term) -> bool:
    """Cell "guided_run", Question 2 and "What to remember": the gentle guide raises the goal
    return J over no guide; the strong guide puts more plan points inside walls and fewer
    plans in free space than no guide ("plans cut into the wall again")."""
    world = ch08_world(term)
    g, ret = world["guide"], world["return"]
    return bool(ret[CH08_GENTLE] > ret[0.0] and g[CH08_STRONG]["in_wall"] > g[0.0]["in_wall"]
                and g[CH08_STRONG]["free"] < g[0.0]["free"])


# --- Chapter 9: the capstone -------------------------------------------------------------
# The world exactly as the lab's given cells draw it: the term's maze log (data/ch09_maze.npz,
# built by labkit.datasets from the seed of "data:ch09_maze"; the lecture term keeps
# GENERATORS' own seed), SEED = term_int("ch09-seed", 0, 0, 10**6) (cell "references"), the
# five given methods' loops of labkit.capstone, and the cells "references", "benchmark_run",
# "beliefs", "leash_sweep" and "demo". The lab's TODOs (normalised_score, evaluate,
# results_table, and the re-entered cql_penalty, awr_weights and awr_policy that capstone.cql_q
# and capstone.iql_awr call) are written here again; evaluate replays the same two random streams as MazeEnv + TablePolicy (the env's
# reset(seed) is default_rng(seed), one draw per step; the actor's own generator, one draw
# per step in a stochastic row) without the Gymnasium overhead, so a term costs ~0.2 s.
# The sweeps of cell "leash_sweep" (the leash over 5 settings, CQL's alpha over 4, 3 seeds each)
# cost about as much again as the benchmark (~2 s a term, most of it CQL's gradient steps).
CH09_SEEDS, CH09_EPISODES, CH09_REFERENCE_EPISODES = 5, 40, 200     # cells "benchmark_run", "references"
CH09_FAR_BELOW = 30.0         # q6_benchmark: "BC should score far below CQL and IQL" (by 30 points)
CH09_DEMO_EPISODES, CH09_DEMO_SEED = 6, 10_000                     # capstone.drive_demo's defaults
CH09_BC, CH09_NAIVE, CH09_PC = "BC", "naive FQI", "policy constraint"
CH09_CQL, CH09_IQL = "CQL", "IQL"
CH09_LEASHES, CH09_ALPHAS, CH09_SWEEP_SEEDS = (0.0, 0.25, 0.5, 0.75, 1.0), (0.0, 0.1, 1.0, 10.0), 3
CH09_TIE = 5.0                # section 8: CQL and IQL "within a few points of each other" (5)


def ch09_cql_penalty(q_values, actions, alpha):
    """TODO 4 (cql_penalty, chapter 5's CQL(H) regulariser): alpha * mean(logsumexp - Q(s, a_data))."""
    import torch
    return alpha * (torch.logsumexp(q_values, dim=1) - q_values.gather(1, actions.view(-1, 1)).squeeze(1)).mean()


def ch09_awr_weights(q, v, observations, actions, beta, w_max=100.0):
    """TODO 5 (awr_weights): min(exp(beta * (Q - V)), w_max) at the logged pairs."""
    return np.minimum(np.exp(beta * (q[observations, actions] - np.asarray(v)[observations])), w_max)


def ch09_awr_policy(weights, observations, actions, n_states, n_actions):
    """TODO 5 (awr_policy): weighted counts per state, uniform where the log never acts."""
    mass = np.zeros((n_states, n_actions))
    np.add.at(mass, (observations, actions), weights)
    total = mass.sum(axis=1, keepdims=True)
    return np.where(total > 0, mass / np.where(total > 0, total, 1.0), 1.0 / n_actions)


def _ch09_train(data: dict) -> dict:
    from labkit import capstone as C
    return C.train_all(data, ch09_cql_penalty, ch09_awr_weights, ch09_awr_policy)


def _ch09_seeds(term) -> tuple[int, int]:
    """(the log's generator seed, -1 for GENERATORS' own; the benchmark's first seed SEED)."""
    from labkit.term import term_int, term_seed
    return (term_seed("data:ch09_maze", term) if term.seed else -1), term_int("ch09-seed", 0, 0, 10**6, term)


@lru_cache(maxsize=256)
def _ch09_data(seed: int) -> dict:
    from labkit import datasets
    generator, kwargs = datasets.GENERATORS["ch09_maze"]
    return datasets.resolve(generator)(**(kwargs if seed < 0 else {**kwargs, "seed": seed}))


def ch09_evaluate(table, policy_seed: int, n_episodes: int, seed: int, paths: bool = False):
    """TODO 2 (evaluate) of ``TablePolicy(table, policy_seed)`` in ``MazeEnv()``, replayed:
    (n_episodes,) the undiscounted returns, the same numbers as the lab's loop; with
    ``paths`` also every episode's visited cells (as capstone.PathRecorder keeps them)."""
    from bisect import bisect_right
    from labkit import capstone as C
    table = np.asarray(table, float)
    cdf = np.cumsum(table, axis=1)
    cdf[:, -1] = 1.0
    cdf = cdf.tolist()
    fixed = [int(row.argmax()) if row.max() == 1.0 else None for row in table]
    horizon = int(n_episodes) * C.MAX_STEPS
    slips = np.random.default_rng(int(seed)).random(horizon).tolist()           # env.np_random
    draws = np.random.default_rng(int(policy_seed)).random(horizon).tolist()    # the actor's
    nxt, goal, start, slip, limit = C.NEXT_STATE.tolist(), C.GOAL, C.START, C.SLIP, C.MAX_STEPS
    out, walks, k, j = np.zeros(int(n_episodes)), [], 0, 0
    for e in range(int(n_episodes)):
        s, t, walk = start, 0, [start]
        while True:
            a = fixed[s]
            if a is None:
                a, j = bisect_right(cdf[s], draws[j]), j + 1
            if slips[k] >= slip:
                s = nxt[s][a]
            k, t = k + 1, t + 1
            if paths:
                walk.append(s)
            if s == goal or t >= limit:
                break
        out[e] = -float(t)
        walks.append(walk)
    return (out, walks) if paths else out


def ch09_score(returns, r_random, r_expert) -> np.ndarray:
    """TODO 1 (normalised_score)."""
    return 100.0 * (np.asarray(returns, float) - float(r_random)) / (float(r_expert) - float(r_random))


def ch09_table(scores) -> tuple[np.ndarray, np.ndarray]:
    """TODO 3 (results_table): mean and std (ddof=0) over seeds of the per-seed mean scores."""
    per_seed = np.asarray(scores, float).mean(axis=2)
    return per_seed.mean(axis=1), per_seed.std(axis=1)


@lru_cache(maxsize=256)
def _ch09_references(first: int) -> tuple[float, float]:
    """Cell "references": (r_random, r_expert) for the term's SEED."""
    from labkit import capstone as C
    return (float(ch09_evaluate(C.random_table(), first, CH09_REFERENCE_EPISODES, first).mean()),
            float(ch09_evaluate(C.expert_table(), first, CH09_REFERENCE_EPISODES, first + 1).mean()))


@lru_cache(maxsize=256)
def _ch09_benchmark(data_seed: int, first: int) -> dict:
    """Cell "benchmark_run": returns (M, K, E), scores, score_mean, score_std (order of METHODS)."""
    from labkit import capstone as C
    data, names = _ch09_data(data_seed), list(C.METHODS)
    r_random, r_expert = _ch09_references(first)
    returns = np.zeros((len(names), CH09_SEEDS, CH09_EPISODES))
    for j, seed in enumerate(first + np.arange(CH09_SEEDS)):
        trained = _ch09_train(C.bootstrap(data, int(seed)))
        for i, name in enumerate(names):
            returns[i, j] = ch09_evaluate(trained[name][0], int(seed), CH09_EPISODES, int(seed) + 1000)
    scores = ch09_score(returns, r_random, r_expert)
    mean, std = ch09_table(scores)
    return {"names": names, "returns": returns, "scores": scores, "mean": mean, "std": std,
            "r_random": r_random, "r_expert": r_expert}


@lru_cache(maxsize=256)
def _ch09_full(data_seed: int) -> dict:
    """Cell "beliefs" and the demo: every method trained on the whole log."""
    return _ch09_train(_ch09_data(data_seed))


@lru_cache(maxsize=256)
def _ch09_sweeps(data_seed: int, first: int) -> dict:
    """Cell "leash_sweep": {"leash": [(mean, std)] per CH09_LEASHES, "alpha": [...] per CH09_ALPHAS},
    each over the bootstrap resamples of the first 3 seeds."""
    from labkit import capstone as C
    data = _ch09_data(data_seed)
    r_random, r_expert = _ch09_references(first)

    def score(train):
        per_episode = np.zeros((1, CH09_SWEEP_SEEDS, CH09_EPISODES))
        for j, seed in enumerate(first + np.arange(CH09_SWEEP_SEEDS)):
            policy = train(C.bootstrap(data, int(seed)))
            per_episode[0, j] = ch09_score(ch09_evaluate(policy, int(seed), CH09_EPISODES, int(seed) + 1000),
                                           r_random, r_expert)
        m, s = ch09_table(per_episode)
        return float(m[0]), float(s[0])
    return {"leash": [score(lambda d: C.leashed_policy(C.LogTables.from_log(d), eps)[0]) for eps in CH09_LEASHES],
            "alpha": [score(lambda d: C.cql_q(d, ch09_cql_penalty, alpha)[0]) for alpha in CH09_ALPHAS]}


@lru_cache(maxsize=256)
def _ch09_beliefs(data_seed: int, first: int) -> dict:
    """Cell "beliefs": {name: (believed Q(S, its action), its episodes' mean discounted worth)}."""
    from labkit import capstone as C
    out = {}
    for name, (policy, q) in _ch09_full(data_seed).items():
        a = int(policy[C.START].argmax())
        steps = -ch09_evaluate(policy, first, CH09_EPISODES, first + 2000)
        out[name] = (float(q[C.START, a]), float(np.mean(-(1 - C.GAMMA ** steps) / (1 - C.GAMMA))))
    return out


def ch09_log_stitches(term) -> bool:
    """Section 2's text and cell "maze_world": the log has 32 trajectories, none from S to G,
    and at J it turns towards the dead end D more than 1.5 times as often as towards G ("about
    twice as often"), though it does take the turn towards G; so BC's mode at J is the turn to D."""
    from labkit import capstone as C
    data = _ch09_data(_ch09_seeds(term)[0])
    traj = C.trajectory_ids(data)
    for k in range(int(traj.max()) + 1):
        visits = np.r_[data["observations"][traj == k][:1], data["next_observations"][traj == k]]
        if visits[0] == C.START and C.GOAL in visits:
            return False
    counts = C.LogTables.from_log(data).counts
    to_dead_end = C.shortest_path_actions(C.DEAD_END)[C.JUNCTION]
    to_goal = C.shortest_path_actions(C.GOAL)[C.JUNCTION]
    return bool(traj.max() + 1 == sum(n for _, _, n in C.PIECES)
                and counts[C.JUNCTION, to_dead_end] > 1.5 * counts[C.JUNCTION, to_goal] > 0
                and _ch09_full(_ch09_seeds(term)[0])[CH09_BC][0][C.JUNCTION].argmax() == to_dead_end)


def ch09_ranking(term) -> bool:
    """Cell "q6_benchmark" (visible checks), the text after cell "references" and section 8:
    the references are sane (-100 <= random < expert < -24) and the random policy never finds G
    (its return is the time limit, -100); on the mean over 5 seeds BC < policy constraint < CQL
    and IQL, BC by more than 30 points below both; CQL and IQL come close to the expert (over 90)."""
    from labkit import capstone as C
    b = _ch09_benchmark(*_ch09_seeds(term))
    score = dict(zip(b["names"], b["mean"]))
    bc, pc, top = score[CH09_BC], score[CH09_PC], min(score[CH09_CQL], score[CH09_IQL])
    return bool(-100.0 <= b["r_random"] < b["r_expert"] < -24.0 and b["r_random"] == -C.MAX_STEPS
                and bc < pc < top and bc + CH09_FAR_BELOW < top and top > 90.0)


def ch09_tie(term) -> bool:
    """Section 8: "CQL versus IQL: a tie. Both reach the expert's level, within a few points of
    each other": on the mean over 5 seeds both over 90 and less than 5 points apart."""
    b = _ch09_benchmark(*_ch09_seeds(term))
    score = dict(zip(b["names"], b["mean"]))
    return bool(min(score[CH09_CQL], score[CH09_IQL]) > 90.0
                and abs(score[CH09_CQL] - score[CH09_IQL]) < CH09_TIE)


def ch09_leash_sweep(term) -> bool:
    """The text before cell "leash_sweep": at eps = 1 the constraint "scores as well as CQL and
    IQL" (over 90, within 5 points of CQL at alpha = 1 on the same 3 seeds), and the leash at 0.5
    scores below it (the benchmark's ordering holds for a moderate leash, not for every leash)."""
    s = _ch09_sweeps(*_ch09_seeds(term))
    leash = dict(zip(CH09_LEASHES, (m for m, _ in s["leash"])))
    cql = dict(zip(CH09_ALPHAS, (m for m, _ in s["alpha"])))
    return bool(leash[1.0] > 90.0 and abs(leash[1.0] - cql[1.0]) < CH09_TIE and leash[0.5] < leash[1.0] - CH09_TIE)


def ch09_alpha_sweep(term) -> bool:
    """The text before cell "leash_sweep" on CQL's strength: alpha = 0 is naive FQI (under 10), a
    small alpha (0.1 and 1) is enough (over 90), a large one (10) is over-conservative (under 10),
    and trained on the whole log at alpha = 10 CQL takes the log's favourite turn at J, towards D."""
    from labkit import capstone as C
    s = _ch09_sweeps(*_ch09_seeds(term))
    cql = dict(zip(CH09_ALPHAS, (m for m, _ in s["alpha"])))
    data = _ch09_data(_ch09_seeds(term)[0])
    strong = C.cql_q(data, ch09_cql_penalty, 10.0)[0]
    to_dead_end = C.shortest_path_actions(C.DEAD_END)[C.JUNCTION]
    return bool(cql[0.0] < 10.0 and cql[0.1] > 90.0 and cql[1.0] > 90.0 and cql[10.0] < 10.0
                and strong[C.JUNCTION].argmax() == to_dead_end)


def ch09_no_stitching(term) -> bool:
    """Section 8: BC "scores about as well as the random policy" (nothing in imitation can
    prefer the rarer turn towards G) and naive FQI "never even leaves the start area": on the
    mean over the 5 seeds both score under 10. (A bootstrap resample with more turns to G than
    to D at J makes BC the expert, scoring ~100 on that seed.)"""
    b = _ch09_benchmark(*_ch09_seeds(term))
    score = dict(zip(b["names"], b["mean"]))
    return bool(score[CH09_BC] < 10.0 and score[CH09_NAIVE] < 10.0)


def ch09_beliefs(term) -> bool:
    """Cell "beliefs" and the text after it: naive FQI believes the start is almost free (Q(S,
    its action) above -5) while every one of its episodes runs out the time limit (worth
    -(1 - gamma^100) / (1 - gamma) = -63.4, the worst an episode can be worth); CQL and IQL
    believe less than their episodes are worth (they under-promise)."""
    from labkit import capstone as C
    w = _ch09_beliefs(*_ch09_seeds(term))
    believed, worth = w[CH09_NAIVE]
    worst = -(1 - C.GAMMA ** C.MAX_STEPS) / (1 - C.GAMMA)
    return bool(believed > -5.0 and abs(worth - worst) < 1e-9
                and all(w[n][0] < w[n][1] for n in (CH09_CQL, CH09_IQL)))


def ch09_believe_and_drive(term) -> bool:
    """Cell "beliefs" and the demo together (what each value method believes, what it does)."""
    return ch09_beliefs(term) and ch09_demo(term)


def ch09_demo(term) -> bool:
    return _ch09_demo(_ch09_seeds(term)[0])


@lru_cache(maxsize=256)
def _ch09_demo(data_seed: int) -> bool:
    """The "Watch them drive" demo (trained on the whole log, its 6 episodes from seed 10,000)
    and the text before it: BC never reaches G; naive FQI runs every episode to the time limit,
    stuck in the start area (S or next to it) pushing into a wall; CQL and IQL reach G in every
    episode."""
    from labkit import capstone as C
    full = _ch09_full(data_seed)
    walks = {name: ch09_evaluate(policy, 0, CH09_DEMO_EPISODES, CH09_DEMO_SEED, paths=True)[1]
             for name, (policy, _) in full.items()}
    naive, near_start = full[CH09_NAIVE][0], C.distances_to(C.START) <= 1
    stuck = all(len(w) == C.MAX_STEPS + 1 and near_start[w[-1]]
                and C.NEXT_STATE[w[-1], int(naive[w[-1]].argmax())] == w[-1] for w in walks[CH09_NAIVE])
    return bool(stuck and all(w[-1] != C.GOAL for w in walks[CH09_BC])
                and all(w[-1] == C.GOAL for n in (CH09_CQL, CH09_IQL) for w in walks[n]))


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
    Claim("ch01_stitching", "on the ten gridworld logs offline RL reaches the goal from >= 90% of the starts, "
          "BC from <= 20% (visible check q5_grid)", ("ch01-grid",), ch01_grid_stitches),
    Claim("ch01_stitching", "on the term's plotted log no trajectory from a start reaches the goal, yet offline "
          "RL reaches it from every start and BC from none", ("ch01-grid",), ch01_plotted_log),
    Claim("ch02_ood_overestimation", "on the corridor log naive FQI ends above r_max/(1-gamma) and keeps "
          "growing after iteration 5, in-data FQI never exceeds it (visible check q6_spiral)",
          ("data:ch02_corridor",), ch02_spiral),
    Claim("ch02_ood_overestimation", "naive FQI ends above the bound for at least 18 of 20 random first "
          "layers, in-data FQI for none", ("data:ch02_corridor",), ch02_not_one_network),
    Claim("ch02_ood_overestimation", "the share of naive backups whose greedy next action lies outside the "
          "data ends higher than after the first fit and is >= 80% from the third fit on; after the fifth fit the "
          "greedy pick's lead over the best logged action beats its value two fits before (cell fqi_greedy, "
          "visible check q6_spiral)",
          ("data:ch02_corridor",), ch02_greedy_prefers_ood),
    Claim("ch03_support", "more data of the narrow pi_beta leaves the optimizer's gap above 3 and open, wide "
          "coverage closes it and picks far better (visible check q5_more_data)", ("ch03-log",),
          ch03_volume_without_coverage),
    Claim("ch03_support", "more data of the narrow pi_beta settles the gap at the endless log's (within 0.5 at "
          "n = 100,000) while the promise's spread over the ten logs shrinks five-fold (the text after "
          "q5_more_data)", ("ch03-log",), ch03_gap_settles),
    Claim("ch03_support", "the log's support is one hump; cloning has KL 0, the cautious improver a finite KL, "
          "the greedy policy OOD mass 1 and KL inf (no logged action in its bin)", ("ch03-log",), ch03_shift_table),
    Claim("ch04_policy_constraints", "the greedy policy on the learned Q leaves the data in every state "
          "and earns less than imitation", ("ch04-problem", "ch04-log"), ch04_greedy_collapses),
    Claim("ch04_policy_constraints", "the best KL leash lies strictly inside the epsilon sweep and beats "
          "imitation by 0.3, epsilon = 0.01 stays near imitation", ("ch04-problem", "ch04-log"), ch04_sweet_spot),
    Claim("ch04_policy_constraints", "loosening the leash only adds OOD mass and promise, and past the "
          "sweet spot the true return falls to the greedy collapse", ("ch04-problem", "ch04-log"), ch04_too_loose),
    Claim("ch04_policy_constraints", "BCQ at threshold 0.1 beats threshold 1 in support, and at 1e-4 it is "
          "the greedy policy again", ("ch04-problem", "ch04-log"), ch04_bcq_thresholds),
    Claim("ch04_policy_constraints", "on the corridor the naive backup grows every iteration past r_max/(1-gamma) "
          "(within ten), the constrained one stays under it; the naive greedy policy earns < 0, the constrained one "
          "its promise (visible check q9_spiral)", ("ch04-mdp", "ch04-mdp-log"), ch04_backup_spirals),
    Claim("ch04_policy_constraints", "broad states' best epsilon > narrow states' and the best global one, which is longer than most "
          "narrow states' best; "
          "the per-state rule log(n/20) beats the best global epsilon by 0.05, within 0.1 of the oracle",
          ("ch04-mixed", "ch04-mixed-log"), ch04_global_eps_crude),
    Claim("ch05_cql", "on the gridworld logs naive FQI never reaches the goal; tabular CQL (alpha 0.3) beats it "
          "on every log and BC on average, never below BC (visible check q5_gridworld)",
          ("ch05-gridworld-logs",), ch05_cql_wins),
    Claim("ch05_cql", "the alpha sweep: alpha 0 is naive FQI return for return, alpha 100 is imitation (within "
          "0.1 of BC) and below the sweep's best", ("ch05-gridworld-logs",), ch05_alpha_sweep),
    Claim("ch05_cql", "CQL values unseen pairs below their true value (naive FQI above) and below the best "
          "logged action in every logged cell, on every log", ("ch05-gridworld-logs",), ch05_pessimism),
    Claim("ch06_iql", "the demo's V starts at the cloud's mean and climbs toward its max with tau, over 60% "
          "of the way at 0.99", ("ch06-demo-cloud",), ch06_demo_climbs),
    Claim("ch06_iql", "on the three property samples the expectile climbs from the mean toward the max, "
          "within 1% of it at tau = 0.9999 (visible check q2b_properties)",
          ("ch06-expectile-samples",), ch06_properties),
    Claim("ch06_iql", "on the ten dock-grid logs IQL (tau 0.9) reaches the goal from >= 90% of the starts, "
          "cloning from <= 10%, and tau 0.9 beats the SARSA-style tau 0.5 (visible check q7_grid)",
          ("ch06-grid-seeds",), ch06_grid_stitches),
    Claim("ch06_iql", "on the term's first dock-grid log no trajectory from a start reaches the goal, those that "
          "do start on the bottom row, most actions in the band go right, and a max over all actions reads a "
          "fantasy at every start (visible check q6_instrument)", ("ch06-grid-seeds",), ch06_instrument_log),
    Claim("ch06_iql", "cloning copies the band's majority and goes to the dock: at least 90% of its walks from "
          "the starts of the ten logs end there", ("ch06-grid-seeds",), ch06_cloning_docks),
    Claim("ch06_iql", "on the coin-flip log the one-network expectile backup prefers safe at tau 0.5 and the lucky "
          "gamble at tau 0.9, while IQL prefers safe at every tau (visible check q11_trap)", ("ch06-lucky-log",),
          ch06_lucky_trap),
    Claim("ch07_showcase", "the value model of an endless log peaks at a never-logged dose in at "
          "least 2 groups (the greedy and the constrained policy disagree)", ("ch07-world",), ch07_world_tempts),
    Claim("ch07_showcase", "on the ten logs (seeds 0-9) the greedy policy promises more and the constrained "
          "policy earns more true reward, on every log (visible check q6_assertion)",
          ("ch07-log", "ch07-world"), ch07_ten_logs),
    Claim("ch07_showcase", "on the ten logs the constrained policy's promise is off by less than half as much as "
          "the greedy one's, and it earns more than the doctors (section 6, Question 2)",
          ("ch07-log", "ch07-world"), ch07_honest_and_better),
    Claim("ch07_showcase", "the ten logs differ: the constrained policy's true value is not the same on all "
          "ten (section 6)", ("ch07-log", "ch07-world"), ch07_logs_differ),
    Claim("ch08_diffuser", "no logged trip passes near both the start and the goal; the optimiser's plan goes "
          "through the wall and, followed, misses the goal", ("data:ch08_denoiser",), ch08_log_fools_the_optimiser),
    Claim("ch08_diffuser", "plans sampled from the trained denoiser reach the goal and stay in free space each at "
          "least 50 percentage points more often than the optimiser's (visible check q5_rates)",
          ("data:ch08_denoiser", "ch08-plans"), ch08_diffuser_beats_optimiser, trained="ch08_denoiser"),
    Claim("ch08_diffuser", "the gentle guide raises the goal return; the strong guide puts more points in walls "
          "and fewer plans in free space than no guide", ("data:ch08_denoiser", "ch08-plans"), ch08_guides,
          trained="ch08_denoiser"),
    Claim("ch09_capstone", "the maze log has no trajectory from S to G, and at J it turns to the dead end over "
          "1.5x as often as to G (so BC turns to D there)", ("data:ch09_maze",), ch09_log_stitches),
    Claim("ch09_capstone", "random never reaches G (-100); on the mean over 5 seeds BC < policy constraint < CQL "
          "and IQL, BC 30 below both, CQL and IQL over 90 (visible check q6_benchmark)",
          ("ch09-seed", "data:ch09_maze"), ch09_ranking),
    Claim("ch09_capstone", "CQL and IQL tie: both over 90 and within 5 points of each other on the mean over 5 seeds",
          ("ch09-seed", "data:ch09_maze"), ch09_tie),
    Claim("ch09_capstone", "the leash at eps = 1 scores over 90, as CQL does (within 5), and eps = 0.5 clearly below "
          "it (3 seeds)", ("ch09-seed", "data:ch09_maze"), ch09_leash_sweep),
    Claim("ch09_capstone", "CQL at alpha = 0 and 10 scores under 10, at 0.1 and 1 over 90 (3 seeds); at alpha = 10 "
          "it turns to D at J", ("ch09-seed", "data:ch09_maze"), ch09_alpha_sweep),
    Claim("ch09_capstone", "BC scores about as well as random and naive FQI never leaves the start area: both under "
          "10 on the mean over 5 seeds", ("ch09-seed", "data:ch09_maze"), ch09_no_stitching),
    Claim("ch09_capstone", "naive FQI believes the start is almost free yet every episode runs out stuck next to S; "
          "CQL and IQL believe less than they get and reach G in every demo episode, BC in none",
          ("ch09-seed", "data:ch09_maze"), ch09_believe_and_drive),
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


def _holds(name: str, claims, train: bool = True) -> tuple[list, list]:
    """In the term ``name``: does each claim hold as first drawn, and after ``choose_redraws``?
    A trained claim whose network is not built (and ``train`` is False) gives None, None."""
    global TRAIN
    from labkit.term import parse_term
    term = parse_term(name)
    untrained = [c for c in claims if not c.trained]
    redrawn, _ = choose_redraws(term, untrained)
    raw, fixed = {id(c): c.holds(term) for c in untrained}, {id(c): c.holds(redrawn) for c in untrained}
    trained = [c for c in claims if c.trained]
    if trained:
        TRAIN, before = train, TRAIN
        try:
            try:
                raw.update({id(c): c.holds(term) for c in trained})
            except NotTrained:
                raw.update({id(c): None for c in trained})
            try:
                final, _ = choose_redraws(redrawn, trained)
                fixed.update({id(c): c.holds(final) for c in trained})
            except NotTrained:
                fixed.update({id(c): None for c in trained})
        finally:
            TRAIN = before
    return [raw[id(c)] for c in claims], [fixed[id(c)] for c in claims]


def _holds_in(name: str, which: tuple[int, ...], train: bool = True) -> tuple[list, list]:
    """``_holds`` for the claims CLAIMS[i], i in ``which`` (what a worker process is sent)."""
    return _holds(name, [CLAIMS[i] for i in which], train)


def sweep(n: int, claims=CLAIMS, workers: int | None = None,
          train: bool = True) -> list[tuple[Claim, int, int, int]]:
    """For each claim over ``n`` terms: (claim, terms where it holds as first drawn, terms
    where it holds after ``choose_redraws``, terms where it was checked). The terms are
    independent, so claims of CLAIMS are checked on ``workers`` processes (default: one per
    core, at most 2). A trained claim trains the term's network on first use (about a
    minute, then cached); ``train=False`` checks it only where the network is built."""
    index = {id(c): i for i, c in enumerate(CLAIMS)}
    names = sample_terms(n)
    workers = min(2, os.cpu_count() or 1) if workers is None else workers
    if all(id(c) in index for c in claims) and workers > 1 and n > 1:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        which = tuple(index[id(c)] for c in claims)
        # spawn, not fork: the caller may hold torch's or BLAS's threads
        with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            results = list(pool.map(_holds_in, names, [which] * n, [train] * n))
    else:
        results = [_holds(name, claims, train) for name in names]
    rows = []
    for k, c in enumerate(claims):
        raw, fixed = [r[k] for r, _ in results], [f[k] for _, f in results]
        rows.append((c, sum(bool(x) for x in raw), sum(bool(x) for x in fixed), sum(x is not None for x in fixed)))
    return rows
