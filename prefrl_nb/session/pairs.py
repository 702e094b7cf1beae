"""Pairs between being asked and being answered: ready, shown, given back, answered.

One :class:`PairQueue` per session, behind one lock. The asking process puts rendered
pairs in; labellers (the panel, a synthetic teacher) take them, answer or give them back.
A pair given back unanswered (a closed panel) is shown again before newer ones; a pair
that was asked but never shown before a stop is rendered again on the next start.
"""

from __future__ import annotations

import dataclasses
import threading
from collections import OrderedDict, deque
from dataclasses import dataclass

from prefrl_nb.data.segments import Segment

_RECENT_ANSWERS = 20
"""Answered pairs kept so that an undo can show the pair again at once."""


@dataclass(frozen=True)
class ReadyQuery:
    """A pair ready to show: its segments and, when the env renders, its two clips."""

    id: int
    left: Segment
    right: Segment
    left_clip: bytes | None
    """H.264 MP4 of the left segment; same length and size as ``right_clip``."""
    right_clip: bytes | None
    fps: float
    """Playback rate of the clips."""
    disagreement: float | None
    """Ensemble disagreement (variance of P̂ across members): why the pair was asked."""
    clips_unavailable: str | None
    """Why no clips can be shown, or ``None`` when they exist."""
    true_preference: str | None
    """What the env's true reward says (``left``/``right``/``equal``), if it exists."""

    @property
    def viewable(self) -> bool:
        """Ready for eyes: its clips are rendered, or it is known that none can be."""
        return self.left_clip is not None or self.clips_unavailable is not None


class PairQueue:
    """Ready pairs in the order they were asked, and the ones labellers hold."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._ready: deque[ReadyQuery] = deque()
        self._returned: deque[ReadyQuery] = deque()  # given back unanswered: shown first
        self._rerender: deque[int] = deque()  # asked but not shown: render again first
        self._outstanding: dict[int, ReadyQuery] = {}
        self._answered: OrderedDict[int, ReadyQuery] = OrderedDict()  # comparison id -> pair

    def put(self, query: ReadyQuery) -> None:
        """A freshly rendered pair, shown after those already waiting."""
        with self._cond:
            self._ready.append(query)
            self._cond.notify_all()

    def take(self, timeout: float | None = 0.0, *, viewable: bool = False) -> ReadyQuery | None:
        """The next pair to judge, waiting up to ``timeout`` s (None: forever).

        With ``viewable``, only a pair whose clips are rendered (or cannot be): the next
        pair waits for its clips rather than being skipped, so pairs keep their order.
        """

        def head() -> ReadyQuery | None:
            source = self._returned or self._ready
            if not source or (viewable and not source[0].viewable):
                return None
            return source[0]

        with self._cond:
            if timeout != 0:
                self._cond.wait_for(lambda: head() is not None, timeout)
            query = head()
            if query is None:
                return None
            (self._returned if self._returned and self._returned[0] is query
             else self._ready).popleft()
            self._outstanding[query.id] = query
            self._cond.notify_all()  # one fewer ready: whoever keeps the queue full
            return query

    def poke(self) -> None:
        """Wake whoever waits in :meth:`wait_for_change` (news from elsewhere)."""
        with self._cond:
            self._cond.notify_all()

    def wait_for_change(self, timeout: float) -> None:
        """Block until a pair is put, taken, given back or rendered, or ``timeout`` s."""
        with self._cond:
            self._cond.wait(timeout)

    def unrendered(self, limit: int | None) -> list[ReadyQuery]:
        """Those of the next ``limit`` waiting pairs (None: all) that have no clips yet."""
        with self._cond:
            waiting = list(self._returned) + list(self._ready)
            head = waiting if limit is None else waiting[:limit]
            return [q for q in head if not q.viewable]

    def set_clips(
        self, query_id: int, left: bytes | None, right: bytes | None, unavailable: str | None,
    ) -> None:
        """The clips of a waiting pair were rendered (or turned out impossible)."""
        with self._cond:
            for source in (self._returned, self._ready):
                for i, q in enumerate(source):
                    if q.id == query_id:
                        source[i] = dataclasses.replace(
                            q, left_clip=left, right_clip=right, clips_unavailable=unavailable)
                        self._cond.notify_all()
                        return

    def give_back(self, query_id: int) -> bool:
        """A pair taken but not answered goes back to the front. False if not held."""
        with self._cond:
            query = self._outstanding.pop(query_id, None)
            if query is None:
                return False
            self._returned.append(query)
            self._cond.notify_all()
            return True

    def answered(self, query_id: int, comparison_id: int) -> ReadyQuery | None:
        """The pair ``query_id`` was answered; returns it if a labeller held it."""
        with self._cond:
            query = self._outstanding.pop(query_id, None)
            if query is not None:
                self._answered[comparison_id] = query
                while len(self._answered) > _RECENT_ANSWERS:
                    self._answered.popitem(last=False)
            return query

    def undone(self, comparison_id: int) -> ReadyQuery | None:
        """An answer was taken back: its pair, held again, if it is still recent."""
        with self._cond:
            query = self._answered.pop(comparison_id, None)
            if query is not None:
                self._outstanding[query.id] = query
            return query

    def render_again(self, query_id: int) -> None:
        """A pair asked earlier (before a stop, or undone long ago) needs its clips again."""
        with self._cond:
            self._rerender.append(query_id)

    def next_to_render_again(self) -> int | None:
        with self._cond:
            return self._rerender.popleft() if self._rerender else None

    def waiting_ids(self) -> set[int]:
        """Pairs waiting to be taken, or to be rendered again."""
        with self._cond:
            return ({q.id for q in self._ready} | {q.id for q in self._returned}
                    | set(self._rerender))

    def held_ids(self) -> set[int]:
        """Pairs a labeller took and has not answered or given back."""
        with self._cond:
            return set(self._outstanding)

    def discard(self, query_ids: set[int]) -> None:
        """Forget waiting pairs that are no longer to be shown here (on a shared session:
        answered or held by a labeller elsewhere) and pairs taken here but not kept."""
        if not query_ids:
            return
        with self._cond:
            self._ready = deque(q for q in self._ready if q.id not in query_ids)
            self._returned = deque(q for q in self._returned if q.id not in query_ids)
            self._rerender = deque(i for i in self._rerender if i not in query_ids)
            for qid in query_ids:
                self._outstanding.pop(qid, None)
            self._cond.notify_all()

    def depth(self) -> int:
        """Pairs ready to be shown."""
        with self._cond:
            return len(self._ready) + len(self._returned)

    def restart(self, pending: list[int]) -> None:
        """A new start: every unanswered query in ``pending`` is rendered again, except the
        ones a labeller holds or gave back (their clips are still good)."""
        with self._cond:
            kept = set(self._outstanding) | {q.id for q in self._returned}
            self._ready.clear()
            self._rerender = deque(qid for qid in pending if qid not in kept)
