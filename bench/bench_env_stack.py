"""The agent's env stack alone: what recording and scoring steps cost, without a session.

SB3 PPO steps the session's VecEnv (:func:`prefrl_nb.rl.build_vec_env`: the session env's
``info``, every step recorded for segments, r̂ of each rollout scored in one batch by an
untrained ensemble, the rollout buffer that adds it) on this one thread, with no other
thread or child process running; then plain PPO on the same env's own reward. The two
alternate ``--repeats`` times. The gap between this ratio and
:mod:`bench.bench_throughput`'s is what running beside the session's other threads and
processes costs the agent.

Usage::

    python -m bench.bench_env_stack Hopper-v5 --timesteps 16384 --repeats 3

The last line printed is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")


def stack_run(env_id: str, timesteps: int, seed: int) -> dict[str, float]:
    """PPO on the session's env stack (learned reward, steps recorded)."""
    from stable_baselines3.common.callbacks import BaseCallback

    from prefrl_nb import Config
    from prefrl_nb.envs.make import default_segment_length, make_env
    from prefrl_nb.reward.ensemble import RewardEnsemble
    from prefrl_nb.reward.features import reward_observation_space, uses_failure_flag
    from prefrl_nb.rl.agent import build_agent, build_vec_env, make_rollout_buffer

    cfg = Config(env_id=env_id, seed=seed)
    probe = make_env(cfg)
    length = default_segment_length(probe)
    flag = uses_failure_flag(cfg.termination, probe.observation_space)
    probe.close()
    buffer = make_rollout_buffer(cfg, length)
    venv, wrapper = build_vec_env(cfg, buffer, failure_flag=flag)
    space = reward_observation_space(wrapper.observation_space, flag)
    ensemble = RewardEnsemble(space, wrapper.action_space, absorbing_flag=flag, seed=seed)
    wrapper.set_predictor(ensemble.predict)
    model = build_agent(cfg, wrapper)

    class Rollouts(BaseCallback):
        def _on_rollout_start(self) -> None:
            wrapper.begin_rollout()

        def _on_step(self) -> bool:
            return True

    t0, c0 = time.monotonic(), time.thread_time()
    model.learn(timesteps, callback=Rollouts())
    seconds, cpu = time.monotonic() - t0, time.thread_time() - c0
    venv.close()
    return {"fps": model.num_timesteps / seconds,
            "cpu_per_10k_steps": cpu * 10_000 / model.num_timesteps}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    import torch

    from bench.plain import plain_run
    from prefrl_nb import Config

    torch.set_num_threads(1)
    p = argparse.ArgumentParser()
    p.add_argument("env_id", nargs="?", default="Hopper-v5")
    p.add_argument("--timesteps", type=int, default=16_384)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    stack: list[dict[str, float]] = []
    plain: list[dict[str, float]] = []
    # Warm up (the first run in a process pays for torch's and MuJoCo's first calls).
    plain_run(Config(env_id=args.env_id, seed=args.seed), 2048)
    for r in range(args.repeats):
        stack.append(stack_run(args.env_id, args.timesteps, args.seed))
        plain.append(plain_run(Config(env_id=args.env_id, seed=args.seed), args.timesteps))
        print(f"repeat {r}: env stack {stack[-1]['fps']:.0f} steps/s, "
              f"{stack[-1]['cpu_per_10k_steps']:.2f} CPU-s/10k; plain PPO "
              f"{plain[-1]['fps']:.0f} steps/s, {plain[-1]['cpu_per_10k_steps']:.2f}",
              flush=True)
    ratios = [s["fps"] / q["fps"] for s, q in zip(stack, plain, strict=True)]
    cpu_ratios = [q["cpu_per_10k_steps"] / s["cpu_per_10k_steps"]
                  for s, q in zip(stack, plain, strict=True)]
    out = {
        "env": args.env_id, "timesteps": args.timesteps, "repeats": args.repeats,
        "stack_fps": [round(s["fps"]) for s in stack],
        "plain_fps": [round(q["fps"]) for q in plain],
        "ratio_mean": statistics.mean(ratios), "ratio_min": min(ratios),
        "cpu_ratio_mean": statistics.mean(cpu_ratios), "cpu_ratio_min": min(cpu_ratios),
        "stack_cpu_per_10k_steps": statistics.mean(s["cpu_per_10k_steps"] for s in stack),
        "plain_cpu_per_10k_steps": statistics.mean(q["cpu_per_10k_steps"] for q in plain),
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
