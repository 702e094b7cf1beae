"""The baseline every throughput benchmark divides by: the same SB3 agent, plain."""

from __future__ import annotations

import time
from typing import Any


def plain_run(config: Any, timesteps: int) -> dict[str, float]:
    """Train ``config``'s agent on the env's own reward for ``timesteps`` steps, with no
    session around it. Returns ``fps`` (counting ``model.num_timesteps``, which rounds up to
    whole rollouts), ``whole_seconds`` and ``cpu_per_10k_steps`` (this thread's CPU
    seconds per 10,000 steps)."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from prefrl_nb.envs import make_env
    from prefrl_nb.rl import build_agent

    venv = DummyVecEnv([lambda: make_env(config)])
    model = build_agent(config, venv)
    t0, c0 = time.monotonic(), time.thread_time()
    model.learn(timesteps)
    seconds, cpu = time.monotonic() - t0, time.thread_time() - c0
    venv.close()
    return {"fps": model.num_timesteps / seconds, "whole_seconds": seconds,
            "cpu_per_10k_steps": cpu * 10_000 / model.num_timesteps}
