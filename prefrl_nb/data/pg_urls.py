"""Where a session on a PostgreSQL server is: its URL read (the conninfo libpq takes, the
session's name), shown without its password, and the name of its schema.

Nothing here needs psycopg: whether a location is a URL is asked before a store is opened.
"""

from __future__ import annotations

import re
from urllib.parse import parse_qsl, urlencode, urlsplit, urlunsplit

URL_SCHEMES = ("postgresql", "postgres")
SCHEMA_PREFIX = "prefrl_"
_SESSION_NAME = re.compile(r"[a-z][a-z0-9_]{0,39}")


def is_url(location: object) -> bool:
    """Whether ``location`` names a PostgreSQL session (a URL) rather than a file."""
    return isinstance(location, str) and location.split("://", 1)[0] in URL_SCHEMES \
        and "://" in location


def parse_url(url: str) -> tuple[str, str, str]:
    """``(conninfo, session, shown)``: the URL libpq takes (without ``session``), the
    session's name, and the URL without its password (for messages).

    Raises:
        ValueError: no ``session=NAME``, or a name that is not a lowercase identifier.
    """
    parts = urlsplit(url)
    query = parse_qsl(parts.query, keep_blank_values=True)
    sessions = [v for k, v in query if k == "session"]
    if not sessions:
        raise ValueError(
            f"the PostgreSQL URL {redact(url)} names no session: add ?session=NAME "
            "(e.g. postgresql://host/dbname?session=pendulum); one database holds many"
        )
    session = sessions[-1]
    if not _SESSION_NAME.fullmatch(session):
        raise ValueError(
            f"session name {session!r} in {redact(url)}: use 1 to 40 lowercase letters, "
            "digits and underscores, starting with a letter"
        )
    rest = [(k, v) for k, v in query if k != "session"]
    conninfo = urlunsplit((parts.scheme, parts.netloc, parts.path, urlencode(rest), ""))
    return conninfo, session, redact(url)


def redact(url: str) -> str:
    """``url`` with its password replaced by ``***``."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.netloc.replace(f":{parts.password}@", ":***@", 1)
    return urlunsplit(parts._replace(netloc=netloc))


def schema_name(session: str) -> str:
    return SCHEMA_PREFIX + session
