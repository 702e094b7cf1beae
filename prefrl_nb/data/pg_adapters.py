"""The store's statements on a PostgreSQL connection: they are written for SQLite (``?``
placeholders, ``lastrowid``), and run here unchanged.

:class:`PgConnection` turns their ``?`` placeholders into psycopg's and gives an ``INSERT``
into a table with ids its new id, as ``sqlite3``'s ``lastrowid`` does; :class:`PgCursor`
reads what a statement returned as from an ``sqlite3`` cursor.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import psycopg

_WITH_ID = ("segments", "queries", "comparisons", "checkpoints")
_INSERT_INTO = re.compile(r"\s*INSERT INTO (\w+)", re.IGNORECASE)


class PgCursor:
    """What a statement returned, read as from an ``sqlite3`` cursor."""

    def __init__(self, cursor: psycopg.Cursor[Any], lastrowid: int | None) -> None:
        self._cursor = cursor
        self.lastrowid = lastrowid

    def fetchone(self) -> Any:
        return self._cursor.fetchone()

    def fetchall(self) -> list[Any]:
        return self._cursor.fetchall()

    def __iter__(self) -> Iterator[Any]:
        return iter(self._cursor.fetchall())


class PgConnection:
    """A psycopg connection that runs the store's SQLite-style statements."""

    def __init__(self, con: psycopg.Connection[Any]) -> None:
        self.raw = con

    def execute(self, sql: str, parameters: Sequence[Any] = ()) -> PgCursor:
        # The store's statements hold no '%' and no '?' inside literals.
        sql = sql.replace("?", "%s")
        match = _INSERT_INTO.match(sql)
        returning = match is not None and match.group(1).lower() in _WITH_ID
        if returning:
            sql += " RETURNING id"
        cur = self.raw.execute(sql, tuple(parameters))
        lastrowid = None
        if returning:
            row = cur.fetchone()
            lastrowid = None if row is None else int(row[0])
        return PgCursor(cur, lastrowid)
