"""Tiny envs used by the tests (real gymnasium envs, made small so sessions run in seconds)."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np


class LineEnv(gym.Env):  # type: ignore[type-arg]
    """A point on a line; actions move it left or right. The env rewards going right.

    Observations are the position, shape (1,); the episode lasts 50 steps. It cannot
    render, so a session on it has no clips (a synthetic teacher still answers).
    """

    metadata = {"render_modes": [], "render_fps": 20}

    def __init__(self, fail: str | None = None) -> None:
        self.observation_space = gym.spaces.Box(-10.0, 10.0, (1,), dtype=np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.x = 0.0
        self.fail = fail

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> Any:
        super().reset(seed=seed)
        self.x = float(self.np_random.uniform(-0.5, 0.5))
        return np.array([self.x], dtype=np.float32), {}

    def step(self, action: Any) -> Any:
        if self.fail == "step":
            raise RuntimeError("injected failure in the env")
        self.x = float(np.clip(self.x + (0.2 if int(action) == 1 else -0.2), -10, 10))
        obs = np.array([self.x], dtype=np.float32)
        return obs, self.x, False, False, {"position": self.x}


def make_line_env() -> gym.Env:  # type: ignore[type-arg]
    return gym.wrappers.TimeLimit(LineEnv(), max_episode_steps=50)
