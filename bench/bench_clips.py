"""Time to render and encode one query's pair of clips (Hopper-v5, 160×160).

Run from the repository root::

    .venv/bin/python -m bench.bench_clips                     # 45 frames, a thread
    .venv/bin/python -m bench.bench_clips --frames 60 --process  # a session's clips

A clip of 1.5 s is 45 frames played at 30 frames/s (one frame per environment step); a
Hopper session's segments have 60 steps. The renderer lives in a worker thread, or with
``--process`` in the clip process a session uses (the pair is sent to it and the MP4s come
back); the first pair pays for the GL context and llvmpipe's shader compilation, so it is
reported apart from the median. The last line printed is one JSON object.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import json
import statistics
import threading
import time

import gymnasium
import numpy as np
import torch

from prefrl_nb.data.segments import Segment
from prefrl_nb.media.mp4 import encode_mp4
from prefrl_nb.media.pair import render_pair
from prefrl_nb.media.render import ClipRenderer

ENV_ID = "Hopper-v5"
FPS = 30
SECONDS = 1.5
SIZE = 160
REPEATS = 7


def record(env_id: str, k: int, seed: int) -> Segment:
    """k steps of a random policy with MuJoCo state, from one episode (failures kept)."""
    env = gymnasium.make(env_id)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    u = env.unwrapped
    rows: dict[str, list[np.ndarray]] = {k_: [] for k_ in ("o", "a", "n", "q", "v")}
    rewards, failed, fell = [], [], False
    for _ in range(k):
        rows["q"].append(u.data.qpos.copy())  # type: ignore[attr-defined]
        rows["v"].append(u.data.qvel.copy())  # type: ignore[attr-defined]
        action = env.action_space.sample()
        next_obs, reward, terminated, _, _ = u.step(action)  # unwrapped: no time limit
        fell = fell or bool(terminated)
        rows["o"].append(obs)
        rows["a"].append(action)
        rows["n"].append(next_obs)
        rewards.append(float(reward))
        failed.append(fell)
        obs = next_obs
    env.close()
    return Segment(
        obs=np.asarray(rows["o"]), actions=np.asarray(rows["a"]), next_obs=np.asarray(rows["n"]),
        true_rewards=np.asarray(rewards), qpos=np.asarray(rows["q"]), qvel=np.asarray(rows["v"]),
        failed=np.asarray(failed), env_id=env_id,
    )


def _cpu_seconds() -> float:
    """CPU time of this process (all threads) plus its finished children (ffmpeg).

    Unlike wall time it hardly changes when other work shares the cores.
    """
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def in_process(left: Segment, right: Segment) -> dict[str, object]:
    """Pairs rendered by the session's clip process (wall time, as the session waits)."""
    from prefrl_nb.session.clip_process import ClipProcess

    t0 = time.perf_counter()
    proc = ClipProcess(ENV_ID, width=SIZE, height=SIZE)
    try:
        first = proc.render_pair(left, right, FPS)
        created_and_first = time.perf_counter() - t0
        pairs = []
        for _ in range(REPEATS):
            t0 = time.perf_counter()
            mp4s = proc.render_pair(left, right, FPS)
            pairs.append(time.perf_counter() - t0)
    finally:
        proc.close()
    assert first is not None and mp4s is not None
    return {"first_pair_with_start": created_and_first, "pairs": pairs,
            "sizes": [len(m) for m in mp4s]}


def main() -> None:
    torch.set_num_threads(1)
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=round(SECONDS * FPS))
    parser.add_argument("--process", action="store_true",
                        help="render in the session's clip process instead of a thread")
    parser.add_argument("--record", action="store_true",
                        help="append the summary to docs/results/clips.jsonl")
    args = parser.parse_args()
    k = args.frames
    left, right = record(ENV_ID, k, seed=0), record(ENV_ID, k, seed=1)
    if args.process:
        out = in_process(left, right)
        pairs = out["pairs"]
        assert isinstance(pairs, list)
        print(f"{ENV_ID}, {SIZE}x{SIZE}, {k} frames per clip, in the clip process; load "
              f"average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
        print(f"  start + first pair   {out['first_pair_with_start']:.3f} s")
        print(f"  pair, median of {REPEATS}   {statistics.median(pairs):.3f} s "
              f"(min {min(pairs):.3f}, max {max(pairs):.3f})")
        _finish(args, {"env": ENV_ID, "frames": k, "size": SIZE, "where": "process",
                       "pair_median_s": statistics.median(pairs), "pair_min_s": min(pairs),
                       "first_pair_with_start_s": out["first_pair_with_start"],
                       "load": os.getloadavg()[0], "clip_bytes": out["sizes"]})
        return
    result: dict[str, object] = {}

    def worker() -> None:
        t0 = time.perf_counter()
        with ClipRenderer(ENV_ID, width=SIZE, height=SIZE) as renderer:
            result["create"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            render_pair(renderer, left, right, FPS)
            result["first_pair"] = time.perf_counter() - t0
            pairs, cpus, renders, encodes = [], [], [], []
            for _ in range(REPEATS):
                c0 = _cpu_seconds()
                t0 = time.perf_counter()
                mp4s = render_pair(renderer, left, right, FPS)
                pairs.append(time.perf_counter() - t0)
                cpus.append(_cpu_seconds() - c0)
                t0 = time.perf_counter()
                frames = renderer.render(left)
                renders.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                encode_mp4(frames, FPS)
                encodes.append(time.perf_counter() - t0)
            result.update(pairs=pairs, cpus=cpus, renders=renders, encodes=encodes,
                          sizes=[len(m) for m in mp4s])

    thread = threading.Thread(target=worker, name="clip-worker")
    thread.start()
    thread.join()

    pairs = result["pairs"]
    assert isinstance(pairs, list)
    med = statistics.median(pairs)
    render_med = statistics.median(result["renders"])  # type: ignore[arg-type]
    load = os.getloadavg()[0]
    print(f"{ENV_ID}, {SIZE}x{SIZE}, {k} frames per clip ({SECONDS} s at {FPS} fps); "
          f"load average {load:.2f} on {os.cpu_count()} cores (other work slows it)")
    print(f"  renderer creation           {result['create']:.3f} s")
    print(f"  first pair (cold)           {result['first_pair']:.3f} s")
    print(f"  pair, median of {REPEATS}          {med:.3f} s "
          f"(min {min(pairs):.3f}, max {max(pairs):.3f})  target <= 0.25 s: "
          f"{'OK' if med <= 0.25 else 'MISSED'}")
    print(f"  CPU per pair, median        {statistics.median(result['cpus']):.3f} s "  # type: ignore[arg-type]
          "(render + ffmpeg; insensitive to other load)")
    print(f"  one clip render, median     {render_med:.3f} s ({k / render_med:.0f} frames/s)")
    print(f"  one clip encode, median     {statistics.median(result['encodes']):.3f} s")  # type: ignore[arg-type]
    print(f"  MP4 sizes                   {result['sizes']} bytes")
    _finish(args, {"env": ENV_ID, "frames": k, "size": SIZE, "where": "thread",
                   "pair_median_s": med, "pair_min_s": min(pairs),
                   "first_pair_s": result["first_pair"], "render_median_s": render_med,
                   "cpu_per_pair_s": statistics.median(result["cpus"]),  # type: ignore[arg-type]
                   "load": load, "clip_bytes": result["sizes"]})


def _finish(args: argparse.Namespace, summary: dict[str, object]) -> None:
    if args.record:
        from bench.results import record as record_row

        record_row("clips", summary)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
