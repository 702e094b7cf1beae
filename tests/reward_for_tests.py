"""Spaces, segments and labels for the reward-model tests."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch

from prefrl_nb.data.segments import Segment
from prefrl_nb.reward.encoding import stack_segments
from prefrl_nb.reward.ensemble import RewardEnsemble
from prefrl_nb.reward.loss import preference_loss

VEC = gym.spaces.Box(-np.inf, np.inf, (4,), np.float64)
ACT = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
IMG = gym.spaces.Box(0, 255, (16, 16, 2), np.uint8)
FLAGGED = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)  # two features + the flag


def make_segments(
    n: int, k: int, rng: np.random.Generator, *, obs_dim: int = 4, act_dim: int = 2,
    reward: np.ndarray | None = None,
) -> list[Segment]:
    """Random segments; with ``reward`` (a weight vector), true reward = [o, a] · reward."""
    out = []
    for _ in range(n):
        obs = rng.normal(size=(k, obs_dim))
        act = rng.uniform(-1, 1, size=(k, act_dim)).astype(np.float32)
        true = None if reward is None else np.concatenate([obs, act], axis=1) @ reward
        out.append(Segment(obs=obs, actions=act, next_obs=obs, true_rewards=true))
    return out


def true_labels(left: list[Segment], right: list[Segment]) -> np.ndarray:
    """μ = 1 where the left segment's true return is higher, else 0; shape ``(P,)``."""
    true_l = np.array([s.true_return for s in left], dtype=float)
    true_r = np.array([s.true_return for s in right], dtype=float)
    return (true_l > true_r).astype(float)


def bt_loss(
    ens: RewardEnsemble, left: list[Segment], right: list[Segment], mu: np.ndarray,
) -> float:
    """The mean noisy Bradley–Terry loss of the published model over all pairs and members."""
    lo, la = stack_segments(left)
    ro, ra = stack_segments(right)
    d = torch.as_tensor(ens.segment_returns(lo, la) - ens.segment_returns(ro, ra))
    return float(preference_loss(d, torch.zeros_like(d), torch.as_tensor(mu)))


def image_segments(n: int, k: int, rng: np.random.Generator) -> list[Segment]:
    """Random 16×16×2 frames; true reward: brightness of channel 0's top-left quadrant."""
    out = []
    for _ in range(n):
        obs = rng.integers(0, 256, size=(k, 16, 16, 2), dtype=np.uint8)
        act = rng.integers(0, 3, size=k)
        # True reward: brightness of the top-left quadrant of channel 0.
        true = obs[:, :8, :8, 0].mean(axis=(1, 2)) / 255.0
        out.append(Segment(obs=obs, actions=act, next_obs=obs, true_rewards=true))
    return out


def failing_segments(
    n: int, k: int, rng: np.random.Generator,
) -> list[Segment]:
    """CartPole-like segments: true reward 1 per live step, 0 once absorbed; the absorbed
    steps carry the placeholder action 0, the live ones random actions in {0, 1}."""
    out = []
    for _ in range(n):
        live = int(rng.integers(0, k + 1))
        absorbed = np.arange(k) >= live
        obs = np.concatenate(
            [rng.normal(size=(k, 2)), absorbed[:, None]], axis=1
        ).astype(np.float32)
        act = np.where(absorbed, 0, rng.integers(0, 2, size=k))
        out.append(Segment(obs=obs, actions=act, next_obs=obs,
                           true_rewards=(~absorbed).astype(float)))
    return out
