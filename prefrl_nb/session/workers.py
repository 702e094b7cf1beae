"""Background threads with one owner: started together, stopped together, errors reported
(:class:`WorkbenchError`, how the person is told of one)."""

from __future__ import annotations

import threading
import traceback
from collections.abc import Callable


class WorkbenchError(RuntimeError):
    """The session stopped because a worker failed; the message holds the traceback."""


class Workers:
    """Runs named worker functions in daemon threads.

    Each function gets the shared stop event and should return soon after it is set.
    An exception in any worker is caught with its traceback, passed to ``on_error`` (which
    keeps the first one, see :meth:`prefrl_nb.session.state.SessionState.fail`) and stops
    every worker; nothing is swallowed.
    """

    def __init__(self, on_error: Callable[[str, str], object]) -> None:
        self.stop_event = threading.Event()
        self._threads: list[threading.Thread] = []
        self._on_error = on_error

    def spawn(self, name: str, fn: Callable[[threading.Event], None]) -> None:
        """Start ``fn(stop_event)`` in a thread called ``prefrl-<name>``."""

        def run() -> None:
            try:
                fn(self.stop_event)
            except BaseException:  # noqa: BLE001 - every error must reach the person
                self._on_error(name, traceback.format_exc())
                self.stop_event.set()

        thread = threading.Thread(target=run, name=f"prefrl-{name}", daemon=True)
        self._threads.append(thread)
        thread.start()

    def alive(self) -> list[str]:
        """Names of the threads still running."""
        return [t.name for t in self._threads if t.is_alive()]

    def stop(self, timeout: float = 10.0) -> list[str]:
        """Signal every worker to stop and join them; returns the names still alive."""
        self.stop_event.set()
        current = threading.current_thread()
        for thread in self._threads:
            if thread is not current:
                thread.join(timeout)
        return [t.name for t in self._threads if t.is_alive() and t is not current]
