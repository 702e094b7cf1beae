"""Background threads with one owner: started together, stopped together, errors kept."""

from __future__ import annotations

import threading
import traceback
from collections.abc import Callable


class Workers:
    """Runs named worker functions in daemon threads and keeps the first error.

    Each function gets the shared stop event and should return soon after it is set.
    An exception in any worker is caught with its traceback, passed to ``on_error`` and
    stops every worker; nothing is swallowed.
    """

    def __init__(self, on_error: Callable[[str, str], None]) -> None:
        self.stop_event = threading.Event()
        self._threads: list[threading.Thread] = []
        self._on_error = on_error
        self.error: str | None = None
        self._lock = threading.Lock()

    def spawn(self, name: str, fn: Callable[[threading.Event], None]) -> None:
        """Start ``fn(stop_event)`` in a thread called ``prefrl-<name>``."""

        def run() -> None:
            try:
                fn(self.stop_event)
            except BaseException:  # noqa: BLE001 - every error must reach the person
                text = traceback.format_exc()
                with self._lock:
                    first = self.error is None
                    if first:
                        self.error = f"error in the {name} worker:\n{text}"
                if first:
                    self._on_error(name, text)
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
