"""Does the agent cope with r̂'s scale? PPO on the true reward, raw and standardized as r̂ is.

Run from the repository root::

    .venv/bin/python -m bench.bench_reward_scale Reacher-v5 --steps 300000 --seeds 10 11

A session gives its agent r̂ normalized to zero mean and unit standard deviation over the
agent's recent steps (``Experimental.normalize_on="recent"``, the reward model's normalization
window of 10,000 steps), which on a task like Reacher (true rewards of −0.1 to −2 a step)
changes the reward's scale and offset as the agent changes. Here the agent a session
builds by default (``prefrl_nb.rl.build_agent``: SB3's PPO defaults) trains on the true
reward twice per seed: as it is, and standardized by the mean and std of the last 10,000
true rewards, refreshed after every rollout. If the standardized run ends
near the raw one, a session's failure on the task lies with the reward model, not with
the scale the agent is given. Final return: deterministic, 10 episodes. The last line
printed is one JSON object; each run is appended to ``docs/results/reward_scale.jsonl``.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import statistics
import time
from typing import Any

import gymnasium as gym
import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

WINDOW = 10_000
"""Steps the standardization reads (the reward model's normalization window)."""


class Standardized(gym.Wrapper):
    """The env's reward minus the mean, over the std, of its last ``WINDOW`` rewards;
    the statistics are refreshed every ``every`` steps (one rollout)."""

    def __init__(self, env: gym.Env, every: int) -> None:
        super().__init__(env)
        self.recent: collections.deque[float] = collections.deque(maxlen=WINDOW)
        self.every, self.steps = every, 0
        self.mean, self.std = 0.0, 1.0

    def step(self, action: Any) -> Any:
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.recent.append(float(reward))
        self.steps += 1
        if self.steps % self.every == 0:
            x = np.asarray(self.recent)
            self.mean, self.std = float(x.mean()), float(x.std()) or 1.0
        return obs, (float(reward) - self.mean) / self.std, terminated, truncated, info


def run(env_id: str, steps: int, seed: int, standardized: bool) -> dict[str, Any]:
    import torch
    from stable_baselines3.common.vec_env import DummyVecEnv

    from prefrl_nb.config import Config
    from prefrl_nb.rl.agent import build_agent
    from prefrl_nb.rl.evaluation import evaluate_model

    torch.set_num_threads(1)
    config = Config(env_id=env_id, total_timesteps=steps, seed=seed, termination="env")
    n_steps = 2048

    def make() -> gym.Env:
        env = gym.make(env_id)
        return Standardized(env, n_steps) if standardized else env

    venv = DummyVecEnv([make])
    venv.seed(seed)
    model = build_agent(config, venv)
    t0 = time.monotonic()
    curve = []
    for k in range(1, 11):
        model.learn(steps // 10, reset_num_timesteps=False)
        curve.append((int(model.num_timesteps),
                      round(evaluate_model(model, config, episodes=10), 2)))
        print(f"progress: seed {seed} {'standardized' if standardized else 'raw'} "
              f"{k}/10: {curve[-1][1]}", flush=True)
    venv.close()
    return {"seed": seed, "reward": "standardized" if standardized else "raw",
            "final_return": curve[-1][1], "curve": curve,
            "seconds": round(time.monotonic() - t0, 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("env_id")
    parser.add_argument("--steps", type=int, default=300_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[10, 11])
    parser.add_argument("--no-record", action="store_true")
    args = parser.parse_args()
    from bench.results import record

    runs = [run(args.env_id, args.steps, seed, std)
            for seed in args.seeds for std in (False, True)]
    by = {kind: [r["final_return"] for r in runs if r["reward"] == kind]
          for kind in ("raw", "standardized")}
    summary: dict[str, Any] = {"env": args.env_id, "steps": args.steps, "seeds": args.seeds,
                               "window": WINDOW, "runs": runs}
    for kind, values in by.items():
        summary[kind] = {"mean": round(statistics.fmean(values), 2), "min": min(values),
                         "sd": round(statistics.stdev(values), 2) if len(values) > 1 else None}
    if not args.no_record:
        record("reward_scale", summary)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
