"""The preference database's API on real SQLite files and on a real PostgreSQL server (each
test that takes ``new_db`` runs on both): segments, queries, answers, undo, config, meta
and checkpoints."""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from prefrl_nb.data.errors import (
    AlreadyAnsweredError,
    CorruptDatabaseError,
    DatabaseError,
    NotFoundError,
)
from prefrl_nb.data.segments import Segment
from prefrl_nb.data.store import PreferenceDB
from tests.postgres_for_tests import Server
from tests.segments_for_tests import (
    assert_same_segment,
    cid,
    full_segment,
    sparse_segment,
    tiny_segment,
)


def test_every_field_survives_reopening(new_db: Callable[[str], str]) -> None:
    path = new_db("s.db")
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


def test_cant_tell_stored_but_not_trained_and_ties_give_half(new_db: Callable[[str], str]) -> None:
    with PreferenceDB(new_db("s.db")) as db:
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


def test_empty_training_set(new_db: Callable[[str], str]) -> None:
    with PreferenceDB(new_db("s.db")) as db:
        left, right, mu = db.training_set()
        assert left == [] and right == [] and mu.shape == (0,)


def test_double_answer_raises_and_undo_reopens_exactly_one(new_db: Callable[[str], str]) -> None:
    with PreferenceDB(new_db("s.db")) as db:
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


def test_two_threads_answering_one_query_record_one_answer(new_db: Callable[[str], str]) -> None:
    with PreferenceDB(new_db("s.db")) as db:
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


def test_bad_input_gives_clear_errors(new_db: Callable[[str], str]) -> None:
    with PreferenceDB(new_db("s.db")) as db:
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


def test_add_pairs_stores_segments_queries_and_meta_together(new_db: Callable[[str], str]) -> None:
    with PreferenceDB(new_db("p.sqlite")) as db:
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


def test_damaged_segment_blob_on_a_server_is_reported(postgres: Server) -> None:
    import psycopg

    url = postgres.url()
    with PreferenceDB(url) as db:
        sid = db.add_segment(full_segment())
        schema = f"prefrl_{db.name}"
    with psycopg.connect(postgres.base_url, autocommit=True) as con:
        blob = bytearray(con.execute(f"SELECT data FROM {schema}.segments").fetchone()[0])
        blob[-3] ^= 0xFF  # the server checks its pages, not the bytes we stored
        con.execute(f"UPDATE {schema}.segments SET data = %s", (bytes(blob),))
    with PreferenceDB(url) as db:
        with pytest.raises(CorruptDatabaseError, match=f"segment {sid} .*checksum mismatch"):
            db.get_segment(sid)


def test_two_processes_answering_one_query_on_a_server_record_one_answer(
    postgres: Server,
) -> None:
    import subprocess
    import sys

    url = postgres.url()
    with PreferenceDB(url) as db:
        a, b = db.add_segments([tiny_segment(0.0), tiny_segment(1.0)])
        ids = [db.add_query(a, b, None, 0).id for _ in range(30)]
    script = (
        "import sys\n"
        "from prefrl_nb.data.errors import AlreadyAnsweredError\n"
        "from prefrl_nb.data.store import PreferenceDB\n"
        "db = PreferenceDB(sys.argv[1]); ok = 0\n"
        f"for q in {ids}:\n"
        "    try: db.answer(q, 'left', sys.argv[2]); ok += 1\n"
        "    except AlreadyAnsweredError: pass\n"
        "print(ok)\n"
    )
    procs = [subprocess.Popen([sys.executable, "-c", script, url, f"human:p{i}"],
                              stdout=subprocess.PIPE, text=True) for i in range(3)]
    counts = [int(p.communicate(timeout=60)[0]) for p in procs]
    assert sum(counts) == 30
    with PreferenceDB(url) as db:
        assert db.num_comparisons() == 30 and db.pending_queries() == []
        assert sorted(c.query_id or 0 for c in db.comparisons()) == ids
