"""The reward model on few labels: how well a fit from k perfect labels ranks unseen segments.

Run from the repository root::

    .venv/bin/python -m bench.bench_small_data_fit [--env HalfCheetah-v5] [--labels 50 100 200]

A pool of segments is cut from random-policy episodes of the task (``play_segments``); half of
them are paired at random and labelled by ``PerfectTeacher``, the other half only score the
fitted model: the Pearson correlation of its predicted segment returns with the true ones.
Each setting fits a fresh ensemble of the session's kind (``Workbench.reward_model_kwargs``)
on the same pairs, from scratch, one torch thread:

- ``default``: the session's settings (adaptive L2 from 1e-4, λ clamped to [1e-6, 1]) and
  its epochs for that many labels (``fit_epochs``);
- ``l2-off``: the same with ``reward_l2=0``;
- ``default-300``, ``l2-off-300``: 300 epochs at lr 1e-3 (more, larger steps);
- ``one-member``: the default with one member instead of three;
- ``l2-cap-1e-3``, ``l2-cap-1e-3-300``: λ bounded by 1e-3 (``Experimental.reward_l2_max``).

It prints the final λ of each fit too: on small data the L2 controller meets its upper bound
(λ = 1) within a few dozen epochs. The figures are printed last as one JSON line and appended to
``docs/results/small_data_fit.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from prefrl_nb import Config, Workbench
from prefrl_nb.analysis import fit_offline, play_segments, return_correlation
from prefrl_nb.data.segments import label_to_mu
from prefrl_nb.session.fit_process import fit_epochs
from prefrl_nb.teachers import PerfectTeacher

RESULTS = Path(__file__).resolve().parent.parent / "docs" / "results" / "small_data_fit.jsonl"
SETTINGS: dict[str, tuple[dict[str, object], int | None]] = {
    # name: (ensemble kwargs changed, epochs; None = the session's for that many labels)
    "default": ({}, None),
    "l2-off": ({"l2_init": 0.0}, None),
    "default-300": ({"lr": 1e-3}, 300),
    "l2-off-300": ({"l2_init": 0.0, "lr": 1e-3}, 300),
    "one-member": ({"n_members": 1}, None),
    "l2-cap-1e-3": ({"l2_max": 1e-3}, None),
    "l2-cap-1e-3-300": ({"l2_max": 1e-3, "lr": 1e-3}, 300),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="HalfCheetah-v5")
    parser.add_argument("--labels", type=int, nargs="+", default=[50, 100, 200])
    parser.add_argument("--episodes", type=int, default=6, help="random-policy episodes")
    parser.add_argument("--segment-length", type=int, default=30)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    args = parser.parse_args()
    torch.set_num_threads(1)
    config = Config(env_id=args.env)
    with tempfile.TemporaryDirectory() as tmp:
        wb = Workbench(config, db_path=Path(tmp) / "spaces.sqlite")
        kwargs = wb.reward_model_kwargs()
        wb.close()
    rows = []
    for seed in args.seeds:
        pool = play_segments(config, None, episodes=args.episodes,
                             segment_length=args.segment_length, seed=100 * seed)
        rng = np.random.default_rng(seed)
        order = rng.permutation(len(pool))
        to_label = [pool[i] for i in order[: len(pool) // 2]]
        to_score = [pool[i] for i in order[len(pool) // 2:]]
        for n in args.labels:
            pairs = [(to_label[i], to_label[j]) for i, j in
                     (rng.choice(len(to_label), 2, replace=False) for _ in range(n))]
            mu = np.array([label_to_mu(a) for a in PerfectTeacher().judge_many(pairs)])
            left, right = [p[0] for p in pairs], [p[1] for p in pairs]
            for name, (change, epochs) in SETTINGS.items():
                started = time.perf_counter()
                model = fit_offline({**kwargs, **change}, left, right, mu,
                                    epochs=epochs or fit_epochs(n), seed=seed)
                row = {
                    "seed": seed, "labels": n, "setting": name,
                    "epochs": epochs or fit_epochs(n),
                    "train_correlation": round(return_correlation(model, to_label), 3),
                    "test_correlation": round(return_correlation(model, to_score), 3),
                    "final_l2": [round(x, 6) for x in model.l2],
                    "seconds": round(time.perf_counter() - started, 1),
                }
                rows.append(row)
                print(json.dumps(row), flush=True)
    summary: dict[str, dict[str, float]] = {}
    for name in SETTINGS:
        summary[name] = {
            str(n): round(float(np.mean([r["test_correlation"] for r in rows
                                         if r["setting"] == name and r["labels"] == n])), 3)
            for n in args.labels
        }
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, check=False).stdout.strip()
    record = {
        "bench": "small_data_fit", "date": time.strftime("%Y-%m-%d"), "commit": commit,
        "cores": os.cpu_count(), "env": args.env, "segment_length": args.segment_length,
        "pool_segments": len(pool), "seeds": args.seeds,
        "mean_test_correlation": summary, "rows": rows,
    }
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    with RESULTS.open("a") as f:
        f.write(json.dumps(record) + "\n")
    print(json.dumps({k: v for k, v in record.items() if k != "rows"}))


if __name__ == "__main__":
    main()
