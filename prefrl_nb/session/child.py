"""Worker child processes: one request at a time over a pipe, errors sent back in full.

The reward fit and the clip renderer each run in a child of their own (see
:mod:`prefrl_nb.session.fit_process` and :mod:`prefrl_nb.session.clip_process`): their
work is Python driving torch or OpenGL, and in a thread it would share the interpreter lock
with the agent's loop. Measured on two cores, Hopper PPO kept 73 % of its steps with a clip thread
rendering a pair per second and 87 % with the same work in a child process.

A child is a fresh interpreter, ``python -m prefrl_nb.session.child``, with two pipes to its
parent. Unlike ``multiprocessing``'s spawn and forkserver, it never imports the parent's
main script, so a plain script that starts a workbench without an
``if __name__ == "__main__":`` guard works; and nothing is forked from a process that runs
threads. It sees the parent's ``sys.path``. A child exits when its parent goes away (its
pipe closes) and runs in its own session, so the notebook's Ctrl-C (interrupt) is the
notebook's alone.

Starting a child costs seconds of CPU: a fit child imports torch (~2.5 s on the 2-core
machine) and, at its first optimizer step, ``torch._dynamo`` (~2 s more: every torch
optimizer imports it). So a child whose work ended cleanly is kept as a *spare* for a while
(:data:`SPARE_IDLE_S`, one per kind): the next child of its kind that this process starts (a
session started after the last one stopped) is the spare, given its new work with what it
imported still imported. Nothing else carries over: the work's objects are made anew from
the new arguments (a fit's random generators are its own, seeded by the session), and a
spare is only taken where the interpreter, ``sys.path`` and environment are those it was
started with.

Messages cross the pipes as :mod:`prefrl_nb.session.pipe` writes them: pickled, their
large arrays out of band.
"""

from __future__ import annotations

import atexit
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

from prefrl_nb.session.pipe import recv, send, widen

__all__ = ["CHILD_NICE_ENV", "SPARE_IDLE_S", "Child", "ChildError", "end_spares", "recv",
           "running", "send"]

_POLL_S = 0.25
"""How often a waiting parent looks at its stop flag. Every wake-up takes the interpreter
lock from the agent's thread for a moment; at 20 a second, these wake-ups across the
session's threads cost the agent ~15 % of its speed (``bench/bench_profile.py``)."""
SPARE_IDLE_S = 60.0
"""How long a child whose work ended waits, unused, for new work before it is ended (0:
no spares)."""
_LIVE: weakref.WeakSet[Child] = weakref.WeakSet()
_SPARES: dict[str, tuple[tuple[Any, ...], Child, threading.Timer]] = {}
_SPARES_LOCK = threading.Lock()
_PARKED = ("parked", None)
CHILD_NICE_ENV = "PREFRL_CHILD_NICE"
"""Set to N in the environment, every child process runs N below its parent's CPU priority
(``os.nice``), so that where the cores are all busy the agent's thread goes first. Unset:
the parent's priority. Lowered by 5, a person's session (a panel, an answer a second,
Hopper) ran no faster, 0.673 of plain PPO against 0.672 over four interleaved repeats
(``bench.bench_throughput --child-nice 5 0``, the ``throughput`` rows of 2026-12-24), so
nothing sets it but that benchmark. What a child computes is the same either way."""
_VOLATILE_ENV = frozenset({"PYTEST_CURRENT_TEST"})
"""Environment variables that change while a process runs and mean nothing to a child."""


def running() -> list[tuple[str, int]]:
    """(name, pid) of every child process of this one that is still running."""
    return [(c.name, c.pid) for c in list(_LIVE) if c.alive()]


class ChildError(RuntimeError):
    """A child process failed or died; the message says how and what to do."""


class _Park:
    """Asks a child to end its work and wait for new work (see :data:`SPARE_IDLE_S`)."""


def _fingerprint(paths: list[str], env: dict[str, str]) -> tuple[Any, ...]:
    return (sys.executable, tuple(paths),
            tuple(sorted((k, v) for k, v in env.items() if k not in _VOLATILE_ENV)))


def _take_spare(name: str, key: tuple[Any, ...]) -> Child | None:
    """The spare of kind ``name`` started as ``key`` says, if there is one."""
    with _SPARES_LOCK:
        entry = _SPARES.pop(name, None)
    if entry is None:
        return None
    spare_key, child, timer = entry
    timer.cancel()
    if spare_key != key or not child.alive():
        child._end()
        return None
    return child


def _put_spare(name: str, key: tuple[Any, ...], child: Child) -> None:
    timer = threading.Timer(SPARE_IDLE_S, _expire, (name, child))
    timer.daemon = True
    with _SPARES_LOCK:
        old = _SPARES.pop(name, None)
        _SPARES[name] = (key, child, timer)
    timer.start()
    if old is not None:
        old[2].cancel()
        old[1]._end()


def _expire(name: str, child: Child) -> None:
    with _SPARES_LOCK:
        entry = _SPARES.get(name)
        if entry is None or entry[1] is not child:
            return  # taken meanwhile
        del _SPARES[name]
    child._end()


def end_spares() -> None:
    """End this process's spare children now (they also end after :data:`SPARE_IDLE_S`
    unused, and when this process exits)."""
    with _SPARES_LOCK:
        entries = list(_SPARES.values())
        _SPARES.clear()
    for _, child, timer in entries:
        timer.cancel()
        child._end()


def _forget_spares() -> None:
    """In a forked process: its parent's spares are not its own to take or end."""
    global _SPARES_LOCK
    _SPARES_LOCK = threading.Lock()  # it may have been held by a thread that was not forked
    _SPARES.clear()


atexit.register(end_spares)
if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_spares)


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

    _proc: subprocess.Popen[bytes]
    _out: Connection
    _in: Connection

    def __init__(
        self, name: str, what: str, setup: Callable[..., Callable[[Any], Any]],
        args: tuple[Any, ...],
    ) -> None:
        self.name, self.what = name, what
        paths = [p or os.getcwd() for p in sys.path]
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(paths),
               "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        self._key = _fingerprint(paths, env)
        # Held by call() from its request to its reply: close() from another thread then
        # ends the child instead of reading the same pipe (two readers tore a reply apart:
        # "struct.error: total struct size too long" when a session stopped mid-fit).
        self._io = threading.Lock()
        self._busy = False
        self._answered = False  # a first reply shows that the child is set up
        self._released = False  # closed: its process ended, or is a spare now
        work = (setup, args, os.getcwd())
        spare = _take_spare(name, self._key)
        if spare is not None:
            self._proc, self._out, self._in = spare._proc, spare._out, spare._in
            self._answered = True  # it answered its earlier work
            try:
                send(self._out, work)
                _LIVE.add(self)
                return
            except (BrokenPipeError, OSError):
                self._end()  # it died while it waited: start a new one
                self._answered = self._released = False
        to_child_r, to_child_w = os.pipe()
        from_child_r, from_child_w = os.pipe()
        widen(to_child_w)
        widen(from_child_w)
        try:
            self._proc = subprocess.Popen(
                [sys.executable, "-m", __name__, str(to_child_r), str(from_child_w)],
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
        _LIVE.add(self)
        try:
            send(self._out, work)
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
        with self._io:
            if self._released:
                raise ChildError(f"the {self.what} process was closed")
            if self._busy and not self._drain(stop):
                return False, None  # still on a request given up on, and stopped meanwhile
            self._busy = True  # before the request: close() must not talk to it now
            try:
                send(self._out, request)
            except (BrokenPipeError, OSError) as err:
                raise self._died() from err
            while True:
                try:
                    if self._in.poll(_POLL_S):
                        break
                except (OSError, ValueError) as err:  # closed from another thread
                    raise self._died() from err
                if stop is not None and stop.is_set():
                    return False, None
                if not self.alive():
                    raise self._died()
            try:
                kind, payload = recv(self._in)
            except (EOFError, OSError) as err:
                raise self._died() from err
            self._busy = False
            self._answered = True
        if kind == "error":
            raise ChildError(f"{self.what} failed (in its own process):\n{payload}")
        return True, payload

    def _drain(self, stop: threading.Event | None) -> bool:
        """Wait for, and drop, the reply to a request whose caller gave up on it (``stop``):
        sent now, a new request would sit in the pipe behind the child's work, and its
        caller would take the old reply for its own. False when ``stop`` is set first.

        Raises:
            ChildError: the child died.
        """
        while not self._in.poll(_POLL_S):
            if stop is not None and stop.is_set():
                return False
            if not self.alive():
                raise self._died()
        try:
            recv(self._in)
        except (EOFError, OSError) as err:
            raise self._died() from err
        self._busy = False
        self._answered = True
        return True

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
        """End this child's work. An idle child that has answered is kept as a spare for
        the next child of its kind (:data:`SPARE_IDLE_S`); a busy one, or one still
        starting, is ended by signal (nothing it holds needs saving)."""
        if self._released:
            return  # closed before: its process may be another child's now
        _LIVE.discard(self)
        if not self._io.acquire(blocking=False):
            # Another thread waits in call() on this pipe (a fit given up on at a stop):
            # nothing may be said to the child now; it is ended by signal.
            self._end(timeout, ask=False)
            return
        try:
            if self.alive() and not self._busy and self._answered and SPARE_IDLE_S > 0:
                try:
                    send(self._out, _Park())
                    if self._in.poll(timeout) and recv(self._in) == _PARKED:
                        spare = Child.__new__(Child)
                        spare.__dict__.update(self.__dict__)
                        self._released = True
                        _put_spare(self.name, self._key, spare)
                        return
                except (EOFError, OSError):
                    pass
            self._end(timeout)
        finally:
            self._io.release()

    def _end(self, timeout: float = 2.0, *, ask: bool = True) -> None:
        """End the process: asked to where it is idle (and ``ask``), by signal where it is
        busy, still starting or does not go."""
        _LIVE.discard(self)
        self._released = True
        asked = False
        if ask and self.alive() and not self._busy and self._answered:
            try:
                send(self._out, None)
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


class _Unreadable:
    def __init__(self, text: str) -> None:
        self.text = text


def _serve(conn_in: Connection, conn_out: Connection) -> None:
    """The child's loop: one work after another (see :data:`SPARE_IDLE_S`), until told to
    stop, left unused, or the parent is gone."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        while _work(conn_in, conn_out):
            if not conn_in.poll(SPARE_IDLE_S + 10.0):  # the parent ends it before that
                return
    except (EOFError, OSError):
        return  # the parent is gone


def _work(conn_in: Connection, conn_out: Connection) -> bool:
    """One work: set up from the parent's first message, then its requests one at a time.
    True when the parent asked this child to wait for more work."""
    handler: Callable[[Any], Any] | None = None
    failure = ""
    try:
        work = recv(conn_in)
    except (EOFError, OSError):
        raise
    except Exception:  # noqa: BLE001 - reported with the first request
        work, failure = (), traceback.format_exc()
    if work is None:
        return False  # ended while it waited as a spare
    try:
        if work:
            setup, args, cwd = work
            os.chdir(cwd)
            handler = setup(*args)
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(1)
    except Exception:  # noqa: BLE001 - reported with the first request
        failure = traceback.format_exc()
    parked = False
    while True:
        try:
            request = recv(conn_in)
        except (EOFError, OSError):
            break  # the parent is gone
        except Exception:  # noqa: BLE001 - a request this child cannot unpickle
            request = _Unreadable(traceback.format_exc())
        if request is None or isinstance(request, _Park):
            parked = request is not None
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
            send(conn_out, reply)
        except (BrokenPipeError, OSError):
            break
        # Not kept while the next request is awaited: a fit's request and reply each hold
        # a reward model with its normalization window.
        del request, reply
    close = getattr(handler, "close", None)
    if callable(close):
        close()
    if parked:
        send(conn_out, _PARKED)
    return parked


if __name__ == "__main__":
    # Served by the module under its own name, so that what the parent pickles as
    # ``prefrl_nb.session.child._Park`` is the class the loop knows (not ``__main__._Park``).
    from prefrl_nb.session.child import CHILD_NICE_ENV
    from prefrl_nb.session.child import _serve as serve

    try:
        os.nice(max(0, int(os.environ.get(CHILD_NICE_ENV, "0"))))
    except (OSError, ValueError):
        pass  # a priority that cannot be lowered, or a bad value: run as the parent does
    serve(Connection(int(sys.argv[1]), writable=False),
          Connection(int(sys.argv[2]), readable=False))
