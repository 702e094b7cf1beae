"""Label efficiency: PerfectTeacher on the learned reward vs the same algorithm on the true reward.

Usage::

    python -m bench.bench_label_efficiency CartPole-v1 --timesteps 50000 --labels 100 --seeds 0 1
    python -m bench.bench_label_efficiency Hopper-v5 --timesteps 300000 --labels 700 \\
        --modes lockstep async --no-baseline

Sessions run in lockstep (reproducible: the result depends only on the seed) unless
``--modes`` asks for the asynchronous schedule too, which is how wall time of the two is
compared. Every run is appended to ``docs/results/label_efficiency.jsonl`` (commit, machine,
settings, result); the last line printed is a JSON summary of this invocation.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

RESULTS = Path(__file__).resolve().parent.parent / "docs" / "results" / "label_efficiency.jsonl"


def commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                             text=True, check=True, cwd=RESULTS.parents[2])
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "prefrl_nb"],
                               capture_output=True, text=True, cwd=RESULTS.parents[2]).stdout
        return out.stdout.strip() + ("+dirty" if dirty.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> None:
    import torch

    from bench.memory import PeakMemory
    from prefrl_nb.cli import run_session
    from prefrl_nb.config import Config
    from prefrl_nb.rl.baseline import train_on_true_reward
    from prefrl_nb.teachers import PerfectTeacher

    torch.set_num_threads(1)
    p = argparse.ArgumentParser()
    p.add_argument("env_id")
    p.add_argument("--timesteps", type=int, default=50_000)
    p.add_argument("--labels", type=int, default=100)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--modes", nargs="+", default=["lockstep"], choices=["lockstep", "async"])
    p.add_argument("--absorb-steps", type=int, default=None)
    p.add_argument("--termination", default="absorb")
    p.add_argument("--selection", default="disagreement")
    p.add_argument("--eval-episodes", type=int, default=10)
    p.add_argument("--no-baseline", action="store_true")
    p.add_argument("--out", type=Path, default=Path("runs/bench"))
    args = p.parse_args()
    rows: list[dict[str, Any]] = []
    for seed in args.seeds:
        for mode in args.modes:
            cfg = Config(env_id=args.env_id, total_timesteps=args.timesteps,
                         label_budget=args.labels, seed=seed, render_clips=False,
                         absorb_steps=args.absorb_steps, termination=args.termination,
                         query_selection=args.selection, lockstep=mode == "lockstep")
            tag = f"{args.env_id}-s{seed}-{mode}-{args.termination}-{args.selection}"
            out = args.out / f"{tag}-{int(time.time())}"
            memory = PeakMemory()
            # A session that stalls is given up, with its status (never waited on forever).
            m = run_session(cfg, PerfectTeacher(), out, progress=False,
                            eval_episodes=args.eval_episodes, stall_timeout=900.0)
            peaks = memory.stop()
            row = {"env": args.env_id, "timesteps": args.timesteps, "seed": seed,
                   "mode": mode, "labels": m["labels"], "label_budget": args.labels,
                   "termination": args.termination, "selection": args.selection,
                   "prefs_final": m["final_eval_return"], "prefs_seconds": round(m["seconds"]),
                   "fits": len(m["fits"]), "commit": commit(), "cores": os.cpu_count(),
                   "machine": platform.node(), "date": time.strftime("%Y-%m-%d"), **peaks}
            rows.append(row)
            RESULTS.parent.mkdir(parents=True, exist_ok=True)
            with RESULTS.open("a") as f:
                f.write(json.dumps(row) + "\n")
            print(json.dumps(row), flush=True)
        if not args.no_baseline:
            t0 = time.monotonic()
            base = train_on_true_reward(cfg, final_episodes=args.eval_episodes).final_return
            base_row = {"env": args.env_id, "timesteps": args.timesteps, "seed": seed,
                        "mode": "true-reward", "final": base,
                        "seconds": round(time.monotonic() - t0), "commit": commit(),
                        "cores": os.cpu_count(), "date": time.strftime("%Y-%m-%d")}
            with RESULTS.open("a") as f:
                f.write(json.dumps(base_row) + "\n")
            for row in rows:
                if row["seed"] == seed and "ratio" not in row:
                    row.update(baseline_final=base,
                               ratio=row["prefs_final"] / base if base else None)
    print(json.dumps({"runs": rows}))


if __name__ == "__main__":
    main()
