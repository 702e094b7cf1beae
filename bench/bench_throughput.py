"""Throughput: env steps/s of a full session vs plain SB3 PPO on the true reward.

The session runs everything at once: RL on r̂, reward fitting as labels arrive, clip
rendering and encoding for every query, and a teacher answering one query per second.
Only the RL phase is timed (after the initial labels). Also reports peak RSS.

Usage::

    python -m bench.bench_throughput Hopper-v5 --timesteps 30000
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")


def main() -> None:
    import torch
    from stable_baselines3.common.vec_env import DummyVecEnv

    from bench.memory import PeakMemory
    from prefrl_nb import Config, Workbench
    from prefrl_nb.envs import make_env
    from prefrl_nb.rl import build_agent
    from prefrl_nb.teachers import PerfectTeacher

    torch.set_num_threads(1)
    p = argparse.ArgumentParser()
    p.add_argument("env_id", nargs="?", default="Hopper-v5")
    p.add_argument("--timesteps", type=int, default=30_000)
    p.add_argument("--labels", type=int, default=200)
    p.add_argument("--interval", type=float, default=1.0, help="seconds between answers")
    p.add_argument("--no-clips", action="store_true")
    p.add_argument("--threads", action="store_true",
                   help="fit and render in threads, not child processes")
    args = p.parse_args()

    cfg = Config(env_id=args.env_id, total_timesteps=args.timesteps, label_budget=args.labels,
                 render_clips=not args.no_clips, initial_label_fraction=0.05,
                 labels_done_at=1.0, child_processes=not args.threads)
    db = Path(tempfile.mkdtemp()) / "throughput.sqlite"
    memory = PeakMemory(every=0.5)
    with Workbench(cfg, db) as wb:
        wb.start()
        wb.teach(PerfectTeacher(), interval=args.interval)
        while wb.status().phase != "training":
            time.sleep(0.01)
        t0, n0, labels0 = time.monotonic(), wb.status().timesteps, wb.num_labels()
        empty_polls = polls = 0
        while not wb.wait(finished=True, timeout=0.5):
            polls += 1
            empty_polls += wb.status().queue_depth == 0
        seconds = time.monotonic() - t0
        steps = wb.status().timesteps - n0
        labels = wb.num_labels() - labels0
        fits = len(wb.history().fits)
    peaks = memory.stop()
    session_fps = steps / seconds

    venv = DummyVecEnv([lambda: make_env(cfg)])
    model = build_agent(cfg, venv)
    t0 = time.monotonic()
    model.learn(args.timesteps)
    plain_fps = args.timesteps / (time.monotonic() - t0)
    print(f"{args.env_id}: session {session_fps:.0f} steps/s ({labels} labels answered, "
          f"{fits} fits, clips {'off' if args.no_clips else 'on'}, queue empty in "
          f"{empty_polls}/{polls} polls); plain PPO {plain_fps:.0f} steps/s; "
          f"ratio {session_fps / plain_fps:.2f}; peak RSS {peaks['peak_rss_mib']} MiB "
          f"(+ {peaks['fit_process_peak_rss_mib']} MiB fit process, "
          f"{peaks['clip_process_peak_rss_mib']} MiB clip process; fit and clips in "
          f"{'child processes' if cfg.child_processes else 'threads'})")


if __name__ == "__main__":
    main()
