"""The writer and the readers: concurrent threads, a killed writer that keeps every
acknowledged answer, readers that never wait, and another process's close that leaves the
WAL alone."""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

from prefrl_nb.data.store import PreferenceDB
from tests.segments_for_tests import cid, tiny_segment


def test_concurrent_writers_and_readers(tmp_path: Path) -> None:
    n = 20
    with PreferenceDB(tmp_path / "s.db") as db:
        base = db.add_segments([tiny_segment(float(i)) for i in range(2 * n)])
        queries = [db.add_query(base[2 * i], base[2 * i + 1], float(i), i) for i in range(n)]
        errors: list[BaseException] = []
        done = threading.Event()
        answered: list[int] = []
        added: list[int] = []

        def guarded(fn: Callable[[], None]) -> Callable[[], None]:
            def run() -> None:
                try:
                    fn()
                except BaseException as e:  # collected, re-raised by the test
                    errors.append(e)
            return run

        def answer_half(part: int) -> None:
            for q in queries[part::2]:
                c = db.answer(q.id, ("left", "right", "equal", "cant_tell")[q.id % 4], "human:a")
                assert c.id is not None
                answered.append(c.id)

        def add_some(part: int) -> None:
            for i in range(n):
                added.extend(db.add_segments([tiny_segment(100.0 * part + i)]))

        def read() -> None:
            seen = 0
            while not done.is_set():
                # Each call sees a later state than the one before it.
                pending = db.pending_queries()
                count = db.num_comparisons()
                assert count >= seen  # never goes back
                seen = count
                comps = db.comparisons()
                assert len(comps) >= count and len(pending) + len(comps) >= n
                left, right, mu = db.training_set()
                assert len(left) == len(right) == len(mu)
                assert len(mu) <= db.num_comparisons(trainable_only=True)
                assert set(mu.tolist()) <= {0.0, 0.5, 1.0}
                ids = [c.left_id for c in comps] + [c.right_id for c in comps]
                assert len(db.get_segments(ids)) == len(ids)

        writers = [threading.Thread(target=guarded(partial(answer_half, p))) for p in (0, 1)]
        writers += [threading.Thread(target=guarded(partial(add_some, p))) for p in (2, 3)]
        readers = [threading.Thread(target=guarded(read)) for _ in range(2)]
        for t in readers + writers:
            t.start()
        for t in writers:
            t.join()
        done.set()
        for t in readers:
            t.join()
        if errors:
            raise errors[0]

    with PreferenceDB(tmp_path / "s.db") as db:
        comps = db.comparisons()
        assert sorted(answered) == [c.id for c in comps] and len(comps) == n
        assert db.pending_queries() == []
        assert {c.query_id for c in comps} == {q.id for q in queries}
        assert db.num_segments() == 2 * n + 2 * n and len(set(added)) == 2 * n
        values = sorted(db.get_segment(i).obs[0, 0] for i in added)
        assert values == sorted([100.0 * p + i for p in (2, 3) for i in range(n)])


_WRITER = textwrap.dedent(
    """
    import sys
    from prefrl_nb.data.store import PreferenceDB

    db = PreferenceDB(sys.argv[1])
    left, right = int(sys.argv[2]), int(sys.argv[3])
    print("ready", flush=True)
    for i in range(100000):
        q = db.add_query(left, right, 0.5, i)
        c = db.answer(q.id, "left" if i % 2 else "right", "teacher:perfect")
        print(c.id, flush=True)  # acknowledged: answer() has returned
    """
)


def test_sigkill_keeps_every_acknowledged_label(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    with PreferenceDB(path) as db:
        a, b = db.add_segments([tiny_segment(0.0), tiny_segment(1.0)])
    acknowledged: list[int] = []
    for stop_after in (7, 23, 41):  # three crashes; each restart reads what the last left
        child = subprocess.Popen(
            [sys.executable, "-c", _WRITER, str(path), str(a), str(b)],
            stdout=subprocess.PIPE, text=True, cwd=Path(__file__).parent.parent,
        )
        assert child.stdout is not None
        assert child.stdout.readline().strip() == "ready"
        got = 0
        while got < stop_after:
            line = child.stdout.readline()
            assert line, "the writer process ended early"
            acknowledged.append(int(line))
            got += 1
        os.kill(child.pid, signal.SIGKILL)  # mid-loop: possibly inside a commit
        rest = child.stdout.read()  # lines printed before the kill
        child.wait()
        child.stdout.close()
        acknowledged += [int(x) for x in rest.split()]
        assert child.returncode == -signal.SIGKILL

        with PreferenceDB(path) as db:
            stored = {cid(c) for c in db.comparisons()}
            assert set(acknowledged) <= stored
            # At most the label whose answer() had not returned may be extra.
            assert len(stored - set(acknowledged)) <= 1
            acknowledged += sorted(stored - set(acknowledged))
    assert len(acknowledged) >= 7 + 23 + 41


def test_reads_do_not_wait_for_a_long_write(tmp_path: Path) -> None:
    """A reader answers while another connection holds the write lock (WAL)."""
    path = tmp_path / "s.db"
    with PreferenceDB(path) as db:
        db.add_segment(tiny_segment())
        other = sqlite3.connect(path, isolation_level=None)
        other.execute("BEGIN IMMEDIATE")
        other.execute("INSERT INTO meta (key, value) VALUES ('x', '1')")
        t0 = time.perf_counter()
        assert db.num_segments() == 1 and db.get_meta("x") is None  # not committed yet
        assert time.perf_counter() - t0 < 1.0
        other.execute("COMMIT")
        other.close()
        assert db.get_meta("x") == 1


def test_file_is_in_wal_mode_with_full_sync(tmp_path: Path) -> None:
    """The durability promise rests on these two settings (a power cut can't be tested)."""
    path = tmp_path / "s.db"
    with PreferenceDB(path) as db:
        assert db._connections._writer.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        con = sqlite3.connect(path)
        assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        con.close()


WAL_READER = textwrap.dedent("""
    import sqlite3, sys
    con = sqlite3.connect(sys.argv[1])
    con.execute("SELECT count(*) FROM checkpoints").fetchone()
    print("open", flush=True)
    sys.stdin.readline()
    con.close()  # the last connection, if it can lock the file alone, removes the WAL
    print("closed", flush=True)
""")


def test_opening_a_session_again_while_it_runs_keeps_its_wal_from_another_processs_close(
    tmp_path: Path,
) -> None:
    # A re-run cell opens a running session's file a second time in the same process, while
    # the fit process reads it. POSIX drops every lock a process holds on a file when the
    # process closes any descriptor of it, so a plain open() and close() of the file would
    # leave the running session without its lock: the fit process, closing, would take
    # itself for the last connection and remove the WAL under the session's writer.
    path = tmp_path / "s.sqlite"
    db = PreferenceDB(path)
    db.add_checkpoint("policy", "before", 0)
    reader = subprocess.Popen([sys.executable, "-c", WAL_READER, str(path)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert reader.stdout is not None and reader.stdout.readline().strip() == "open"
        PreferenceDB(path).close()
        out, _ = reader.communicate("\n", timeout=30)
        assert out.strip() == "closed"
        assert Path(f"{path}-wal").exists(), "the other process removed the running session's WAL"
        db.add_checkpoint("policy", "after", 1)
    finally:
        reader.kill()
        db.close()
    with PreferenceDB(path) as again:
        assert [c["path"] for c in again.checkpoints()] == ["before", "after"]
