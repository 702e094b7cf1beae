"""What a session's server said, told to its user: a refused login, a missing database or
role, a server that cannot be reached (each with what to check in the URL), and what an
outage's message adds about going on.
"""

from __future__ import annotations

_AFTER_OUTAGE = ("A labeller's kernel and a running session's runner reconnect by themselves "
                 "once the server is back (a runner waits Config.server_away_seconds, then "
                 "stops: go on with Workbench.open(url).start())")
"""What an outage message adds: who goes on by themselves, and what to do otherwise."""


def _describe(e: Exception, shown: str) -> str:
    msg = " ".join(str(e).split())
    if "password authentication failed" in msg:
        return (f"PostgreSQL refused the password for {shown} ({msg}); check the user and "
                "password in the URL (a labeller's URL comes from 'prefrl-nb labellers add')")
    if "does not exist" in msg and "database" in msg:
        return (f"{shown}: {msg}; create the database first (createdb NAME) or fix the "
                "database name in the URL")
    if "role" in msg and "does not exist" in msg:
        return f"{shown}: {msg}; check the user name in the URL"
    import psycopg

    if not isinstance(e, psycopg.OperationalError):
        return f"{shown}: the server says: {msg}"
    return (f"cannot reach the PostgreSQL server of {shown} ({msg}); check the host and port "
            "in the URL and that the server is running")
