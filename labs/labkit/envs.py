"""Small environments with the Gymnasium ``Env`` API."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class CorridorEnv(gym.Env):
    """A robot in a corridor of ``n_cells`` cells; the goal is the last cell.

    Actions are moves along the corridor: ``MOVES = (-1, 0, +1, +2)``
    (back, wait, step, jump). Reaching the goal ends the episode with reward 1;
    every reward carries sensor noise N(0, reward_noise^2). Observations are the
    cell index (an int). Episodes start in a random non-goal cell.
    """

    MOVES = (-1, 0, 1, 2)
    ACTION_NAMES = ("back", "wait", "step", "jump")
    metadata = {"render_modes": []}

    def __init__(self, n_cells: int = 8, reward_noise: float = 0.1, max_steps: int = 12):
        self.n_cells = n_cells
        self.reward_noise = reward_noise
        self.max_steps = max_steps
        self.observation_space = spaces.Discrete(n_cells)
        self.action_space = spaces.Discrete(len(self.MOVES))
        self._cell = 0
        self._t = 0

    @property
    def goal(self) -> int:
        return self.n_cells - 1

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._cell = int(self.np_random.integers(0, self.goal))
        self._t = 0
        return self._cell, {}

    def step(self, action):
        move = self.MOVES[int(action)]
        self._cell = int(np.clip(self._cell + move, 0, self.goal))
        self._t += 1
        terminated = self._cell == self.goal
        reward = float(terminated) + self.reward_noise * float(self.np_random.standard_normal())
        truncated = (not terminated) and self._t >= self.max_steps
        return self._cell, reward, terminated, truncated, {}
