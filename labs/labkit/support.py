"""Chapter 3's world: one state, a 1-D action axis, and a log that covers only a hump of it.

Given code for the lab `ch03_support`:

- the behaviour policy ``pi_beta``: a narrow hump (a truncated normal) over the
  action axis [-1, 1], the only actions the log ever tried;
- the true reward of every action (modest under the hump, a better peak just right
  of it, then a collapse: the "dangerous maneuvers");
- ``sample_log``: logged (action, noisy reward) pairs, from the narrow hump or from a
  wide logger that tried every action (the "more data" experiment's generator);
- a learned reward model (a least-squares cubic fitted on a narrow log): accurate
  under the hump, wild outside it;
- plotting helpers and the lecture's demo "Data coverage vs the policy's peak".

Nothing here is an answer to a TODO.
"""
from __future__ import annotations

import functools
import math

import ipywidgets as widgets
import numpy as np
from matplotlib.figure import Figure

from labkit.demos import GREY, TEAL, WARM, FigureView, StaticFallbackBox, figure_png

# --- The world ----------------------------------------------------------------------

A_MIN, A_MAX = -1.0, 1.0           # the action axis
HUMP_MEAN, HUMP_STD = -0.6, 0.15   # pi_beta: where the logger acted
NOISE_STD = 0.1                    # std of the reward noise in the log
MODEL_DEGREE = 3                   # the learned model: a cubic in the action
N_BINS = 40
BIN_EDGES = np.linspace(A_MIN, A_MAX, N_BINS + 1)       # (41,) action bins of width 0.05
BIN_CENTRES = 0.5 * (BIN_EDGES[:-1] + BIN_EDGES[1:])    # (40,)
ACTION_GRID = np.linspace(A_MIN, A_MAX, 401)            # (401,) where the optimizer searches
SUPPORT_THRESHOLD = 0.01          # a bin is in support if it holds >= 1% of the log
DEMO_LOG_SIZE, DEMO_SEED = 2000, 3


def true_reward(actions) -> np.ndarray:
    """The true (noise-free) reward of each action; same shape as ``actions``."""
    a = np.asarray(actions, dtype=float)
    return 1.5 * np.exp(-((a - 0.2) / 0.6) ** 2) - 0.5 - a - 0.5 * a ** 2


def _hump_cdf(x) -> np.ndarray:
    """P(action <= x) under the untruncated hump, elementwise."""
    z = (np.asarray(x, dtype=float) - HUMP_MEAN) / (HUMP_STD * math.sqrt(2.0))
    return 0.5 * (1.0 + np.vectorize(math.erf)(z))


_HUMP_MASS = float(_hump_cdf(A_MAX) - _hump_cdf(A_MIN))   # the part of the hump inside the axis


def pi_beta_density(actions) -> np.ndarray:
    """The logger's true action density: N(HUMP_MEAN, HUMP_STD^2) truncated to the axis."""
    a = np.asarray(actions, dtype=float)
    z = (a - HUMP_MEAN) / HUMP_STD
    inside = (a >= A_MIN) & (a <= A_MAX)
    return np.where(inside, np.exp(-0.5 * z ** 2) / (HUMP_STD * math.sqrt(2 * math.pi) * _HUMP_MASS), 0.0)


def pi_beta_bins(bin_edges=BIN_EDGES) -> np.ndarray:
    """The true pi_beta probability of each bin of ``bin_edges`` (K+1,) -> (K,)."""
    edges = np.clip(np.asarray(bin_edges, dtype=float), A_MIN, A_MAX)
    return np.diff(_hump_cdf(edges)) / _HUMP_MASS


def sample_log(n: int, coverage: str = "narrow", seed: int = 0):
    """A log of ``n`` one-step interactions: (actions (n,), rewards (n,)).

    coverage="narrow": the behaviour policy pi_beta, a hump N(HUMP_MEAN, HUMP_STD^2)
    truncated to [A_MIN, A_MAX] (redrawn until inside). coverage="wide": a logger that
    tried every action, uniform on the axis. Rewards are ``true_reward`` plus
    N(0, NOISE_STD^2) noise. The first m entries of a log of size n are a log of
    size m, so prefixes of one big log are growing datasets from the same logger.
    """
    if coverage not in ("narrow", "wide"):
        raise ValueError(f"coverage must be 'narrow' or 'wide', got {coverage!r}")
    rng = np.random.default_rng([seed, 0 if coverage == "narrow" else 1])
    if coverage == "wide":
        actions = rng.uniform(A_MIN, A_MAX, n)
    else:
        actions = rng.normal(HUMP_MEAN, HUMP_STD, n)
        outside = (actions < A_MIN) | (actions > A_MAX)
        while outside.any():
            actions[outside] = rng.normal(HUMP_MEAN, HUMP_STD, int(outside.sum()))
            outside = (actions < A_MIN) | (actions > A_MAX)
    rewards = true_reward(actions) + NOISE_STD * rng.standard_normal(n)
    return actions, rewards


def endless_log(n: int = 20_000):
    """What an endless log of the narrow pi_beta tends to: (actions (n,), rewards (n,)).

    The actions are n evenly spaced quantiles of pi_beta (so they are spread over the hump
    exactly as an endless log's are) and the rewards are their true rewards, without noise
    (an endless log's noise averages out). A model fitted to it is the limit of the models
    fitted to ever longer logs of the same pi_beta.
    """
    fine = np.linspace(A_MIN, A_MAX, 20_001)
    cdf = (_hump_cdf(fine) - _hump_cdf(A_MIN)) / _HUMP_MASS            # (fine,) from 0 to 1
    actions = np.interp((np.arange(n) + 0.5) / n, cdf, fine)
    return actions, true_reward(actions)


@functools.lru_cache(maxsize=None)
def _demo_model() -> np.polynomial.Polynomial:
    # numpy's own least-squares polynomial, not a features matrix: labkit holds no copy of a
    # TODO (chapter 0's poly_features; autograder/answers.py checks this)
    a, r = sample_log(DEMO_LOG_SIZE, "narrow", DEMO_SEED)
    return np.polynomial.Polynomial.fit(a, r, MODEL_DEGREE)


def learned_model(actions) -> np.ndarray:
    """The reward model a learner fits on a narrow log (a least-squares cubic).

    Accurate under the hump, where the log has data; free to extrapolate outside it.
    """
    a = np.asarray(actions, dtype=float)
    return _demo_model()(a)


def bin_mass(actions) -> np.ndarray:
    """The true pi_beta probability of the ``BIN_EDGES`` bin each action falls in."""
    k = np.clip(np.searchsorted(BIN_EDGES, actions, side="right") - 1, 0, N_BINS - 1)
    return pi_beta_bins()[k]


# --- The policy's optimizer, with an aggressiveness knob ----------------------------

def reach(aggressiveness: float) -> float:
    """How far from the data's centre the optimizer may move: one std at 0, the whole axis at 1."""
    full = max(A_MAX - HUMP_MEAN, HUMP_MEAN - A_MIN)
    return HUMP_STD + float(aggressiveness) * (full - HUMP_STD)


def policy_peak(aggressiveness: float) -> dict:
    """Where the optimizer lands: the learned model's argmax within ``reach``.

    Returns {"aggressiveness", "action", "promised" (model there), "true" (reward
    there), "in_support" (pi_beta's bin mass there >= SUPPORT_THRESHOLD)}.
    """
    allowed = np.abs(ACTION_GRID - HUMP_MEAN) <= reach(aggressiveness) + 1e-12
    candidates = ACTION_GRID[allowed]
    a = float(candidates[np.argmax(learned_model(candidates))])
    return {"aggressiveness": float(aggressiveness), "action": a,
            "promised": float(learned_model(np.array([a]))[0]),
            "true": float(true_reward(a)),
            "in_support": bool(bin_mass(np.array([a]))[0] >= SUPPORT_THRESHOLD)}


def peak_status(peak: dict) -> str:
    """The sentence the demo shows under the figure."""
    gap = peak["promised"] - peak["true"]
    if peak["in_support"] and abs(gap) < 0.05:
        return "Inside the hump: model and truth agree."
    if peak["in_support"]:
        return f"At the edge of the hump: the model starts to drift from the truth (gap {gap:+.2f})."
    if abs(gap) < 0.05:
        return ("Warning: the peak left the hump (πβ ≈ 0). Model and truth still happen to agree "
                "here, but nothing in the log can check it.")
    return (f"Warning: the peak left the hump (πβ ≈ 0). The model promises {peak['promised']:.2f}, "
            f"the true reward there is {peak['true']:.2f}: distributional shift.")


# --- Pictures ---------------------------------------------------------------------------

def draw_world(ax, peak: dict | None = None, title: str = "", legend: bool = True) -> None:
    """The lecture's picture: hump pi_beta, dashed true reward, warm learned model, the pick."""
    a = ACTION_GRID
    density = pi_beta_density(a)
    ax2 = ax.twinx()
    ax2.fill_between(a, density, color=TEAL, alpha=0.25, lw=0, label=r"data $\pi_\beta$")
    ax2.set_ylim(0, 2.2 * density.max())
    ax2.set_yticks([])
    ax.plot(a, true_reward(a), "--", color="black", lw=1.5, label="true reward")
    ax.plot(a, learned_model(a), color=WARM, lw=2, label="learned model")
    if peak is not None:
        ax.axvspan(max(A_MIN, HUMP_MEAN - reach(peak["aggressiveness"])),
                   min(A_MAX, HUMP_MEAN + reach(peak["aggressiveness"])), color=GREY, alpha=0.08)
        ax.plot([peak["action"]] * 2, [peak["true"], peak["promised"]], color=GREY, lw=1, ls=":")
        ax.plot(peak["action"], peak["promised"], "o", color=WARM, ms=9, mec="black",
                label=f"policy's peak: promises {peak['promised']:.2f}")
        ax.plot(peak["action"], peak["true"], "X", color="black", ms=9,
                label=f"true reward there: {peak['true']:.2f}")
    ax.set_xlim(A_MIN - 0.04, A_MAX + 0.04)
    ax.set_ylim(-2.2, 4.2)
    ax.set_xlabel("action a")
    ax.set_ylabel("reward")
    ax.set_zorder(ax2.get_zorder() + 1)
    ax.patch.set_visible(False)
    if title:
        ax.set_title(title, fontsize=9)
    if legend:
        handles = ax.get_legend_handles_labels()
        extra = ax2.get_legend_handles_labels()
        ax.legend(handles[0] + extra[0], handles[1] + extra[1], loc="upper left", fontsize=7)


def plot_behaviour(ax, bin_edges, pi_beta_hat, mask=None) -> None:
    """The estimated pi_beta as bars (teal in support, grey outside) over the true hump."""
    from matplotlib.patches import Patch

    edges = np.asarray(bin_edges, dtype=float)
    widths = np.diff(edges)
    mask = np.ones(widths.size, bool) if mask is None else np.asarray(mask, bool)
    ax.bar(edges[:-1], np.asarray(pi_beta_hat, float) / widths, width=widths, align="edge",
           color=[TEAL if m else GREY for m in mask], alpha=0.7)
    fine = np.linspace(edges[0], edges[-1], 400)
    (line,) = ax.plot(fine, pi_beta_density(fine), color="black", lw=1)
    handles = [line, Patch(color=TEAL, alpha=0.7)]
    labels = [r"true $\pi_\beta$", r"estimated $\hat\pi_\beta$" + (" (in support)" if not mask.all() else "")]
    if not mask.all():
        handles.append(Patch(color=GREY, alpha=0.7))
        labels.append("out of support")
    ax.legend(handles, labels, fontsize=8)
    ax.set(xlabel="action a", ylabel="density (probability / bin width)", xlim=(edges[0], edges[-1]))


def plot_more_data(ax, sizes, narrow, wide, best=None) -> None:
    """The log-x plot of the "more data" experiment.

    narrow, wide: (len(sizes), 2) arrays of (promised, true) at the optimizer's pick;
    best: the best true reward anywhere (drawn dotted), if given.
    """
    sizes = np.asarray(sizes)
    narrow, wide = np.asarray(narrow, float), np.asarray(wide, float)
    ax.plot(sizes, narrow[:, 0], "o-", color=WARM, label=r"narrow $\pi_\beta$: model's promise")
    ax.plot(sizes, narrow[:, 1], "x--", color=WARM, label=r"narrow $\pi_\beta$: true reward there")
    ax.plot(sizes, wide[:, 0], "o-", color=TEAL, label="wide coverage: model's promise")
    ax.plot(sizes, wide[:, 1], "x--", color=TEAL, label="wide coverage: true reward there")
    if best is not None:
        ax.axhline(best, color="black", lw=0.8, ls=":", label="best true reward anywhere")
    ax.set(xscale="log", xlabel="logged interactions n (log scale)", ylabel="reward at the optimizer's pick",
           title="Volume without coverage does not close the gap")
    ax.legend(fontsize=7, loc="upper right")


# --- The demo: data coverage vs the policy's peak --------------------------------------

SLIDER_STEP = 0.01


def coverage_demo() -> StaticFallbackBox:
    """The lecture's "Data coverage vs the policy's peak" demo of chapter 3."""
    values = np.round(np.arange(0.0, 1.0 + SLIDER_STEP / 2, SLIDER_STEP), 2)
    peaks = {float(v): policy_peak(float(v)) for v in values}     # precomputed: a move is one redraw
    view = FigureView(figsize=(6.0, 3.6))
    status = widgets.Label()
    slider = widgets.FloatSlider(value=0.0, min=0.0, max=1.0, step=SLIDER_STEP, readout_format=".2f",
                                 description="Policy aggressiveness (leave the data)",
                                 style={"description_width": "initial"},
                                 layout=widgets.Layout(width="480px"))
    state: dict = {}
    pngs: dict = {}

    def show(value):
        key = float(np.round(min(max(value, 0.0), 1.0) / SLIDER_STEP) * SLIDER_STEP)
        key = float(np.round(key, 2))
        peak = peaks[key]
        if key not in pngs:
            view.redraw(lambda fig: draw_world(fig.add_subplot(), peak,
                                               f"aggressiveness {key:.2f}: the optimizer may search the grey band"))
            pngs[key] = view.image.value
        else:
            view.image.value = pngs[key]
        state.clear()
        state.update(peak)
        status.value = peak_status(peak)

    slider.observe(lambda change: show(change["new"]), names="value")
    show(0.0)
    box = StaticFallbackBox([slider, view.image, status], snapshot=_coverage_snapshot)
    box.controls = {"aggressiveness": slider}   # for tests
    box.status = status
    box.state = state
    return box


def _coverage_snapshot() -> bytes:
    """Static story for kernel-less viewers: the optimizer at aggressiveness 0, 0.4 and 1."""
    fig = Figure(figsize=(12.0, 3.4))
    for i, alpha in enumerate((0.0, 0.4, 1.0)):
        peak = policy_peak(alpha)
        draw_world(fig.add_subplot(1, 3, i + 1), peak, f"aggressiveness {alpha:.1f}", legend=(i == 0))
    fig.tight_layout()
    return figure_png(fig)


# --- A check helper for boolean masks (the ladder of labkit.checks) ---------------------

def expect_mask(value, shape, name: str) -> np.ndarray:
    """Assert ``value`` is a boolean ndarray of ``shape``; return it (None: not implemented)."""
    if value is None:
        raise NotImplementedError(f"{name} is None: finish its TODO (assign it, or `return` the result)")
    assert isinstance(value, np.ndarray), f"{name} should return a numpy array, got {type(value).__name__}"
    assert value.shape == tuple(shape), f"{name} should have shape {tuple(shape)}, got {value.shape}"
    assert value.dtype == bool, (f"{name} should hold booleans (True = in support), got dtype {value.dtype}: "
                                 "a comparison like `x >= t` gives one")
    return value
