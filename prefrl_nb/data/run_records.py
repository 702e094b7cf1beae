"""What a session keeps besides its labels: the run configuration, metadata by key, and
records of the checkpoints it saved (the ``config``, ``meta`` and ``checkpoints`` tables).

Values are stored as JSON text (made by the helpers of :mod:`prefrl_nb.data.schema`); a
checkpoint's files stay where they were saved, and the table records their path. The
statements run in a transaction that :class:`~prefrl_nb.data.store.PreferenceDB` opens.
"""

from __future__ import annotations

import json
import time
from typing import Any, cast

from prefrl_nb.data.connections import Connection


def _put_config(con: Connection, value: str) -> None:
    con.execute(
        "INSERT INTO config (id, value, updated_at) VALUES (1, ?, ?) ON CONFLICT(id) "
        "DO UPDATE SET value = excluded.value, updated_at = excluded.updated_at",
        (value, time.time()),
    )


def _get_config(con: Connection) -> dict[str, Any] | None:
    row = con.execute("SELECT value FROM config WHERE id = 1").fetchone()
    return None if row is None else cast(dict[str, Any], json.loads(row[0]))


def _put_meta(con: Connection, key: str, text: str) -> None:
    con.execute(
        "INSERT INTO meta (key, value) VALUES (?, ?) "
        "ON CONFLICT(key) DO UPDATE SET value = excluded.value", (key, text),
    )


def _get_meta(con: Connection, key: str, default: Any) -> Any:
    row = con.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
    return default if row is None else json.loads(row[0])


def _insert_checkpoint(con: Connection, row: tuple[Any, ...]) -> int:
    """Record a checkpoint, ``(kind, path, timestep, created_at, extra)``; returns its id."""
    return cast(int, con.execute(
        "INSERT INTO checkpoints (kind, path, timestep, created_at, extra) "
        "VALUES (?, ?, ?, ?, ?)", row,
    ).lastrowid)


def _select_checkpoints(con: Connection, kind: str | None) -> list[dict[str, Any]]:
    sql = "SELECT id, kind, path, timestep, created_at, extra FROM checkpoints"
    params: tuple[str, ...] = ()
    if kind is not None:
        sql, params = sql + " WHERE kind = ?", (kind,)
    rows = con.execute(sql + " ORDER BY id", params).fetchall()
    keys = ("id", "kind", "path", "timestep", "created_at", "extra")
    return [dict(zip(keys, (*r[:5], json.loads(r[5])), strict=True)) for r in rows]
