"""Function approximators the labs hand to students (given code)."""
from __future__ import annotations

import numpy as np


def random_relu_features(n_features: int, seed: int, n_cells: int,
                         action_scale: float = 2.0, bias_scale: float = 0.5):
    """A one-hidden-layer ReLU network whose first layer is random and frozen.

    Returns ``phi(cells, moves) -> (B, n_features)`` for integer cells (B,) and
    action moves (B,). Only the last layer is learned (by least squares), so
    "fitting Q" is linear regression on these features. ReLU units extrapolate
    linearly, which is what makes unseen moves (outside the logged range) get
    confident, unchecked values.
    """
    rng = np.random.default_rng(seed)
    W = rng.standard_normal((2, n_features))          # (2, H)
    b = bias_scale * rng.standard_normal(n_features)  # (H,)

    def phi(cells, moves):
        u = np.asarray(cells, float) / (n_cells - 1)
        x = np.asarray(moves, float) * action_scale
        return np.maximum(np.stack([u, x], -1) @ W + b, 0.0)  # (B, H)

    return phi
