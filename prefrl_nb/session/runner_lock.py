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


class ServerRunnerLock:
    """The exclusive right to run a session on a PostgreSQL server: a session-level
    advisory lock, held on a connection of its own while the session runs. The server
    releases it when that connection ends (the runner stopped, its process died, or its
    machine went away), so a crash never leaves the session locked, and runners on
    different machines are kept apart."""

    def __init__(self, db: PreferenceDB) -> None:
        self.db = db
        self._con: Any = None

    @property
    def held(self) -> bool:
        return self._con is not None

    def acquire(self) -> None:
        """Take the hold, or raise :class:`SessionBusyError` naming who has it."""
        if self._con is not None:
            return
        server = _server(self.db)
        name = f"prefrl-nb runner {os.getpid()}@{socket.gethostname()}"[:63]
        con = server.dedicated(application_name=name)
        try:
            got = con.execute("SELECT pg_try_advisory_lock(%s, hashtext(%s))",
                              (_ADVISORY_KEY, server.schema)).fetchone()
            if not (got and got[0]):
                holder = con.execute(
                    "SELECT a.application_name FROM pg_locks l JOIN pg_stat_activity a "
                    "ON a.pid = l.pid WHERE " + _RUNNER_LOCK, (_ADVISORY_KEY, server.schema),
                ).fetchone()
                raise SessionBusyError(
                    f"the session {self.db.location} is already running in "
                    f"{(holder and holder[0]) or 'another process'} (stop it there with "
                    "wb.stop(), or end that process). Only one runner may train a session; "
                    "you can still read it here, or label it with prefrl_nb.join(url)."
                )
        except BaseException:
            con.close()
            raise
        self._con = con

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
