"""Label efficiency: PerfectTeacher on the learned reward vs the same algorithm on the true reward.

Usage::

    python -m bench.bench_label_efficiency CartPole-v1 --timesteps 50000 --labels 100 --seeds 0 1
    python -m bench.bench_label_efficiency Hopper-v5 --timesteps 300000 --labels 700

Prints, per seed, the final deterministic-evaluation return of both agents and their ratio,
and writes each run's report under ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    import torch

    from bench.memory import PeakMemory
    from prefrl_nb.cli import run_session
    from prefrl_nb.config import Config
    from prefrl_nb.evaluation import train_on_true_reward
    from prefrl_nb.teachers import PerfectTeacher

    torch.set_num_threads(1)
    p = argparse.ArgumentParser()
    p.add_argument("env_id")
    p.add_argument("--timesteps", type=int, default=50_000)
    p.add_argument("--labels", type=int, default=100)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--absorb-steps", type=int, default=None)
    p.add_argument("--termination", default="absorb")
    p.add_argument("--selection", default="disagreement")
    p.add_argument("--no-baseline", action="store_true")
    p.add_argument("--out", type=Path, default=Path("runs/bench"))
    args = p.parse_args()
    rows: list[dict[str, Any]] = []
    for seed in args.seeds:
        cfg = Config(env_id=args.env_id, total_timesteps=args.timesteps,
                     label_budget=args.labels, seed=seed, render_clips=False,
                     absorb_steps=args.absorb_steps, termination=args.termination,
                     query_selection=args.selection)
        tag = f"{args.env_id}-s{seed}-a{args.absorb_steps}-{args.termination}-{args.selection}"
        out = args.out / f"{tag}-{int(time.time())}"
        memory = PeakMemory()
        m = run_session(cfg, PerfectTeacher(), out, progress=False)
        peaks = memory.stop()
        row = {"env": args.env_id, "seed": seed, "labels": m["labels"],
               "prefs_final": m["final_eval_return"], "prefs_seconds": round(m["seconds"]),
               **peaks}
        if not args.no_baseline:
            t0 = time.monotonic()
            _, base = train_on_true_reward(cfg)
            row.update(baseline_final=base, baseline_seconds=round(time.monotonic() - t0),
                       ratio=m["final_eval_return"] / base if base else None)
        rows.append(row)
        print(json.dumps(row), flush=True)


if __name__ == "__main__":
    main()
