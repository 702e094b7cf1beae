"""The one owner of a session's shared state: phase, error, counters and series.

Workers report through small methods; readers (``status()``, ``history()``, the panel)
take consistent copies. Every access holds one lock, so a series is never read while a
worker appends to it, and an error, once set, is never hidden by a later phase.
"""

from __future__ import annotations

import dataclasses
import threading
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from prefrl_nb.reward.stats import correlation

if TYPE_CHECKING:
    from prefrl_nb.reward.training import FitReport

RECENT_SEGMENTS = 300
"""Segments kept for the predicted-vs-true scatter."""

PHASES = ("created", "collecting", "exploring", "waiting_for_labels", "training", "finished",
          "stopped", "error")


@dataclass(frozen=True)
class Progress:
    """The small part of the state that a status line needs."""

    phase: str
    error: str | None
    timesteps: int
    fps: float
    labels: int
    """Comparisons answered (can't tell included)."""
    queries_made: int
    """Queries asked so far (answered or not)."""
    last_true_return: float | None
    human_agreement: float | None
    last_fit: FitReport | None


@dataclass(frozen=True)
class Series:
    """Copies of the series behind the live plots."""

    returns: tuple[tuple[int, float], ...]
    eval_returns: tuple[tuple[int, float], ...]
    labels: tuple[tuple[int, int], ...]
    fits: tuple[tuple[int, FitReport], ...]
    segment_returns: np.ndarray
    """(N, 2): predicted and true return of recent segments."""


@dataclass(frozen=True)
class Cursor:
    """How much of the series a reader has seen (:meth:`SessionState.news`)."""

    labels: int = 0
    """Entries of the label history."""
    evals: int = 0
    """Evaluations."""
    fits: int = 0
    """Fit reports."""
    return_step: int = -1
    """Timestep of the last training episode's return (the returns keep only the latest
    10,000, so they are counted by time; one env ends at most one episode a step)."""


@dataclass(frozen=True)
class News:
    """What was reported since a :class:`Cursor`."""

    timesteps: int
    fps: float
    queries_made: int
    labels: tuple[tuple[int, int], ...]
    """(timestep, labels so far)."""
    eval_returns: tuple[tuple[int, float], ...]
    fits: tuple[tuple[int, FitReport], ...]
    returns: tuple[tuple[int, float], ...]


class SessionState:
    """What several threads report and the person reads, behind one lock.

    Args:
        labels: Comparisons in the database when the session was opened.
        queries_made: Queries in the database when the session was opened.
        timesteps, returns, eval_returns, label_history, fits: Saved series of a resumed
            session.
    """

    def __init__(
        self, *, labels: int = 0, queries_made: int = 0, timesteps: int = 0,
        returns: Iterable[tuple[int, float]] = (),
        eval_returns: Iterable[tuple[int, float]] = (),
        label_history: Iterable[tuple[int, int]] = (),
        fits: Iterable[tuple[int, FitReport]] = (),
    ) -> None:
        self._lock = threading.Lock()
        self._phase = "created"
        self._error: str | None = None
        self._timesteps = int(timesteps)
        self._fps = 0.0
        self._labels = int(labels)
        self._queries_made = int(queries_made)
        self._returns: deque[tuple[int, float]] = deque(
            ((int(t), float(r)) for t, r in returns), 10_000)
        self._eval_returns = [(int(t), float(r)) for t, r in eval_returns]
        self._label_history = [(int(t), int(n)) for t, n in label_history]
        self._fits: list[tuple[int, FitReport]] = [(int(n), r) for n, r in fits]
        self._segment_returns: deque[tuple[float, float]] = deque(maxlen=RECENT_SEGMENTS)
        self._segments_added = 0
        self._correlation: tuple[int, float | None] = (0, None)  # (segments added, value)
        self._human = [0, 0]  # agreeing, total

    # ------------------------------------------------------------------ phase and error
    def set_phase(self, phase: str) -> None:
        """Move to ``phase``, unless an error is showing (it stays until a restart)."""
        if phase not in PHASES or phase == "error":
            raise ValueError(f"unknown phase {phase!r}; report errors with fail()")
        with self._lock:
            if self._phase != "error":
                self._phase = phase

    def fail(self, worker: str, text: str) -> bool:
        """Record a worker's error; only the first one is kept. Returns whether it was."""
        with self._lock:
            if self._error is not None:
                return False
            self._error = f"error in the {worker} worker:\n{text}"
            self._phase = "error"
            return True

    @property
    def error(self) -> str | None:
        with self._lock:
            return self._error

    @property
    def phase(self) -> str:
        with self._lock:
            return self._phase

    # ------------------------------------------------------------------ counters
    def report_timesteps(self, timesteps: int, fps: float | None = None) -> None:
        with self._lock:
            self._timesteps = int(timesteps)
            if fps is not None:
                self._fps = float(fps)

    @property
    def timesteps(self) -> int:
        with self._lock:
            return self._timesteps

    def query_asked(self) -> None:
        with self._lock:
            self._queries_made += 1

    def queries_counted(self, queries: int) -> None:
        """The database holds ``queries`` queries (counted again after the server went
        away while some were being stored)."""
        with self._lock:
            self._queries_made = int(queries)

    @property
    def queries_made(self) -> int:
        with self._lock:
            return self._queries_made

    def labels_changed(self, labels: int) -> None:
        """The database now holds ``labels`` answers (after an answer or an undo)."""
        with self._lock:
            self._labels = int(labels)
            self._label_history.append((self._timesteps, self._labels))

    @property
    def labels(self) -> int:
        """Answers in the database, kept as a counter (RL reads it every step)."""
        with self._lock:
            return self._labels

    def human_answered(self, agrees_with_true_reward: bool) -> None:
        with self._lock:
            self._human[0] += int(agrees_with_true_reward)
            self._human[1] += 1

    # ------------------------------------------------------------------ series
    def add_return(self, true_return: float) -> None:
        """A training episode ended with this true return (at the current timestep)."""
        with self._lock:
            self._returns.append((self._timesteps, float(true_return)))

    def add_eval(self, timesteps: int, mean_return: float) -> None:
        with self._lock:
            self._eval_returns.append((int(timesteps), float(mean_return)))

    def last_evaluated(self) -> int:
        """The timestep of the latest evaluation reported (0 before any)."""
        with self._lock:
            return max((t for t, _ in self._eval_returns), default=0)

    def add_fit(self, labels: int, report: FitReport) -> None:
        with self._lock:
            self._fits.append((int(labels), report))

    def add_segment_returns(self, predicted: np.ndarray, true: np.ndarray) -> None:
        with self._lock:
            self._segment_returns.extend(
                zip(map(float, predicted), map(float, true), strict=True))
            self._segments_added += len(predicted)

    # ------------------------------------------------------------------ readers
    def progress(self) -> Progress:
        with self._lock:
            human = self._human[0] / self._human[1] if self._human[1] else None
            return Progress(
                phase=self._phase, error=self._error, timesteps=self._timesteps,
                fps=self._fps, labels=self._labels, queries_made=self._queries_made,
                last_true_return=self._returns[-1][1] if self._returns else None,
                human_agreement=human, last_fit=self._fits[-1][1] if self._fits else None,
            )

    def news(self, cursor: Cursor) -> tuple[News, Cursor]:
        """The entries reported since ``cursor``, and the cursor after them: a log reads
        only what is new, and holds the lock for as long as copying that takes."""
        with self._lock:
            returns = []
            for t, r in reversed(self._returns):
                if t <= cursor.return_step:
                    break
                returns.append((t, r))
            returns.reverse()
            news = News(
                timesteps=self._timesteps, fps=self._fps, queries_made=self._queries_made,
                labels=tuple(self._label_history[cursor.labels:]),
                eval_returns=tuple(self._eval_returns[cursor.evals:]),
                fits=tuple(self._fits[cursor.fits:]), returns=tuple(returns),
            )
            after = Cursor(
                labels=len(self._label_history), evals=len(self._eval_returns),
                fits=len(self._fits),
                return_step=returns[-1][0] if returns else cursor.return_step,
            )
        return news, after

    def segment_correlation(self) -> float | None:
        """Correlation of predicted and true returns over the recent candidate segments
        (:func:`prefrl_nb.reward.stats.correlation`), computed again only when segments were added:
        ``status()`` asks for it at every poll of a progress display."""
        with self._lock:
            added, value = self._correlation
            if added == self._segments_added:
                return value
            added = self._segments_added
            pairs = np.array(self._segment_returns, dtype=float).reshape(-1, 2)
        value = correlation(pairs[:, 0], pairs[:, 1])
        with self._lock:
            self._correlation = (added, value)
        return value

    def series(self) -> Series:
        with self._lock:
            return Series(
                returns=tuple(self._returns), eval_returns=tuple(self._eval_returns),
                labels=tuple(self._label_history), fits=tuple(self._fits),
                segment_returns=np.array(self._segment_returns, dtype=float).reshape(-1, 2),
            )

    @staticmethod
    def fits_from_saved(saved: Iterable[tuple[int, dict[str, object]]]) -> list[
            tuple[int, FitReport]]:
        """The fit reports of :meth:`saved` read back (JSON lists become tuples)."""
        from prefrl_nb.reward.training import FitReport

        out = []
        for n, fields in saved:
            values = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
            out.append((int(n), FitReport(**values)))  # type: ignore[arg-type]
        return out

    def saved(self) -> dict[str, object]:
        """What a checkpoint keeps of the series (the database's ``meta``)."""
        with self._lock:
            return {
                "timesteps": self._timesteps,
                "returns": list(self._returns)[-2000:],
                "eval_returns": list(self._eval_returns),
                "label_history": self._label_history[-5000:],
                "fits": [(n, dataclasses.asdict(r)) for n, r in self._fits[-2000:]],
            }
