"""CPU time by thread of this process and by child process over a stretch of a run, how
often each thread of this process blocked (its voluntary context switches), and how long
each waited for a core (its run-queue time).

Where a session's CPU goes apart from the agent's own thread: the fit thread (which hands
fits to its child and publishes each new ensemble), the query thread, the teacher, the
parent's waits, and the fit and clip processes. CPU seconds do not depend on what else
the machine runs, unlike wall time. Threads are named by :mod:`threading`; a thread that
ended keeps its last sample.

Waits: torch's Python bindings release the interpreter lock around every op, so another
thread that wakes (a reply from a child, a SQLite write done, a timer) takes the lock at
the agent's next op, and the agent blocks until it is handed back. Plain PPO's thread,
alone, does not block at all; each of the agent's waits in a session is such a handoff.
"""

from __future__ import annotations

import os
import statistics
import threading
from pathlib import Path

from prefrl_nb.session.child import running

_TICK = os.sysconf("SC_CLK_TCK")


def _cpu_seconds(stat_path: str, *, waited_children: bool = False) -> float | None:
    """utime + stime of a /proc stat file, seconds (with ``waited_children``, plus those
    of its children that ended: the clip process's ffmpeg runs); None if it is gone."""
    try:
        text = Path(stat_path).read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2:].split()  # after "pid (comm) "
    ticks = int(fields[11]) + int(fields[12])
    if waited_children:
        ticks += int(fields[13]) + int(fields[14])
    return ticks / _TICK


def waits(tid: int | None = None) -> int | None:
    """Voluntary context switches of thread ``tid`` of this process so far (the calling
    thread's by default): how often it blocked, on I/O, a lock, or the interpreter lock
    while another thread held it. None if the thread is gone."""
    tid = threading.get_native_id() if tid is None else tid
    try:
        text = Path(f"/proc/{os.getpid()}/task/{tid}/status").read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("voluntary_ctxt_switches:"):
            return int(line.split()[1])
    return None


def queued(tid: int | None = None) -> float | None:
    """Seconds thread ``tid`` of this process (the calling thread by default) has spent
    runnable but waiting for a core so far (``/proc/.../schedstat``'s run-queue time): the
    time other processes, or other threads, held the cores it could have run on. Unlike a
    wait for the interpreter lock, which is a block, not a queue. None if the thread is
    gone or the kernel keeps no schedstat."""
    tid = threading.get_native_id() if tid is None else tid
    try:
        fields = Path(f"/proc/{os.getpid()}/task/{tid}/schedstat").read_text().split()
    except OSError:
        return None
    return int(fields[1]) / 1e9


class CpuByThread:
    """Samples every thread of this process and every session child between
    :meth:`begin` and :meth:`end`; :meth:`end` returns CPU seconds by name, and then
    :meth:`waits` the voluntary context switches of this process's threads.

    Reading ``/proc`` releases the interpreter lock, and each release may hand it to
    another thread: the sampler looks every ``every`` seconds only. A thread that ends
    between two looks keeps what the last look saw."""

    def __init__(self, every: float = 2.0) -> None:
        self._every = every
        self._start: dict[str, tuple[float, int, float]] = {}
        self._last: dict[str, tuple[float, int, float]] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _sample(self) -> dict[str, tuple[float, int, float]]:
        """(CPU seconds, voluntary switches, run-queue seconds) by thread name and by child
        (0 switches; the child's main thread's queue)."""
        out: dict[str, tuple[float, int, float]] = {}
        pid = os.getpid()
        for t in threading.enumerate():
            if t.native_id is None:
                continue
            cpu = _cpu_seconds(f"/proc/{pid}/task/{t.native_id}/stat")
            n = waits(t.native_id)
            q = queued(t.native_id)
            if cpu is not None and n is not None:
                had = out.get(t.name, (0.0, 0, 0.0))
                out[t.name] = (had[0] + cpu, had[1] + n, had[2] + (q or 0.0))
        for name, child in running():
            cpu = _cpu_seconds(f"/proc/{child}/stat", waited_children=True)
            if cpu is not None:
                out[f"process {name}"] = (cpu, 0, 0.0)
        return out

    def begin(self) -> None:
        self._start = self._sample()
        self._last = dict(self._start)
        self._thread = threading.Thread(target=self._watch, daemon=True, name="bench-cpu")
        self._thread.start()

    def _watch(self) -> None:
        while not self._stop.wait(self._every):
            self._last.update(self._sample())

    def _used(self, i: int) -> dict[str, float]:
        return {k: v[i] - self._start.get(k, (0.0, 0, 0.0))[i] for k, v in self._last.items()
                if k != "bench-cpu"}

    def end(self) -> dict[str, float]:
        """CPU seconds each thread and child used since :meth:`begin`, largest first."""
        self._last.update(self._sample())
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        return dict(sorted(((k, round(v, 2)) for k, v in self._used(0).items() if v > 0),
                           key=lambda kv: -kv[1]))

    def waits(self) -> dict[str, int]:
        """Voluntary context switches of each thread of this process between
        :meth:`begin` and :meth:`end`, most first."""
        return dict(sorted(((k, int(v)) for k, v in self._used(1).items()
                            if v > 0 and not k.startswith("process ")),
                           key=lambda kv: -kv[1]))


    def queued(self) -> dict[str, float]:
        """Seconds each thread of this process spent waiting for a core between
        :meth:`begin` and :meth:`end` (:func:`queued`), most first."""
        return dict(sorted(((k, round(v, 3)) for k, v in self._used(2).items()
                            if v > 0 and not k.startswith("process ")),
                           key=lambda kv: -kv[1]))


AGENT = "prefrl-rl"
"""The session's agent thread."""


def time_split(fps: float, cpu: float, queued: float) -> dict[str, float]:
    """An agent's seconds per 10,000 steps at ``fps``: all of them (``wall``), on a core
    (``cpu`` per 10,000 steps), waiting for one (``queued``), and the rest blocked."""
    wall = 10_000 / fps
    return {"wall": round(wall, 3), "on_core": round(cpu, 3), "waiting_for_a_core":
            round(queued, 3), "blocked": round(wall - cpu - queued, 3)}


def mean_by_key(dicts: list[dict[str, float]]) -> dict[str, float]:
    """The mean of each key over ``dicts`` (0 where one lacks it), largest total first."""
    keys = sorted({k for d in dicts for k in d}, key=lambda k: -sum(d.get(k, 0) for d in dicts))
    return {k: round(statistics.mean(d.get(k, 0.0) for d in dicts), 3) for k in keys}


def pin_agent(agent_thread: str) -> set[int]:
    """Give the thread named ``agent_thread`` core 0 alone, and this process's other
    threads and its child processes the other cores (Linux; a machine of ≥ 2 cores).
    Threads started later take the affinity of the thread that starts them. Returns the
    cores this process had, for :func:`unpin`."""
    cores = sorted(os.sched_getaffinity(0))
    if len(cores) < 2:
        raise RuntimeError(f"pinning needs 2 cores or more; this process may use {cores}")
    agent, rest = {cores[0]}, set(cores[1:])
    found = False
    for t in threading.enumerate():
        if t.native_id is None:
            continue
        found |= t.name == agent_thread
        os.sched_setaffinity(t.native_id, agent if t.name == agent_thread else rest)
    if not found:
        raise RuntimeError(f"no thread named {agent_thread!r} is running")
    for _, pid in running():
        os.sched_setaffinity(pid, rest)
    return set(cores)


def unpin(every: set[int]) -> None:
    """Every thread of this process and its children back on the cores ``every``."""
    for t in threading.enumerate():
        if t.native_id is not None:
            os.sched_setaffinity(t.native_id, every)
    for _, pid in running():
        os.sched_setaffinity(pid, every)
