"""The PostgreSQL engine: a session as a schema of a PostgreSQL database.

A session on a server is named by a URL, ``postgresql://user:password@host:port/dbname?
session=NAME``: the usual libpq URL, plus ``session``, the session's name. One database
holds any number of sessions, each in a schema of its own, ``prefrl_<NAME>``, with the
tables an SQLite file holds (:mod:`prefrl_nb.data.schema`) and two more that only a
shared session needs: ``schema_info`` (the schema version, what ``PRAGMA user_version``
is to a file) and ``leases`` (which labeller holds which pair until when, see
:mod:`prefrl_nb.data.handout`), and a column more, ``queries.answered``, kept by a trigger
for handing pairs out fast. A session made by an older prefrl-nb is upgraded in place, in
one transaction, when a user who owns its tables (its runner) opens it; a labeller's role
is told to wait for that (:class:`~prefrl_nb.data.errors.SchemaTooOldError`).

The store's promises hold as they do on SQLite, kept by the server: an answer is durable
before the call returns (each write is a transaction, committed with the server's
default ``synchronous_commit = on``); readers never wait for writers (MVCC; a snapshot
read is one ``REPEATABLE READ`` transaction); a schema that is not a session's is never
written to. Connections come from a pool (psycopg_pool) that checks each one before use,
so a restarted server is reconnected to by itself.

The statements of the store's tables (:mod:`~prefrl_nb.data.segment_rows`,
:mod:`~prefrl_nb.data.queries`, :mod:`~prefrl_nb.data.answers`,
:mod:`~prefrl_nb.data.run_records`) are shared with SQLite:
:class:`~prefrl_nb.data.pg_adapters.PgConnection` turns their ``?`` placeholders into
psycopg's and gives an ``INSERT`` its new id, as ``sqlite3``'s ``lastrowid`` does.

The engine's parts have modules of their own: the session's tables and their upgrades in
:mod:`prefrl_nb.data.pg_schema`, the URL (read, shown without its password) and the schema's
name in :mod:`prefrl_nb.data.pg_urls` (its names are imported from here still), the
statements' connection and cursor in :mod:`prefrl_nb.data.pg_adapters`, what the server's
errors are told as in :mod:`prefrl_nb.data.pg_errors`, the pool's log kept quiet during an
outage in :mod:`prefrl_nb.data.pg_logging`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, Any

from prefrl_nb.data.errors import (
    DatabaseError,
    NotADatabaseError,
    PermissionDeniedError,
    SchemaTooNewError,
    SchemaTooOldError,
    ServerAwayError,
)
from prefrl_nb.data.pg_adapters import PgConnection
from prefrl_nb.data.pg_adapters import PgCursor as PgCursor
from prefrl_nb.data.pg_errors import _AFTER_OUTAGE, _describe
from prefrl_nb.data.pg_logging import _QUIET
from prefrl_nb.data.pg_schema import _UPGRADES, _first_version
from prefrl_nb.data.pg_urls import SCHEMA_PREFIX, parse_url, schema_name
from prefrl_nb.data.pg_urls import URL_SCHEMES as URL_SCHEMES
from prefrl_nb.data.pg_urls import is_url as is_url
from prefrl_nb.data.pg_urls import redact as redact
from prefrl_nb.data.schema import SCHEMA_VERSION

if TYPE_CHECKING:
    import psycopg

_CONNECT_TIMEOUT_S = 10
_POOL_WAIT_S = 5
"""Longest wait for a connection of the pool: past it, the server is reported away."""
_REPOOL_S = 10.0
_POOL_SIZE = 4
_UPGRADE_TRIES = 3


def _require_psycopg() -> None:
    try:
        import psycopg  # noqa: F401
        import psycopg_pool  # noqa: F401
    except ImportError:
        raise ImportError(
            "a PostgreSQL session needs psycopg 3 and psycopg_pool: "
            "pip install 'prefrl-nb[postgres]'"
        ) from None


class PgConnections:
    """The connections to one session on a PostgreSQL server, safe to share between threads.

    :meth:`write` and :meth:`read` take a connection of a pool, as
    :class:`prefrl_nb.data.connections.Connections` does for a file: the server does the
    locking, so writers do not wait for each other here.

    Args:
        url: ``postgresql://…/dbname?session=NAME``.
        create: Create the session's tables if the session does not exist yet; otherwise
            a missing session is an error.

    Raises:
        ValueError: the URL names no session, or a bad one.
        DatabaseError: the server cannot be reached, refuses the login, or (``create``
            false) holds no such session.
        NotADatabaseError: the session's schema exists but is not a session's.
        SchemaTooNewError: the session was written by a newer prefrl-nb.
        SchemaTooOldError: the session was made by an older prefrl-nb and this user (a
            labeller's role) may not upgrade it; its owner (the runner) upgrades it in place.
    """

    def __init__(self, url: str, *, create: bool = True) -> None:
        _require_psycopg()
        import psycopg
        self.url = url
        self.conninfo, self.session, self.shown = parse_url(url)
        self.schema = schema_name(self.session)
        self.channel = self.schema
        """The LISTEN/NOTIFY channel on which new pairs are announced."""
        self._closed = True
        try:
            first = psycopg.connect(self.conninfo, autocommit=True,
                                    connect_timeout=_CONNECT_TIMEOUT_S)
        except psycopg.Error as e:
            raise DatabaseError(_describe(e, self.shown)) from None
        try:
            self._prepare(first, create)
        finally:
            first.close()
        self._lock = threading.Lock()
        self._pool = self._new_pool()
        self._closed = False

    def _new_pool(self) -> Any:
        from psycopg_pool import ConnectionPool

        self._pool_born = time.monotonic()
        logging.getLogger("psycopg.pool").addFilter(_QUIET)  # once: a filter is a set
        pool = ConnectionPool(
            self.conninfo, min_size=1, max_size=_POOL_SIZE, open=False,
            kwargs={"autocommit": True, "connect_timeout": _CONNECT_TIMEOUT_S},
            configure=self._configure, check=ConnectionPool.check_connection,
            name=f"prefrl-{self.session}",
        )
        pool.open(wait=False)
        return pool

    def _reconnect(self, *, now: bool = False) -> None:
        """After the server went away: a fresh pool, which tries to connect at once (the
        old one's retries back off, doubling, past a minute after a longer outage). Not
        more often than every :data:`_REPOOL_S` unless ``now``: a pool still making its
        first connection (slow, on a loaded machine) is let finish it."""
        with self._lock:
            if self._closed or (not now and time.monotonic() - self._pool_born < _REPOOL_S):
                return
            old, self._pool = self._pool, self._new_pool()
        threading.Thread(target=old.close, kwargs={"timeout": 1.0}, daemon=True,
                         name="prefrl-pool-close").start()

    def renew(self) -> None:
        """Replace the pool now, once the server is known to be back (its connections
        were ended by its restart): the fresh pool connects at once, where the old one
        may be waiting out its retries' back-off."""
        self._reconnect(now=True)

    def ping(self) -> None:
        """One statement on a pooled connection.

        Raises:
            ServerAwayError: the server cannot be reached.
        """
        with self.read() as con:
            con.execute("SELECT 1")

    def _configure(self, con: psycopg.Connection[Any]) -> None:
        from psycopg import sql

        con.execute(sql.SQL("SET search_path TO {}").format(sql.Identifier(self.schema)))

    def _prepare(self, con: psycopg.Connection[Any], create: bool) -> None:
        """Check the session's schema, or create it (once, even with several at once), and
        upgrade one made by an older prefrl-nb."""
        import psycopg

        for attempt in range(_UPGRADE_TRIES):
            try:
                with con.transaction():
                    self._check_or_create(con, create)
                return
            except psycopg.errors.InsufficientPrivilege as e:
                raise DatabaseError(
                    f"{self.shown}: {' '.join(str(e).split())}; the runner's user must be "
                    "allowed to create schemas in this database (GRANT CREATE ON DATABASE …), "
                    "or create the session once as the database's owner"
                ) from None
            except psycopg.errors.DeadlockDetected:
                # An upgrade locks the tables that labellers of the old version may be
                # using this moment; the server broke a deadlock by undoing the upgrade.
                if attempt == _UPGRADE_TRIES - 1:
                    raise DatabaseError(
                        f"{self.shown}: upgrading the session deadlocked with its labellers "
                        f"{_UPGRADE_TRIES} times; open it again") from None
            except psycopg.Error as e:
                raise DatabaseError(_describe(e, self.shown)) from None

    def _check_or_create(self, con: psycopg.Connection[Any], create: bool) -> None:
        from psycopg import sql

        # Two runners creating (or upgrading) one session at once: the second waits, then
        # sees it done.
        con.execute("SELECT pg_advisory_xact_lock(hashtext(%s))", (self.schema,))
        exists = con.execute(
            "SELECT 1 FROM pg_namespace WHERE nspname = %s", (self.schema,)
        ).fetchone() is not None
        if not exists:
            if not create:
                names = self._sessions(con)
                raise DatabaseError(
                    f"no session {self.session!r} in {self.shown.split('?')[0]}: "
                    + (f"its sessions are {', '.join(names)}" if names else
                       "it holds no session yet (the runner's Workbench creates one)")
                    + "; check session= in the URL"
                )
            con.execute(sql.SQL("CREATE SCHEMA {}").format(sql.Identifier(self.schema)))
            self._configure(con)
            for statement in _first_version():
                con.execute(statement)
            self._upgrade(con, 1)
            return
        self._configure(con)
        has_info = con.execute(
            "SELECT 1 FROM pg_tables WHERE schemaname = %s AND tablename = "
            "'schema_info'", (self.schema,)).fetchone() is not None
        row = con.execute(
            "SELECT application, version FROM schema_info WHERE id = 1"
        ).fetchone() if has_info else None
        if row is None or row[0] != "prefrl-nb":
            raise NotADatabaseError(
                f"the schema {self.schema} of {self.shown.split('?')[0]} is not a prefrl-nb "
                "session (it has no schema_info); choose another session name"
            )
        version = int(row[1])
        if version > SCHEMA_VERSION:
            raise SchemaTooNewError(
                f"the session {self.shown} has schema version {version} but this prefrl-nb "
                f"reads versions up to {SCHEMA_VERSION}; upgrade prefrl-nb to open it"
            )
        if version < SCHEMA_VERSION:
            owner = con.execute(
                "SELECT pg_has_role(current_user, c.relowner, 'USAGE') FROM pg_class c "
                "WHERE c.oid = 'queries'::regclass").fetchone()
            if not (owner and owner[0]):
                raise SchemaTooOldError(
                    f"the session {self.shown} has schema version {version}, made by an "
                    f"older prefrl-nb; this one works on version {SCHEMA_VERSION}, to which "
                    "the session is upgraded when its runner opens it (Workbench.open(url)) "
                    "with this prefrl-nb. A labeller's role may not change its tables: ask "
                    "whoever runs the session to open it once, then join again (or join "
                    "with the prefrl-nb that made it)"
                )
            self._upgrade(con, version)

    def _upgrade(self, con: psycopg.Connection[Any], version: int) -> None:
        """Take the session from ``version`` to :data:`SCHEMA_VERSION`, in the caller's
        transaction: all of it or, should anything fail, none."""
        from psycopg import sql

        if version == SCHEMA_VERSION:
            return
        # Every table an upgrade may change, locked at once before any is changed: answers
        # of the old version's labellers wait a moment, rather than see half of it.
        con.execute("LOCK TABLE queries, comparisons, leases IN ACCESS EXCLUSIVE MODE")
        for step in range(version + 1, SCHEMA_VERSION + 1):
            for statement in _UPGRADES[step]:
                con.execute(sql.SQL(statement).format(schema=sql.Identifier(self.schema)))
        con.execute("UPDATE schema_info SET version = %s WHERE id = 1", (SCHEMA_VERSION,))

    @staticmethod
    def _sessions(con: psycopg.Connection[Any]) -> list[str]:
        rows = con.execute(
            "SELECT substr(nspname, %s) FROM pg_namespace WHERE nspname LIKE %s ORDER BY 1",
            (len(SCHEMA_PREFIX) + 1, SCHEMA_PREFIX.replace("_", r"\_") + "%"),
        ).fetchall()
        return [r[0] for r in rows]

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Close every connection. Idempotent; later calls to other methods raise."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._pool.close()

    def _check_open(self) -> None:
        if self._closed:
            raise DatabaseError(f"the database {self.shown} is closed; open it again")

    def _pooled(self) -> tuple[Any, psycopg.Connection[Any]]:
        """A connection of the pool, and that pool, within :data:`_POOL_WAIT_S`. A pool
        replaced while this waited (:meth:`renew`, :meth:`_reconnect`) fails its waiting
        clients: the new one is asked then, as nothing was done yet."""
        from psycopg_pool import PoolClosed, PoolTimeout

        deadline = time.monotonic() + _POOL_WAIT_S
        while True:
            pool = self._pool
            try:
                return pool, pool.getconn(timeout=max(0.0, deadline - time.monotonic()))
            except PoolClosed:
                if self._closed or pool is self._pool:
                    raise
                if time.monotonic() >= deadline:
                    raise PoolTimeout(f"no connection within {_POOL_WAIT_S} s") from None

    @contextmanager
    def _connection(self) -> Iterator[psycopg.Connection[Any]]:
        import psycopg
        from psycopg_pool import PoolTimeout

        self._check_open()
        try:
            pool, con = self._pooled()
            try:
                with con:  # committed, or rolled back, and given back to its pool
                    yield con
            finally:
                pool.putconn(con)
        except PoolTimeout:
            self._reconnect()
            raise ServerAwayError(
                f"the PostgreSQL server of {self.shown} did not answer for "
                f"{_POOL_WAIT_S} s; it may be down or restarting. Nothing of this call was "
                f"recorded. {_AFTER_OUTAGE}"
            ) from None
        except psycopg.errors.InsufficientPrivilege as e:
            raise PermissionDeniedError(
                f"the server refused this for {self.shown} ({' '.join(str(e).split())}): a "
                "labeller's role may read the session and add, or undo, answers under its "
                "own name only"
            ) from None
        except psycopg.errors.TransactionRollback as e:  # a deadlock: the server's word
            raise DatabaseError(f"{self.shown}: {' '.join(str(e).split())}; try again") from None
        except psycopg.OperationalError as e:
            self._reconnect()
            raise ServerAwayError(
                f"lost the connection to the PostgreSQL server of {self.shown} ("
                f"{' '.join(str(e).split())}); this call may not have been recorded (a lost "
                f"commit's answer is refused as answered if given again). {_AFTER_OUTAGE}"
            ) from None

    @contextmanager
    def write(self) -> Iterator[PgConnection]:
        """One write transaction; committed (durably) when the block exits."""
        with self._connection() as con, con.transaction():
            yield PgConnection(con)

    @contextmanager
    def read(self, snapshot: bool = False) -> Iterator[PgConnection]:
        """A pooled connection; ``snapshot``: several statements see one state."""
        with self._connection() as con:
            if not snapshot:
                yield PgConnection(con)
                return
            with con.transaction():
                con.execute("SET TRANSACTION ISOLATION LEVEL REPEATABLE READ, READ ONLY")
                yield PgConnection(con)

    def dedicated(self, application_name: str = "prefrl-nb", *,
                  connect_timeout: int = _CONNECT_TIMEOUT_S) -> psycopg.Connection[Any]:
        """A connection of its own, outside the pool (autocommit, the session's schema),
        for a hold that lasts as long as the connection: the caller closes it."""
        import psycopg

        self._check_open()
        try:
            con = psycopg.connect(self.conninfo, autocommit=True,
                                  connect_timeout=connect_timeout,
                                  application_name=application_name)
        except psycopg.Error as e:
            raise DatabaseError(_describe(e, self.shown)) from None
        self._configure(con)
        return con

    @contextmanager
    def raw(self) -> Iterator[psycopg.Connection[Any]]:
        """A pooled psycopg connection of its own (autocommit), for what only PostgreSQL
        does: leases, LISTEN/NOTIFY, roles."""
        with self._connection() as con:
            yield con
