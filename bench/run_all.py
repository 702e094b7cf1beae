"""Runs the quick benchmarks one after another (a few minutes in all).

The long ones are run on their own: ``bench.bench_throughput`` and ``bench.bench_panel``
(needs Chromium) with the arguments in docs/benchmarks.md, ``bench.bench_label_efficiency``
(tens of minutes per env; superseded by the grid) with those in the Label efficiency section
of docs/archive/benchmarks-2026-12.md; the reproduction grid (learned reward against PPO
baselines over seeds) is ``bench.reproduce``.
"""

from __future__ import annotations

import subprocess
import sys

QUICK = ["bench.bench_database", "bench.bench_reward_model", "bench.bench_clips",
         "bench.bench_render_contention"]


def main() -> int:
    failed = []
    for module in QUICK:
        print(f"\n=== {module}", flush=True)
        if subprocess.run([sys.executable, "-m", module]).returncode != 0:
            failed.append(module)
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
