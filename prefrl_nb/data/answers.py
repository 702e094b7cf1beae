"""Answers as rows of the ``comparisons`` table: recorded, undone, counted, and read as
the training data of a reward fit.

A query is answered once. Its row is read first, under a row lock on a server
(:data:`_FOR_UPDATE`), then the check that no comparison answers it yet; a second answer
raises :class:`~prefrl_nb.data.errors.AlreadyAnsweredError`, and ``UNIQUE (query_id)``
backs the check. The statements run in a transaction that
:class:`~prefrl_nb.data.store.PreferenceDB` opens; rows become values by the helpers of
:mod:`prefrl_nb.data.schema`.
"""

from __future__ import annotations

from typing import cast

import numpy as np

from prefrl_nb.data.connections import Connection
from prefrl_nb.data.errors import AlreadyAnsweredError, NotFoundError, PermissionDeniedError
from prefrl_nb.data.schema import (
    _CANT_TELL,
    _COMPARISON_COLUMNS,
    _MU_SQL,
    _QUERY_COLUMNS,
    _comparison_from_row,
    _insert_comparison,
    _query_from_row,
)
from prefrl_nb.data.segments import Comparison, Label

# Row locks are the server's way to keep two answers to one query apart; SQLite's
# single writer already does (and has no FOR UPDATE).
_FOR_UPDATE = {"postgresql": " FOR UPDATE", "sqlite": ""}
"""Per engine, what reading a query to answer it adds to its ``SELECT``."""


def _answer_query(
    con: Connection, qid: int, label: str, labeller: str, rt: float | None, now: float, *,
    engine: str, location: str,
) -> Comparison:
    """Record the answer to query ``qid`` (its arguments checked already)."""
    row = con.execute(
        f"SELECT {_QUERY_COLUMNS} FROM queries WHERE id = ?{_FOR_UPDATE[engine]}", (qid,)
    ).fetchone()
    if row is None:
        raise NotFoundError(f"no query with id {qid} in {location}")
    query = _query_from_row(row)
    prior = con.execute(
        "SELECT id, label, labeller FROM comparisons WHERE query_id = ?", (qid,)
    ).fetchone()
    if prior is not None:
        raise AlreadyAnsweredError(
            f"query {qid} already has an answer ({prior[1]!r} by {prior[2]}, "
            f"comparison {prior[0]}); undo that comparison first to change it"
        )
    comp = Comparison(
        left_id=query.left_id, right_id=query.right_id, label=cast(Label, label),
        labeller=labeller, created_at=now, response_time=rt,
        disagreement=query.disagreement, timestep=query.timestep, query_id=qid,
    )
    if engine == "postgresql":  # the pair's lease ends with its answer
        con.execute("DELETE FROM leases WHERE query_id = ?", (qid,))
    return _insert_comparison(con, comp)


def _select_comparison(con: Connection, cid: int) -> Comparison | None:
    """The comparison with this id, or None."""
    row = con.execute(
        f"SELECT {_COMPARISON_COLUMNS} FROM comparisons WHERE id = ?", (cid,)
    ).fetchone()
    return None if row is None else _comparison_from_row(row)


def _delete_comparison(con: Connection, cid: int, *, engine: str, location: str) -> int | None:
    """Delete exactly comparison ``cid``; returns the id of the query it answered, if any."""
    row = con.execute(
        "SELECT query_id FROM comparisons WHERE id = ?", (cid,)
    ).fetchone()
    if row is None:
        raise NotFoundError(f"no comparison with id {cid} in {location} to undo")
    if engine == "sqlite":
        con.execute("DELETE FROM comparisons WHERE id = ?", (cid,))
    elif con.execute("DELETE FROM comparisons WHERE id = ? RETURNING id",
                     (cid,)).fetchone() is None:
        # Row-level security hides the row from a labeller's DELETE: not theirs.
        raise PermissionDeniedError(
            f"comparison {cid} in {location} is another labeller's answer: a "
            "labeller may undo only their own answers")
    return cast("int | None", row[0])


def _select_comparisons(con: Connection, *, include_cant_tell: bool) -> list[Comparison]:
    sql = f"SELECT {_COMPARISON_COLUMNS} FROM comparisons"
    params: list[str] = []
    if not include_cant_tell:
        sql += f" WHERE label NOT IN ({', '.join('?' * len(_CANT_TELL))})"
        params = _CANT_TELL
    rows = con.execute(sql + " ORDER BY id", params).fetchall()
    return [_comparison_from_row(r) for r in rows]


def _count_comparisons(con: Connection, *, trainable_only: bool, labeller: str | None) -> int:
    where: list[str] = []
    params: list[str] = []
    if trainable_only:
        where.append(f"label NOT IN ({', '.join('?' * len(_CANT_TELL))})")
        params += _CANT_TELL
    if labeller is not None:
        where.append("labeller = ?")
        params.append(labeller)
    sql = "SELECT count(*) FROM comparisons" + (" WHERE " + " AND ".join(where)
                                                 if where else "")
    return int(con.execute(sql, params).fetchone()[0])


def _training_labellers(con: Connection) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Left ids, right ids, μ (all ``(P,)``) and the labellers of the trainable comparisons,
    by comparison id."""
    rows = con.execute(
        f"SELECT left_id, right_id, {_MU_SQL}, labeller FROM comparisons "
        f"WHERE label NOT IN ({', '.join('?' * len(_CANT_TELL))}) ORDER BY id",
        _CANT_TELL,
    ).fetchall()
    table = np.array([r[:3] for r in rows], dtype=np.float64).reshape(-1, 3)  # ids < 2**53
    return (table[:, 0].astype(np.int64), table[:, 1].astype(np.int64), table[:, 2].copy(),
            [str(r[3]) for r in rows])
