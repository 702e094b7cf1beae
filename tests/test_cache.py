"""The cache of decoded segments: shared read-only objects, bounded by bytes, and hits even
when every read is larger than it."""

from __future__ import annotations

from pathlib import Path

import pytest

from prefrl_nb.data.errors import NotFoundError
from prefrl_nb.data.store import PreferenceDB
from tests.segments_for_tests import assert_same_segment, tiny_segment


def test_segments_are_cached_read_only_and_bounded(tmp_path: Path) -> None:
    with PreferenceDB(tmp_path / "s.db") as db:
        a, b = db.add_segments([tiny_segment(1.0), tiny_segment(2.0)])
    # A tiny segment costs 72 bytes of arrays plus 1 KiB of overhead: room for one.
    with PreferenceDB(tmp_path / "s.db", cache_bytes=1500) as db:
        first = db.get_segment(a)
        assert db.get_segment(a) is first  # decoded once
        with pytest.raises(ValueError):
            first.obs[0, 0] = 5.0  # immutable: shared by every reader of the cache
        db.get_segment(b)  # evicts a: the budget holds one segment
        assert db.get_segment(a) is not first
        assert_same_segment(db.get_segment(a), first)
        assert [s.obs[0, 0] for s in db.get_segments([b, a, b])] == [2.0, 1.0, 2.0]
        with pytest.raises(NotFoundError, match="no segment with id 99"):
            db.get_segment(99)


def test_cache_keeps_hits_when_every_read_is_larger_than_it(tmp_path: Path) -> None:
    with PreferenceDB(tmp_path / "s.db") as db:
        ids = db.add_segments([tiny_segment(float(i)) for i in range(6)])
    with PreferenceDB(tmp_path / "s.db", cache_bytes=3 * 1096) as db:  # room for three
        first = db.get_segments(ids)
        for _ in range(3):  # a plain LRU would find none of them again
            again = db.get_segments(ids)
            assert sum(x is y for x, y in zip(first, again, strict=True)) == 3
