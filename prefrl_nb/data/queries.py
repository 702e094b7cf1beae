"""The ``queries`` table: the pairs asked about, and which of them still wait for an answer.

A query is pending while no comparison answers it. The two engines find those differently
(:data:`_PENDING`); on a server, labellers listening are told when pairs come
(:func:`_notify_new_pairs`), and :mod:`prefrl_nb.data.handout` leases pending queries to
them. The statements run in a transaction that :class:`~prefrl_nb.data.store.PreferenceDB`
opens.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from prefrl_nb.data.connections import Connection, Connections
from prefrl_nb.data.postgres import PgConnections
from prefrl_nb.data.schema import _QUERY_COLUMNS, _query_from_row
from prefrl_nb.data.segments import Query

# A server session keeps whether a query is answered in its row (schema version 2),
# which a partial index finds; a file asks its comparisons' UNIQUE (query_id) index.
_PENDING = {
    "postgresql": "NOT q.answered",
    "sqlite": "NOT EXISTS (SELECT 1 FROM comparisons c WHERE c.query_id = q.id)",
}
"""Per engine, the condition on a query ``q`` that it has no answer yet."""


def _insert_queries(con: Connection, rows: Sequence[tuple[Any, ...]]) -> list[Query]:
    out = []
    for row in rows:
        qid = con.execute(
            "INSERT INTO queries (left_id, right_id, disagreement, timestep, created_at) "
            "VALUES (?, ?, ?, ?, ?)", row,
        ).lastrowid
        out.append(_query_from_row((qid, *row)))
    return out


def _notify_new_pairs(
    con: Connection, connections: Connections | PgConnections, queries: Sequence[Query],
) -> None:
    """On a server, tell the labellers listening that pairs came (delivered when the
    transaction commits): they lease them at once instead of at their next look."""
    if queries and isinstance(connections, PgConnections):
        con.execute("SELECT pg_notify(?, 'pairs')", (connections.channel,))


def _select_query(con: Connection, qid: int) -> Query | None:
    """The query with this id, or None."""
    row = con.execute(
        f"SELECT {_QUERY_COLUMNS} FROM queries WHERE id = ?", (qid,)
    ).fetchone()
    return None if row is None else _query_from_row(row)


def _pending_queries(con: Connection, engine: str) -> list[Query]:
    rows = con.execute(
        f"SELECT {_QUERY_COLUMNS} FROM queries q WHERE {_PENDING[engine]} ORDER BY id"
    ).fetchall()
    return [_query_from_row(r) for r in rows]


def _count_queries(con: Connection, engine: str, *, pending_only: bool) -> int:
    sql = "SELECT count(*) FROM queries q"
    if pending_only:
        sql += f" WHERE {_PENDING[engine]}"
    return int(con.execute(sql).fetchone()[0])
