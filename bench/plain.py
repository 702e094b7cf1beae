"""The baseline every throughput benchmark divides by: the same SB3 agent, plain."""

from __future__ import annotations

import time
from typing import Any


def plain_run(config: Any, timesteps: int) -> dict[str, float]:
    """Train ``config``'s agent on the env's own reward for ``timesteps`` steps, with no
    session around it. Returns ``fps`` (counting ``model.num_timesteps``, which rounds up to
    whole rollouts), ``whole_seconds`` and ``cpu_per_10k_steps`` (this thread's CPU
    seconds per 10,000 steps), ``waits_per_10k_steps`` (its voluntary context switches,
    :func:`bench.cpu.waits`) and ``queued_per_10k_steps`` (seconds it waited for a core,
    :func:`bench.cpu.queued`)."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    from bench.cpu import queued, waits
    from prefrl_nb.envs.make import make_env
    from prefrl_nb.rl.agent import build_agent

    venv = DummyVecEnv([lambda: make_env(config)])
    model = build_agent(config, venv)
    t0, c0, w0, q0 = time.monotonic(), time.thread_time(), waits(), queued()
    model.learn(timesteps)
    seconds, cpu, w1, q1 = time.monotonic() - t0, time.thread_time() - c0, waits(), queued()
    venv.close()
    per_10k = 10_000 / model.num_timesteps
    return {"fps": model.num_timesteps / seconds, "whole_seconds": seconds,
            "cpu_per_10k_steps": cpu * per_10k,
            "waits_per_10k_steps": ((w1 or 0) - (w0 or 0)) * per_10k,
            "queued_per_10k_steps": ((q1 or 0.0) - (q0 or 0.0)) * per_10k}
