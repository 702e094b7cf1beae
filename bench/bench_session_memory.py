"""Peak memory of a whole session, summed over its processes, at a large label count.

A lockstep session with a perfect teacher and a viewer open (so the clip process runs
and renders the next pairs, as for a person), ``--labels`` labels over ``--timesteps``
steps. Memory does not grow with the run's length once its bounded stores are full: the
step buffer keeps ``Config.buffer_steps`` steps (reached after that many steps) and each
database connection's segment cache is capped; what grows with the run is the labelled
segments. So a short run with the labels of a long one comes near the long one's peak, but
not all the way: on Hopper-v5 with 700 labels, 100k steps peaked at 940 MiB of summed Pss
and 1M steps at 998 MiB (the fit process grew most; table ``session_memory`` in
``docs/results/README.md``, and the archive's Memory section,
``docs/archive/benchmarks-2026-12.md``). The run's length is given with the result.

Usage::

    python -m bench.bench_session_memory Hopper-v5 --timesteps 100000 --labels 700

The last line printed is one JSON object: peak resident memory (VmHWM) of the session's
process, its fit process and its clip process, and their sum; and the peak of the
processes' summed proportional set size (shared library pages counted once; see
:mod:`bench.memory`).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")


def main(argv: list[str] | None = None) -> dict[str, Any]:
    import torch

    from bench.memory import PeakMemory
    from bench.session_wait import wait_until_finished
    from prefrl_nb import Config, Workbench
    from prefrl_nb.teachers import PerfectTeacher

    torch.set_num_threads(1)
    p = argparse.ArgumentParser()
    p.add_argument("env_id", nargs="?", default="Hopper-v5")
    p.add_argument("--timesteps", type=int, default=100_000)
    p.add_argument("--labels", type=int, default=700)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-viewer", action="store_true", help="no clip process")
    p.add_argument("--record", action="store_true",
                   help="append the summary to docs/results/session_memory.jsonl")
    args = p.parse_args(argv)
    cfg = Config(env_id=args.env_id, total_timesteps=args.timesteps, label_budget=args.labels,
                 seed=args.seed, lockstep=True)
    memory = PeakMemory(every=0.5)
    t0 = time.monotonic()
    with Workbench(cfg, Path(tempfile.mkdtemp()) / "memory.sqlite") as wb:
        wb.start()
        if not args.no_viewer:
            wb.add_viewer()
        wb.teach(PerfectTeacher())
        status = wait_until_finished(wb, stall_timeout=900)
        labels, timesteps = wb.num_labels(), status.timesteps
    peaks = memory.stop()
    summary = {
        "env": args.env_id, "timesteps": timesteps, "labels": labels,
        "viewer": not args.no_viewer, "seconds": round(time.monotonic() - t0),
        **peaks,
        "total_peak_rss_mib": sum(v for k, v in peaks.items() if k.endswith("rss_mib")),
    }
    if args.record:
        from bench.results import record

        record("session_memory", summary)
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
