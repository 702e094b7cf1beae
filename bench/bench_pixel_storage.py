"""How much a pixel segment takes in the database, and what storing it costs.

Cuts ``--segments`` segments of 25 steps out of random play of an Atari game through the
session's own env (four stacked 84×84 frames per step and the emulator's state), and
encodes and decodes each as the database does.

Usage::

    python -m bench.bench_pixel_storage ALE/Pong-v5

The last line printed is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from typing import Any


def main(argv: list[str] | None = None) -> dict[str, Any]:
    import numpy as np

    from prefrl_nb import Config
    from prefrl_nb.data.codec import decode_segment, encode_segment
    from prefrl_nb.envs.make import ATARI_SEGMENT_LENGTH
    from prefrl_nb.rl.agent import build_vec_env, make_rollout_buffer

    p = argparse.ArgumentParser()
    p.add_argument("env_id", nargs="?", default="ALE/Pong-v5")
    p.add_argument("--steps", type=int, default=400, help="random steps played")
    p.add_argument("--segments", type=int, default=20)
    args = p.parse_args(argv)
    cfg = Config(env_id=args.env_id, seed=0)
    buffer = make_rollout_buffer(cfg, ATARI_SEGMENT_LENGTH)
    venv, env = build_vec_env(cfg, buffer)
    env.reset()
    rng = np.random.default_rng(0)
    n_actions = int(env.action_space.n)  # type: ignore[attr-defined]
    for _ in range(args.steps):
        env.step(rng.integers(0, n_actions, (1,)))
    venv.close()
    raw, stored, encode_ms, decode_ms = [], [], [], []
    for seg in buffer.sample(args.segments, ATARI_SEGMENT_LENGTH, rng):
        t0 = time.perf_counter()
        blob = encode_segment(seg)
        t1 = time.perf_counter()
        decode_segment(blob)
        decode_ms.append(1000 * (time.perf_counter() - t1))
        encode_ms.append(1000 * (t1 - t0))
        stored.append(len(blob))
        # Uncompressed, next_obs would still keep only its last row.
        raw.append(seg.obs.nbytes + seg.obs[0].nbytes
                   + (0 if seg.state is None else seg.state.nbytes))
    summary = {
        "env": args.env_id, "segments": len(stored),
        "raw_kib_per_segment": round(statistics.mean(raw) / 1024, 1),
        "stored_kib_per_segment": round(statistics.mean(stored) / 1024, 1),
        "ratio": round(statistics.mean(raw) / statistics.mean(stored), 1),
        "mib_per_label": round(2 * statistics.mean(stored) / 2**20, 3),
        "encode_ms_median": round(statistics.median(encode_ms), 2),
        "decode_ms_median": round(statistics.median(decode_ms), 2),
    }
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
