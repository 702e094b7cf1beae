"""The one episode loop: a policy playing whole episodes of an env, step by step.

Videos of a policy (:mod:`prefrl_nb.rl.video`) and segments of fresh behaviour
(:func:`prefrl_nb.analysis.behaviours.play_segments`) both play through :func:`play`.
Scoring a policy's return uses SB3's own ``evaluate_policy`` (:mod:`prefrl_nb.rl.evaluation`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np


@dataclass(frozen=True)
class Transition:
    """One step of an episode, as the env returned it."""

    episode: int
    """Index of the episode in the call to :func:`play` (0, 1, …)."""
    obs: np.ndarray
    """Observation the action was chosen on."""
    action: np.ndarray
    next_obs: np.ndarray
    reward: float
    """The env's own reward."""
    terminated: bool
    truncated: bool
    """The env's time limit, or ``max_steps`` reached."""
    info: dict[str, Any]
    before: Any = None
    """What ``before_step`` returned just before this step (a frame, a simulator state)."""


def play(
    env: gym.Env, act: Callable[[Any], Any] | None, *, seeds: Sequence[int | None],
    max_steps: int | None = None, before_step: Callable[[], Any] | None = None,
) -> Iterator[Transition]:
    """Play one episode per entry of ``seeds`` and yield every step.

    Args:
        env: The env (not closed here).
        act: ``act(obs) -> action``, e.g. ``lambda o: model.predict(o, deterministic=True)[0]``;
            None samples the action space (seed it for repeatable actions).
        seeds: The seed of each episode's reset; None continues the env's own generator.
        max_steps: End an episode after this many steps (``truncated``); None: the env's.
        before_step: Called before each step, its result kept in ``Transition.before``.
    """
    for episode, seed in enumerate(seeds):
        obs, _ = env.reset(seed=seed)
        steps = 0
        done = False
        while not done:
            before = None if before_step is None else before_step()
            action = env.action_space.sample() if act is None else act(obs)
            nxt, reward, terminated, truncated, info = env.step(action)
            steps += 1
            truncated = bool(truncated) or (max_steps is not None and steps >= max_steps)
            yield Transition(episode=episode, obs=np.asarray(obs), action=np.asarray(action),
                             next_obs=np.asarray(nxt), reward=float(reward),
                             terminated=bool(terminated), truncated=truncated, info=info,
                             before=before)
            obs, done = nxt, bool(terminated) or truncated
