"""One runner per session: a second ``start()`` on a running session is refused.

Two runners would train on, and write to, the same database and checkpoints. The hold is
an exclusive ``flock`` on ``<name>.ckpt/runner.lock``: the operating system releases it
when its holder closes it or dies (SIGKILL included), so a crash never leaves a session
locked. ``flock`` locks belong to an open file, so a second workbench in the same
process (a re-run notebook cell) is refused as well. Reading a running session (its
labels, status or an export) needs no hold.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import IO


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
