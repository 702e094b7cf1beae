"""Cost of the reward model: fitting throughput and prediction against the environment's step.

Run from the repository root::

    .venv/bin/python -m bench.bench_reward_model

- **fit**: an ensemble of 3 MLPs (64, 64) on 1,000 comparisons of 50-step Hopper-sized
  segments (observation 11, action 3), default settings (10 epochs), one torch thread.
  Throughput is pairs × epochs / seconds; the first fit starts from random weights, the
  later ones warm-start as in the workbench. The segments are random (the cost does not
  depend on their content) and labelled by a random linear reward.
- **predict**: r̂ for one PPO rollout of 2,048 steps, as one call and as 2,048 one-step
  calls (what a single-env reward wrapper does), against 2,048 ``env.step`` of Hopper-v5
  with random actions (resets included). Target: one call ≤ 10 % of the env's time.
- **select_pairs**: choosing 10 queries from 200 candidate segments (100 candidate pairs).
"""

from __future__ import annotations

import statistics
import time

import gymnasium
import numpy as np
import torch

from prefrl_nb.data.segments import Segment
from prefrl_nb.reward.ensemble import RewardEnsemble
from prefrl_nb.reward.query_selection import select_pairs

OBS_DIM, ACT_DIM, K, PAIRS, ROLLOUT = 11, 3, 50, 1000, 2048


def hopper_like_segments(n: int, rng: np.random.Generator, w: np.ndarray) -> list[Segment]:
    out = []
    for _ in range(n):
        obs = rng.normal(size=(K, OBS_DIM))
        act = rng.uniform(-1, 1, size=(K, ACT_DIM)).astype(np.float32)
        true = np.concatenate([obs, act], axis=1) @ w
        out.append(Segment(obs=obs, actions=act, next_obs=obs, true_rewards=true))
    return out


def median_seconds(fn: object, repeats: int) -> float:
    assert callable(fn)
    fn()  # warm up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def env_rollout_seconds(repeats: int = 5) -> float:
    env = gymnasium.make("Hopper-v5")
    env.reset(seed=0)
    env.action_space.seed(0)

    def rollout() -> None:
        for _ in range(ROLLOUT):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()

    seconds = median_seconds(rollout, repeats)
    env.close()
    return seconds


def main() -> None:
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    w = rng.normal(size=OBS_DIM + ACT_DIM)
    left, right = hopper_like_segments(PAIRS, rng, w), hopper_like_segments(PAIRS, rng, w)
    true_l = np.array([s.true_return for s in left], dtype=float)
    true_r = np.array([s.true_return for s in right], dtype=float)
    mu = (true_l > true_r).astype(float)
    obs_space = gymnasium.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float64)
    act_space = gymnasium.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)
    ens = RewardEnsemble(obs_space, act_space)

    print(f"fit: 3 × MLP(64, 64), {PAIRS} comparisons of {K}-step segments, 1 torch thread")
    rates = []
    for i in range(3):
        report = ens.fit(left, right, mu, rng=np.random.default_rng(i))
        rate = PAIRS * report.epochs / report.seconds
        rates.append(rate)
        kind = "cold" if i == 0 else "warm"
        print(
            f"  fit {i + 1} ({kind}): {report.seconds:.2f} s for {report.epochs} epochs, "
            f"{rate:,.0f} pairs/s; val acc {report.val_accuracy:.3f}, "
            f"return corr {report.return_correlation:.3f}"
        )
    print(f"  median throughput: {statistics.median(rates):,.0f} pairs × epochs / s")

    obs = rng.normal(size=(ROLLOUT, OBS_DIM))
    act = rng.uniform(-1, 1, size=(ROLLOUT, ACT_DIM)).astype(np.float32)
    one_call = median_seconds(lambda: ens.predict(obs, act), 50)

    def per_step() -> None:
        for t in range(ROLLOUT):
            ens.predict(obs[t:t + 1], act[t:t + 1])

    stepwise = median_seconds(per_step, 3)
    env_s = env_rollout_seconds()
    print(f"predict over one rollout of {ROLLOUT} steps:")
    print(f"  Hopper-v5 env.step ×{ROLLOUT} (random actions): {env_s * 1e3:.1f} ms")
    print(f"  predict, one call of {ROLLOUT} steps: {one_call * 1e3:.2f} ms "
          f"= {100 * one_call / env_s:.1f} % of the env's time (target ≤ 10 %)")
    print(f"  predict, {ROLLOUT} one-step calls: {stepwise * 1e3:.1f} ms "
          f"({stepwise / ROLLOUT * 1e6:.0f} µs per call) = {100 * stepwise / env_s:.0f} % "
          "of the env's time")

    pool = left[:100] + right[:100]
    select_s = median_seconds(
        lambda: select_pairs(pool, 10, ensemble=ens, rng=np.random.default_rng(0)), 20
    )
    print(f"select_pairs: 10 queries from 200 segments (100 candidates): {select_s * 1e3:.2f} ms")


if __name__ == "__main__":
    main()
