"""PPO's own training statistics on the learned reward against the true reward.

Run from the repository root::

    .venv/bin/python -m bench.bench_agent_stats InvertedPendulum-v5 --seed 10 --labels 50 \\
        [--timesteps 50000] [--set scale_agent_reward=false] [--record]

Two runs of the same agent and seed, one after the other in this process: a lockstep
session with a ``PerfectTeacher`` (r̂, the absorbing state, the session's reward scaling),
then PPO on the env's own reward. SB3 computes the statistics in every ``train()`` (value
loss, explained variance of the critic, clip fraction, approximate KL, the policy's action
std); the session also records the rewards of each rollout as PPO sees them
(``reward/*``). Both are read through ``prefrl_nb.rl.set_training_log``.

Each run prints one line per update; the figures (medians over the run's updates, the
reward range, the final evaluation) are printed last as one JSON line, and with
``--record`` appended to ``docs/results/agent_stats.jsonl``. This is where the learned
reward's scale showed: on InvertedPendulum PPO's value loss was ~1,000 on r̂ against ~30
on the true reward and its critic explained nothing for the whole run, until the agent's
reward was scaled by its return's running std (``Config.scale_agent_reward``).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.logger import KVWriter

os.environ.setdefault("MUJOCO_GL", "egl")

KEYS = ("value_loss", "explained_variance", "clip_fraction", "approx_kl", "std")
"""SB3's ``train/…`` entries this benchmark summarizes."""


class Collect(KVWriter):
    """Keeps each dump's ``train/`` and ``reward/`` entries."""

    def __init__(self) -> None:
        self.rows: list[dict[str, float]] = []

    def write(self, key_values: dict[str, Any], key_excluded: Any, step: int = 0) -> None:
        row = {k: float(v) for k, v in key_values.items()
               if k.startswith(("train/", "reward/")) and isinstance(v, int | float | np.floating)}
        if row:
            self.rows.append({"step": float(step), **row})

    def close(self) -> None:
        pass


def summary(rows: list[dict[str, float]]) -> dict[str, Any]:
    """Medians of the updates' statistics, and the range of the rewards PPO saw."""
    out: dict[str, Any] = {"updates": sum("train/value_loss" in r for r in rows)}
    for k in KEYS:
        values = [r[f"train/{k}"] for r in rows if f"train/{k}" in r]
        if values:
            out[f"median_{k}"] = round(float(np.median(values)), 4)
    for k in ("min", "max"):
        values = [r[f"reward/{k}"] for r in rows if f"reward/{k}" in r]
        if values:
            out[f"reward_{k}"] = round(float(min(values) if k == "min" else max(values)), 3)
    return out


def show(name: str, rows: list[dict[str, float]]) -> None:
    print(f"-- {name}: step, value loss, explained variance, clip fraction, action std, "
          "reward min / max", flush=True)
    for r in rows:
        if "train/value_loss" not in r:
            continue
        rmin, rmax = r.get("reward/min", float("nan")), r.get("reward/max", float("nan"))
        print(f"{int(r['step']):>8} {r['train/value_loss']:>10.2f} "
              f"{r.get('train/explained_variance', float('nan')):>6.2f} "
              f"{r.get('train/clip_fraction', float('nan')):>6.3f} "
              f"{r.get('train/std', float('nan')):>6.3f} {rmin:>9.2f} / {rmax:.2f}", flush=True)


def session_run(config: Any) -> tuple[list[dict[str, float]], float]:
    from bench.session_wait import wait_until_finished
    from prefrl_nb.rl.agent import set_training_log
    from prefrl_nb.rl.evaluation import evaluate_saved_policy
    from prefrl_nb.teachers import PerfectTeacher
    from prefrl_nb.workbench import Workbench

    log = Collect()
    set_training_log(log)
    try:
        with tempfile.TemporaryDirectory() as tmp, \
                Workbench(config, Path(tmp) / "session.sqlite") as wb:
            wb.start()
            wb.teach(PerfectTeacher(seed=config.seed))
            wait_until_finished(wb, stall_timeout=600, poll=5.0)
            wb.stop()
            final = evaluate_saved_policy(config, wb.checkpoints.require_policy(), episodes=10)
    finally:
        set_training_log(None)
    return log.rows, final


def plain_run(config: Any) -> tuple[list[dict[str, float]], float]:
    from stable_baselines3.common.vec_env import DummyVecEnv

    from prefrl_nb.envs.make import make_env
    from prefrl_nb.rl.agent import build_agent, set_training_log
    from prefrl_nb.rl.evaluation import evaluate_model

    log = Collect()
    set_training_log(log)
    try:
        venv = DummyVecEnv([lambda: make_env(config)])
        model = build_agent(config, venv)
        model.learn(config.total_timesteps)
        final = evaluate_model(model, config, episodes=10, seed=config.seed + 10_000)
        venv.close()
    finally:
        set_training_log(None)
    return log.rows, final


def main() -> None:
    import torch

    from bench.reproduce import parse_set
    from prefrl_nb.config import Config

    torch.set_num_threads(1)
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("env", nargs="?", default="InvertedPendulum-v5")
    parser.add_argument("--seed", type=int, default=10)
    parser.add_argument("--labels", type=int, default=50)
    parser.add_argument("--timesteps", type=int, default=50_000)
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="a Config field for the session (JSON value), e.g. "
                             "scale_agent_reward=false")
    parser.add_argument("--record", action="store_true",
                        help="append the figures to docs/results/agent_stats.jsonl")
    args = parser.parse_args()
    overrides = parse_set(args.set)
    base = Config(env_id=args.env, total_timesteps=args.timesteps, seed=args.seed)
    session_cfg = Config(env_id=args.env, total_timesteps=args.timesteps, seed=args.seed,
                         label_budget=args.labels, lockstep=True, render_clips=False,
                         **overrides)
    runs = {}
    for name, run, cfg in (("session", session_run, session_cfg), ("true reward", plain_run,
                                                                    base)):
        rows, final = run(cfg)
        show(name, rows)
        runs[name] = {**summary(rows), "final_return": round(float(final), 1)}
    figures = {"env": args.env, "seed": args.seed, "labels": args.labels,
               "timesteps": args.timesteps, "overrides": overrides,
               "session": runs["session"], "true_reward": runs["true reward"]}
    if args.record:
        from bench.results import record

        record("agent_stats", figures)
    print(json.dumps(figures), flush=True)


if __name__ == "__main__":
    main()
