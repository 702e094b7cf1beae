"""Waiting on a session in a benchmark: never forever, and never past a worker's error.

A benchmark once sat idle for minutes because the session's workers had all ended before
its phase became ``training`` and its loop checked neither ``status().error`` nor a
deadline. Every wait in bench/ goes through these two functions.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Collection
from typing import Any

ENDED = ("finished", "stopped", "error")
"""Phases a session does not leave."""


class SessionWaitError(RuntimeError):
    """The session failed, ended, or made no progress while a benchmark waited on it."""


def _why(status: Any) -> str:
    return f"; its error:\n{status.error}" if status.error else " (no error was recorded)"


def wait_for_phase(wb: Any, phases: Collection[str], *, timeout: float,
                   poll: float = 0.01) -> Any:
    """Until the session is in one of ``phases``; its status then.

    Raises:
        SessionWaitError: it recorded an error, ended in another phase, or was not there
            after ``timeout`` seconds (the message has the phase and the error).
    """
    deadline = time.monotonic() + timeout
    wanted = " or ".join(sorted(phases))
    while True:
        s = wb.status()
        if s.phase in phases:
            return s
        if s.error is not None or s.phase in ENDED:
            raise SessionWaitError(f"the session is {s.phase!r}, waiting for {wanted}{_why(s)}")
        if time.monotonic() > deadline:
            raise SessionWaitError(f"the session was still {s.phase!r} after {timeout:.0f} s "
                                   f"waiting for {wanted}{_why(s)}")
        time.sleep(poll)


def wait_until_finished(
    wb: Any, *, stall_timeout: float = 600.0, poll: float = 0.5,
    on_poll: Callable[[Any], None] | None = None,
) -> Any:
    """Until the session finished; its status then. ``on_poll`` sees the status every
    ``poll`` seconds meanwhile.

    Raises:
        SessionWaitError: it recorded an error or stopped, or neither its timesteps nor
            its labels moved for ``stall_timeout`` seconds.
    """
    from prefrl_nb.workbench import WorkbenchError

    last, since = None, time.monotonic()
    while True:
        try:
            if wb.wait(finished=True, timeout=poll, progress=False):
                return wb.status()
        except WorkbenchError as err:  # a worker failed: wait() says so
            raise SessionWaitError(str(err)) from err
        s = wb.status()
        if s.phase == "finished" and s.error is None:  # just now, after wait() returned
            return s
        if s.error is not None or s.phase in ENDED:
            raise SessionWaitError(f"the session ended {s.phase!r} before finishing{_why(s)}")
        progress = (s.timesteps, s.labels)
        if progress != last:
            last, since = progress, time.monotonic()
        elif time.monotonic() - since > stall_timeout:
            raise SessionWaitError(
                f"the session made no progress for {stall_timeout:.0f} s (phase {s.phase!r}, "
                f"{s.timesteps}/{s.total_timesteps} steps, {s.labels}/{s.label_budget} "
                f"labels){_why(s)}")
        if on_poll is not None:
            on_poll(s)


def add_session_arguments(parser: Any) -> None:
    """The arguments every session benchmark shares: the task, its length, the label
    budget and how often the synthetic teacher answers."""
    parser.add_argument("env_id", nargs="?", default="Hopper-v5")
    parser.add_argument("--timesteps", type=int, default=30_000)
    parser.add_argument("--labels", type=int, default=200)
    parser.add_argument("--interval", type=float, default=1.0, help="seconds between answers")


def start_taught(wb: Any, *, viewer: bool, interval: float) -> None:
    """Start a session as a person's would run: a viewer open if ``viewer`` (clips
    rendered) and a perfect teacher answering every ``interval`` seconds."""
    from prefrl_nb.teachers import PerfectTeacher

    wb.start()
    if viewer:
        wb.add_viewer()
    wb.teach(PerfectTeacher(), interval=interval)
