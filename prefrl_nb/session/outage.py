"""The runner rides out a restart of its database server (a session on a PostgreSQL server).

When the server restarts, or the network to it is cut, every connection to it ends, the
runner's advisory lock (:class:`~prefrl_nb.session.runner_lock.ServerRunnerLock`) with
them. The runner's threads that talk to the database (asking pairs, fitting, checkpoints,
a teacher answering in its kernel) report the :class:`ServerAwayError` to the session's
:class:`ServerWatch` and wait, instead of stopping. One thread, the watch's own
(``prefrl-server``), looks at the server every second: once it answers and the lock is
taken back, every waiting thread goes on, each redoing the step that failed (what may have
been committed before the connection dropped is read back first, see
:meth:`prefrl_nb.session.asking.QueryMaker.ask`).

The agent keeps acting and learning meanwhile, on the reward model it has: it writes
nothing per step (segments are cut from its rollout buffer, which is bounded memory, when
pairs are asked), and the labellers cannot answer while the server is away anyway, so a
pause would gain nothing. Its periodic checkpoints wait for the server; its last one
writes its files at once and their index once the server is back. Nothing that was
acknowledged is ever at stake: an answer is committed on the server before it is
acknowledged.

A server away longer than ``Config.server_away_seconds`` stops the session with
:class:`ServerGoneError`, whose message says how to go on; another runner that took the
session while the lock was not held stops this one with a
:class:`~prefrl_nb.session.runner_lock.SessionBusyError`, before it writes anything more.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, TypeVar

from prefrl_nb.data.errors import ServerAwayError

if TYPE_CHECKING:
    from prefrl_nb.data.postgres import PgConnections
    from prefrl_nb.session.runner_lock import ServerRunnerLock

log = logging.getLogger(__name__)

LOOK_EVERY_S = 1.0
"""Seconds between two looks of the watch's thread at the server (and its lock)."""
RETRY_S = 1.0
"""Without the watch's thread, how long a waiting caller waits before it tries again."""

T = TypeVar("T")


class ServerGoneError(RuntimeError):
    """The session's database server stayed away longer than the runner waits for it."""


class ServerWatch:
    """Whether the session's database server can be reached now, and since when not.

    Inert on a session in a file, whose database never goes away: nothing reports to it,
    and :meth:`call` is a plain call.

    Args:
        location: The session, for messages (a URL without its password).
        limit_s: How long the runner waits for the server before it stops
            (``Config.server_away_seconds``).
    """

    def __init__(self, location: str = "the session", limit_s: float = 300.0) -> None:
        self.location = location
        self.limit_s = float(limit_s)
        self._lock = threading.Lock()
        self._since: float | None = None  # time.monotonic() when it was found away
        self._why = ""
        self._back = threading.Event()
        self._back.set()
        self._wake = threading.Event()  # a thread found it away: look at once
        self._looking = False  # the watch's thread runs (run())
        self.taken = False
        """Another runner took the session while the server was away: write nothing."""

    # ------------------------------------------------------------------ what threads call
    def lost(self, err: BaseException) -> None:
        """A thread found the server away: the outage starts now (logged once), unless it
        started already."""
        with self._lock:
            first = self._since is None
            if first:
                self._since = time.monotonic()
                self._why = " ".join(str(err).split())
                self._back.clear()
        if first:
            log.warning("the database server of %s cannot be reached (%s); the runner waits "
                        "for it for up to %.0f s and goes on by itself when it is back",
                        self.location, self._why, self.limit_s)
            self._wake.set()  # the watch's thread looks at once, then every LOOK_EVERY_S

    def wait(self, stop: threading.Event | None = None, timeout: float | None = None) -> bool:
        """Block while the server is away.

        Returns:
            True once it is back; False when ``stop`` is set first or ``timeout`` s
            passed. Without the watch's thread looking at the server, True after
            :data:`RETRY_S`: the caller tries again itself.
        """
        start = time.monotonic()
        while not self._back.is_set():
            if stop is not None and stop.is_set():
                return False
            waited = time.monotonic() - start
            if timeout is not None and waited >= timeout:
                return False
            if not self._looking and waited >= RETRY_S:
                return True
            self._back.wait(0.25 if timeout is None else min(0.25, timeout - waited))
        return stop is None or not stop.is_set()

    def call(self, fn: Callable[[], T], stop: threading.Event | None) -> T | None:
        """``fn()``, called again once the server is back each time it finds it away.

        Returns:
            What ``fn`` returned; None when the server is away and ``stop`` is set (with
            ``stop`` None, when it is away: nothing waits).
        """
        while True:
            if self._since is not None and (stop is None or not self.wait(stop)):
                return None
            try:
                out = fn()
            except ServerAwayError as err:
                self.lost(err)
                continue
            if self._since is not None and not self._looking:
                self._recovered()  # no thread of the watch's to say so
            return out

    def reset(self) -> None:
        """A new start of the runner, which holds the session again: no outage now."""
        self.taken = False
        self._recovered()

    # ------------------------------------------------------------------ what readers see
    def away_for(self) -> float | None:
        """Seconds since the server was found away; None while it can be reached."""
        since = self._since
        return None if since is None else time.monotonic() - since

    @property
    def away(self) -> bool:
        return self._since is not None

    def notice(self) -> str | None:
        """What the status says while the server is away (None while it can be reached)."""
        seconds = self.away_for()
        if seconds is None:
            return None
        return (f"the database server cannot be reached since {seconds:.0f} s; the session "
                f"goes on by itself when it is back (the runner stops after "
                f"{self.limit_s:.0f} s away: Config.server_away_seconds)")

    # ------------------------------------------------------------------ the watch's thread
    def run(self, stop: threading.Event, hold: ServerRunnerLock, server: PgConnections) -> None:
        """Look at the server every :data:`LOOK_EVERY_S` (at once when a thread found it
        away) until ``stop``: keep the runner's lock (taken again after a restart), and
        once the server answers again, say it is back.

        Raises:
            ServerGoneError: the server stayed away longer than ``limit_s``.
            prefrl_nb.session.runner_lock.SessionBusyError: another runner took the session.
        """
        from prefrl_nb.session.runner_lock import SessionBusyError

        self._looking = True
        try:
            while not stop.is_set():
                self._wake.wait(LOOK_EVERY_S)
                self._wake.clear()
                if stop.is_set():
                    return
                try:
                    if hold.keep():
                        server.renew()  # its connections ended with the restart
                    if self._since is not None:
                        server.ping()
                        self._recovered()
                except ServerAwayError as err:
                    self.lost(err)
                    self._check_limit(server)
                except SessionBusyError:
                    self.taken = True
                    raise
        finally:
            self._looking = False

    def _check_limit(self, server: PgConnections) -> None:
        seconds = self.away_for() or 0.0
        if seconds <= self.limit_s:
            return
        raise ServerGoneError(
            f"the database server of {self.location} could not be reached for "
            f"{seconds:.0f} s ({self._why}), longer than the runner waits for it "
            f"(Config.server_away_seconds = {self.limit_s:g}), so it stopped. Every answer "
            "acknowledged is kept on the server, and the policy and reward model are saved "
            "in the session's checkpoint folder. Once the server is back, go on with "
            f"Workbench.open(url).start() (url: {server.shown})."
        )

    def _recovered(self) -> None:
        with self._lock:
            since, self._since = self._since, None
            self._back.set()
        if since is not None:
            log.info("the database server of %s is back after %.0f s; the session goes on",
                     self.location, time.monotonic() - since)
