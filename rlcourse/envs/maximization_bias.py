"""The maximization-bias MDP of Sutton & Barto (2018), Example 6.7 (Figure 6.5).

::

    end <--(any of n actions, reward ~ N(-0.1, 1))-- B <--(left, 0)-- A --(right, 0)--> end

Every episode starts in A. *Right* ends the episode with reward 0. *Left* moves to B with reward
0; in B each of ``n_b_actions`` actions ends the episode with a reward drawn from N(μ, σ²),
μ = -0.1, σ = 1. Going left is worse in expectation (-0.1 < 0), yet a learner that maximises over
noisy estimates of the B actions believes B is worth more than 0 and goes left.

Action space. Gymnasium needs one fixed action space, so it is ``Discrete(n_b_actions)`` in every
state. In A only action 0 (left) and action 1 (right) are legal; ``info["action_mask"]`` (an
``int8`` array, the convention of Gymnasium's Taxi) marks the legal actions of the current state.
An illegal action in A is treated as *right*, so an agent that ignores the mask still acts in a
well-defined MDP (with ``n_b_actions - 1`` copies of *right*), and ``check_env``'s random actions
are fine. The book's Figure 6.5 needs the two-action A: an ε-greedy agent that respects the mask
explores left with probability ε/2, as in the book.

Observations: 0 = A, 1 = B, 2 = terminal (the observation returned with ``terminated=True``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

A, B, TERMINAL = 0, 1, 2
LEFT, RIGHT = 0, 1

_CELL = 32  # pixels per cell of the rgb_array frame
_COLOURS = {  # background of each cell of the frame: [end-left, B, A, end-right]
    "terminal": (200, 200, 200),
    "state": (255, 255, 255),
    "agent": (220, 60, 60),
}


class MaximizationBiasEnv(gym.Env):
    """Sutton & Barto's Example 6.7 as a Gymnasium environment (see the module docstring)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, n_b_actions: int = 10, reward_mean: float = -0.1, reward_std: float = 1.0,
                 render_mode: str | None = None):
        if n_b_actions < 2:
            raise ValueError(f"n_b_actions must be at least 2 (A has two actions), "
                             f"got {n_b_actions}")
        if reward_std < 0:
            raise ValueError(f"reward_std must be non-negative, got {reward_std}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.n_b_actions = n_b_actions
        self.reward_mean = reward_mean
        self.reward_std = reward_std
        self.render_mode = render_mode
        self.observation_space = spaces.Discrete(3)
        self.action_space = spaces.Discrete(n_b_actions)
        self.state = A
        # Where the agent ended: left of B or right of A (only the picture needs it).
        self._end_cell = 0

    def _info(self) -> dict[str, Any]:
        mask = np.zeros(self.n_b_actions, dtype=np.int8)
        if self.state == A:
            mask[[LEFT, RIGHT]] = 1
        elif self.state == B:
            mask[:] = 1
        return {"action_mask": mask}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.state = A
        return A, self._info()

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an int in [0, {self.n_b_actions}), got {action!r}")
        if self.state == TERMINAL:
            raise RuntimeError("step() called after the episode terminated; call reset()")
        if self.state == A:
            if int(action) == LEFT:
                self.state, reward, terminated = B, 0.0, False
            else:  # right, or an illegal action (treated as right; see the module docstring)
                self.state, reward, terminated, self._end_cell = TERMINAL, 0.0, True, 3
        else:  # B: every action ends the episode with a noisy, on average negative, reward
            reward = float(self.np_random.normal(self.reward_mean, self.reward_std))
            self.state, terminated, self._end_cell = TERMINAL, True, 0
        return self.state, reward, terminated, False, self._info()

    def render(self):
        """An ``rgb_array`` frame: cells [end, B, A, end] left to right, the agent's cell in red."""
        if self.render_mode is None:
            gym.logger.warn("render() without a render_mode; use render_mode='rgb_array'")
            return None
        frame = np.full((_CELL, 4 * _CELL, 3), 255, dtype=np.uint8)
        agent_cell = {A: 2, B: 1, TERMINAL: self._end_cell}[self.state]
        for cell, kind in enumerate(["terminal", "state", "state", "terminal"]):
            colour = _COLOURS["agent"] if cell == agent_cell else _COLOURS[kind]
            frame[2:-2, cell * _CELL + 2:(cell + 1) * _CELL - 2] = colour
        return frame
