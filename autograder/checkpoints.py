"""Checkpoints the labs load from data/, trained by deterministic scripts kept out of labkit.

Training a network needs pieces a lab asks students to write (chapter 8's denoiser needs
the forward noising q(x_t | x_0)), so the training code lives here, with the instructor's
tools, and never ships in the student bundle. ``python -m autograder data`` runs it
through ``labkit.datasets.TRAINED`` and writes the result to data/.

A trained artefact is not byte-reproducible across CPUs: torch picks vectorised kernels at
run time (AVX-512, AVX2, plain) that sum in different orders, and 3000 Adam steps amplify
the last-bit differences. So it is built once per term, shipped, and checked by its
behaviour: ``behaviour`` measures what chapter 8 teaches (plans sampled from the denoiser
reach the goal and stay in free space) and the loss at the end of training, and
``equivalent`` compares two builds within the tolerances below, measured between this
machine's native capability (AVX-512) and ``ATEN_CPU_CAPABILITY=default``.
"""
from __future__ import annotations

import numpy as np

from labkit.diffuser import DIMS, HORIZON, N_DIFFUSION, _net_class, cosine_schedule, make_trajectories

# chapter 8's denoiser: DDPM training on the U-maze log
TRAIN_STEPS = 3000   # Adam steps (about 70 s of one thread on this 2-core x86-64, 55 s on another)
# torch threads while training: fixed, as the thread count enters the sums. Two train alone in
# 50 s instead of 70 s, but oversubscribe two cores shared with other work: two trainings side
# by side (as the suite runs them) took 116 ms a step with two threads each, 31 ms with one,
# and a first `build --term` (the labs rendered beside it) took 108 s instead of 83 s.
TRAIN_THREADS = 1
BATCH = 64           # trajectories per step
LR = 3e-3            # Adam's learning rate, cosine-annealed to 0 over TRAIN_STEPS
LOSS_WINDOW = 200    # "final loss": the mean training loss of the last LOSS_WINDOW steps
# Bump when the training (or the network) changes: a manifest entry of another version is
# stale and `build` retrains it; an entry of this version is reused (never retrained).
DENOISER_VERSION = 2

# Two builds of one checkpoint are equivalent when (measured AVX-512 vs default, seed 0:
# rates equal, final loss 5e-6 relative, weights 4.9e-4 relative L2) ...
RATE_TOL = 0.10      # ... the reach and free-space rates of sampled plans differ by at most this
LOSS_RTOL = 1e-3     # ... the final training losses agree to this relative tolerance
WEIGHT_RTOL = 1e-2   # ... ||w_a - w_b|| / ||w_a|| over all weights is at most this
N_BEHAVIOUR = 64     # plans sampled to measure the rates (fixed noise: seed 0)


def _train(trajectories, seed: int, steps: int = TRAIN_STEPS):
    """Train a denoiser on the log with the DDPM loss ||eps - eps_theta(x_t, t)||^2; deterministic.

    TRAIN_THREADS threads (on any number of cores), a fixed seed, batches in an order drawn
    from ``seed``: the same weights, bit for bit, on every run of the same torch build and CPU.
    """
    import torch
    threads = torch.get_num_threads()
    torch.set_num_threads(TRAIN_THREADS)
    try:
        torch.manual_seed(seed)
        net = _net_class()()
        opt = torch.optim.Adam(net.parameters(), lr=LR)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
        _, alpha_bar = cosine_schedule()
        ab = torch.tensor(alpha_bar, dtype=torch.float32)
        data = torch.tensor(np.asarray(trajectories), dtype=torch.float32)
        rng = np.random.default_rng(seed)
        losses = []
        for _ in range(steps):
            idx = torch.from_numpy(rng.integers(0, len(data), BATCH))
            t = torch.from_numpy(rng.integers(0, N_DIFFUSION, BATCH))
            eps = torch.from_numpy(rng.standard_normal((BATCH, HORIZON, DIMS)).astype(np.float32))
            scale = ab[t][:, None, None]
            clean = data[idx]
            noisy = torch.sqrt(scale) * clean + torch.sqrt(1 - scale) * eps       # q(x_t | x_0), batched
            # As in Diffuser's training: the network sees the endpoints as they will be at
            # planning time (clean, held fixed) and learns the noise of the points between.
            noisy[:, 0], noisy[:, -1] = clean[:, 0], clean[:, -1]
            loss = torch.mean((net(noisy, t) - eps)[:, 1:-1] ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(loss.item())
        return net, float(np.mean(losses[-LOSS_WINDOW:]))
    finally:
        torch.set_num_threads(threads)


def denoiser_checkpoint(seed: int = 0) -> dict:
    """data/ch08_denoiser.npz: the log (its trajectories) and the denoiser trained on it.

    Keys: "trajectories" (N, H, 2) float32, "seed" (1,), "final_loss" (1,) float64 (mean
    DDPM loss of the last LOSS_WINDOW steps) and "net/<parameter>" float32 for every weight
    of the network. Deterministic in ``seed`` on one machine (see ``_train``), not across CPUs.
    """
    trajectories = make_trajectories(seed).astype(np.float32)
    net, final_loss = _train(trajectories, seed)
    out = {"trajectories": trajectories, "seed": np.array([seed], dtype=np.int64),
           "final_loss": np.array([final_loss], dtype=np.float64)}
    out.update({f"net/{k}": v.detach().numpy().astype(np.float32) for k, v in net.state_dict().items()})
    return out


denoiser_checkpoint.version = DENOISER_VERSION


# --- Behaviour: what a build of the checkpoint does, to compare two builds ---------------

def sample_plans(checkpoint: dict, n: int = N_BEHAVIOUR, seed: int = 0) -> np.ndarray:
    """(n, H, 2) plans from the checkpoint's denoiser: DDPM ancestral sampling from fixed
    noise (``seed``) with the start and the goal inpainted at every step, as chapter 8 plans."""
    from labkit.diffuser import GOAL, START, load_denoiser
    eps_model = load_denoiser(checkpoint)
    betas, alpha_bar = cosine_schedule()
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((n, HORIZON, DIMS))                                # (n, H, 2)
    for t in range(N_DIFFUSION - 1, -1, -1):
        x[:, 0], x[:, -1] = START, GOAL
        ab_prev = alpha_bar[t - 1] if t > 0 else 1.0
        x0 = (x - np.sqrt(1 - alpha_bar[t]) * eps_model(x, np.full(n, t))) / np.sqrt(alpha_bar[t])
        x0 = np.clip(x0, -1.0, 1.0)
        mean = (np.sqrt(ab_prev) * betas[t] * x0 + np.sqrt(1 - betas[t]) * (1 - ab_prev) * x) / (1 - alpha_bar[t])
        sigma = np.sqrt(betas[t] * (1 - ab_prev) / (1 - alpha_bar[t]))
        x = mean + sigma * rng.standard_normal(x.shape)
    x[:, 0], x[:, -1] = START, GOAL
    return x


def behaviour(checkpoint: dict) -> dict:
    """What the lab relies on: {"reach", "free", "in_wall"} of sampled plans, "final_loss"."""
    from labkit.diffuser import score_plans
    return {**score_plans(sample_plans(checkpoint)), "final_loss": float(checkpoint["final_loss"][0])}


def weight_distance(a: dict, b: dict) -> float:
    """||w_a - w_b|| / ||w_a|| over every "net/" weight of two checkpoints."""
    keys = sorted(k for k in a if k.startswith("net/"))
    wa = np.concatenate([np.ravel(a[k]).astype(np.float64) for k in keys])
    wb = np.concatenate([np.ravel(b[k]).astype(np.float64) for k in keys])
    return float(np.linalg.norm(wa - wb) / np.linalg.norm(wa))


def equivalent(a: dict, b: dict) -> list[str]:
    """The ways two builds of the denoiser checkpoint differ beyond the tolerances ([]: none)."""
    if set(a) != set(b):
        return [f"different keys: {sorted(set(a) ^ set(b))}"]
    problems = []
    if not np.array_equal(a["trajectories"], b["trajectories"]):
        problems.append("the logged trajectories differ (they come from numpy: they must be identical)")
    ba, bb = behaviour(a), behaviour(b)
    for key in ("reach", "free"):
        if abs(ba[key] - bb[key]) > RATE_TOL:
            problems.append(f"{key} rate {ba[key]:.2f} vs {bb[key]:.2f} (tolerance {RATE_TOL})")
    if abs(ba["final_loss"] - bb["final_loss"]) > LOSS_RTOL * abs(ba["final_loss"]):
        problems.append(f"final loss {ba['final_loss']:.6f} vs {bb['final_loss']:.6f} (rtol {LOSS_RTOL})")
    dist = weight_distance(a, b)
    if dist > WEIGHT_RTOL:
        problems.append(f"weights differ by {dist:.2e} relative (tolerance {WEIGHT_RTOL})")
    return problems
