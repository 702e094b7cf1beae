"""How long handing out one pair takes on a PostgreSQL session, as answers pile up.

Run from the repository root::

    .venv/bin/python -m bench.bench_lease [--answered 1000 5000 15000] [--leases 50]

For each count, a fresh session on a throwaway local server (``prefrl_nb.data.local_server``)
is filled with that many answered queries, by 20 labellers, and 200 more that are pending
(rows written straight into the session's tables: the statement under test reads only
ids, pairs, answers and leases; from schema version 2 on, the session's trigger marks each
query answered as its comparison is written, as it does for an answer). Then
``prefrl_nb.data.handout.lease_next`` is timed for ``--leases`` calls, each by one of the
labellers in turn, and the plan of its ``SELECT`` is read with ``EXPLAIN (ANALYZE,
BUFFERS)``, right after the fill (how many queries it reads, and how many pages) and again
after the timed leases (``plan_pages_then``: an answer leaves its query's old row version
behind, for the first scan that passes it, or VACUUM, to clear).

A lease should not cost more as a session grows: the figures show whether it does. Rows
go to ``docs/results/lease.jsonl``; the figures are printed last as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import time
import traceback
from typing import Any

from bench.results import record

PENDING = 200
LABELLERS = 20


def fill(con: Any, answered: int) -> None:
    """``answered`` answered queries and :data:`PENDING` pending ones, each on its own
    pair of segments."""
    n = answered + PENDING
    con.execute("INSERT INTO segments (env_id, timestep, episode, start, length, created_at, "
                "checksum, data) SELECT 'bench', g, 0, 0, 1, 0, 0, '\\x00' "
                "FROM generate_series(1, %s) g", (2 * n,))
    con.execute("INSERT INTO queries (left_id, right_id, disagreement, timestep, created_at) "
                "SELECT 2 * g - 1, 2 * g, 0, g, 0 FROM generate_series(1, %s) g", (n,))
    con.execute("INSERT INTO comparisons (query_id, left_id, right_id, label, labeller, "
                "created_at, timestep) SELECT g, 2 * g - 1, 2 * g, 'left', "
                "'human:l' || (g %% %s), 0, g FROM generate_series(1, %s) g",
                (LABELLERS, answered))
    con.execute("ANALYZE")


def walked(con: Any, labeller: str) -> tuple[int | None, float | None, int | None]:
    """Rows the lease's ``SELECT`` reads from ``queries``, its execution time (ms), and the
    pages (buffers) it touched."""
    from prefrl_nb.data import handout

    plan = [r[0] for r in con.execute(
        f"EXPLAIN (ANALYZE, BUFFERS) SELECT {handout._QUERY_COLUMNS} FROM queries q WHERE "
        f"{handout._FREE} AND NOT (q.id = ANY(%(skip)s)) ORDER BY q.id LIMIT 1 "
        "FOR UPDATE SKIP LOCKED", {"me": labeller, "skip": []}).fetchall()]
    rows = [int(m.group(1)) for line in plan if " on queries q" in line
            and (m := re.search(r"actual time=\S+ rows=(\d+)", line))]
    ms = next((float(m.group(1)) for line in plan
               if (m := re.search(r"Execution Time: ([\d.]+) ms", line))), None)
    pages = next((sum(int(n) for n in re.findall(r"(?:hit|read)=(\d+)", line))
                  for line in plan if line.strip().startswith("Buffers:")), None)
    return (rows[0] if rows else None), ms, pages


def measure(server: Any, answered: int, leases: int) -> dict[str, Any]:
    import psycopg

    from prefrl_nb.data import handout
    from prefrl_nb.data.store import PreferenceDB

    name = f"lease{answered}"
    db = PreferenceDB(server.url(name))
    try:
        with psycopg.connect(server.url(name).split("?")[0], autocommit=True) as con:
            con.execute(f"SET search_path TO prefrl_{name}")
            fill(con, answered)
            rows_walked, plan_ms, plan_pages = walked(con, "human:l3")
        times = []
        for i in range(leases):
            start = time.perf_counter()
            got = handout.lease_next(db, f"human:l{i % LABELLERS}", 60.0)
            times.append(1000 * (time.perf_counter() - start))
            if got is None:
                raise RuntimeError(f"no pair was free after {i} leases of {PENDING} pending")
        with psycopg.connect(server.url(name).split("?")[0], autocommit=True) as con:
            con.execute(f"SET search_path TO prefrl_{name}")
            pages_then = walked(con, "human:l3")[2]
    finally:
        db.close()
    times.sort()
    return {"answered": answered, "leases": leases,
            "lease_ms_p50": round(times[len(times) // 2], 2),
            "lease_ms_p95": round(times[int(0.95 * (len(times) - 1))], 2),
            "lease_ms_mean": round(statistics.fmean(times), 2),
            "queries_walked": rows_walked, "plan_ms": plan_ms, "plan_pages": plan_pages,
            "plan_pages_then": pages_then}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--answered", type=int, nargs="+", default=[1000, 5000, 15000])
    parser.add_argument("--leases", type=int, default=50)
    args = parser.parse_args()
    if args.leases > PENDING:
        raise SystemExit(f"--leases must be at most {PENDING} (the pending pairs)")
    from prefrl_nb.data.local_server import PostgresNotInstalledError, start_local_server

    try:
        server = start_local_server()
    except PostgresNotInstalledError as err:
        raise SystemExit(str(err)) from None
    out = []
    try:
        for answered in args.answered:
            try:
                row = measure(server, answered, args.leases)
            except Exception as err:  # noqa: BLE001 - a crash is a row too
                row = {"answered": answered, "leases": args.leases,
                       "error": f"{type(err).__name__}: {err}",
                       "traceback": traceback.format_exc(limit=5)}
            row["bench"] = "lease"
            record("lease", row)
            out.append({k: v for k, v in row.items() if k != "traceback"})
            print(json.dumps(out[-1]), flush=True)
    finally:
        server.close()
    print(json.dumps({"bench": "lease", "rows": out}))


if __name__ == "__main__":
    main()
