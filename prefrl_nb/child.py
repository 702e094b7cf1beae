"""Worker child processes: one request at a time over a pipe, errors sent back in full.

The reward fit and the clip renderer each run in a child of their own (see
:mod:`prefrl_nb.fit_process` and :mod:`prefrl_nb.clip_process`): their work is Python
driving torch or OpenGL, and in a thread it would share the interpreter lock with the
agent's loop. Measured on two cores, Hopper PPO kept 73 % of its steps with a clip thread
rendering a pair per second and 87 % with the same work in a child process.

A child is a fresh interpreter, ``python -m prefrl_nb.child``, with two pipes to its
parent. Unlike ``multiprocessing``'s spawn and forkserver, it never imports the parent's
main script, so a plain script that starts a workbench without an
``if __name__ == "__main__":`` guard works; and nothing is forked from a process that runs
threads. It sees the parent's ``sys.path``. A child exits when its parent goes away (its
pipe closes) and runs in its own session, so the notebook's Ctrl-C (interrupt) is the
notebook's alone.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import traceback
import weakref
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

_POLL_S = 0.25
"""How often a waiting parent looks at its stop flag. Every wake-up takes the interpreter
lock from the agent's thread for a moment; at 20 a second, these wake-ups across the
session's threads cost the agent ~15 % of its speed (``bench/bench_profile.py``)."""
_PIPE_BYTES = 1 << 20
"""Pipe capacity asked for (Linux's default is 64 KiB). A fit's request and reply are
~0.5–1.2 MB; through 64 KiB each took a dozen or more reads and writes, every one of them
a moment when the interpreter lock could pass from the agent's thread and back."""
_LIVE: weakref.WeakSet[Child] = weakref.WeakSet()


def _widen(fd: int, size: int = _PIPE_BYTES) -> None:
    """Make the pipe of ``fd`` hold ``size`` bytes where the system lets it (Linux; no
    change elsewhere, or over ``/proc/sys/fs/pipe-max-size``)."""
    try:
        import fcntl

        fcntl.fcntl(fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), size)
    except (ImportError, OSError):
        pass


def running() -> list[tuple[str, int]]:
    """(name, pid) of every child process of this one that is still running."""
    return [(c.name, c.pid) for c in list(_LIVE) if c.alive()]


class ChildError(RuntimeError):
    """A child process failed or died; the message says how and what to do."""


class Child:
    """A child process that answers requests with ``handler(request)``.

    Args:
        name: Names the child in :func:`running`, ``prefrl-<what>``.
        what: Says what the child does, for error messages ("reward fitting").
        setup: A picklable callable (a module-level class or function), called in the
            child with ``args``; returns the handler of requests. A handler with a
            ``close()`` method has it called when the child ends.
        args: Picklable arguments of ``setup``.
    """

    def __init__(
        self, name: str, what: str, setup: Callable[..., Callable[[Any], Any]],
        args: tuple[Any, ...],
    ) -> None:
        self.name, self.what = name, what
        to_child_r, to_child_w = os.pipe()
        from_child_r, from_child_w = os.pipe()
        _widen(to_child_w)
        _widen(from_child_w)
        paths = [p or os.getcwd() for p in sys.path]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(paths),
               "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", "prefrl_nb.child", str(to_child_r), str(from_child_w)],
                pass_fds=(to_child_r, from_child_w), stdin=subprocess.DEVNULL, env=env,
                start_new_session=True,
            )
        except BaseException:
            for fd in (to_child_r, to_child_w, from_child_r, from_child_w):
                os.close(fd)
            raise
        os.close(to_child_r)
        os.close(from_child_w)
        self._out = Connection(to_child_w, readable=False)
        self._in = Connection(from_child_r, writable=False)
        self._busy = False
        self._answered = False  # a first reply shows that the child is set up
        _LIVE.add(self)
        try:
            self._out.send((setup, args))
        except (BrokenPipeError, OSError) as err:
            raise self._died() from err

    @property
    def pid(self) -> int:
        return self._proc.pid

    def alive(self) -> bool:
        return self._proc.poll() is None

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
            self._out.send(request)
        except (BrokenPipeError, OSError) as err:
            raise self._died() from err
        self._busy = True
        while not self._in.poll(_POLL_S):
            if stop is not None and stop.is_set():
                return False, None
            if not self.alive():
                raise self._died()
        try:
            kind, payload = self._in.recv()
        except (EOFError, OSError) as err:
            raise self._died() from err
        self._busy = False
        self._answered = True
        if kind == "error":
            raise ChildError(f"{self.what} failed (in its own process):\n{payload}")
        return True, payload

    def _died(self) -> ChildError:
        self._busy = False
        try:
            code = self._proc.wait(1.0)
        except subprocess.TimeoutExpired:
            code = None
        return ChildError(
            f"the {self.what} process (pid {self._proc.pid}) died with exit code {code}; "
            "the session's labels are safe in its database: reopen it with "
            "Workbench.open to go on"
        )

    def close(self, timeout: float = 2.0) -> None:
        """End the child: asked to if it is idle, by signal if it is busy or still
        starting (nothing it holds needs saving)."""
        asked = False
        if self.alive() and not self._busy and self._answered:
            try:
                self._out.send(None)
                asked = True
            except (BrokenPipeError, OSError):
                pass
        ends = (None, self._proc.terminate, self._proc.kill)
        for end in ends if asked else ends[1:]:
            if end is not None and self.alive():
                end()  # busy, starting or stuck: nothing of its request is kept
            try:
                self._proc.wait(timeout)
                break
            except subprocess.TimeoutExpired:
                continue
        self._out.close()
        self._in.close()
        _LIVE.discard(self)


class _Unreadable:
    def __init__(self, text: str) -> None:
        self.text = text


def _serve(conn_in: Connection, conn_out: Connection) -> None:
    """The child's loop: one request at a time until told to stop or the parent is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    handler: Callable[[Any], Any] | None = None
    failure = ""
    try:
        setup, args = conn_in.recv()
        handler = setup(*args)
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(1)
    except (EOFError, OSError):
        return
    except Exception:  # noqa: BLE001 - reported with the first request
        failure = traceback.format_exc()
    while True:
        try:
            request = conn_in.recv()
        except (EOFError, OSError):
            break  # the parent is gone
        except Exception:  # noqa: BLE001 - a request this child cannot unpickle
            request = _Unreadable(traceback.format_exc())
        if request is None:
            break
        try:
            if isinstance(request, _Unreadable):
                reply: tuple[str, Any] = ("error", request.text)
            elif handler is None:
                reply = ("error", failure)
            else:
                reply = ("ok", handler(request))
        except Exception:  # noqa: BLE001 - sent to the parent, which shows it
            reply = ("error", traceback.format_exc())
        try:
            conn_out.send(reply)
        except (BrokenPipeError, OSError):
            break
    close = getattr(handler, "close", None)
    if callable(close):
        close()


if __name__ == "__main__":
    _serve(Connection(int(sys.argv[1]), writable=False),
           Connection(int(sys.argv[2]), readable=False))
