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


def ch02_fqi(data: dict, feature_seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(naive mean targets (n_iters,), in-data mean targets (n_iters,)) of linear fitted
    Q-iteration on the corridor log with the lab's random ReLU features (cell "fqi_run")."""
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


def ch02_not_one_network(term) -> bool:
    """Cell "fqi_seeds" ("Is that one unlucky network?"): naive FQI ends above the bound for
    at least 18 of the 20 random first layers, in-data FQI stays below it for all 20."""
    runs = _ch02_runs(_ch02_seed(term))
    return bool((runs[:, 0, -1] > CH02_BOUND).sum() >= 18 and (runs[:, 1].max(1) <= CH02_BOUND).all())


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
    Claim("ch02_ood_overestimation", "on the corridor log naive FQI ends above r_max/(1-gamma) and keeps "
          "growing after iteration 5, in-data FQI never exceeds it (visible check q6_spiral)",
          ("data:ch02_corridor",), ch02_spiral),
    Claim("ch02_ood_overestimation", "naive FQI ends above the bound for at least 18 of 20 random first "
          "layers, in-data FQI for none", ("data:ch02_corridor",), ch02_not_one_network),
    Claim("ch04_policy_constraints", "the greedy policy on the learned Q leaves the data in every state "
          "and earns less than imitation", ("ch04-problem", "ch04-log"), ch04_greedy_collapses),
    Claim("ch04_policy_constraints", "the best KL leash lies strictly inside the epsilon sweep and beats "
          "imitation by 0.3, epsilon = 0.01 stays near imitation", ("ch04-problem", "ch04-log"), ch04_sweet_spot),
    Claim("ch04_policy_constraints", "loosening the leash only adds OOD mass and promise, and past the "
          "sweet spot the true return falls to the greedy collapse", ("ch04-problem", "ch04-log"), ch04_too_loose),
    Claim("ch04_policy_constraints", "BCQ at threshold 0.1 beats threshold 1 in support, and at 1e-4 it is "
          "the greedy policy again", ("ch04-problem", "ch04-log"), ch04_bcq_thresholds),
    Claim("ch06_iql", "the demo's V starts at the cloud's mean and climbs toward its max with tau, over 60% "
          "of the way at 0.99", ("ch06-demo-cloud",), ch06_demo_climbs),
    Claim("ch06_iql", "on the three property samples the expectile climbs from the mean toward the max, "
          "within 1% of it at tau = 0.9999 (visible check q2b_properties)",
          ("ch06-expectile-samples",), ch06_properties),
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
