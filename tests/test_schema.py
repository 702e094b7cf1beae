"""Opening a session: a file that is not ours, too new or damaged is refused and left
unchanged; an empty one becomes a database. One made by an older prefrl-nb opens: a file as
it is (its tables are the newest files'), a session on a server upgraded in place by its
runner, and refused, clearly, to a labeller's role until then."""

from __future__ import annotations

import hashlib
import json
import sqlite3
import zlib
from pathlib import Path

import pytest

from prefrl_nb import Config
from prefrl_nb.data import handout
from prefrl_nb.data.errors import (
    CorruptDatabaseError,
    NotADatabaseError,
    SchemaTooNewError,
    SchemaTooOldError,
)
from prefrl_nb.data.schema import FILE_SCHEMA_VERSION, SCHEMA_VERSION
from prefrl_nb.data.segments import Comparison
from prefrl_nb.data.store import PreferenceDB
from tests.postgres_for_tests import Server
from tests.segments_for_tests import assert_same_segment, tiny_segment
from tests.test_shared_session import TINY, answered_flags

SAVED_V1 = Path(__file__).parent / "data" / "saved-2026-12-23" / "session-2026-12-23.sqlite"
"""A file written by the code of 2026-12-23, schema version 1 (see ``make_session.py``)."""


def file_state(path: Path) -> tuple[str, int, list[str]]:
    """Content hash, mtime and the side files next to ``path``."""
    side = sorted(p.name for p in path.parent.iterdir() if p.name != path.name)
    return hashlib.sha256(path.read_bytes()).hexdigest(), path.stat().st_mtime_ns, side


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


def user_version(path: Path) -> int:
    con = sqlite3.connect(path)
    try:
        return int(con.execute("PRAGMA user_version").fetchone()[0])
    finally:
        con.close()


def test_a_file_of_version_1_opens_and_works_as_it_is(tmp_path: Path) -> None:
    path = tmp_path / "old.sqlite"
    path.write_bytes(SAVED_V1.read_bytes())
    assert user_version(path) == 1
    with PreferenceDB(path) as db:
        assert db.num_comparisons() == 6 and db.num_queries(pending_only=True) == 0
        a, b = db.add_segments([tiny_segment(0.0), tiny_segment(1.0)])
        q = db.add_query(a, b, None, 0)
        assert db.pending_queries() == [q]
        answer = db.answer(q.id, "left", "human:ana")
        assert db.num_comparisons(labeller="human:ana") == 1 and not db.pending_queries()
        assert db.undo(answer.id or 0) == q and db.pending_queries() == [q]
    # Version 2 changed a server session's tables only: a file stays as version 1 wrote it,
    # which version 1 opens still; new files are written so too.
    assert user_version(path) == FILE_SCHEMA_VERSION == 1 < SCHEMA_VERSION
    make_db(tmp_path / "new.db")
    assert user_version(tmp_path / "new.db") == FILE_SCHEMA_VERSION


def a_version_1_session(server: Server) -> tuple[str, str, list[int]]:
    """A session as prefrl-nb made it at schema version 1: its tables by version 1's
    statements, four pairs of which the first two are answered (by a labeller's role,
    ana's, made with version 1's grants, and by a teacher), as version 1 stored them.
    Returns the owner's URL, ana's and the query ids."""
    import psycopg
    from psycopg import sql

    from prefrl_nb.data import pg_schema, roles
    from prefrl_nb.data.codec import encode_segment

    url = server.url()
    session = url.rsplit("=", 1)[1]
    schema, role = f"prefrl_{session}", roles.role_name(session, "ana")
    with psycopg.connect(url.split("?")[0], autocommit=True) as con, con.transaction():
        con.execute(sql.SQL("CREATE SCHEMA {}").format(sql.Identifier(schema)))
        con.execute(sql.SQL("SET search_path TO {}").format(sql.Identifier(schema)))
        for statement in pg_schema._first_version():
            con.execute(statement)
        con.execute("INSERT INTO config (id, value, updated_at) VALUES (1, %s, 0)",
                    (json.dumps(Config(**TINY).to_dict()),))  # type: ignore[arg-type]
        ids = []
        for i in range(4):
            pair = []
            for value in (float(i), i + 0.5):
                seg = tiny_segment(value)
                blob = encode_segment(seg)
                pair.append(con.execute(
                    "INSERT INTO segments (env_id, timestep, episode, start, length, "
                    "created_at, checksum, data) VALUES (%s, %s, %s, %s, %s, 0, %s, %s) "
                    "RETURNING id", (seg.env_id, seg.timestep, seg.episode, seg.start,
                                     len(seg), zlib.crc32(blob), blob)).fetchone()[0])
            ids.append(con.execute(
                "INSERT INTO queries (left_id, right_id, disagreement, timestep, created_at) "
                "VALUES (%s, %s, NULL, %s, 0) RETURNING id", (*pair, i)).fetchone()[0])
        con.execute(sql.SQL("CREATE ROLE {} LOGIN PASSWORD 'pw-ana'").format(
            sql.Identifier(role)))
        for grant in roles._GRANTS:
            con.execute(sql.SQL(grant).format(schema=sql.Identifier(schema),
                                              role=sql.Identifier(role)))
        con.execute("INSERT INTO labellers VALUES (%s, 'human:ana')", (role,))
        for qid, who in zip(ids[:2], ("human:ana", "teacher:t"), strict=True):
            con.execute("INSERT INTO comparisons (query_id, left_id, right_id, label, "
                        "labeller, created_at, timestep) SELECT id, left_id, right_id, "
                        "'left', %s, 0, 0 FROM queries WHERE id = %s", (who, qid))
    return url, roles.labeller_url(url, role, "pw-ana"), ids


def test_a_version_1_session_on_a_server_is_upgraded_when_its_runner_opens_it(
    postgres: Server,
) -> None:
    import prefrl_nb

    # A hash of version 1's statements: an upgrade changes a session, never them.
    from prefrl_nb.data import pg_schema

    assert hashlib.sha256(pg_schema._PG_SCHEMA.encode()).hexdigest()[:16] == "849b0bc2a250981e", (
        "version 1's statements changed: leave them as they were and add an upgrade")
    url, ana_url, (q1, q2, q3, q4) = a_version_1_session(postgres)

    import psycopg

    def stored_version() -> int:
        with psycopg.connect(url.split("?")[0], autocommit=True) as con:
            return int(con.execute(f"SELECT version FROM prefrl_{url.rsplit('=', 1)[1]}"
                                   ".schema_info").fetchone()[0])

    # A labeller's role cannot upgrade it, and is told who will.
    for opening in (lambda: PreferenceDB(ana_url, create=False),
                    lambda: prefrl_nb.join(ana_url, labeller="human:ana")):
        with pytest.raises(SchemaTooOldError, match="schema version 1.*when its runner opens"):
            opening()
    assert stored_version() == 1
    # Its runner (the tables' owner) upgrades it in place: every answer and flag right.
    with PreferenceDB(url) as db:
        assert stored_version() == SCHEMA_VERSION
        assert answered_flags(url) == {q1: True, q2: True, q3: False, q4: False}
        assert [q.id for q in db.pending_queries()] == [q3, q4]
        assert [(c.query_id, c.labeller) for c in db.comparisons()] == [
            (q1, "human:ana"), (q2, "teacher:t")]
        assert_same_segment(db.get_segment(db.get_query(q3).left_id), tiny_segment(2.0))
    with PreferenceDB(url) as db:  # opened again: nothing more to do
        assert stored_version() == SCHEMA_VERSION
    # Then ana labels on it, under her role of version 1, as on a new session.
    with PreferenceDB(ana_url, create=False) as db:
        assert db.num_comparisons(labeller="human:ana") == 1
        leased = handout.lease_next(db, "human:ana", 60)
        assert leased is not None and leased.id == q3
        mine = db.answer(q3, "right", "human:ana")
        assert answered_flags(url) == {q1: True, q2: True, q3: True, q4: False}
        db.undo(mine.id or 0)
        assert answered_flags(url)[q3] is False
