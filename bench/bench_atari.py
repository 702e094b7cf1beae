"""Atari sessions: steps/s of a whole session ÷ plain SB3 on the same game, and memory.

The session runs as a person would use it (asynchronous schedule): the agent learns on r̂
with the paper's preprocessing, the reward model (the paper's CNN) is refitted as labels
arrive in its child process, and a perfect teacher answers one pair every ``--interval``
seconds; with ``--viewer`` the next pairs are also replayed to colour clips in the clip
process. Plain SB3 (the same algorithm and policy on the same preprocessed game, the env's
score as reward) runs right after each session in this process, ``--repeats`` times
interleaved; both count the steps the agent really took (``model.num_timesteps``). Only the
session's training phase is timed for the ratio. Peak memory is the peak resident set of
the session's process plus those of its fit and clip children (read from ``/proc`` while
they live), and the peak of the three processes' summed proportional set size, with each
one's own peak (``bench.memory.PeakMemory``); ``bench.bench_pixel_memory`` says what holds
it. ``--reward-cnn`` chooses r̂'s CNN (``Config.reward_cnn``).

Usage::

    python -m bench.bench_atari ALE/Pong-v5 --algorithm a2c --timesteps 3000 --viewer

The last line printed is one JSON object with every figure; it is also appended to
``docs/results/atari.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "atari.jsonl"
START_TIMEOUT = 900.0
"""Seconds a session may take to start training (initial labels and the first fit)."""
STALL_TIMEOUT = 300.0
"""Seconds without a new step or label before a run is given up."""


def session_run(args: argparse.Namespace, seed: int) -> dict[str, Any]:
    from bench.cpu import AGENT, CpuByThread, time_split
    from bench.memory import PeakMemory
    from bench.session_wait import start_taught, wait_for_phase, wait_until_finished
    from prefrl_nb import Config, Workbench

    cfg = Config(env_id=args.env_id, algorithm=args.algorithm, total_timesteps=args.timesteps,
                 label_budget=args.labels, initial_label_fraction=args.initial_fraction,
                 labels_done_at=1.0, seed=seed, lockstep=False, eval_every=10**9,
                 **({} if args.reward_cnn is None else {"reward_cnn": args.reward_cnn}))
    db = Path(tempfile.mkdtemp()) / "atari.sqlite"
    memory = PeakMemory(every=0.5)
    t_start = time.monotonic()
    with Workbench(cfg, db) as wb:
        start_taught(wb, viewer=args.viewer, interval=args.interval)
        # Both waits give up with the session's error, or after a bound (bench.session_wait).
        wait_for_phase(wb, {"training"}, timeout=START_TIMEOUT)
        t0, n0, labels0 = time.monotonic(), wb.status().timesteps, wb.num_labels()
        cpu = CpuByThread()
        cpu.begin()
        empty_polls = polls = 0

        def poll(s: Any) -> None:
            nonlocal polls, empty_polls
            polls += 1
            empty_polls += s.queue_depth == 0

        status = wait_until_finished(wb, stall_timeout=STALL_TIMEOUT, poll=0.5, on_poll=poll)
        seconds = time.monotonic() - t0
        steps = max(status.timesteps - n0, 1)
        used, queued = cpu.end(), cpu.queued()
        out = {"fps": (status.timesteps - n0) / seconds,
               # CPU seconds per 10,000 training steps by thread and child process, and the
               # agent's wall time split (bench.cpu.time_split) as bench_throughput does.
               "cpu_per_10k_steps": {k: round(v * 10_000 / steps, 2) for k, v in used.items()},
               "agent_seconds_per_10k_steps": time_split(
                   steps / seconds, used.get(AGENT, 0.0) * 10_000 / steps,
                   queued.get(AGENT, 0.0) * 10_000 / steps),
               "whole_seconds": time.monotonic() - t_start,
               "labels": wb.num_labels(), "labels_in_training": wb.num_labels() - labels0,
               "fits": len(wb.history().fits), "cnn": wb.reward_model_kwargs()["cnn"],
               "fit_seconds_last": status.fit.seconds if status.fit else None,
               "queue_empty_share": empty_polls / max(polls, 1),
               "db_mib": db.stat().st_size / 2**20}
    out.update(memory.stop())
    out["peak_rss_mib_total"] = (out["peak_rss_mib"] + out["fit_process_peak_rss_mib"]
                                 + out["clip_process_peak_rss_mib"])
    return out


def plain_run(args: argparse.Namespace, seed: int) -> dict[str, Any]:
    from bench.plain import plain_run as run
    from prefrl_nb import Config

    cfg = Config(env_id=args.env_id, algorithm=args.algorithm, seed=seed)
    return dict(run(cfg, args.timesteps))


def recorded_pair(env_id: str) -> tuple[Any, Any]:
    """Two 25-step segments of random play recorded as a session records them."""
    from prefrl_nb import Config
    from prefrl_nb.data.segments import Segment
    from prefrl_nb.envs.info import INFO_PRE_STATE
    from prefrl_nb.envs.session_env import make_session_env

    env = make_session_env(Config(env_id=env_id))
    obs, _ = env.reset(seed=0)
    rows = []
    for _ in range(100):
        action = env.action_space.sample()
        nxt, *_, info = env.step(action)
        rows.append((obs, action, nxt, info[INFO_PRE_STATE]))
        obs = nxt
    env.close()

    def segment(start: int) -> Segment:
        part = rows[start:start + 25]
        return Segment(obs=np.stack([r[0] for r in part]), actions=np.array([r[1] for r in part]),
                       next_obs=np.stack([r[2] for r in part]),
                       state=np.stack([r[3] for r in part]), env_id=env_id)

    return segment(10), segment(60)


def clip_pair_seconds(args: argparse.Namespace) -> dict[str, float]:
    """Replay and encode one pair of 25-step clips from recorded steps (median of 5)."""
    from prefrl_nb.media.pair import render_pair
    from prefrl_nb.media.render import ClipRenderer

    left, right = recorded_pair(args.env_id)
    times, sizes = [], []
    with ClipRenderer(args.env_id) as renderer:
        for _ in range(5):
            t0 = time.perf_counter()
            a, b = render_pair(renderer, left, right, fps=17)
            times.append(time.perf_counter() - t0)
            sizes.append((len(a) + len(b)) / 2)
    return {"clip_pair_seconds_median": statistics.median(times),
            "clip_kib": statistics.mean(sizes) / 1024}


def main() -> None:
    import os

    import torch

    torch.set_num_threads(1)
    p = argparse.ArgumentParser()
    p.add_argument("env_id", nargs="?", default="ALE/Pong-v5")
    p.add_argument("--algorithm", default="a2c", choices=["a2c", "ppo"])
    p.add_argument("--timesteps", type=int, default=3_000)
    p.add_argument("--labels", type=int, default=20)
    p.add_argument("--initial-fraction", type=float, default=0.25)
    p.add_argument("--interval", type=float, default=1.0, help="seconds between answers")
    p.add_argument("--viewer", action="store_true", help="a viewer is open: clips rendered")
    p.add_argument("--reward-cnn", choices=["paper", "small"], default=None,
                   help="Config.reward_cnn (default: Config's)")
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--no-record", action="store_true", help="do not append to atari.jsonl")
    args = p.parse_args()

    from bench.cpu import mean_by_key, time_split
    from bench.results import append_row, commit, machine, versions
    from prefrl_nb import Config
    from prefrl_nb.envs.make import make_env
    from prefrl_nb.envs.session_env import step_nbytes

    env = make_env(Config(env_id=args.env_id))
    env.reset(seed=0)
    per_step = step_nbytes(env)
    env.close()
    load = machine()
    sessions, plains = [], []
    for rep in range(args.repeats):
        sessions.append(session_run(args, rep))
        plains.append(plain_run(args, rep))
        print(f"repeat {rep}: session {sessions[-1]['fps']:.1f} steps/s, plain "
              f"{args.algorithm} {plains[-1]['fps']:.1f} steps/s", flush=True)
    clips = clip_pair_seconds(args)
    ratios = [s["fps"] / q["fps"] for s, q in zip(sessions, plains, strict=True)]
    summary = {
        "bench": "atari", "env": args.env_id, "algorithm": args.algorithm,
        "timesteps": args.timesteps, "labels": args.labels, "viewer": args.viewer,
        "reward_cnn": sessions[0]["cnn"],
        "interval": args.interval, "repeats": args.repeats, "device": "cpu",
        "session_fps": [round(s["fps"], 1) for s in sessions],
        "plain_fps": [round(q["fps"], 1) for q in plains],
        "ratio_mean": round(statistics.mean(ratios), 3), "ratio_min": round(min(ratios), 3),
        "whole_session_seconds": [round(s["whole_seconds"]) for s in sessions],
        "fits": [s["fits"] for s in sessions],
        "fit_seconds_last": [s["fit_seconds_last"] for s in sessions],
        "cpu_per_10k_steps": mean_by_key([s["cpu_per_10k_steps"] for s in sessions]),
        "agent_seconds_per_10k_steps": {
            "session": mean_by_key([s["agent_seconds_per_10k_steps"] for s in sessions]),
            "plain": mean_by_key([time_split(q["fps"], q["cpu_per_10k_steps"],
                                              q["queued_per_10k_steps"]) for q in plains]),
        },
        "queue_empty_share": [round(s["queue_empty_share"], 3) for s in sessions],
        "peak_rss_mib_total": max(round(s["peak_rss_mib_total"]) for s in sessions),
        # What the session holds at its peak, shared pages split between its processes.
        "peak_total_pss_mib": max(s["peak_total_pss_mib"] for s in sessions),
        "pss_peak_mib": {k: max(s["pss_peak_mib"].get(k, 0) for s in sessions)
                         for k in sessions[0]["pss_peak_mib"]},
        "pss_at_peak_mib": max(sessions, key=lambda s: s["peak_total_pss_mib"])["pss_at_peak_mib"],
        "peak_rss_mib": {k: max(s[k] for s in sessions) for k in
                         ("peak_rss_mib", "fit_process_peak_rss_mib",
                          "clip_process_peak_rss_mib")},
        "db_mib_per_label": round(max(s["db_mib"] / max(s["labels"], 1) for s in sessions), 2),
        "step_kib": round(per_step / 1024, 1),
        **{k: round(v, 3) for k, v in clips.items()},
        "machine": load, "load_1min_end": round(os.getloadavg()[0], 2),
        "versions": versions(), **commit(),
        "date": time.strftime("%Y-%m-%d"),
    }
    if not args.no_record:
        append_row(RESULTS, summary)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
