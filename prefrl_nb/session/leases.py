"""A shared session's pairs, each leased to one labeller at a time.

On a session on a PostgreSQL server, a pair taken from the queue is claimed in the
database for one labeller (:mod:`prefrl_nb.data.handout`); one they may not have (the
other copy of a second opinion they answered) goes back for others.
"""

from __future__ import annotations

import time

from prefrl_nb.data import handout
from prefrl_nb.data.errors import ServerAwayError
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.session.outage import ServerWatch
from prefrl_nb.session.pairs import PairQueue, ReadyQuery


def take_leased(
    pairs: PairQueue, db: PreferenceDB, watch: ServerWatch, labeller: str,
    lease_seconds: float, timeout: float | None, with_clips: bool,
) -> ReadyQuery | None:
    """The next pair ``labeller`` may judge, leased to them for ``lease_seconds``,
    waiting up to ``timeout`` seconds (None: until one is); ``None`` if none."""
    deadline = None if timeout is None else time.monotonic() + timeout
    passed: list[int] = []  # pairs this labeller may not have: left for others
    try:
        while True:
            left = None if deadline is None else max(0.0, deadline - time.monotonic())
            if watch.away and not watch.wait(timeout=left):
                return None  # no pair can be leased while the server is away
            q = pairs.take(left, viewable=with_clips)
            if q is None:
                return None
            try:
                claimed = handout.claim(db, labeller, q.id, lease_seconds)
            except ServerAwayError as err:
                watch.lost(err)
                pairs.give_back(q.id)
                continue
            if claimed:
                return q
            passed.append(q.id)
    finally:
        for qid in passed:
            pairs.give_back(qid)
