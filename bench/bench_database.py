"""Speed of the preference database: durable labels per second, and opening a big session.

Run from the repository root::

    .venv/bin/python -m bench.bench_database [--comparisons 10000] [--labels 300]

1. ``answer()`` in a loop on one thread: each call commits and fsyncs before it returns.
2. A session file with 10,000 comparisons between 20,000 Hopper-sized segments of 50 steps
   (obs 11 float64, action 3 float32, qpos 6 and qvel 6 float64, reward, failed flag, two
   info entries) is built, closed and opened again: the time to open it (with and without
   the integrity check, which reads the whole file), to read the training set cold and
   again with the segment cache warm, and to export and re-import it.

Times are from a warm page cache: the file was just written.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from prefrl_nb.data.segments import LABELS, Comparison, Segment
from prefrl_nb.data.store import PreferenceDB

STEPS = 50


def hopper_segment(rng: np.random.Generator, timestep: int) -> Segment:
    """A segment shaped like Hopper-v5's, with random contents."""
    obs = rng.normal(size=(STEPS + 1, 11))
    return Segment(
        obs=obs[:-1],
        actions=rng.uniform(-1, 1, size=(STEPS, 3)).astype(np.float32),
        next_obs=obs[1:],
        true_rewards=rng.normal(size=STEPS),
        infos={"x_position": rng.normal(size=STEPS), "x_velocity": rng.normal(size=STEPS)},
        qpos=rng.normal(size=(STEPS, 6)),
        qvel=rng.normal(size=(STEPS, 6)),
        failed=np.zeros(STEPS, dtype=bool),
        env_id="Hopper-v5",
        timestep=timestep,
        episode=timestep // 1000,
        start=timestep % 1000,
    )


def bench_labels(tmp: Path, n: int) -> None:
    rng = np.random.default_rng(0)
    with PreferenceDB(tmp / "labels.db") as db:
        a, b = db.add_segments([hopper_segment(rng, 0), hopper_segment(rng, 1)])
        queries = db.add_queries([(a, b, 0.1)] * n, timestep=0)
        times = []
        t_all = time.perf_counter()
        for i, q in enumerate(queries):
            t0 = time.perf_counter()
            db.answer(q.id, ("left", "right", "equal")[i % 3], "teacher:bench")
            times.append(time.perf_counter() - t0)
        total = time.perf_counter() - t_all
    ms = np.array(times) * 1e3
    print(f"durable labels: {n / total:8.0f} labels/s   (answer(): median "
          f"{np.median(ms):.2f} ms, p99 {np.percentile(ms, 99):.2f} ms, max {ms.max():.2f} ms)")


def build(path: Path, n_comparisons: int) -> None:
    rng = np.random.default_rng(1)
    batch = 1000
    with PreferenceDB(path) as db:
        for start in range(0, n_comparisons, batch):
            m = min(batch, n_comparisons - start)
            ids = db.add_segments([hopper_segment(rng, 100 * (start + i)) for i in range(2 * m)])
            db.add_comparisons([
                Comparison(ids[2 * i], ids[2 * i + 1], LABELS[int(rng.integers(len(LABELS)))],
                           "teacher:bench", created_at=time.time(), response_time=3.0,
                           disagreement=float(rng.random()), timestep=100 * (start + i))
                for i in range(m)
            ])


def timed(fn: Callable[[], object], repeats: int = 1) -> float:
    """Median seconds of ``repeats`` calls of ``fn``."""
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return statistics.median(out)


def bench_big(tmp: Path, n: int) -> None:
    path = tmp / "big.db"
    t_build = timed(lambda: build(path, n))
    size_mb = path.stat().st_size / 2**20
    print(f"built {n} comparisons / {2 * n} segments of {STEPS} steps in {t_build:.1f} s "
          f"({size_mb:.0f} MiB, {size_mb * 2**20 / (2 * n) / 1024:.1f} KiB per segment)")

    def open_close(verify: bool) -> None:
        PreferenceDB(path, verify=verify).close()

    print(f"open (integrity check):  {timed(lambda: open_close(True), 3) * 1e3:8.1f} ms")
    print(f"open (no check):         {timed(lambda: open_close(False), 3) * 1e3:8.1f} ms")

    with PreferenceDB(path) as db:
        t_count = timed(lambda: db.num_comparisons(trainable_only=True), 3)
        t_ids = timed(db.training_ids, 3)
        t_cold = timed(db.training_set)
        t_warm = timed(db.training_set, 3)
        left, _, mu = db.training_set()
        cache = db._cache
        print(f"num_comparisons:         {t_count * 1e3:8.1f} ms")
        print(f"training_ids ({len(mu)} pairs): {t_ids * 1e3:6.1f} ms")
        print(f"training_set cold:       {t_cold * 1e3:8.1f} ms")
        print(f"training_set warm:       {t_warm * 1e3:8.1f} ms   (cache holds {len(cache)} "
              f"segments, {cache.nbytes / 2**20:.0f} MiB)")
        t_export = timed(lambda: db.export(tmp / "export"))
    export_mb = sum(p.stat().st_size for p in (tmp / "export").iterdir()) / 2**20
    print(f"export:                  {t_export:8.2f} s    ({export_mb:.0f} MiB)")
    t_import = timed(lambda: PreferenceDB.import_export(tmp / "export", tmp / "copy.db").close())
    print(f"import into a new file:  {t_import:8.2f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--comparisons", type=int, default=10_000)
    parser.add_argument("--labels", type=int, default=300)
    parser.add_argument("--dir", type=Path, default=None,
                        help="where to write the files (default: a temporary directory)")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_db_", dir=args.dir))
    try:
        bench_labels(tmp, args.labels)
        bench_big(tmp, args.comparisons)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
