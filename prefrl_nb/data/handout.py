"""Handing pairs out to several labellers of one session on a PostgreSQL server.

Every labeller (the runner's own panel or teacher, and each kernel that joined) takes a
pair by *leasing* it: a row in ``leases`` says who holds which pending query until when.
A pair is leased to one labeller at a time, for ``Config.lease_seconds`` from when it was
handed out; not answered by then (a closed laptop, a killed kernel, a panel left open and
idle), it goes back to the pool by itself. Leases are not renewed: a labeller who left
would otherwise hold pairs that the label schedule waits for. Answering deletes the lease
in the answer's own transaction; the answer itself stays guarded by ``UNIQUE (query_id)``
and the row lock of :meth:`PreferenceDB.answer <prefrl_nb.data.store.PreferenceDB.answer>`,
so a pair handed out again after its lease ran out is still answered once: the first
answer counts, and the other labeller is told it was answered already.

A *second opinion* (``Config.overlap``) is a second query on the same two segments. The
pool never hands a labeller a pair it has answered or holds already, so the two copies go
to two labellers, and their answers measure agreement.

Choosing the next pair is one statement, ``SELECT … FOR UPDATE SKIP LOCKED``: labellers
asking at the same moment each lock a different query and never wait for each other. Once
the row is locked, a second statement checks that the pair is free still: the first one
judged by a snapshot taken before the lock, and an answer or a lease committed in between
(each written under the same row lock) would have been missed.
Times are the server's clock, so labellers on machines whose clocks differ agree on
when a lease ends.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

from prefrl_nb.data.schema import _QUERY_COLUMNS, _index, _query_from_row
from prefrl_nb.data.segments import Query, check_labeller

if TYPE_CHECKING:
    from prefrl_nb.data.postgres import PgConnections
    from prefrl_nb.data.store import PreferenceDB

_NOW = "extract(epoch FROM clock_timestamp())"

# A query ``q`` that may be handed to labeller %(me)s: unanswered, not leased to anyone
# now, and not a pair this labeller has answered or holds (a second opinion's first copy).
# ``answered`` is kept by a trigger in each answer's and undo's transaction (schema version
# 2, :mod:`prefrl_nb.data.pg_schema`): the oldest free query is read from the partial index
# of the unanswered ones, so a lease costs the same however many answers the session has.
_FREE = f"""
    NOT q.answered
    AND NOT EXISTS (SELECT 1 FROM leases l WHERE l.query_id = q.id AND l.expires_at > {_NOW})
    AND NOT EXISTS (SELECT 1 FROM comparisons c WHERE c.labeller = %(me)s
                    AND c.left_id = q.left_id AND c.right_id = q.right_id)
    AND NOT EXISTS (SELECT 1 FROM leases l JOIN queries o ON o.id = l.query_id
                    WHERE o.left_id = q.left_id AND o.right_id = q.right_id
                    AND l.labeller = %(me)s AND l.expires_at > {_NOW})
"""

_LEASE = f"""
    INSERT INTO leases (query_id, labeller, expires_at) VALUES (%(id)s, %(me)s, {_NOW} + %(s)s)
    ON CONFLICT (query_id) DO UPDATE SET labeller = excluded.labeller,
        expires_at = excluded.expires_at
    WHERE leases.expires_at <= {_NOW} OR leases.labeller = excluded.labeller
    RETURNING query_id
"""
# The WHERE is checked against the newest committed lease: a labeller whose snapshot was
# taken just before another's lease committed finds the row taken here, not twice.
_TRIES = 5


def _server(db: PreferenceDB) -> PgConnections:
    from prefrl_nb.data.postgres import PgConnections

    connections = db._connections
    if not isinstance(connections, PgConnections):
        raise ValueError(
            f"{db.location} is an SQLite file: pairs are handed out to several labellers "
            "only on a session on a PostgreSQL server (see docs/many_labellers.md)"
        )
    return connections


def _seconds(seconds: float) -> float:
    s = float(seconds)
    if not s > 0:
        raise ValueError(f"a lease must last more than 0 seconds, got {seconds!r}")
    return s


def lease_next(
    db: PreferenceDB, labeller: str, seconds: float, *, skip: Sequence[int] = (),
) -> Query | None:
    """Lease the oldest pair ``labeller`` may take, for ``seconds``; None if none is free.

    Args:
        skip: Query ids not to take (e.g. those the caller holds already).
    """
    check_labeller(labeller)
    skipped = [_index(i, "query id") for i in skip]
    params: dict[str, object] = {"me": labeller, "s": _seconds(seconds)}
    for _ in range(_TRIES):
        params["skip"] = skipped
        with _server(db).raw() as con, con.transaction():
            row = con.execute(
                f"SELECT {_QUERY_COLUMNS} FROM queries q WHERE {_FREE} "
                "AND NOT (q.id = ANY(%(skip)s)) ORDER BY q.id LIMIT 1 FOR UPDATE SKIP LOCKED",
                params,
            ).fetchone()
            if row is None:
                return None
            if _still_free(con, {**params, "id": row[0]}) and con.execute(
                    _LEASE, {**params, "id": row[0]}).fetchone() is not None:
                return _query_from_row(row)
        skipped = [*skipped, int(row[0])]  # taken a moment ago: try the next
    return None


def claim(db: PreferenceDB, labeller: str, query_id: int, seconds: float) -> bool:
    """Lease this one pair to ``labeller`` if it may have it now (see :func:`lease_next`);
    True if it does. A pair this labeller holds already is renewed."""
    check_labeller(labeller)
    qid = _index(query_id, "query id")
    params = {"me": labeller, "s": _seconds(seconds), "id": qid}
    with _server(db).raw() as con, con.transaction():
        # The row lock is waited for, not skipped: a labeller leasing this very pair at this
        # moment (this labeller's own prefetch among them) holds it for a few milliseconds,
        # and the lease it commits decides. Skipping it would refuse a pair that is free, or
        # already this labeller's.
        if con.execute("SELECT q.id FROM queries q WHERE q.id = %(id)s FOR UPDATE",
                       params).fetchone() is None:
            return False
        mine = con.execute(
            f"UPDATE leases SET expires_at = {_NOW} + %(s)s WHERE query_id = %(id)s "
            f"AND labeller = %(me)s AND expires_at > {_NOW} RETURNING query_id", params,
        ).fetchone()
        if mine is not None:
            return True
        return _still_free(con, params) and con.execute(_LEASE, params).fetchone() is not None


def _still_free(con: Any, params: dict[str, object]) -> bool:
    """Whether the query whose row this transaction has just locked is free still.

    The statement that locked it judged it by a snapshot taken before the lock: an answer
    or a lease committed in between (each holds the same row lock while it is written)
    was not seen. A new statement sees every one committed, and none can commit now."""
    return con.execute(f"SELECT 1 FROM queries q WHERE q.id = %(id)s AND {_FREE}",
                       params).fetchone() is not None


def taken_elsewhere(db: PreferenceDB, labeller: str, query_ids: Iterable[int]) -> set[int]:
    """Those of ``query_ids`` (pairs ``labeller`` was handed) that are no longer theirs to
    answer: answered, or leased now to someone else (after their lease ran out)."""
    ids = [_index(i, "query id") for i in query_ids]
    if not ids:
        return set()
    with _server(db).raw() as con:
        rows = con.execute(
            "SELECT q.id FROM queries q WHERE q.id = ANY(%s) AND (q.answered OR EXISTS "
            "(SELECT 1 FROM leases l WHERE "
            f"l.query_id = q.id AND l.labeller <> %s AND l.expires_at > {_NOW}))",
            (ids, labeller),
        ).fetchall()
    return {int(r[0]) for r in rows}


def release(db: PreferenceDB, labeller: str | None, query_ids: Iterable[int]) -> None:
    """Give pairs back to the pool unanswered (a closed panel); ``labeller`` None:
    whoever holds them."""
    ids = [_index(i, "query id") for i in query_ids]
    if ids:
        with _server(db).raw() as con:
            con.execute("DELETE FROM leases WHERE (labeller = %s OR %s::text IS NULL) "
                        "AND query_id = ANY(%s)", (labeller, labeller, ids))


def free_ids(db: PreferenceDB) -> set[int]:
    """Pending queries that nobody holds now (any labeller may take some of them)."""
    with _server(db).raw() as con:
        rows = con.execute(
            "SELECT q.id FROM queries q WHERE NOT q.answered AND NOT EXISTS (SELECT 1 FROM "
            f"leases l WHERE l.query_id = q.id AND l.expires_at > {_NOW})"
        ).fetchall()
    return {int(r[0]) for r in rows}


def leases(db: PreferenceDB) -> dict[int, tuple[str, float]]:
    """Every lease in force: query id → (labeller, seconds left)."""
    with _server(db).raw() as con:
        rows = con.execute(
            f"SELECT query_id, labeller, expires_at - {_NOW} FROM leases "
            f"WHERE expires_at > {_NOW} ORDER BY query_id"
        ).fetchall()
    return {int(q): (str(who), float(left)) for q, who, left in rows}
