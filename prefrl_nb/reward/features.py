"""What the reward model reads: the observation, plus a failure flag on absorbing steps.

With ``termination="absorb"`` the env is held in its final state after a failure. The
frozen final observation is often barely different from the last healthy one (CartPole
ends when the pole passes 12°; the step before it was at 11.9°), so a reward model on
the observation alone must learn a sharp threshold from a few labels. As in
Discriminator-Actor-Critic (Kostrikov et al., 2019), the reward model gets one more input
that says "this step is in the absorbing state": the env declares that a failure happened,
and the labels alone decide whether it is bad. The agent's own observations are untouched.

Only the frozen steps after a failure are flagged, not the failing step itself: that one is
a real step, taken by the agent with a real action. The reward model gives all flagged
steps one learned value (``RewardEnsemble(absorbing_flag=True)``), r̂_abs.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import gymnasium as gym
import numpy as np

from prefrl_nb.data.segments import Segment
from prefrl_nb.envs.info import INFO_ABSORBING


def uses_failure_flag(termination: str, observation_space: gym.Space) -> bool:
    """Whether the reward model gets the flag: absorbing episodes with vector observations."""
    return (
        termination == "absorb"
        and isinstance(observation_space, gym.spaces.Box)
        and len(observation_space.shape) == 1
    )


def reward_observation_space(observation_space: gym.Space, flag: bool) -> gym.Space:
    """The reward model's observation space: one more dimension when ``flag``."""
    if not flag:
        return observation_space
    assert isinstance(observation_space, gym.spaces.Box)
    low = np.append(observation_space.low, 0.0).astype(np.float32)
    high = np.append(observation_space.high, 1.0).astype(np.float32)
    return gym.spaces.Box(low, high, dtype=np.float32)


def with_flag(obs: np.ndarray, failed: np.ndarray) -> np.ndarray:
    """``obs`` (N, d) with ``failed`` (N,) appended as a last column, (N, d + 1)."""
    flag = np.asarray(failed, dtype=obs.dtype if obs.dtype.kind == "f" else np.float32)
    return np.concatenate([obs, flag.reshape(-1, 1)], axis=1)


def segment_features(segments: Sequence[Segment], flag: bool) -> list[Segment]:
    """The segments as the reward model reads them."""
    if not flag:
        return list(segments)
    out = []
    for seg in segments:
        absorbing = absorbing_steps(seg)
        out.append(dataclasses.replace(
            seg, obs=with_flag(seg.obs, absorbing), next_obs=with_flag(seg.next_obs, absorbing)
        ))
    return out


def absorbing_steps(segment: Segment) -> np.ndarray:
    """Which steps of ``segment`` lie in the absorbing state, shape ``(k,)`` bool."""
    if INFO_ABSORBING in segment.infos:
        return np.asarray(segment.infos[INFO_ABSORBING]) > 0.5
    return np.zeros(len(segment), dtype=bool)


def step_features(steps: Segment, flag: bool) -> tuple[np.ndarray, np.ndarray]:
    """Observations and actions of a batch of steps (:meth:`RolloutBuffer.recent_episode
    <prefrl_nb.rl.rollouts.RolloutBuffer.recent_episode>`) as the reward model reads them,
    (N, ...)."""
    if not flag:
        return steps.obs, steps.actions
    return with_flag(steps.obs, absorbing_steps(steps)), steps.actions


def agent_absorbing_reward(
    scored: np.ndarray, *, floor: float | None = None, ceiling: float | None = None,
    value: float | None = None,
) -> np.ndarray:
    """r̂_abs as the agent takes it after a failure, from r̂_abs as scored, shape ``(K,)``.

    Args:
        scored: r̂ of the absorbing state (normalized: in standard deviations of r̂).
        floor: B: at least −B (``Config.agent_absorbing_floor``); the labels do not bound
            how much worse failing is, and on CartPole r̂_abs sinks to about −10³.
        ceiling: C: at most −C, after the floor (``Experimental.agent_absorbing_ceiling``).
        value: This value instead, whatever was scored (``Experimental.agent_absorbing_value``,
            an ablation).

    >>> agent_absorbing_reward(np.array([-900.0, -2.0, 1.0]), floor=5.0).tolist()
    [-5.0, -2.0, 1.0]
    >>> agent_absorbing_reward(np.array([-900.0, 1.0]), floor=5.0, ceiling=3.0).tolist()
    [-5.0, -3.0]
    """
    if value is not None:
        return np.full_like(scored, value)
    if floor is not None:
        scored = np.maximum(scored, -floor)
    if ceiling is not None:
        scored = np.minimum(scored, -ceiling)
    return scored
