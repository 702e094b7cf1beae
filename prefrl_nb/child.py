"""Worker child processes: one request at a time over a pipe, errors sent back in full.

The reward fit and the clip renderer each run in a child of their own (see
:mod:`prefrl_nb.fit_process` and :mod:`prefrl_nb.clip_process`): their work is Python
driving torch or OpenGL, and in a thread it would share the interpreter lock with the
agent's loop. Measured on two cores, Hopper PPO kept 73 % of its steps with a clip thread
rendering a pair per second and 87 % with the same work in a child process.

Children are forked from a ``forkserver`` that has imported torch once: starting one takes
milliseconds, and no process that runs threads is ever forked. A child exits when its
parent goes away (the pipe closes) and ignores Ctrl-C, which is meant for the notebook.
"""

from __future__ import annotations

import multiprocessing
import signal
import threading
import traceback
from collections.abc import Callable
from typing import Any

_POLL_S = 0.05
PRELOAD = ["prefrl_nb.fit_process"]
"""Modules the forkserver imports once, so children start with them loaded."""


class ChildError(RuntimeError):
    """A child process failed or died; the message says how and what to do."""


class Child:
    """A child process that answers requests with ``handler(request)``.

    Args:
        name: Process name, ``prefrl-<what>``.
        what: Says what the child does, for error messages ("reward fitting").
        setup: Called in the child with ``args``; returns the handler of requests.
        args: Picklable arguments of ``setup``.
    """

    def __init__(
        self, name: str, what: str, setup: Callable[..., Callable[[Any], Any]],
        args: tuple[Any, ...],
    ) -> None:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(PRELOAD)
        self.what = what
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, setup, args), name=name,
                                 daemon=True)
        self._proc.start()
        child.close()
        self._busy = False

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    def call(self, request: Any, stop: threading.Event | None = None) -> tuple[bool, Any]:
        """Send ``request`` and wait for the handler's result.

        Returns:
            (True, result), or (False, None) when ``stop`` was set first (the child is
            then still busy; :meth:`close` ends it).

        Raises:
            ChildError: the handler raised (the message holds the child's traceback), or
                the child died.
        """
        try:
            self._conn.send(request)
        except (BrokenPipeError, OSError) as err:
            raise self._died() from err
        self._busy = True
        while not self._conn.poll(_POLL_S):
            if stop is not None and stop.is_set():
                return False, None
            if not self._proc.is_alive():
                raise self._died()
        try:
            kind, payload = self._conn.recv()
        except (EOFError, OSError) as err:
            raise self._died() from err
        self._busy = False
        if kind == "error":
            raise ChildError(f"{self.what} failed (in its own process):\n{payload}")
        return True, payload

    def _died(self) -> ChildError:
        self._busy = False
        self._proc.join(1.0)
        return ChildError(
            f"the {self.what} process (pid {self._proc.pid}) died with exit code "
            f"{self._proc.exitcode}; the session's labels are safe in its database: "
            "reopen it with Workbench.open to go on"
        )

    def close(self, timeout: float = 2.0) -> None:
        """End the child: at once if it is idle, by signal if it is busy."""
        if self._proc.is_alive() and not self._busy:
            try:
                self._conn.send(None)
            except (BrokenPipeError, OSError):
                pass
            self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.terminate()  # mid-request: nothing of it is kept
            self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout)
        self._conn.close()


def _serve(conn: Any, setup: Callable[..., Callable[[Any], Any]], args: tuple[Any, ...]) -> None:
    """The child's loop: one request at a time until told to stop or the parent is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        import torch

        torch.set_num_threads(1)
        handler = setup(*args)
    except Exception:  # noqa: BLE001 - reported with the first request
        handler, failure = None, traceback.format_exc()
    while True:
        try:
            request = conn.recv()
        except (EOFError, OSError):
            break  # the parent is gone
        if request is None:
            break
        try:
            if handler is None:
                reply: tuple[str, Any] = ("error", failure)
            else:
                reply = ("ok", handler(request))
        except Exception:  # noqa: BLE001 - sent to the parent, which shows it
            reply = ("error", traceback.format_exc())
        try:
            conn.send(reply)
        except (BrokenPipeError, OSError):
            break
    close = getattr(handler, "close", None)
    if callable(close):
        close()
