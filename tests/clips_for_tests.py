"""Segments recorded from real envs, with the state to re-render them, for the clip tests."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any, TypeVar

import gymnasium
import numpy as np

from prefrl_nb.data.segments import Segment

T = TypeVar("T")


def in_thread(fn: Callable[[], T]) -> T:
    """Run ``fn`` in a fresh background thread (as the clip worker does); re-raise errors."""
    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["value"] = fn()
        except BaseException as e:  # handed back to the test thread
            box["error"] = e

    thread = threading.Thread(target=target, name="clip-worker")
    thread.start()
    thread.join()
    if "error" in box:
        raise box["error"]
    return box["value"]


def record(env_id: str, k: int, seed: int = 0, *, mujoco: bool = True) -> Segment:
    """k steps of a random policy, with the state needed to re-render each step."""
    env = gymnasium.make(env_id)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    u: Any = env.unwrapped
    obs_l, act_l, next_l, rew_l, qpos_l, qvel_l, state_l = [], [], [], [], [], [], []
    for _ in range(k):
        if mujoco:
            qpos_l.append(u.data.qpos.copy())
            qvel_l.append(u.data.qvel.copy())
        else:
            state_l.append(np.array(u.state, dtype=np.float64))
        action = env.action_space.sample()
        next_obs, reward, _, _, _ = u.step(action)  # unwrapped: keep going past a fall
        obs_l.append(obs)
        act_l.append(action)
        next_l.append(next_obs)
        rew_l.append(float(reward))
        obs = next_obs
    env.close()
    return Segment(
        obs=np.asarray(obs_l),
        actions=np.asarray(act_l),
        next_obs=np.asarray(next_l),
        true_rewards=np.asarray(rew_l),
        qpos=np.asarray(qpos_l) if mujoco else None,
        qvel=np.asarray(qvel_l) if mujoco else None,
        state=None if mujoco else np.asarray(state_l),
        env_id=env_id,
    )


def with_fields(seg: Segment, **changes: Any) -> Segment:
    fields = {name: getattr(seg, name) for name in (
        "obs", "actions", "next_obs", "true_rewards", "infos", "qpos", "qvel", "state",
        "failed", "env_id", "timestep", "episode", "start")}
    fields.update(changes)
    return Segment(**fields)


def hopper_pair() -> tuple[Segment, Segment]:
    """Two Hopper segments of 8 and 5 random steps."""
    return record("Hopper-v5", 8, seed=0), record("Hopper-v5", 5, seed=1)
