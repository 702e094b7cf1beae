"""An off-policy session's cost: steps/s of a SAC session ÷ plain SB3 SAC, and what
scoring its replayed rewards costs against relabelling the buffer.

The session runs asynchronously (``lockstep=False``) with a perfect synthetic teacher and
no viewer; its training phase (after the initial labels and the first fit) is timed.
Plain SAC on the env's own reward, built with the same settings, runs in the same
process; the two alternate ``--repeats`` times and the ratio is of their medians.

Beside the ratio it measures, on the task's spaces and a default reward model
(3 members, 64×64): scoring one sampled batch (``--batch-size``, what every gradient step
adds) against relabelling a whole buffer of ``--relabel-steps`` transitions (what
PEBBLE does at every fit), and saving and loading a replay buffer of that many steps.

Usage::

    python -m bench.bench_sac_session Hopper-v5 --timesteps 3000 --repeats 2

The last line printed is one JSON object with every figure; it is appended to
``docs/results/sac_session.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

STALL_TIMEOUT = 300.0
"""Seconds without a new step or label before a run is given up."""


def config(args: argparse.Namespace, seed: int) -> Any:
    from prefrl_nb import Config

    sac = {"policy_kwargs": {"net_arch": args.net}, "batch_size": args.batch_size,
           "train_freq": args.train_freq, "gradient_steps": args.gradient_steps,
           "learning_starts": 100}
    return Config(env_id=args.env_id, algorithm="sac", algorithm_kwargs=sac,
                  total_timesteps=args.timesteps, label_budget=args.labels,
                  initial_label_fraction=0.25, labels_done_at=1.0, seed=seed,
                  lockstep=False, render_clips=False, eval_every=10**9)


def session_run(args: argparse.Namespace, seed: int) -> dict[str, float]:
    from bench.session_wait import wait_for_phase, wait_until_finished
    from prefrl_nb import Workbench
    from prefrl_nb.teachers import PerfectTeacher

    db = Path(tempfile.mkdtemp()) / "sac.sqlite"
    with Workbench(config(args, seed), db) as wb:
        wb.start()
        wb.teach(PerfectTeacher())
        wait_for_phase(wb, {"training"}, timeout=600.0)
        t0, n0 = time.monotonic(), wb.status().timesteps
        wait_until_finished(wb, stall_timeout=STALL_TIMEOUT, poll=0.5)
        seconds = time.monotonic() - t0
        n1 = wb.status().timesteps
        wb.stop()
        labels = wb.num_labels()
    return {"fps": (n1 - n0) / seconds, "seconds": seconds, "labels": labels}


def scoring_costs(args: argparse.Namespace) -> dict[str, float]:
    """Seconds to score a batch, relabel a buffer, and save and load one."""
    import gymnasium as gym
    import numpy as np

    from prefrl_nb.envs.make import make_env
    from prefrl_nb.reward.ensemble import RewardEnsemble
    from prefrl_nb.reward.features import reward_observation_space, with_flag
    from prefrl_nb.rl.replay import ScoredReplayBuffer

    env = make_env(config(args, 0))
    obs_space, act_space = env.observation_space, env.action_space
    assert isinstance(act_space, gym.spaces.Box)
    ensemble = RewardEnsemble(reward_observation_space(obs_space, True), act_space,
                              absorbing_flag=True)
    rng = np.random.default_rng(0)
    n = args.relabel_steps
    dim = int(np.prod(obs_space.shape or ()))
    obs = rng.normal(size=(n, dim)).astype(obs_space.dtype)
    act = rng.uniform(-1, 1, size=(n, *act_space.shape)).astype(np.float32)
    flagged = with_flag(obs, np.zeros(n, dtype=bool))
    ensemble.update_normalization(flagged[:4096], act[:4096])
    predict = ensemble.predictor()

    def best_of(fn: Any, times: int) -> float:
        out = []
        for _ in range(times):
            t = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t)
        return min(out)

    b = args.batch_size
    batch_s = best_of(lambda: predict(with_flag(obs[:b], np.zeros(b, dtype=bool)), act[:b]),
                      200)
    relabel_s = best_of(lambda: predict(flagged, act), 3)

    buf = ScoredReplayBuffer(1_000_000, obs_space, act_space, device="cpu")
    infos: list[dict[str, Any]] = [{}]
    for i in range(n):
        buf.add(obs[i:i + 1], obs[i:i + 1], act[i:i + 1], np.zeros(1), np.zeros(1), infos)
    with tempfile.TemporaryDirectory() as tmp:
        # What the session's checkpoints call (save_replay_buffer, load_replay_buffer).
        from stable_baselines3.common.save_util import load_from_pkl, save_to_pkl

        path = Path(tmp) / "replay.pkl"
        t = time.perf_counter()
        save_to_pkl(path, buf)
        save_s = time.perf_counter() - t
        size = path.stat().st_size
        t = time.perf_counter()
        load_from_pkl(path)
        load_s = time.perf_counter() - t
    return {"score_batch_ms": batch_s * 1e3, "relabel_s": relabel_s,
            "replay_save_s": save_s, "replay_load_s": load_s, "replay_mib": size / 2**20}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("env_id", nargs="?", default="Hopper-v5")
    parser.add_argument("--timesteps", type=int, default=3_000)
    parser.add_argument("--labels", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--net", type=int, nargs="+", default=[64, 64])
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--train-freq", type=int, default=1)
    parser.add_argument("--gradient-steps", type=int, default=1)
    parser.add_argument("--relabel-steps", type=int, default=300_000)
    parser.add_argument("--no-record", action="store_true", help="print, append no row")
    args = parser.parse_args(argv)

    import torch

    from bench.plain import plain_run

    torch.set_num_threads(1)
    sessions, plains = [], []
    for r in range(args.repeats):  # interleaved: the machine's load falls on both
        sessions.append(session_run(args, seed=r))
        print("session", json.dumps(sessions[-1]), flush=True)
        plains.append(plain_run(config(args, r), args.timesteps))
        print("plain", json.dumps(plains[-1]), flush=True)
    session_fps = statistics.median(s["fps"] for s in sessions)
    plain_fps = statistics.median(p["fps"] for p in plains)
    summary = {
        "bench": "sac_session", "env_id": args.env_id, "timesteps": args.timesteps,
        "labels": args.labels, "repeats": args.repeats,
        "settings": {"net_arch": args.net, "batch_size": args.batch_size,
                     "train_freq": args.train_freq, "gradient_steps": args.gradient_steps},
        "session_fps": [round(s["fps"], 1) for s in sessions],
        "plain_fps": [round(p["fps"], 1) for p in plains],
        "ratio": round(session_fps / plain_fps, 3),
        **{k: round(v, 4) for k, v in scoring_costs(args).items()},
        "relabel_steps": args.relabel_steps,
    }
    if not args.no_record:
        from bench.results import record

        record("sac_session", summary)
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
