"""Tests of the preference database, on real SQLite files."""

from __future__ import annotations

import hashlib
import json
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

import numpy as np
import pytest

from prefrl_nb.data.segments import Comparison, Segment
from prefrl_nb.data.store import (
    SCHEMA_VERSION,
    AlreadyAnsweredError,
    CorruptDatabaseError,
    DatabaseError,
    ExportFormatError,
    NotADatabaseError,
    NotFoundError,
    PreferenceDB,
    SchemaTooNewError,
    decode_segment,
    encode_segment,
)

SEGMENT_FIELDS = ("obs", "actions", "next_obs", "true_rewards", "qpos", "qvel", "state", "failed")


def full_segment(k: int = 4, seed: int = 0) -> Segment:
    """A MuJoCo-like segment with every optional field set and mixed dtypes."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(k + 1, 3)).astype(np.float32)
    obs[1, 0] = -0.0  # bit patterns must survive, not only values
    return Segment(
        obs=obs[:-1],
        actions=rng.normal(size=(k, 2)).astype(np.float32),
        next_obs=obs[1:],
        true_rewards=rng.normal(size=k),
        infos={
            "x_velocity": rng.normal(size=k),
            "contact": rng.normal(size=(k, 2)).astype(np.float32),
            "flag": rng.random(k) > 0.5,
            "count": np.arange(k, dtype=np.int64) * 2**40,
        },
        qpos=rng.normal(size=(k, 6)),
        qvel=rng.normal(size=(k, 6)),
        state=rng.integers(0, 9, size=(k, 2)).astype(np.int64),
        failed=np.array([False] * (k - 1) + [True]),
        env_id="Hopper-v5 ✓",
        timestep=2**40 + 3,
        episode=7,
        start=12,
    )


def sparse_segment(k: int = 3) -> Segment:
    """A discrete-action segment with every optional field ``None`` and next_obs not shifted."""
    return Segment(
        obs=np.arange(k * 4, dtype=np.int64).reshape(k, 4),
        actions=np.array([0, 1, 1][:k], dtype=np.int64),  # 0-d action shape
        next_obs=np.full((k, 4), 9, dtype=np.int64),
        failed=None,
    )


def tiny_segment(value: float = 0.0, k: int = 2) -> Segment:
    obs = np.full((k, 2), value)
    return Segment(obs=obs, actions=np.zeros((k, 1), np.float32), next_obs=obs + 1.0)


def assert_same_segment(a: Segment, b: Segment) -> None:
    for name in SEGMENT_FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        if x is None or y is None:
            assert x is None and y is None, name
            continue
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name
    assert list(a.infos) == list(b.infos)
    for key in a.infos:
        x, y = np.asarray(a.infos[key]), np.asarray(b.infos[key])
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), key
    assert (a.env_id, a.timestep, a.episode, a.start) == (b.env_id, b.timestep, b.episode, b.start)


def cid(c: Comparison) -> int:
    """The id of a stored comparison (``Comparison.id`` is optional in the data model)."""
    assert c.id is not None
    return c.id


def file_state(path: Path) -> tuple[str, int, list[str]]:
    """Content hash, mtime and the side files next to ``path``."""
    side = sorted(p.name for p in path.parent.iterdir() if p.name != path.name)
    return hashlib.sha256(path.read_bytes()).hexdigest(), path.stat().st_mtime_ns, side


# ------------------------------------------------------------------------- round trips


def test_segment_blob_round_trip_and_read_only() -> None:
    for seg in (full_segment(), sparse_segment(), full_segment(k=1)):
        back = decode_segment(encode_segment(seg), env_id=seg.env_id, timestep=seg.timestep,
                              episode=seg.episode, start=seg.start)
        assert_same_segment(seg, back)
        assert not back.obs.flags.writeable and not back.next_obs.flags.writeable
    # A shifted next_obs stores only its last row.
    seg = full_segment(k=50)
    unshifted = Segment(obs=seg.obs, actions=seg.actions, next_obs=seg.next_obs.copy() + 1)
    shifted = Segment(obs=seg.obs, actions=seg.actions, next_obs=seg.next_obs)
    saved = len(encode_segment(unshifted)) - len(encode_segment(shifted))
    assert abs(saved - 49 * 3 * 4) <= 8  # 49 rows of 3 float32, give or take padding


def test_picture_segments_are_stored_deflated_and_come_back_exactly(tmp_path: Path) -> None:
    # 25 steps of 4 stacked 84x84 frames, as Atari sessions store them: each step's stack
    # repeats three frames of the last one; the screens are flat colour with a moving block.
    rng = np.random.default_rng(0)
    frames = np.full((28, 84, 84), 40, np.uint8)
    for t in range(28):
        frames[t, 10 + t:20 + t, 30:40] = 200
        frames[t, 70:, :] = rng.integers(0, 4, (14, 84), dtype=np.uint8)  # a noisy strip
    stacks = np.stack([frames[t:t + 4] for t in range(25)])  # (25, 4, 84, 84)
    state = rng.integers(0, 3, (25, 14_000), dtype=np.uint8)
    seg = Segment(obs=stacks[:-1].copy(), actions=np.arange(24), next_obs=stacks[1:].copy(),
                  true_rewards=np.zeros(24), state=state[:24])
    blob = encode_segment(seg)
    raw = seg.obs.nbytes + 4 * 84 * 84 + seg.state.nbytes  # next_obs keeps only its last row
    assert len(blob) < raw / 4
    back = decode_segment(blob)
    assert_same_segment(seg, back)
    assert not back.obs.flags.writeable
    # Only the pictures are deflated (their header entries carry a stored size); vector
    # segments stay raw, read back as views into the stored bytes.
    def deflated(b: bytes) -> set[str]:
        n = int.from_bytes(b[4:8], "little")
        return {e[0] for e in json.loads(b[8:8 + n])["arrays"] if len(e) == 5}

    assert deflated(blob) == {"obs", "next_obs", "state"}  # next_obs: its last stack
    assert deflated(encode_segment(full_segment())) == set()
    with PreferenceDB(tmp_path / "s.db") as db:
        sid = db.add_segment(seg)
    with PreferenceDB(tmp_path / "s.db") as db:
        assert_same_segment(seg, db.get_segment(sid))


def test_every_field_survives_reopening(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    segs = [full_segment(), sparse_segment(), tiny_segment(1.5)]
    with PreferenceDB(path) as db:
        ids = db.add_segments(segs)
        q1 = db.add_query(ids[0], ids[1], disagreement=0.25, timestep=1000)
        q2 = db.add_query(ids[1], ids[2], disagreement=None, timestep=2000)
        c1 = db.answer(q1.id, "right", "human:ana", response_time=3.5)
        c2 = db.add_comparison(ids[2], ids[0], "equal", "teacher:perfect", disagreement=0.5,
                               timestep=77, created_at=123.25)
        assert c1.query_id == q1.id and c1.disagreement == 0.25 and c1.timestep == 1000
        assert (c1.left_id, c1.right_id) == (ids[0], ids[1]) and c2.query_id is None
        db.set_config({"env_id": "Hopper-v5", "lr": 3e-4, "sizes": [64, 64], "n": np.int64(3)})
        db.set_meta("timesteps", 12345)
        db.set_meta("state", {"a": [1, 2], "big": 2**100})
        ck = db.add_checkpoint("policy", "ckpt/p1.zip", 500, {"return": 12.5})
        db.add_checkpoint("policy", "ckpt/p2.zip", 900)
        db.add_checkpoint("reward", "ckpt/r1.pt", 600)

    with PreferenceDB(path) as db:  # a fresh process would see the same: nothing cached
        assert db.num_segments() == 3
        for i, seg in zip(ids, segs, strict=True):
            assert_same_segment(seg, db.get_segment(i))
        assert db.get_query(q1.id) == q1 and db.get_query(q2.id) == q2
        assert db.comparisons() == [c1, c2]
        assert db.get_comparison(cid(c1)) == c1
        assert db.pending_queries() == [q2]
        assert db.get_config() == {"env_id": "Hopper-v5", "lr": 3e-4, "sizes": [64, 64], "n": 3}
        assert db.get_meta("timesteps") == 12345
        assert db.get_meta("state") == {"a": [1, 2], "big": 2**100}
        assert db.get_meta("missing", default="d") == "d"
        latest = db.latest_checkpoint("policy")
        assert latest is not None and latest["path"] == "ckpt/p2.zip" and latest["extra"] == {}
        assert db.checkpoints("policy")[0]["id"] == ck
        assert db.checkpoints("policy")[0]["extra"] == {"return": 12.5}
        assert db.latest_checkpoint("nothing") is None


def test_segments_are_cached_read_only_and_bounded(tmp_path: Path) -> None:
    with PreferenceDB(tmp_path / "s.db") as db:
        a, b = db.add_segments([tiny_segment(1.0), tiny_segment(2.0)])
    # A tiny segment costs 72 bytes of arrays plus 1 KiB of overhead: room for one.
    with PreferenceDB(tmp_path / "s.db", cache_bytes=1500) as db:
        first = db.get_segment(a)
        assert db.get_segment(a) is first  # decoded once
        with pytest.raises(ValueError):
            first.obs[0, 0] = 5.0  # immutable: shared by every reader of the cache
        db.get_segment(b)  # evicts a: the budget holds one segment
        assert db.get_segment(a) is not first
        assert_same_segment(db.get_segment(a), first)
        assert [s.obs[0, 0] for s in db.get_segments([b, a, b])] == [2.0, 1.0, 2.0]
        with pytest.raises(NotFoundError, match="no segment with id 99"):
            db.get_segment(99)


def test_cache_keeps_hits_when_every_read_is_larger_than_it(tmp_path: Path) -> None:
    with PreferenceDB(tmp_path / "s.db") as db:
        ids = db.add_segments([tiny_segment(float(i)) for i in range(6)])
    with PreferenceDB(tmp_path / "s.db", cache_bytes=3 * 1096) as db:  # room for three
        first = db.get_segments(ids)
        for _ in range(3):  # a plain LRU would find none of them again
            again = db.get_segments(ids)
            assert sum(x is y for x, y in zip(first, again, strict=True)) == 3


# ------------------------------------------------------------------------- labels


def test_cant_tell_stored_but_not_trained_and_ties_give_half(tmp_path: Path) -> None:
    with PreferenceDB(tmp_path / "s.db") as db:
        s = db.add_segments([tiny_segment(float(i)) for i in range(4)])
        labels = ["left", "cant_tell", "equal", "right"]
        queries = [db.add_query(s[i], s[(i + 1) % 4], 0.1 * i, i) for i in range(4)]
        for q, label in zip(queries, labels, strict=True):
            db.answer(q.id, label, "human:ana")
        assert [c.label for c in db.comparisons()] == labels
        assert [c.label for c in db.comparisons(include_cant_tell=False)] == ["left", "equal",
                                                                              "right"]
        assert db.num_comparisons() == 4 and db.num_comparisons(trainable_only=True) == 3
        left, right, mu = db.training_set()
        assert mu.dtype == np.float64 and mu.tolist() == [1.0, 0.5, 0.0]
        assert [x.obs[0, 0] for x in left] == [0.0, 2.0, 3.0]
        assert [x.obs[0, 0] for x in right] == [1.0, 3.0, 0.0]
        lid, rid, mu2 = db.training_ids()
        assert lid.tolist() == [s[0], s[2], s[3]] and rid.tolist() == [s[1], s[3], s[0]]
        assert lid.dtype == np.int64 and mu2.tolist() == mu.tolist()


def test_empty_training_set(tmp_path: Path) -> None:
    with PreferenceDB(tmp_path / "s.db") as db:
        left, right, mu = db.training_set()
        assert left == [] and right == [] and mu.shape == (0,)


def test_double_answer_raises_and_undo_reopens_exactly_one(tmp_path: Path) -> None:
    with PreferenceDB(tmp_path / "s.db") as db:
        a, b = db.add_segments([tiny_segment(0.0), tiny_segment(1.0)])
        q1 = db.add_query(a, b, 0.3, 10)
        q2 = db.add_query(b, a, 0.2, 11)
        c1 = db.answer(q1.id, "left", "human:ana")
        with pytest.raises(AlreadyAnsweredError, match=f"query {q1.id} already has an answer"):
            db.answer(q1.id, "right", "human:ana")
        c2 = db.answer(q2.id, "right", "human:ana")
        c3 = db.add_comparison(a, b, "equal", "teacher:perfect")
        assert db.num_comparisons() == 3

        assert db.undo(cid(c1)) == q1
        assert [c.id for c in db.comparisons()] == [c2.id, c3.id]
        assert db.pending_queries() == [q1]
        assert db.undo(cid(c3)) is None  # a comparison without a query
        with pytest.raises(NotFoundError, match="to undo"):
            db.undo(cid(c1))
        c4 = db.answer(q1.id, "right", "human:ana")  # answerable again
        assert cid(c4) > cid(c3)  # ids are never reused
        assert [c.label for c in db.comparisons()] == ["right", "right"]


def test_two_threads_answering_one_query_record_one_answer(tmp_path: Path) -> None:
    with PreferenceDB(tmp_path / "s.db") as db:
        a, b = db.add_segments([tiny_segment(0.0), tiny_segment(1.0)])
        queries = [db.add_query(a, b, None, 0) for _ in range(10)]
        outcomes: list[str] = []
        barrier = threading.Barrier(2)

        def click(label: str) -> None:
            barrier.wait()
            for q in queries:
                try:
                    db.answer(q.id, label, "human:ana")
                    outcomes.append("ok")
                except AlreadyAnsweredError:
                    outcomes.append("refused")

        threads = [threading.Thread(target=click, args=(x,)) for x in ("left", "right")]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert outcomes.count("ok") == 10 and outcomes.count("refused") == 10
        assert db.num_comparisons() == 10 and db.pending_queries() == []


def test_bad_input_gives_clear_errors(tmp_path: Path) -> None:
    with PreferenceDB(tmp_path / "s.db") as db:
        a, b = db.add_segments([tiny_segment(0.0), tiny_segment(1.0)])
        q = db.add_query(a, b, None, 0)
        with pytest.raises(ValueError, match="unknown answer 'better'"):
            db.answer(q.id, "better", "human:ana")
        with pytest.raises(ValueError, match="must look like 'kind:name'"):
            db.answer(q.id, "left", "ana")
        with pytest.raises(ValueError, match="must look like 'kind:name'"):
            db.add_comparison(a, b, "left", "human:")
        with pytest.raises(ValueError, match="unknown answer"):
            db.add_comparison(a, b, "LEFT", "human:ana")
        with pytest.raises(ValueError, match="response time must be a finite"):
            db.answer(q.id, "left", "human:ana", response_time=float("nan"))
        with pytest.raises(NotFoundError, match="no query with id 999"):
            db.answer(999, "left", "human:ana")
        with pytest.raises(NotFoundError, match="no segment with id 42"):
            db.add_query(a, 42, None, 0)
        with pytest.raises(TypeError, match="must be an integer"):
            db.add_query(a, 1.5, None, 0)  # type: ignore[arg-type]
        with pytest.raises(TypeError, match="config must be a mapping"):
            db.set_config([1, 2])  # type: ignore[arg-type]
        with pytest.raises(TypeError, match="must be JSON data"):
            db.set_meta("x", object())
        bad = Segment(obs=np.array([["a"], ["b"]]), actions=np.zeros(2), next_obs=np.array(
            [["a"], ["b"]]))
        with pytest.raises(ValueError, match="only bool, integer, float"):
            db.add_segment(bad)
        # Nothing of the failed calls was stored, the query is still open.
        assert db.num_comparisons() == 0 and db.pending_queries() == [q]
        assert db.num_segments() == 2
        # numpy integers are fine as ids (query selection hands them out).
        c = db.answer(np.int64(q.id), "left", "human:ana")
        assert c.query_id == q.id
    with pytest.raises(DatabaseError, match="is closed"):
        db.num_segments()


# ------------------------------------------------------------------------- concurrency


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


# ------------------------------------------------------------------------- crash safety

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


# ------------------------------------------------------------------------- refusing files


def make_db(path: Path, n_segments: int = 3, n_comparisons: int = 2) -> None:
    with PreferenceDB(path) as db:
        ids = db.add_segments([tiny_segment(float(i)) for i in range(n_segments)])
        db.add_comparisons([
            Comparison(ids[i % n_segments], ids[(i + 1) % n_segments], "left", "human:a", 0.0)
            for i in range(n_comparisons)
        ])
    assert not Path(f"{path}-wal").exists()


def test_new_schema_is_refused_and_left_unchanged(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    make_db(path)
    con = sqlite3.connect(path)
    con.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    con.close()
    before = file_state(path)
    with pytest.raises(SchemaTooNewError, match=f"schema version {SCHEMA_VERSION + 1}.*upgrade"):
        PreferenceDB(path)
    assert file_state(path) == before


def test_text_file_is_refused_and_left_unchanged(tmp_path: Path) -> None:
    path = tmp_path / "notes.db"
    path.write_text("my labels\nleft, right\n")
    before = file_state(path)
    with pytest.raises(NotADatabaseError, match="is not an SQLite database.*new file name"):
        PreferenceDB(path)
    assert file_state(path) == before
    with pytest.raises(NotADatabaseError, match="is a directory"):
        PreferenceDB(tmp_path)


def test_other_programs_sqlite_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "other.db"
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE users (name TEXT)")
    con.commit()
    con.close()
    before = file_state(path)
    with pytest.raises(NotADatabaseError, match="another program.*'users'"):
        PreferenceDB(path)
    assert file_state(path) == before


@pytest.mark.parametrize("damage", ["middle_page", "header"])
def test_corrupt_file_is_refused_and_left_unchanged(tmp_path: Path, damage: str) -> None:
    path = tmp_path / "s.db"
    # Small rows only: every page is a b-tree page, so damage anywhere is detectable.
    make_db(path, n_segments=40, n_comparisons=300)
    data = bytearray(path.read_bytes())
    page = 4096
    pages = len(data) // page
    assert pages >= 8
    if damage == "middle_page":
        mid = pages // 2
        data[mid * page : (mid + 1) * page] = b"\xff" * page
    else:
        data[16:24] = b"\x00\x03\x07\x09\x00\x00\x00\x00"  # page size 3, bad versions
    path.write_bytes(bytes(data))
    before = file_state(path)
    with pytest.raises(CorruptDatabaseError, match="damaged") as info:
        PreferenceDB(path)
    assert str(path) in str(info.value)
    assert file_state(path) == before


def test_damaged_segment_blob_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    with PreferenceDB(path) as db:
        sid = db.add_segment(full_segment())
    con = sqlite3.connect(path)
    blob = bytearray(con.execute("SELECT data FROM segments").fetchone()[0])
    blob[-3] ^= 0xFF  # SQLite's own checks can't see a flipped bit inside a blob
    con.execute("UPDATE segments SET data = ?", (bytes(blob),))
    con.commit()
    con.close()
    with PreferenceDB(path) as db:
        with pytest.raises(CorruptDatabaseError, match=f"segment {sid} .*checksum mismatch"):
            db.get_segment(sid)


def test_empty_file_becomes_a_database(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "dir" / "s.db"
    path.parent.mkdir(parents=True)
    path.touch()
    with PreferenceDB(path) as db:
        db.add_segment(tiny_segment())
    with PreferenceDB(path) as db:
        assert db.num_segments() == 1
    with PreferenceDB(tmp_path / "new" / "s.db") as db:  # parents created
        assert db.num_segments() == 0


# ------------------------------------------------------------------------- export / import


def test_export_import_round_trip(tmp_path: Path) -> None:
    src_path = tmp_path / "src.db"
    with PreferenceDB(src_path) as src:
        ids = src.add_segments([full_segment(seed=1), sparse_segment(), tiny_segment(3.0),
                                tiny_segment(4.0), tiny_segment(5.0, k=3)])
        q = src.add_query(ids[0], ids[1], 0.125, 500)
        src.add_query(ids[2], ids[3], None, 600)  # pending: not exported
        src.answer(q.id, "left", "human:ana", response_time=2.25)
        src.add_comparison(ids[1], ids[2], "cant_tell", "teacher:noisy", disagreement=0.5,
                           timestep=9, created_at=1.5)
        src.add_comparison(ids[2], ids[0], "equal", "teacher:perfect")
        src.add_comparison(ids[4], ids[2], "right", "teacher:perfect")
        src.set_config({"env_id": "Hopper-v5"})
        out = src.export(tmp_path / "export")
        src_comps = src.comparisons()
        src_segs = {i: src.get_segment(i) for i in ids}
        src_query = src.get_query(q.id)

    assert out == tmp_path / "export"
    assert sorted(p.name for p in out.iterdir()) == [
        "comparisons.jsonl", "manifest.json", "segments.npz"]
    lines = (out / "comparisons.jsonl").read_text().splitlines()
    assert len(lines) == 4 and json.loads(lines[0])["label"] == "left"
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["num_segments"] == 4  # the pending query's segment 4 is not used
    assert manifest["config"] == {"env_id": "Hopper-v5"}
    assert manifest["source"] == src_path.name  # no folder of the exporter's disk
    # Three different layouts (fields, dtypes, shapes): three groups of stacked arrays.
    assert [[m["id"] for m in g["segments"]] for g in manifest["groups"]] == [[1], [2], [3, 5]]
    assert manifest["groups"][0]["infos"] == ["x_velocity", "contact", "flag", "count"]
    with np.load(out / "segments.npz") as npz:  # readable with numpy alone
        assert npz["g0/obs"].dtype == np.float32 and npz["g0/obs"].shape == (4, 3)
        assert npz["g0/info/1"].shape == (4, 2) and "g1/qpos" not in npz
        assert npz["g2/obs"].shape == (2 + 3, 2)

    # Into an existing database that already has rows: every id moves.
    dst_path = tmp_path / "dst.db"
    with PreferenceDB(dst_path) as dst:
        dst.add_segments([tiny_segment(9.0)] * 5)
        dst.add_comparison(1, 2, "left", "human:bo")
    with PreferenceDB(dst_path) as dst:
        result = dst.import_from(out)
        assert set(result.segment_ids) == {ids[0], ids[1], ids[2], ids[4]}
        assert all(new != old for old, new in result.segment_ids.items())
        imported = dst.comparisons()[1:]
        assert len(imported) == 4
        for old, new in zip(src_comps, imported, strict=True):
            assert result.comparison_ids[cid(old)] == new.id
            assert new.left_id == result.segment_ids[old.left_id]
            assert new.right_id == result.segment_ids[old.right_id]
            assert (new.label, new.labeller, new.created_at, new.response_time,
                    new.disagreement, new.timestep) == (
                        old.label, old.labeller, old.created_at, old.response_time,
                        old.disagreement, old.timestep)
            assert (new.query_id is None) == (old.query_id is None)
            assert_same_segment(dst.get_segment(new.left_id), src_segs[old.left_id])
            assert_same_segment(dst.get_segment(new.right_id), src_segs[old.right_id])
        new_query = dst.get_query(result.query_ids[q.id])
        assert new_query.created_at == src_query.created_at
        assert new_query.disagreement == 0.125 and new_query.timestep == 500
        assert dst.pending_queries() == []  # answered queries come back answered
        assert dst.num_comparisons(trainable_only=True) == 4  # 1 old + 3 imported

    # Into a new file, via the class method; a second export of it is identical in content.
    with PreferenceDB.import_export(out, tmp_path / "new.db") as fresh:
        assert [c.label for c in fresh.comparisons()] == ["left", "cant_tell", "equal", "right"]
        again = fresh.export(tmp_path / "export2")
    lines2 = (again / "comparisons.jsonl").read_text().splitlines()
    strip = [{k: v for k, v in json.loads(x).items() if k not in ("id", "left_id", "right_id",
                                                                   "query")} for x in lines]
    strip2 = [{k: v for k, v in json.loads(x).items() if k not in ("id", "left_id", "right_id",
                                                                    "query")} for x in lines2]
    assert strip == strip2


def test_import_of_a_broken_export_changes_nothing(tmp_path: Path) -> None:
    with PreferenceDB(tmp_path / "src.db") as src:
        a, b = src.add_segments([tiny_segment(0.0), tiny_segment(1.0)])
        src.add_comparison(a, b, "left", "human:ana")
        out = src.export(tmp_path / "export")
    lines = (out / "comparisons.jsonl").read_text()
    (out / "comparisons.jsonl").write_text(lines + lines.replace(f'"left_id": {a}',
                                                                 '"left_id": 77'))
    with PreferenceDB(tmp_path / "dst.db") as dst:
        with pytest.raises(ExportFormatError, match=r"segments \[77\] missing"):
            dst.import_from(out)
        (out / "comparisons.jsonl").write_text(lines.replace('"left"', '"sideways"'))
        with pytest.raises(ExportFormatError, match="unknown answer 'sideways'"):
            dst.import_from(out)
        with pytest.raises(ExportFormatError, match="manifest.json is missing"):
            dst.import_from(tmp_path)
        assert dst.num_segments() == 0 and dst.num_comparisons() == 0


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
        assert db._writer.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        con = sqlite3.connect(path)
        assert con.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        con.close()


def test_importing_an_export_twice_keeps_one_copy_of_each_label(tmp_path: Path) -> None:
    with PreferenceDB(tmp_path / "src.db") as src:
        a, b, c = src.add_segments([tiny_segment(0.0), tiny_segment(1.0), tiny_segment(2.0)])
        first = src.add_comparison(a, b, "left", "human:ana")
        src.add_comparison(b, c, "equal", "teacher:perfect")
        out = src.export(tmp_path / "export")
        src.add_comparison(a, c, "right", "human:ana")
        later = src.export(tmp_path / "export-later")  # overlaps the first export
    with PreferenceDB(tmp_path / "dst.db") as dst:
        once = dst.import_from(out)
        assert len(once.comparison_ids) == 2 and once.already_here == {}
        twice = dst.import_from(out)
        assert twice.comparison_ids == {} and twice.segment_ids == {}
        assert twice.already_here == once.comparison_ids
        merged = dst.import_from(later)
        assert len(merged.comparison_ids) == 1 and len(merged.already_here) == 2
        assert merged.already_here[cid(first)] == once.comparison_ids[cid(first)]
        assert dst.num_comparisons() == 3
        assert [x.label for x in dst.comparisons()] == ["left", "equal", "right"]


def test_add_pairs_stores_segments_queries_and_meta_together(tmp_path: Path) -> None:
    with PreferenceDB(tmp_path / "p.sqlite") as db:
        pairs = [(tiny_segment(1.0), tiny_segment(2.0), 0.5, 10),
                 (tiny_segment(3.0), tiny_segment(4.0), None, 20)]
        queries = db.add_pairs(pairs, meta={"rng": {"state": 7}})
        assert [q.disagreement for q in queries] == [0.5, None]
        assert [q.timestep for q in queries] == [10, 20]
        for query, (left, right, _, _) in zip(queries, pairs, strict=True):
            assert db.get_query(query.id) == query
            got_left, got_right = db.get_segments([query.left_id, query.right_id])
            assert_same_segment(got_left, left)
            assert_same_segment(got_right, right)
        assert db.get_meta("rng") == {"state": 7}
        # A value that cannot be stored stores nothing of the call.
        with pytest.raises(TypeError, match="meta value"):
            db.add_pairs([(tiny_segment(5.0), tiny_segment(6.0), 0.1, 30)],
                         meta={"rng": object()})
        assert db.num_queries() == 2 and db.num_segments() == 4
        # A pair refused half way through the transaction takes its segments back with it.
        with pytest.raises(ValueError, match="disagreement"):
            db.add_pairs([(tiny_segment(5.0), tiny_segment(6.0), float("nan"), 30)])
        assert db.num_queries() == 2 and db.num_segments() == 4
        assert db.add_pairs([], meta={"rng": 1}) == [] and db.get_meta("rng") == 1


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
