"""The bars of ``notebooks/04_new_behaviour.ipynb``'s cheetah, measured over seeds.

Runs the notebook's HalfCheetah session (backwards, lockstep, ``PerfectTeacher`` with the
notebook's ``reward_fn``) for each seed and measures what the notebook asserts: the mean
x-velocity of three deterministic episodes, and the correlation of Σ r̂ with the taste over
the same clips the notebook scores (six random-action episodes, three of the trained agent).

Usage::

    python -m bench.bench_new_behaviour --seeds 0 1 2 3 4              # the quick budget
    python -m bench.bench_new_behaviour --steps 150000 --labels 300 --seeds 0 1 2

A lockstep run depends on its seed and on the CPU (float rounding), so every seed's result
is appended to ``docs/results/new_behaviour.jsonl`` with the machine it ran on. The last line
printed is a JSON summary of this invocation.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")


def backwards(obs: Any, action: Any, next_obs: Any, info: Any) -> float:
    """The notebook's taste: speed to the left."""
    return -float(info["x_velocity"])


def run_seed(seed: int, steps: int, labels: int, folder: Path) -> dict[str, Any]:
    import gymnasium as gym

    from prefrl_nb import Config, Workbench
    from prefrl_nb.analysis import play_segments, return_correlation
    from prefrl_nb.teachers import PerfectTeacher

    config = Config(env_id="HalfCheetah-v5", true_reward=False, total_timesteps=steps,
                    label_budget=labels,
                    algorithm_kwargs={"n_steps": 512, "gamma": 0.98, "gae_lambda": 0.92},
                    eval_every=10**9, seed=seed, lockstep=True, render_clips=False)
    started = time.time()
    with Workbench(config, db_path=folder / f"cheetah-{seed}.sqlite") as wb:
        wb.start()
        wb.teach(PerfectTeacher(reward_fn=backwards))
        if not wb.wait(finished=True, timeout=7200, progress=False):
            raise RuntimeError(f"seed {seed}: the session did not finish: {wb.status()}")
        wb.stop()
        model = wb.agent()
        reward_model = wb.reward_model
        length = wb.segment_length
    seconds = time.time() - started
    env = gym.make(config.env_id)
    velocities = []
    for episode in range(3):  # as the notebook's play(): seeds 1000, 1001, 1002
        obs, _ = env.reset(seed=1000 + episode)
        done = False
        while not done:
            action = model.predict(obs, deterministic=True)[0]
            obs, _, terminated, truncated, info = env.step(action)
            velocities.append(info["x_velocity"])
            done = terminated or truncated
    env.close()
    clips = play_segments(config, None, episodes=6, segment_length=length, seed=3000,
                          reward_fn=backwards)
    clips += play_segments(config, lambda o: model.predict(o, deterministic=True)[0],
                           episodes=3, segment_length=length, seed=4000, reward_fn=backwards)
    model.get_env().close()
    assert reward_model is not None
    return {"seed": seed, "steps": steps, "labels": labels,
            "velocity": round(float(np.mean(velocities)), 3),
            "correlation": round(return_correlation(reward_model, clips), 3),
            "session_seconds": round(seconds, 1)}


def main() -> None:
    import torch

    from bench.results import append_row, commit, machine

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--steps", type=int, default=30_000, help="the quick budget: 30,000")
    parser.add_argument("--labels", type=int, default=60, help="the quick budget: 60")
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = Path(__file__).resolve().parent.parent / "docs" / "results" / "new_behaviour.jsonl"
    rows = []
    with tempfile.TemporaryDirectory() as folder:
        for seed in args.seeds:
            row = run_seed(seed, args.steps, args.labels, Path(folder))
            append_row(results, {**row, **commit(), "machine": machine(),
                                 "date": time.strftime("%Y-%m-%d %H:%M")})
            print(json.dumps(row), flush=True)
            rows.append(row)
    v = np.array([r["velocity"] for r in rows])
    c = np.array([r["correlation"] for r in rows])
    print(json.dumps({"benchmark": "new_behaviour", "steps": args.steps, "labels": args.labels,
                      "seeds": args.seeds, "cpu": machine()["cpu_model"],
                      "velocity": {"mean": round(float(v.mean()), 3),
                                   "sd": round(float(v.std()), 3),
                                   "max": round(float(v.max()), 3)},
                      "correlation": {"mean": round(float(c.mean()), 3),
                                      "sd": round(float(c.std()), 3),
                                      "min": round(float(c.min()), 3)}}))


if __name__ == "__main__":
    main()
