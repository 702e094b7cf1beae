"""A synthetic teacher as a labeller: it takes pairs and answers them, as a person does.

It answers through the workbench's own ``next_query`` and ``answer``, so its labels take
the same path as a person's and are committed before the next pair is taken.
"""

from __future__ import annotations

import threading
import traceback
from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from prefrl_nb.data.segments import Comparison
    from prefrl_nb.session.pairs import ReadyQuery
    from prefrl_nb.teachers.simulated import SimulatedTeacher


class TeacherThread:
    """Answers pairs with ``teacher`` in a background thread until stopped.

    Args:
        teacher: Judges each pair.
        take: ``next_query(timeout)``: the next pair, or None.
        answer: ``answer(query_id, label, labeller=...)``.
        n: Answer only the next ``n`` pairs, then end.
        interval: Seconds between answers (to mimic a person).
        running: Whether the session still runs (when no pair comes, the thread ends
            once it does not).
        on_error: Gets the traceback of an error (the session shows it and stops).
    """

    def __init__(
        self, teacher: SimulatedTeacher, *, take: Callable[[float], ReadyQuery | None],
        answer: Callable[..., Comparison | None], n: int | None, interval: float,
        running: Callable[[], bool], on_error: Callable[[str], None],
    ) -> None:
        self.teacher = teacher
        self._take, self._answer = take, answer
        self._n, self._interval = n, interval
        self._running, self._on_error = running, on_error
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="prefrl-teacher", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            done = 0
            while not self._stop.is_set() and (self._n is None or done < self._n):
                q = self._take(0.2)
                if q is None:
                    if not self._running():
                        break
                    continue
                label = self.teacher.judge(q.left, q.right)
                self._answer(q.id, label, labeller=self.teacher.labeller)
                done += 1
                if self._interval:
                    self._stop.wait(self._interval)
        except BaseException:  # noqa: BLE001 - a teacher's error must reach the person
            self._on_error(traceback.format_exc())

    @property
    def alive(self) -> bool:
        """Whether it still answers (it ends after ``n`` answers, or once no pair comes and
        the session does not run)."""
        return self._thread.is_alive()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout)
