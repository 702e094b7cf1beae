"""What plain SB3 SAC costs and learns on a task under a few settings: a cost scan of
``train_freq``/``gradient_steps``, network size and batch size, not a verdict on them.

Each setting trains plain SAC on the env's own reward (``build_agent``, as a session's
agent is built, with ``learning_starts=100``) for ``--timesteps`` steps, once per seed,
settings interleaved within a seed so the machine's load falls on all of them. It records
steps/s of ``model.learn`` and the final deterministic return (``evaluate_model``, the
evaluation every grid row ends with, ``--eval-episodes`` episodes) and the process's CPU
seconds per 1,000 steps, which a loaded machine changes far less than steps/s. A setting is
``TRAIN_FREQ/GRADIENT_STEPS/WIDTH/BATCH``: ``4/1/64/256`` is a gradient step every four
env steps on 64×64 nets with batches of 256.

Usage::

    python -m bench.bench_sac_settings Hopper-v5 --timesteps 3000 \\
        --settings 1/1/64/256 4/4/64/256 4/1/64/256 8/2/64/256 4/1/256/256 4/1/64/128

The last line printed is one JSON object with every setting's figures (mean over seeds);
every setting's run is also a row of ``docs/results/sac_settings.jsonl``, appended as it
ends (its machine load with it: timings on a shared machine are noisy).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")


def parse_setting(text: str) -> dict[str, Any]:
    """``"4/1/64/256"`` → SB3 SAC keyword arguments."""
    try:
        freq, steps, width, batch = (int(p) for p in text.split("/"))
    except ValueError:
        raise SystemExit(f"--settings {text!r}: give TRAIN_FREQ/GRADIENT_STEPS/WIDTH/BATCH, "
                         "e.g. 4/1/64/256") from None
    return {"train_freq": freq, "gradient_steps": steps, "batch_size": batch,
            "learning_starts": 100, "policy_kwargs": {"net_arch": [width, width]}}


def run_setting(env_id: str, setting: str, seed: int, timesteps: int,
                episodes: int) -> dict[str, Any]:
    from stable_baselines3.common.vec_env import DummyVecEnv

    from bench.results import machine
    from prefrl_nb import Config
    from prefrl_nb.envs.make import make_env
    from prefrl_nb.rl.agent import build_agent
    from prefrl_nb.rl.evaluation import evaluate_model

    config = Config(env_id=env_id, algorithm="sac", algorithm_kwargs=parse_setting(setting),
                    total_timesteps=timesteps, seed=seed)
    load = machine()["load_1min"]
    venv = DummyVecEnv([lambda: make_env(config)])
    venv.seed(seed)
    model = build_agent(config, venv)
    t0, c0 = time.monotonic(), time.process_time()
    model.learn(timesteps)
    seconds, cpu = time.monotonic() - t0, time.process_time() - c0
    final = evaluate_model(model, config, episodes=episodes)
    venv.close()
    return {"setting": setting, "seed": seed, "fps": round(model.num_timesteps / seconds, 1),
            "learn_seconds": round(seconds, 1),
            # CPU seconds per 1,000 steps: what a setting costs whatever else the machine
            # runs (steps/s falls with the load; this one much less).
            "cpu_per_1k_steps": round(cpu * 1000 / model.num_timesteps, 2),
            "final_return": round(float(final), 2),
            "load_1min_before": load}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("env_id", nargs="?", default="Hopper-v5")
    parser.add_argument("--timesteps", type=int, default=3_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0])
    parser.add_argument("--settings", nargs="+",
                        default=["1/1/64/256", "4/4/64/256", "4/1/64/256", "8/2/64/256",
                                 "4/1/256/256", "4/1/64/128"])
    parser.add_argument("--eval-episodes", type=int, default=5)
    parser.add_argument("--no-record", action="store_true", help="print, append no row")
    args = parser.parse_args(argv)
    for s in args.settings:
        parse_setting(s)

    import torch

    from bench.results import record

    torch.set_num_threads(1)
    runs: list[dict[str, Any]] = []
    for seed in args.seeds:
        for setting in args.settings:
            run = run_setting(args.env_id, setting, seed, args.timesteps, args.eval_episodes)
            runs.append(run)
            print("run", json.dumps(run), flush=True)
            if not args.no_record:
                record("sac_settings", {"bench": "sac_settings", "env_id": args.env_id,
                                        "timesteps": args.timesteps,
                                        "eval_episodes": args.eval_episodes,
                                        "settings": parse_setting(setting), **run})
    by: dict[str, Any] = {}
    for setting in args.settings:
        mine = [r for r in runs if r["setting"] == setting]
        finals = [r["final_return"] for r in mine]
        by[setting] = {
            "fps": round(statistics.mean(r["fps"] for r in mine), 1),
            "cpu_per_1k_steps": round(statistics.mean(r["cpu_per_1k_steps"] for r in mine), 2),
            "final_mean": round(statistics.mean(finals), 1), "final_min": min(finals),
            "final_sd": round(statistics.stdev(finals), 1) if len(finals) > 1 else None,
        }
    summary = {"bench": "sac_settings", "env_id": args.env_id, "timesteps": args.timesteps,
               "seeds": args.seeds, "by_setting": by}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
