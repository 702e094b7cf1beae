"""The file's layout: its tables, how a file is told to be ours, and rows ↔ values.

A file is ours when its ``PRAGMA application_id`` is :data:`APPLICATION_ID`; its
``PRAGMA user_version`` is the layout's version (:data:`FILE_SCHEMA_VERSION`). An existing file is
checked before anything is written to it (:func:`_validate_existing`), and a new one gets
its tables in one transaction (:func:`_create_tables`). The helpers at the end turn rows
into :class:`Comparison` and :class:`Query` values and check values before they are bound.
"""

from __future__ import annotations

import dataclasses
import json
import math
import operator
import os
import sqlite3
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from prefrl_nb.data.errors import CorruptDatabaseError, NotADatabaseError, SchemaTooNewError
from prefrl_nb.data.segments import LABELS, Comparison, Query, label_to_mu

if TYPE_CHECKING:
    from prefrl_nb.data.connections import Connection

SCHEMA_VERSION = 2
"""Version of a session's layout, on either engine. Bump it whenever a table changes, with
an upgrade: a server session's in :data:`prefrl_nb.data.pg_schema._UPGRADES`, a file's
beside :data:`FILE_SCHEMA_VERSION`. Version 2 added ``queries.answered`` (kept by a
trigger) and two indexes to a session on a server, for handing out pairs to many
labellers."""

FILE_SCHEMA_VERSION = 1
"""The ``PRAGMA user_version`` a new file gets: the newest :data:`SCHEMA_VERSION` that
changed a file's tables. Version 2 changed a server session's only (a file has one
labeller and hands no pairs out; its pending queries are found through the comparisons'
``UNIQUE (query_id)`` index), so files are written, and read, as before, and prefrl-nb
of version 1 opens them still. A file of any version up to :data:`SCHEMA_VERSION` is read."""

APPLICATION_ID = 0x50524546
"""``PRAGMA application_id`` of our files ("PREF"): tells our files from other SQLite files."""

_SQLITE_MAGIC = b"SQLite format 3\x00"
_TABLES = ("segments", "queries", "comparisons", "config", "meta", "checkpoints")
_CANT_TELL: list[str] = [lab for lab in LABELS if label_to_mu(lab) is None]
# μ computed by SQLite from the same table as label_to_mu, so training_ids needs no loop.
_MU_SQL = "CASE label " + " ".join(
    f"WHEN '{lab}' THEN {label_to_mu(lab)!r}" for lab in LABELS if label_to_mu(lab) is not None
) + " END"

_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS segments (
    id         INTEGER PRIMARY KEY,
    env_id     TEXT    NOT NULL,
    timestep   INTEGER NOT NULL,
    episode    INTEGER NOT NULL,
    start      INTEGER NOT NULL,
    length     INTEGER NOT NULL,
    created_at REAL    NOT NULL,
    checksum   INTEGER NOT NULL,  -- CRC-32 of data: SQLite checks pages, not blob bytes
    data       BLOB    NOT NULL   -- last, so reading the other columns skips its pages
);
-- AUTOINCREMENT: an id is never handed out twice, even after the newest row is deleted
-- (undo), so a stale id held by a UI can never hit a newer answer.
CREATE TABLE IF NOT EXISTS queries (
    id           INTEGER PRIMARY KEY AUTOINCREMENT,
    left_id      INTEGER NOT NULL REFERENCES segments(id),
    right_id     INTEGER NOT NULL REFERENCES segments(id),
    disagreement REAL,
    timestep     INTEGER NOT NULL,
    created_at   REAL    NOT NULL
);
CREATE TABLE IF NOT EXISTS comparisons (
    id            INTEGER PRIMARY KEY AUTOINCREMENT,
    query_id      INTEGER UNIQUE REFERENCES queries(id),  -- at most one answer per query
    left_id       INTEGER NOT NULL REFERENCES segments(id),
    right_id      INTEGER NOT NULL REFERENCES segments(id),
    label         TEXT    NOT NULL CHECK (label IN ({", ".join(f"'{lab}'" for lab in LABELS)})),
    labeller      TEXT    NOT NULL,
    created_at    REAL    NOT NULL,
    response_time REAL,
    disagreement  REAL,
    timestep      INTEGER NOT NULL
);
CREATE TABLE IF NOT EXISTS config (
    id         INTEGER PRIMARY KEY CHECK (id = 1),
    value      TEXT NOT NULL,
    updated_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS meta (
    key   TEXT PRIMARY KEY,
    value TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS checkpoints (
    id         INTEGER PRIMARY KEY AUTOINCREMENT,
    kind       TEXT    NOT NULL,
    path       TEXT    NOT NULL,
    timestep   INTEGER NOT NULL,
    created_at REAL    NOT NULL,
    extra      TEXT    NOT NULL
);
CREATE INDEX IF NOT EXISTS checkpoints_by_kind ON checkpoints(kind, id);
"""

_COMPARISON_COLUMNS = (
    "id, query_id, left_id, right_id, label, labeller, created_at, response_time, "
    "disagreement, timestep"
)
_QUERY_COLUMNS = "id, left_id, right_id, disagreement, timestep, created_at"
_SEGMENT_COLUMNS = "id, env_id, timestep, episode, start, checksum, data"


# ---------------------------------------------------------------------------------------
# Opening a file: is it ours, and can we read it?
# ---------------------------------------------------------------------------------------


def _check_magic(path: Path) -> None:
    """Raise :class:`NotADatabaseError` if ``path`` does not start as SQLite files do (read
    only where SQLite could not read it: see :func:`_validate_existing`)."""
    with open(path, "rb") as f:
        head = f.read(100)
    if not head.startswith(_SQLITE_MAGIC):
        raise NotADatabaseError(
            f"{path} is not an SQLite database (it starts with {head[:16]!r}); "
            "choose a new file name for the session database"
        )


def _validate_existing(path: Path, verify: bool) -> bool:
    """Check an existing file without writing to it. Returns True if it needs initializing.

    Raises:
        NotADatabaseError, SchemaTooNewError, CorruptDatabaseError: see the classes.
    """
    if path.is_dir():
        raise NotADatabaseError(f"{path} is a directory; give the path of a database file")
    if path.stat().st_size == 0:
        return True  # SQLite treats an empty file as an empty database
    # The file is read through SQLite only: it may be open in this process already (a
    # session running while a cell opens it again), and POSIX drops every lock a process
    # holds on a file when the process closes any descriptor of it, which SQLite avoids for
    # its own. Without its lock, another process's closing connection would take itself for
    # the last one and remove the WAL under the running session.
    # Without a WAL or rollback journal beside it the file itself is the whole state, so it
    # is opened immutable: no locks and no -wal/-shm side files are created.
    side_files = any(Path(f"{path}{s}").exists() for s in ("-wal", "-journal"))
    uri = path.resolve().as_uri() + ("?mode=ro" if side_files else "?mode=ro&immutable=1")
    try:
        con = sqlite3.connect(uri, uri=True, isolation_level=None)
        try:
            app_id = con.execute("PRAGMA application_id").fetchone()[0]
            version = con.execute("PRAGMA user_version").fetchone()[0]
            tables = {
                r[0] for r in con.execute("SELECT name FROM sqlite_master WHERE type = 'table'")
            }
            check = (
                [r[0] for r in con.execute("PRAGMA quick_check(5)")]
                if verify and app_id == APPLICATION_ID and version <= SCHEMA_VERSION
                else ["ok"]
            )
        finally:
            con.close()
    except sqlite3.Error as e:
        if isinstance(e, sqlite3.DatabaseError) and "not a database" in str(e):
            _check_magic(path)
        raise CorruptDatabaseError(
            f"{path} has an SQLite header but cannot be read ({e}); "
            "it is damaged: restore it from a backup or an export"
        ) from e
    if app_id != APPLICATION_ID:
        if app_id == 0 and not tables:
            return True  # an empty SQLite file: ours to fill
        raise NotADatabaseError(
            f"{path} is an SQLite database of another program (application id {app_id:#x}, "
            f"tables {sorted(tables)}), not a prefrl-nb preference database; "
            "choose a new file name"
        )
    if version > SCHEMA_VERSION:
        raise SchemaTooNewError(
            f"{path} has schema version {version} but this prefrl-nb reads versions up to "
            f"{SCHEMA_VERSION}; upgrade prefrl-nb to open it (the file was left unchanged)"
        )
    if version < 1:
        raise CorruptDatabaseError(f"{path} has no schema version; it is damaged")
    missing = [t for t in _TABLES if t not in tables]
    if missing:
        raise CorruptDatabaseError(f"{path} lacks the tables {missing}; it is damaged")
    if check != ["ok"]:
        raise CorruptDatabaseError(
            f"{path} is damaged: SQLite's integrity check reports {'; '.join(check)}. "
            "Restore it from a backup or an export (the file was left unchanged)"
        )
    return False


def _create_tables(con: sqlite3.Connection) -> None:
    """Give a new (empty) file our tables and mark it as ours, in one transaction."""
    con.execute("BEGIN IMMEDIATE")
    try:
        # Checked again under the write lock: another process may have created it meanwhile.
        if con.execute("PRAGMA application_id").fetchone()[0] != APPLICATION_ID:
            for statement in _SCHEMA.split(";"):
                if statement.strip():
                    con.execute(statement)
            con.execute(f"PRAGMA application_id = {APPLICATION_ID}")
            con.execute(f"PRAGMA user_version = {FILE_SCHEMA_VERSION}")
        con.execute("COMMIT")
    except BaseException:
        if con.in_transaction:
            con.execute("ROLLBACK")
        raise


# ---------------------------------------------------------------------------------------
# Rows and values
# ---------------------------------------------------------------------------------------


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"{type(value).__name__} is not JSON data")


def _to_json(value: Any, what: str) -> str:
    try:
        return json.dumps(value, default=_json_default)
    except (TypeError, ValueError) as e:
        raise TypeError(
            f"{what} must be JSON data (numbers, strings, booleans, None, lists and dicts "
            f"with string keys; numpy scalars and arrays are converted): {e}"
        ) from None


def _meta_text(key: Any, value: Any) -> str:
    """The stored text of a meta value; its key must be a string."""
    if not isinstance(key, str):
        raise TypeError(f"meta keys are strings, got {key!r}")
    return _to_json(value, f"meta value for {key!r}")


def _opt_float(value: float | None, what: str) -> float | None:
    if value is None:
        return None
    out = float(value)
    if not math.isfinite(out):
        raise ValueError(f"{what} must be a finite number or None, got {value!r}")
    return out


def _index(value: Any, what: str) -> int:
    """An integer id or timestep; numpy integers welcome (sqlite3 cannot bind them)."""
    try:
        return operator.index(value)
    except TypeError:
        raise TypeError(f"{what} must be an integer, got {value!r}") from None


def _comparison_from_row(row: Sequence[Any]) -> Comparison:
    cid, qid, left, right, label, labeller, created, rt, dis, ts = row
    return Comparison(
        left_id=left, right_id=right, label=label, labeller=labeller, created_at=created,
        response_time=rt, disagreement=dis, timestep=ts, query_id=qid, id=cid,
    )


def _query_from_row(row: Sequence[Any]) -> Query:
    qid, left, right, dis, ts, created = row
    return Query(id=qid, left_id=left, right_id=right, disagreement=dis, timestep=ts,
                 created_at=created)


def _insert_comparison(con: Connection, comp: Comparison) -> Comparison:
    cid = con.execute(
        "INSERT INTO comparisons (query_id, left_id, right_id, label, labeller, created_at, "
        "response_time, disagreement, timestep) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
        (comp.query_id, comp.left_id, comp.right_id, comp.label, comp.labeller,
         comp.created_at, comp.response_time, comp.disagreement, comp.timestep),
    ).lastrowid
    return dataclasses.replace(comp, id=cid)
