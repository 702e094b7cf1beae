"""A lockstep session's fingerprint: what must not change when the code is only moved.

Runs one lockstep session with a perfect synthetic teacher through the public API and prints
its final return, its curves and SHA-256 digests of the labels, the reward model's weights
and the agent's policy. Two runs of the same config on one machine (CPU, one torch thread)
print the same line; a refactor that changes no behaviour prints the same line before and
after it. Usage::

    python -m bench.lockstep_fingerprint quickstart      # notebook 01's session
    python -m bench.lockstep_fingerprint hopper          # Hopper, 30k steps, 100 labels
    python -m bench.lockstep_fingerprint hopper --out docs/results/lockstep_fingerprint.jsonl

The last line printed is the JSON fingerprint.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench.results import commit, machine  # noqa: E402
from prefrl_nb import Config, Workbench  # noqa: E402
from prefrl_nb.teachers import PerfectTeacher  # noqa: E402

CONFIGS: dict[str, dict[str, Any]] = {
    "quickstart": dict(env_id="InvertedPendulum-v5", total_timesteps=60_000, label_budget=50,
                       seed=0),
    "hopper": dict(env_id="Hopper-v5", total_timesteps=30_000, label_budget=100, seed=0,
                   eval_every=10_000),
}
"""Named sessions: notebook 01's quickstart and a short Hopper session."""


def _digest(arrays: list[np.ndarray]) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(str((a.dtype, a.shape)).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _leaves(tree: Any) -> list[Any]:
    """The numeric leaves of a nested state dict, in a fixed order."""
    if isinstance(tree, dict):
        return [leaf for key in sorted(tree, key=str) for leaf in _leaves(tree[key])]
    if isinstance(tree, (list, tuple)):
        return [leaf for item in tree for leaf in _leaves(item)]
    if isinstance(tree, (torch.Tensor, np.ndarray, int, float, bool)):
        return [tree]
    return []


def fingerprint(name: str) -> dict[str, Any]:
    """Run the named session in lockstep and return its fingerprint."""
    torch.set_num_threads(1)
    cfg = Config(lockstep=True, **CONFIGS[name])
    started_at = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime())
    started = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        wb = Workbench(cfg, db_path=Path(tmp) / "session.sqlite")
        wb.start()
        wb.teach(PerfectTeacher())
        finished = wb.wait(finished=True, timeout=3600, progress=False)
        wb.stop()
        history = wb.history()
        final_return = wb.evaluate(episodes=10)
        model = wb.reward_model
        reward_weights = [] if model is None else [
            np.asarray(v.detach().cpu() if isinstance(v, torch.Tensor) else v, dtype=float)
            for v in _leaves(model.state_dict())]
        policy = wb.agent().policy
        policy_weights = [v.detach().cpu().numpy() for v in policy.state_dict().values()]
        labels = [np.array([c.left_id, c.right_id, "lrec".index(c.label[0])], dtype=np.int64)
                  for c in wb.db.comparisons()]
        row = {
            "session": name,
            "finished": bool(finished),
            "labels": wb.num_labels(),
            "final_return": final_return, "final_return_digits": repr(final_return),
            "eval_curve": [list(p) for p in history.eval_returns],
            "returns_digest": _digest([np.array(history.returns, dtype=float)]),
            "labels_digest": _digest(labels),
            "reward_model_digest": _digest(reward_weights),
            "policy_digest": _digest(policy_weights),
            "wall_seconds": round(time.perf_counter() - started, 1),
            "started_at": started_at, "machine": machine(), **commit(),
        }
        wb.close()
    return row


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("session", choices=sorted(CONFIGS))
    parser.add_argument("--out", type=Path, help="append the row to this JSON-lines file")
    parser.add_argument("--tag", default="", help="a label kept in the row (e.g. a commit)")
    args = parser.parse_args(argv)
    row = fingerprint(args.session)
    if args.tag:
        row["tag"] = args.tag
    if args.out:
        with args.out.open("a") as f:
            f.write(json.dumps(row) + "\n")
    print(json.dumps(row))


if __name__ == "__main__":
    main()
