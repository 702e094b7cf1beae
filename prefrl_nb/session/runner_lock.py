"""One runner per session: a second ``start()`` on a running session is refused.

Two runners would train on, and write to, the same database and checkpoints. The hold is
an exclusive ``flock`` on ``<name>.ckpt/runner.lock``: the operating system releases it
when its holder closes it or dies (SIGKILL included), so a crash never leaves a session
locked. ``flock`` locks belong to an open file, so a second workbench in the same
process (a re-run notebook cell) is refused as well. Reading a running session (its
labels, status or an export) needs no hold. A session on a PostgreSQL server is held by
an advisory lock on the server instead (:class:`ServerRunnerLock`), which also keeps
runners on different machines apart.
"""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import IO, Any

from prefrl_nb.data.errors import DatabaseError, ServerAwayError
from prefrl_nb.data.postgres import PgConnections
from prefrl_nb.data.store import PreferenceDB


class SessionBusyError(RuntimeError):
    """The session is being run by another workbench; the message names the holder."""


class RunnerLock:
    """The exclusive right to run the session whose lock file is ``path``."""

    def __init__(self, path: Path, session: Path) -> None:
        self.path = path
        self.session = session
        self._file: IO[str] | None = None

    @property
    def held(self) -> bool:
        return self._file is not None

    def acquire(self) -> None:
        """Take the hold, or raise :class:`SessionBusyError` naming who has it."""
        import fcntl

        if self._file is not None:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        f = open(self.path, "a+", encoding="utf-8")  # noqa: SIM115 - held until release()
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "unknown"
            f.close()
            raise SessionBusyError(self._busy_message(holder)) from None
        f.seek(0)
        f.truncate()
        f.write(str(os.getpid()))
        f.flush()
        self._file = f

    def release(self) -> None:
        f, self._file = self._file, None
        if f is not None:
            f.close()  # closing the file releases the flock

    def _busy_message(self, holder: str) -> str:
        where = (
            "this process (another Workbench object, e.g. from a cell run earlier: call "
            "its stop())" if holder == str(os.getpid())
            else f"process {holder} (stop it there with wb.stop(), or end that process)"
        )
        return (
            f"the session {self.session} is already running in {where}. Only one runner "
            "may train a session; you can still read it here (labels, status, export) "
            "without calling start()."
        )


_ADVISORY_KEY = 0x50524546  # "PREF": our advisory locks, apart from other programs' ones
_RETAKE_TIMEOUT_S = 3
"""Seconds a try to take the lock back may wait for a connection (libpq's least is 2)."""


class ServerRunnerLock:
    """The exclusive right to run a session on a PostgreSQL server: a session-level
    advisory lock, held on a connection of its own while the session runs. The server
    releases it when that connection ends (the runner stopped, its process died, or its
    machine went away), so a crash never leaves the session locked, and runners on
    different machines are kept apart. A restart of the server ends the connection too:
    :meth:`keep` takes the lock again once the server is back."""

    def __init__(self, db: PreferenceDB) -> None:
        self.db = db
        self._con: Any = None
        self._name = f"prefrl-nb runner {os.getpid()}@{socket.gethostname()}"[:63]
        self._backend = -1  # the server's process of the lock's connection, once taken

    @property
    def held(self) -> bool:
        return self._con is not None

    def acquire(self) -> None:
        """Take the hold, or raise :class:`SessionBusyError` naming who has it."""
        if self._con is not None:
            return
        holder, _ = self._take()
        if holder is not None:
            raise SessionBusyError(
                f"the session {self.db.location} is already running in {holder} (stop it "
                "there with wb.stop(), or end that process). Only one runner may train a "
                "session; you can still read it here, or label it with prefrl_nb.join(url)."
            )

    def keep(self) -> bool:
        """Make sure the hold is still this runner's: its connection answers, or (the
        server ended it, and the lock with it: a restart) the lock is taken again.

        Returns:
            True when the lock was taken again.

        Raises:
            ServerAwayError: the server cannot be reached (or still holds this runner's
                old connection); the lock is not held now.
            SessionBusyError: another runner took the session while the lock was not held.
        """
        import psycopg

        con = self._con
        if con is not None:
            try:
                con.execute("SELECT 1")
                return False
            except psycopg.Error:
                self._con = None
                con.close()
        lost = self._backend
        try:
            # Not long per try: the runner's stop() waits for whoever tries.
            holder, backend = self._take(connect_timeout=_RETAKE_TIMEOUT_S)
        except (DatabaseError, psycopg.Error) as err:  # away, or starting up, still
            raise ServerAwayError(" ".join(str(err).split())) from None
        if holder is not None and backend == lost:
            # A cut network rather than a restart: the server has not yet noticed that
            # this runner's old connection is gone, and holds the lock for it.
            raise ServerAwayError(f"the server of {self.db.location} still holds this "
                                  "runner's lock on a connection it lost")
        if holder is not None:
            raise SessionBusyError(
                f"while the database server of {self.db.location} could not be reached, "
                f"another runner took the session: {holder}. This runner stopped without "
                "saving, so as not to write over that runner's checkpoints; every "
                "acknowledged answer is on the server. Go on in that runner, or stop it "
                "there (wb.stop()) and start this session again here with "
                "Workbench.open(url).start()."
            )
        return True

    def _take(self, **connect: Any) -> tuple[str | None, int]:
        """Try to take the lock on a new connection: (None, its server process) when
        taken, else (the holder's name, its process and machine; its server process)."""
        server = _server(self.db)
        con = server.dedicated(application_name=self._name, **connect)
        try:
            got = con.execute("SELECT pg_try_advisory_lock(%s, hashtext(%s))",
                              (_ADVISORY_KEY, server.schema)).fetchone()
            if got and got[0]:
                self._con, self._backend = con, int(con.info.backend_pid)
                return None, self._backend
            holder = con.execute(
                "SELECT a.application_name, l.pid FROM pg_locks l JOIN pg_stat_activity a "
                "ON a.pid = l.pid WHERE " + _RUNNER_LOCK, (_ADVISORY_KEY, server.schema),
            ).fetchone()
        except BaseException:
            con.close()
            raise
        con.close()
        if holder is None:
            return "another process", -2
        return str(holder[0] or "another process"), int(holder[1])

    def release(self) -> None:
        con, self._con = self._con, None
        if con is not None:
            con.close()  # the session's end releases the advisory lock


_RUNNER_LOCK = ("l.locktype = 'advisory' AND l.granted AND l.classid = %s "
                "AND l.objid = (hashtext(%s)::bigint & 4294967295)::oid AND l.objsubid = 2")


def runner_running(db: PreferenceDB) -> bool:
    """Whether a runner holds the session on its server now."""
    server = _server(db)
    with server.raw() as con:
        row = con.execute(f"SELECT count(*) FROM pg_locks l WHERE {_RUNNER_LOCK}",
                          (_ADVISORY_KEY, server.schema)).fetchone()
    return bool(row and row[0])


def _server(db: PreferenceDB) -> PgConnections:
    connections = db._connections
    if not isinstance(connections, PgConnections):
        raise ValueError(f"{db.location} is not a session on a PostgreSQL server")
    return connections
