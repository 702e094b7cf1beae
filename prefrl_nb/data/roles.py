"""Who may do what on a shared session: a PostgreSQL role per labeller.

The runner's user owns the session's tables. A labeller connects with a role of their own
that may read the session (config, segments, queries, answers, leases, progress) and
write only what labelling needs, and only under their own name: answers (and undoing
them) and leases on pairs. GRANTs leave everything else read-only or unreadable, and
row-level security (the policies made with the session's tables,
:mod:`prefrl_nb.data.pg_schema`) binds each row a labeller writes to the labeller name
their role was given. The config, models, checkpoints and other labellers' answers are
out of their reach; the server refuses, and the store says so
(:class:`~prefrl_nb.data.errors.PermissionDeniedError`).

``prefrl-nb labellers add URL NAME`` makes such a role and prints the URL to hand out.
"""

from __future__ import annotations

import re
import secrets
from urllib.parse import quote, urlsplit, urlunsplit

from prefrl_nb.data.errors import DatabaseError
from prefrl_nb.data.postgres import PgConnections

_NAME = re.compile(r"[a-z][a-z0-9_]{0,19}")

# What a labeller's role may do in the session's schema (beyond reading pg_catalog).
_GRANTS = (
    "GRANT USAGE ON SCHEMA {schema} TO {role}",
    "GRANT SELECT ON ALL TABLES IN SCHEMA {schema} TO {role}",
    "GRANT INSERT, DELETE ON {schema}.comparisons TO {role}",
    "GRANT INSERT, UPDATE, DELETE ON {schema}.leases TO {role}",
    # Row locks (SELECT … FOR UPDATE) need an UPDATE right; a policy forbids any change.
    "GRANT UPDATE (created_at) ON {schema}.queries TO {role}",
)


def role_name(session: str, name: str) -> str:
    """The role of labeller ``name`` on ``session`` (roles are the server's, not the
    database's: the session's name keeps two sessions' labellers apart)."""
    return f"prefrl_{session}_{name}"


def add_labeller(db: object, name: str, password: str | None = None) -> tuple[str, str]:
    """Create the role of labeller ``name`` (labeller id ``human:<name>``) on ``db``'s
    session, or give an existing one a new password.

    Args:
        db: A :class:`~prefrl_nb.data.store.PreferenceDB` of a session on a server,
            opened by a user allowed to create roles (the session's owner).
        name: 1 to 20 lowercase letters, digits and underscores, starting with a letter.
        password: The role's password; default a new random one.

    Returns:
        ``(labeller id, URL)``: the name answers are stored under, and the URL to hand to
        the labeller (``prefrl_nb.join(url, labeller=...)``), with the password in it.

    Raises:
        ValueError: a bad name, or a file session.
        PermissionDeniedError: the URL's user may not create roles.
    """
    from psycopg import sql

    server = getattr(db, "_connections", None)
    if not isinstance(server, PgConnections):
        raise ValueError("labellers with roles of their own exist only on a session on a "
                         "PostgreSQL server; a file session has one kernel that labels it")
    if not _NAME.fullmatch(name):
        raise ValueError(f"labeller name {name!r}: use 1 to 20 lowercase letters, digits and "
                         "underscores, starting with a letter")
    role = role_name(server.session, name)
    labeller = f"human:{name}"
    secret = password or secrets.token_urlsafe(18)
    ident = sql.Identifier(role)
    with server.write() as con:
        raw = con.raw
        exists = raw.execute("SELECT 1 FROM pg_roles WHERE rolname = %s", (role,)).fetchone()
        verb = "ALTER" if exists else "CREATE"
        raw.execute(sql.SQL(verb + " ROLE {} LOGIN PASSWORD {}").format(
            ident, sql.Literal(secret)))
        for grant in _GRANTS:
            raw.execute(sql.SQL(grant).format(schema=sql.Identifier(server.schema), role=ident))
        raw.execute("INSERT INTO labellers (role, labeller) VALUES (%s, %s) ON CONFLICT "
                    "(role) DO UPDATE SET labeller = excluded.labeller", (role, labeller))
    return labeller, labeller_url(server.url, role, secret)


def labeller_url(url: str, role: str, password: str) -> str:
    """``url`` with its user and password replaced by the labeller's."""
    parts = urlsplit(url)
    host = parts.netloc.rpartition("@")[2]
    if not host:
        raise DatabaseError("the URL names no host; give the server's address in it")
    netloc = f"{quote(role, safe='')}:{quote(password, safe='')}@{host}"
    return urlunsplit(parts._replace(netloc=netloc))
