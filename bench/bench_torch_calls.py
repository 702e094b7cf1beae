"""Torch calls the fit thread makes in the session's own process, per fit and per refresh.

The fits themselves run in the fit process, but the session's fit thread still sends each
one the model's state, loads the result, publishes it, checkpoints it, and refreshes r̂'s
normalization on the agent's recent steps between fits. torch's Python bindings release
the interpreter lock around every call, so each of these calls is a moment the lock can
pass from the agent's thread to this one and back (docs/archive/benchmarks-2026-12.md,
"Session ÷ plain PPO, sixth round"). This counts them, with a dispatch mode active in the fit
thread only, over one asynchronous session (a perfect teacher, an answer every
``--interval`` seconds, no viewer). The counts do not depend on the machine's load.

Usage::

    python -m bench.bench_torch_calls Hopper-v5 --timesteps 20000 --labels 40

The last line printed is one JSON object with every figure; ``--record`` appends it to
``docs/results/torch_calls.jsonl`` (table ``torch_calls`` in docs/results/README.md).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

COUNTED = ("fit_now", "refresh_normalization")
"""The fit thread's two kinds of work (:class:`prefrl_nb.session.fitting.RewardFitter`)."""


def count_calls(env_id: str, timesteps: int, labels: int, interval: float,
                seed: int) -> dict[str, list[int]]:
    """Torch calls of each fit and each normalization refresh that happened, in order."""
    from torch.utils._python_dispatch import TorchDispatchMode

    from bench.session_wait import wait_until_finished
    from prefrl_nb import Config, Workbench
    from prefrl_nb.session import fitting
    from prefrl_nb.teachers import PerfectTeacher

    class Count(TorchDispatchMode):
        """Counts every op dispatched in the thread that entered it (modes are per thread)."""

        def __init__(self) -> None:
            super().__init__()
            self.n = 0

        def __torch_dispatch__(self, func: Any, types: Any, args: Any = (),
                               kwargs: Any = None) -> Any:
            self.n += 1
            return func(*args, **(kwargs or {}))

    calls: dict[str, list[int]] = {name: [] for name in COUNTED}
    originals = {name: getattr(fitting.RewardFitter, name) for name in COUNTED}

    def counting(name: str) -> Any:
        def wrapped(self: Any, *args: Any, **kwargs: Any) -> Any:
            with Count() as c:
                done = originals[name](self, *args, **kwargs)
            if done:  # a fit or refresh that happened (False: nothing to do yet)
                calls[name].append(c.n)
            return done
        return wrapped

    cfg = Config(env_id=env_id, total_timesteps=timesteps, label_budget=labels,
                 initial_label_fraction=0.05, labels_done_at=1.0, seed=seed, lockstep=False)
    try:
        for name in COUNTED:
            setattr(fitting.RewardFitter, name, counting(name))
        with Workbench(cfg, Path(tempfile.mkdtemp()) / "calls.sqlite") as wb:
            wb.start()
            wb.teach(PerfectTeacher(), interval=interval)
            wait_until_finished(wb, stall_timeout=300)
    finally:
        for name, original in originals.items():
            setattr(fitting.RewardFitter, name, original)
    return calls


def main(argv: list[str] | None = None) -> dict[str, Any]:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("env_id", nargs="?", default="Hopper-v5")
    p.add_argument("--timesteps", type=int, default=20_000)
    p.add_argument("--labels", type=int, default=40)
    p.add_argument("--interval", type=float, default=1.0,
                   help="seconds between the teacher's answers")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--record", action="store_true",
                   help="append the summary to docs/results/torch_calls.jsonl")
    args = p.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    calls = count_calls(args.env_id, args.timesteps, args.labels, args.interval, args.seed)
    summary: dict[str, Any] = {"env": args.env_id, "timesteps": args.timesteps,
                               "labels": args.labels, "interval": args.interval}
    for name, counts in calls.items():
        summary[name] = {"n": len(counts), "calls_each": counts,
                         "mean": round(statistics.fmean(counts), 1) if counts else None}
    if args.record:
        from bench.results import record

        record("torch_calls", summary)
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
