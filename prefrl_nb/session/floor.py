"""Who runs in the session's interpreter while the agent trains: the agent, and the other
threads between its rollouts.

Beside a training agent, the query and fit threads of an asynchronous session
(:class:`~prefrl_nb.session.turns.Concurrent`) do a few milliseconds of Python work at a
time: cutting and scoring candidate segments, writing pairs, preparing a fit's request,
loading its reply. Done at any moment, each piece takes the interpreter lock from the
agent's thread, again at every torch op and every return from a system call: the agent's
thread then waits for the lock hundreds of times a second, and runs ~10 % slower than
plain PPO for the same work (``docs/benchmarks.md``, "Throughput").

A :class:`Floor` gathers those pieces into the agent's rollout boundaries. While the agent
collects and trains it holds the floor; a thread with work asks for a :meth:`Floor.turn`
and waits, without the lock, for the next boundary. There the agent opens the floor
(:meth:`Floor.between_rollouts`), every thread that was waiting does its piece, and the
agent goes on once they are done. Waiting for a child process (the fit itself, a clip)
happens outside turns: the child runs on the other core while the agent trains.

The floor only orders work that is already safe to run concurrently; it guards no data.
Whatever goes wrong with it costs speed, never correctness, so every wait is bounded:
a thread waits at most :data:`TURN_WAIT_S` for a boundary, the agent at most
:data:`BOUNDARY_WAIT_S` for the turns it let in.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager, contextmanager

Turn = Callable[[threading.Event | None], AbstractContextManager[None]]
"""Where a thread runs a piece of its work: :meth:`Floor.turn`, or :func:`anytime`."""
TURN_WAIT_S = 10.0
"""Longest a thread waits for a rollout boundary before doing its piece anyway (a Hopper
rollout with its update takes ~2.5 s)."""
BOUNDARY_WAIT_S = 2.0
"""Longest the agent waits at a boundary for the turns it let in to end."""


class Floor:
    """The agent's thread holds the floor while it trains; other threads take turns at its
    rollout boundaries.

    Args:
        bypass: While it returns True, turns are granted at once (e.g. while a person
            watches: the next pair matters more than the agent's speed).
    """

    def __init__(self, bypass: Callable[[], bool] | None = None) -> None:
        self._cond = threading.Condition()
        self._held = False
        self._window = 0  # counts the openings at boundaries
        self._queued = 0  # threads waiting for an opening
        self._admitted = 0  # let in at the latest opening, not yet started
        self._active = 0  # turns running now
        self._bypass = bypass
        self._open = False
        self.turns_waited = 0
        """Turns that waited for a boundary (for benchmarks and tests)."""
        self.boundaries = 0
        """Boundaries at which turns ran."""
        self.boundary_seconds = 0.0
        """Time the agent spent at those boundaries, waiting for the turns to end."""

    # ------------------------------------------------------------------ the agent's side
    @property
    def held(self) -> bool:
        """Whether the agent holds the floor now (it is collecting or training)."""
        return self._held

    @property
    def open(self) -> bool:
        """Whether the agent waits at a boundary now while the turns it let in run."""
        return self._open

    def claim(self) -> None:
        """The agent trains from now on: other threads wait for its boundaries."""
        with self._cond:
            self._held = True

    def release(self) -> None:
        """The agent stopped training (finished, stopped or failed): turns run at once."""
        with self._cond:
            self._held = False
            self._cond.notify_all()

    @contextmanager
    def released(self) -> Iterator[None]:
        """The agent waits (paused, or for the labeller): the others run meanwhile."""
        was = self._held
        self.release()
        try:
            yield
        finally:
            if was:
                self.claim()

    def between_rollouts(self, stop: threading.Event | None = None) -> None:
        """At a rollout boundary: let every thread waiting for a turn run its piece, and
        return once they are done (at most :data:`BOUNDARY_WAIT_S`). Returns at once, with
        no wake-up of anyone, when no thread waits."""
        with self._cond:
            if not self._held or (self._queued == 0 and self._active == 0):
                return
            self._window += 1
            self._admitted = self._queued
            self.boundaries += 1
            self._open = True
            self._cond.notify_all()
            t0 = time.monotonic()
            deadline = t0 + BOUNDARY_WAIT_S
            try:
                while self._admitted > 0 or self._active > 0:
                    left = deadline - time.monotonic()
                    if left <= 0 or (stop is not None and stop.is_set()):
                        break
                    self._cond.wait(left)
            finally:
                self._admitted = 0
                self._open = False
                self.boundary_seconds += time.monotonic() - t0

    # ------------------------------------------------------------------ everyone else's
    @contextmanager
    def turn(self, stop: threading.Event | None = None) -> Iterator[None]:
        """Run the body between the agent's rollouts (at once while the agent does not
        train, or while ``bypass`` says so)."""
        with self._cond:
            if self._held and not (self._bypass is not None and self._bypass()):
                self.turns_waited += 1
                self._queued += 1
                window = self._window
                deadline = time.monotonic() + TURN_WAIT_S
                try:
                    while self._held and self._window == window:
                        left = deadline - time.monotonic()
                        if left <= 0 or (stop is not None and stop.is_set()):
                            break
                        # Wakes at an opening or a release; the timeout only bounds a
                        # wait that nothing ends.
                        self._cond.wait(min(left, 1.0))
                finally:
                    self._queued -= 1
                    if self._window != window and self._admitted > 0:
                        self._admitted -= 1
            self._active += 1
        try:
            yield
        finally:
            with self._cond:
                self._active -= 1
                self._cond.notify_all()


@contextmanager
def anytime(stop: threading.Event | None = None) -> Iterator[None]:
    """A turn that never waits (no floor: lockstep, or fits in threads)."""
    yield
