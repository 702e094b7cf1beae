"""How a database file is opened and shared: one writer behind a lock, a pool of readers.

Two of the promises of :mod:`prefrl_nb.data.store` are kept here. An answer is durable
before the call that writes it returns: every write is its own transaction, committed with
``synchronous=FULL`` in WAL mode. Readers never wait for writers: WAL gives each read
connection a consistent snapshot. The third, that a file that is not ours is never
touched, is kept by checking the file (:func:`prefrl_nb.data.schema._validate_existing`)
before the first connection is made.
"""

from __future__ import annotations

import sqlite3
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Protocol

from prefrl_nb.data.errors import CorruptDatabaseError, DatabaseError
from prefrl_nb.data.schema import _create_tables, _validate_existing

_BUSY_TIMEOUT_S = 10.0
_MAX_IDLE_READERS = 4


class Cursor(Protocol):
    """What a statement gives back: rows, and the id an ``INSERT`` made."""

    @property
    def lastrowid(self) -> int | None: ...

    def fetchone(self) -> Any: ...

    def fetchall(self) -> list[Any]: ...

    def __iter__(self) -> Iterator[Any]: ...


class Connection(Protocol):
    """A connection the store's statements run on: an ``sqlite3.Connection``, or a
    :class:`prefrl_nb.data.pg_adapters.PgConnection` on a server."""

    def execute(self, sql: str, parameters: Any = ..., /) -> Cursor: ...


def _translate(path: Path, e: sqlite3.Error) -> DatabaseError:
    msg = str(e)
    if isinstance(e, sqlite3.DatabaseError) and (
        "malformed" in msg or "not a database" in msg
    ):
        return CorruptDatabaseError(
            f"{path} is damaged ({msg}); restore it from a backup or an export"
        )
    if "locked" in msg or "busy" in msg:
        return DatabaseError(
            f"{path} stayed locked by another process for {_BUSY_TIMEOUT_S:.0f} s ({msg}); "
            "close other programs writing to it"
        )
    return DatabaseError(f"{path}: {msg}")



class Connections:
    """The connections to one database file, safe to share between threads.

    Writes go through one connection behind a lock (:meth:`write`); reads take a
    connection of a small pool (:meth:`read`). See :class:`prefrl_nb.data.store.PreferenceDB`
    for why.

    Args:
        path: The database file; created (with its parent directories) if missing.
        verify: Run SQLite's quick integrity check when opening an existing file.

    Raises:
        NotADatabaseError, SchemaTooNewError, CorruptDatabaseError: see the classes.
    """

    def __init__(self, path: Path, *, verify: bool) -> None:
        self.path = path
        self._closed = True
        self._write_lock = threading.Lock()
        self._pool_lock = threading.Lock()
        self._idle: list[sqlite3.Connection] = []
        fresh = not self.path.exists() or _validate_existing(self.path, verify)
        if fresh:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._writer = self._connect()
            try:
                self._writer.execute("PRAGMA journal_mode = WAL")
                # FULL: the WAL is fsynced at every commit, so an answer survives a power cut
                # too, not only a crash of this process (NORMAL would only promise the latter).
                self._writer.execute("PRAGMA synchronous = FULL")
                self._writer.execute("PRAGMA foreign_keys = ON")
                # The WAL is reused after checkpoints; cap what it keeps after a bulk import.
                self._writer.execute("PRAGMA journal_size_limit = 67108864")
                if fresh:
                    _create_tables(self._writer)
            except BaseException:
                self._writer.close()
                raise
        except sqlite3.Error as e:
            raise _translate(self.path, e) from e
        self._closed = False

    def _connect(self) -> sqlite3.Connection:
        # check_same_thread=False: the writer is used from any thread under _write_lock, a
        # reader by one thread at a time through the pool.
        return sqlite3.connect(
            self.path, timeout=_BUSY_TIMEOUT_S, isolation_level=None, check_same_thread=False
        )

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Close every connection. Idempotent; later calls to other methods raise."""
        with self._pool_lock:
            if self._closed:
                return
            self._closed = True
            idle, self._idle = self._idle, []
        for con in idle:
            con.close()
        with self._write_lock:
            # Closed last: the last connection checkpoints the WAL and removes -wal/-shm.
            self._writer.close()

    def _check_open(self) -> None:
        if self._closed:
            raise DatabaseError(f"the database {self.path} is closed; open it again")

    @contextmanager
    def write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction; committed (durably) when the block exits."""
        with self._write_lock:
            self._check_open()
            con = self._writer
            try:
                # IMMEDIATE takes the write lock now, so another process can't make this
                # transaction fail half way with "database is locked".
                con.execute("BEGIN IMMEDIATE")
                try:
                    yield con
                    con.execute("COMMIT")
                finally:
                    if con.in_transaction:
                        con.execute("ROLLBACK")
            except sqlite3.Error as e:
                raise _translate(self.path, e) from e

    @contextmanager
    def read(self, snapshot: bool = False) -> Iterator[sqlite3.Connection]:
        """A pooled read connection; ``snapshot``: several statements see one state."""
        with self._pool_lock:
            self._check_open()
            con = self._idle.pop() if self._idle else None
        try:
            if con is None:
                con = self._connect()
                con.execute("PRAGMA query_only = ON")
            if snapshot:
                con.execute("BEGIN")
            try:
                yield con
            finally:
                if con.in_transaction:
                    con.execute("COMMIT")  # ends the read transaction, nothing to write
        except sqlite3.Error as e:
            raise _translate(self.path, e) from e
        finally:
            if con is not None:
                with self._pool_lock:
                    keep = not self._closed and len(self._idle) < _MAX_IDLE_READERS
                    if keep:
                        self._idle.append(con)
                if not keep:
                    con.close()
