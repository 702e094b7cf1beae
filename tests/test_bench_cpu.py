"""The benchmarks' per-thread CPU and wait counters read what the kernel counts."""

from __future__ import annotations

import threading
import time

from bench.cpu import CpuByThread, waits


def test_waits_counts_a_threads_blocking() -> None:
    before = waits()
    assert before is not None
    for _ in range(20):
        time.sleep(0.001)  # each sleep blocks this thread once
    after = waits()
    assert after is not None and after - before >= 20


def test_cpu_by_thread_tells_a_busy_thread_from_a_waiting_one() -> None:
    stop = threading.Event()
    spun = threading.Event()

    def spin() -> None:
        end = time.thread_time() + 0.3
        while time.thread_time() < end:
            pass
        spun.set()
        stop.wait()  # alive until the sampler's last look, which then sees all it used

    def nap() -> None:
        while not stop.wait(0.002):
            pass

    sampler = CpuByThread(every=0.05)
    sampler.begin()
    napper = threading.Thread(target=nap, name="test-nap")
    spinner = threading.Thread(target=spin, name="test-spin")
    napper.start()
    spinner.start()
    spun.wait()
    time.sleep(0.1)
    used = sampler.end()
    stop.set()
    napper.join()
    spinner.join()
    blocked = sampler.waits()
    assert used.get("test-spin", 0.0) >= 0.2
    assert used.get("test-nap", 0.0) < used["test-spin"]
    assert blocked.get("test-nap", 0) >= 20
    assert "bench-cpu" not in used and "bench-cpu" not in blocked


def test_queued_counts_the_time_a_thread_waited_for_a_core() -> None:
    import os
    import subprocess
    import sys

    from bench.cpu import queued, time_split

    # More busy processes than cores: this spinning thread must wait for one in turn.
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
               for _ in range(len(os.sched_getaffinity(0)) + 1)]
    try:
        time.sleep(0.2)
        before = queued()
        end = time.thread_time() + 0.5
        while time.thread_time() < end:
            pass
        after = queued()
    finally:
        for b in burners:
            b.kill()
            b.wait()
    assert before is not None and after is not None
    assert after - before > 0.1, after - before
    split = time_split(2_000, 4.0, 0.5)  # 10,000 steps in 5 s: 4 on a core, 0.5 queued
    assert split == {"wall": 5.0, "on_core": 4.0, "waiting_for_a_core": 0.5, "blocked": 0.5}
