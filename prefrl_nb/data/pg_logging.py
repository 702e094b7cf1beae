"""What this package's pools leave out of the log: psycopg_pool's warning at each failed
try to connect, which a server's restart repeats about once a second.
"""

from __future__ import annotations

import logging


class _QuietRetries(logging.Filter):
    """Drops psycopg_pool's warning at each failed try of one of this package's pools to
    connect (about one a second while a server restarts): the outage is said once, by the
    runner (:mod:`prefrl_nb.session.outage`) or in the labeller's status."""

    def filter(self, record: logging.LogRecord) -> bool:
        args = record.args if isinstance(record.args, tuple) else ()
        return not (record.msg == "error connecting in %r: %s" and len(args) > 0
                    and str(args[0]).startswith("prefrl-"))


_QUIET = _QuietRetries()
