"""The cache of decoded segments that a database keeps in memory, bounded by bytes."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Container, Iterable

from prefrl_nb.data.codec import _ARRAY_FIELDS
from prefrl_nb.data.segments import Segment


def _segment_nbytes(seg: Segment) -> int:
    """Approximate memory a decoded segment holds, for the cache's budget."""
    total = sum(v.nbytes for v in seg.infos.values())
    for name in _ARRAY_FIELDS:
        value = getattr(seg, name)
        if value is not None:
            total += value.nbytes
    return total + 1024  # Python objects around the arrays


class SegmentCache:
    """Thread-safe LRU of decoded segments, bounded by their bytes.

    Segments never change once stored, so entries never go stale. Bounded by bytes rather
    than count because a segment of image observations is a thousand times a MuJoCo one.
    A plain LRU gets no hits at all when every reward fit reads more segments than fit, in
    the same order each time; so a read never evicts segments it used itself, and once the
    cache holds only those it stops adding. Then each fit finds as many as fit.
    """

    def __init__(self, max_bytes: int) -> None:
        self.max_bytes = max_bytes
        self._items: OrderedDict[int, tuple[Segment, int]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._items)

    @property
    def nbytes(self) -> int:
        return self._bytes

    def get_many(self, ids: Iterable[int]) -> dict[int, Segment]:
        """The cached ones among ``ids``, marked as recently used."""
        out: dict[int, Segment] = {}
        with self._lock:
            for i in ids:
                item = self._items.get(i)
                if item is not None:
                    self._items.move_to_end(i)
                    out[i] = item[0]
        return out

    def put_many(self, items: Iterable[tuple[int, Segment]], protect: Container[int] = ()) -> None:
        """Add segments, evicting the least recently used ones except those in ``protect``."""
        with self._lock:
            for segment_id, seg in items:
                size = _segment_nbytes(seg)
                if segment_id in self._items or size > self.max_bytes:
                    continue
                while self._bytes + size > self.max_bytes:
                    oldest = next(iter(self._items))
                    if oldest in protect:
                        return  # recently used ones sit at the end: all are protected
                    self._bytes -= self._items.pop(oldest)[1]
                self._items[segment_id] = (seg, size)
                self._bytes += size
