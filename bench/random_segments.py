"""Segments of an env's episodes under uniformly random actions, with its true rewards:
the stand-in behaviour of benchmarks and tests that need real segments but no agent."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from prefrl_nb.data.segments import Segment


def random_action_segments(env_id: str, n: int, length: int, seed: int) -> list[Segment]:
    """``n`` segments of ``length`` steps from ``env_id`` (a ``Box`` action space), the
    actions drawn uniformly in its bounds with ``seed``; an episode that ends goes on in a
    fresh one within the same segment."""
    env = gym.make(env_id)
    try:
        space = env.action_space
        assert isinstance(space, gym.spaces.Box), f"{env_id} has no Box action space"
        rng = np.random.default_rng(seed)
        out: list[Segment] = []
        obs, _ = env.reset(seed=seed)
        while len(out) < n:
            o, a, o2, r = [], [], [], []
            for _ in range(length):
                act = rng.uniform(space.low, space.high).astype(np.float32)
                nxt, rew, term, trunc, _ = env.step(act)
                o.append(obs)
                a.append(act)
                o2.append(nxt)
                r.append(float(rew))
                obs = nxt
                if term or trunc:
                    obs, _ = env.reset()
            out.append(Segment(obs=np.array(o), actions=np.array(a), next_obs=np.array(o2),
                               true_rewards=np.array(r, dtype=np.float64), env_id=env_id))
        return out
    finally:
        env.close()
