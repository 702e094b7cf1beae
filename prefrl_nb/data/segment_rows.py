"""Segments as rows of the ``segments`` table: written, read back by id, and checked.

A segment is encoded (its blob and the blob's CRC-32) before the store takes the write lock
(:func:`_segment_rows`), so the lock is held for the inserts alone. A row read back is
decoded only after its checksum matches: SQLite checks its pages, not the bytes of a blob.
The statements run in a transaction that :class:`~prefrl_nb.data.store.PreferenceDB` opens.
"""

from __future__ import annotations

import struct
import time
import zlib
from collections.abc import Iterable, Sequence
from typing import Any, cast

from prefrl_nb.data.codec import decode_segment, encode_segment
from prefrl_nb.data.connections import Connection
from prefrl_nb.data.errors import CorruptDatabaseError, NotFoundError
from prefrl_nb.data.schema import _SEGMENT_COLUMNS, _index
from prefrl_nb.data.segments import Segment

_IN_CHUNK = 500  # ids per "IN (...)" query, well under SQLite's bound-parameter limit


def _segment_rows(segs: Sequence[Segment]) -> list[tuple[Any, ...]]:
    now = time.time()
    rows = []
    for seg in segs:
        if not isinstance(seg, Segment):
            raise TypeError(f"add_segments takes Segment objects, got {type(seg).__name__}")
        blob = encode_segment(seg)
        rows.append((
            str(seg.env_id), _index(seg.timestep, "segment timestep"),
            _index(seg.episode, "segment episode"), _index(seg.start, "segment start"),
            len(seg), now, zlib.crc32(blob), blob,
        ))
    return rows


def _insert_segments(con: Connection, rows: Sequence[tuple[Any, ...]]) -> list[int]:
    return [
        cast(int, con.execute(
            "INSERT INTO segments (env_id, timestep, episode, start, length, "
            "created_at, checksum, data) VALUES (?, ?, ?, ?, ?, ?, ?, ?)", row,
        ).lastrowid)
        for row in rows
    ]


def _select_segments(con: Connection, ids: Sequence[int]) -> list[Any]:
    """The rows of the segments with these ids, in no particular order; an id with no
    segment has no row."""
    rows = []
    for k in range(0, len(ids), _IN_CHUNK):
        chunk = ids[k : k + _IN_CHUNK]
        rows += con.execute(
            f"SELECT {_SEGMENT_COLUMNS} FROM segments "
            f"WHERE id IN ({', '.join('?' * len(chunk))})", chunk,
        ).fetchall()
    return rows


def _decode_row(row: Sequence[Any], location: str) -> Segment:
    sid, env_id, timestep, episode, start, checksum, blob = row
    if zlib.crc32(blob) != checksum:
        raise CorruptDatabaseError(
            f"segment {sid} in {location} is damaged (checksum mismatch); "
            "restore the file from a backup or an export"
        )
    try:
        return decode_segment(
            blob, env_id=env_id, timestep=timestep, episode=episode, start=start
        )
    except (ValueError, KeyError, TypeError, struct.error) as e:
        raise CorruptDatabaseError(
            f"segment {sid} in {location} cannot be decoded: {e}"
        ) from e


def _count_segments(con: Connection) -> int:
    return int(con.execute("SELECT count(*) FROM segments").fetchone()[0])


def _require_segments(con: Connection, ids: Iterable[int], location: str) -> None:
    need = sorted(set(ids))
    have = {
        r[0] for r in con.execute(
            f"SELECT id FROM segments WHERE id IN ({', '.join('?' * len(need))})", need
        )
    }
    absent = [i for i in need if i not in have]
    if absent:
        raise NotFoundError(
            f"no segment with id {', '.join(map(str, absent))} in {location}; "
            "store segments with add_segment before referring to them"
        )
