"""Joining a running session: a labeller in any kernel that reaches the session's server.

A session on a PostgreSQL server (``Workbench(cfg, "postgresql://…?session=NAME")``) is
run by one kernel, the runner, and labelled by any number of others:

    >>> ana = prefrl_nb.join("postgresql://ana:…@host/course?session=pendulum",
    ...                      labeller="human:ana")  # doctest: +SKIP
    >>> ana.panel()  # doctest: +SKIP

The kernel that joins runs no RL and fits nothing. It leases pairs from the session's
pool (:mod:`prefrl_nb.data.handout`), reads their segments from the database and renders
the clips itself, from the stored config (the env is made here), so more labellers add
no load to the runner. A background thread keeps ``prefetch`` pairs leased and rendered
ahead of the person; a pair left unanswered (a closed laptop, an idle panel) returns to
the pool once its lease ends, ``Config.lease_seconds`` after it was handed out. Every answer is
committed to the database before :meth:`Labeller.answer` returns, under the name the
labeller joined with, whoever chose it (the person, or a teacher driving the panel).
"""

from __future__ import annotations

import dataclasses
import threading
import time
import traceback
from typing import TYPE_CHECKING, Any

import numpy as np

from prefrl_nb.config import Config
from prefrl_nb.data import handout
from prefrl_nb.data.errors import (
    AlreadyAnsweredError,
    DatabaseError,
    PermissionDeniedError,
    ServerAwayError,
)
from prefrl_nb.data.postgres import PgConnections, is_url, redact
from prefrl_nb.data.segments import Comparison, check_labeller
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.session.asking import LIVE_KEY
from prefrl_nb.session.labellers import TeacherThread
from prefrl_nb.session.pairs import PairQueue, ReadyQuery
from prefrl_nb.session.runner_lock import runner_running
from prefrl_nb.session.state import SessionState
from prefrl_nb.session.views import History, Status

if TYPE_CHECKING:
    from prefrl_nb.data.segments import Segment
    from prefrl_nb.teachers.simulated import SimulatedTeacher

__all__ = ["RUNNER_AWAY", "Labeller", "join"]

RUNNER_AWAY = "runner_away"
"""The phase a labeller sees while no runner holds the session (``Status.phase``)."""
SERVER_AWAY = "server_away"
"""The phase a labeller sees while the session's server cannot be reached."""
_IDLE_S = 2.0
"""Longest wait of the labeller's thread between two looks at the pool: new pairs wake it
at once (LISTEN/NOTIFY); the wait bounds how late it sees a lease run out elsewhere."""


def _role_labeller(db: PreferenceDB) -> str | None:
    """The labeller name the URL's role was made for (``prefrl-nb labellers add``), or
    None for the session's owner, who may answer as anyone."""
    server = db._connections
    assert isinstance(server, PgConnections)
    with server.raw() as con:
        row = con.execute("SELECT labeller FROM labellers WHERE role = current_user"
                          ).fetchone()
    return None if row is None else str(row[0])


def join(url: str, labeller: str, **kwargs: Any) -> Labeller:
    """Join the running session at ``url`` as ``labeller``: see :class:`Labeller`."""
    return Labeller(url, labeller, **kwargs)


class Labeller:
    """One labeller of a shared session, in its own kernel: pairs, answers, a panel.

    It offers what the labelling panel uses of a workbench (``next_query``, ``answer``,
    ``undo``, ``status``, ``history``), so :meth:`panel` is the panel a person knows,
    with the same keys; the controls of training (pause, stop) stay with the runner.

    Args:
        url: The session, ``postgresql://user:password@host/dbname?session=NAME``.
        labeller: Who answers, ``kind:name`` (``human:ana``; ``teacher:s1`` for a
            synthetic stand-in).
        prefetch: Pairs kept leased and ready ahead of the person.

    Raises:
        ValueError: ``url`` is a file (a file session is labelled in its runner's kernel,
            with ``wb.panel()``), or the session has no config yet.
        prefrl_nb.data.errors.DatabaseError: the server cannot be reached, refuses the
            login, or holds no such session.
    """

    runs_training = False
    """The panel shows no training controls for a labeller: only the runner has them."""

    def __init__(self, url: str, labeller: str, *, prefetch: int = 2) -> None:
        check_labeller(labeller)
        if not is_url(url):
            raise ValueError(
                f"join takes the URL of a session on a PostgreSQL server "
                f"(postgresql://…/dbname?session=NAME), got {redact(str(url))!r}; a session "
                "in a file has one kernel: label it there with wb.panel()"
            )
        if prefetch < 1:
            raise ValueError(f"prefetch must be at least 1 pair, got {prefetch}")
        self.db = PreferenceDB(url, create=False)
        saved = self.db.get_config()
        if saved is None:
            self.db.close()
            raise ValueError(f"{self.db.location} has no session config yet: its runner "
                             "creates it (Workbench(cfg, url)); join once it has")
        self.config = Config.from_dict(saved)
        own = _role_labeller(self.db)
        if own is not None and own != labeller:
            self.db.close()
            raise PermissionDeniedError(
                f"this URL's role answers as {own} only; join with labeller={own!r}")
        self.labeller = labeller
        self.prefetch = int(prefetch)
        self.clips_unavailable: str | None = None
        """Why this kernel shows no clips, or None."""
        self._pairs = PairQueue()
        self._viewers = 0
        self._lock = threading.Lock()
        self._last: int | None = None  # comparison id of this labeller's last answer
        self._error: str | None = None
        self._away: str | None = None  # why the server cannot be reached now
        self._status: Status | None = None  # the last one read, shown while it cannot
        self._runner = runner_running(self.db)
        self._pool_left = True  # free pairs in the pool at the last look
        self._teacher: TeacherThread | None = None
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._run, name="prefrl-labeller", daemon=True)
        self._thread.start()
        self._listener = threading.Thread(target=self._listen, name="prefrl-labeller-listen",
                                          daemon=True)
        self._listener.start()

    # ------------------------------------------------------------------ labelling
    def next_query(
        self, timeout: float | None = 0.0, *, with_clips: bool = False, **_: Any,
    ) -> ReadyQuery | None:
        """The next pair leased to this labeller, waiting up to ``timeout`` seconds.

        Args:
            timeout: Seconds to wait (None: until one is ready).
            with_clips: Only a pair whose clips are rendered (or cannot be); clips are
                rendered while a viewer is open (:meth:`add_viewer`, the panel does).
        """
        self._check_open()
        return self._pairs.take(timeout, viewable=with_clips)

    def answer(
        self, query_id: int, label: str, *, response_time: float | None = None,
        labeller: str | None = None,
    ) -> Comparison:
        """Record an answer under this labeller's name; committed before this returns.

        Args:
            query_id: ``ReadyQuery.id``.
            label: ``"left"``, ``"right"``, ``"equal"`` or ``"cant_tell"``.
            response_time: Seconds from showing the pair to the answer.
            labeller: Ignored (what chose the answer, e.g. a teacher driving the panel):
                a joined labeller answers as itself.

        Raises:
            prefrl_nb.data.errors.AlreadyAnsweredError: someone answered it already
                (its lease had expired and it went to another labeller).
        """
        self._check_open()
        comparison = self.db.answer(query_id, label, self.labeller, response_time)
        self._pairs.answered(query_id, comparison.id or -1)
        with self._lock:
            self._last = comparison.id
        return comparison

    def _answer_patiently(self, query_id: int, label: str, **_: Any) -> Comparison | None:
        """A teacher's answer, tried again while the server cannot be reached (a person
        sees the error and answers again)."""
        while True:
            try:
                return self.answer(query_id, label)
            except AlreadyAnsweredError:
                return None  # committed before the connection dropped, or someone else's
            except ServerAwayError:
                if self._closed.wait(1.0):
                    raise

    def undo(self, comparison_id: int | None = None) -> ReadyQuery | None:
        """Take back an answer of this labeller (default: the last one); returns its pair,
        leased to this labeller again, if it is still at hand.

        Raises:
            ValueError: nothing to undo.
            PermissionError: the answer is another labeller's.
        """
        self._check_open()
        with self._lock:
            cid = self._last if comparison_id is None else int(comparison_id)
        if cid is None:
            raise ValueError(f"{self.labeller} has no answer to undo")
        comparison = self.db.get_comparison(cid)
        if comparison.labeller != self.labeller:
            raise PermissionError(
                f"comparison {cid} was answered by {comparison.labeller}, not by "
                f"{self.labeller}: a labeller undoes only their own answers"
            )
        query = self.db.undo(cid)
        with self._lock:
            if self._last == cid:
                self._last = None
        pair = self._pairs.undone(cid)
        if query is not None and not handout.claim(
                self.db, self.labeller, query.id, self.config.lease_seconds):
            pair = None  # taken meanwhile by someone else: it is theirs
        if pair is None and query is not None:
            self._pairs.discard({query.id})
        return pair

    def requeue(self, query_id: int) -> bool:
        """A pair taken but not answered (a closed panel) is shown again first."""
        return self._pairs.give_back(query_id)

    def teach(
        self, teacher: SimulatedTeacher | None, *, n: int | None = None,
        interval: float = 0.0,
    ) -> None:
        """Let a synthetic teacher answer this labeller's pairs in a background thread,
        under this labeller's name (a stand-in for a person).

        Args:
            teacher: The teacher, or ``None`` to stop the one answering now.
            n: Answer only the next ``n`` pairs, then stop.
            interval: Seconds between answers (to mimic a person).
        """
        if self._teacher is not None:
            self._teacher.stop()
            self._teacher = None
        if teacher is None:
            return
        self._check_open()
        self._teacher = TeacherThread(
            teacher, take=self.next_query, answer=self._answer_patiently, n=n,
            interval=interval,
            running=self._more_to_come,
            on_error=self._fail,
        )

    def wait(self, *, answers: int | None = None, timeout: float | None = None) -> bool:
        """Block until this labeller has given ``answers`` answers in all, or the teacher
        answering for it stopped; True when the count was reached."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._error is not None:
                raise RuntimeError(f"the labeller {self.labeller} failed:\n{self._error}")
            try:
                if answers is not None and self.my_answers() >= answers:
                    return True
            except ServerAwayError:
                pass  # the server is away: wait for it (the deadline still holds)
            teacher = self._teacher
            if answers is None and (teacher is None or not teacher.alive):
                return True
            if deadline is not None and time.monotonic() > deadline:
                return False
            time.sleep(0.1)

    def my_answers(self) -> int:
        """Answers this labeller has in the session (across every kernel it joined from)."""
        # Counted on the server (an index on the labeller): the panel asks twice a second,
        # and reading every answer of the session each time grew with the session.
        return self.db.num_comparisons(labeller=self.labeller)

    # ------------------------------------------------------------------ what the panel reads
    @property
    def clip_size(self) -> tuple[int, int]:
        """(width, height) of the clips, as the runner's."""
        from prefrl_nb.envs.make import is_atari

        if is_atari(self.config.env_id) and self.config.env_factory is None:
            from prefrl_nb.media.render import atari_clip_size

            return atari_clip_size(*self.config.clip_size)
        return self.config.clip_size

    def add_viewer(self) -> None:
        """A view showing clips opened: the next pairs get clips, rendered here."""
        with self._lock:
            self._viewers += 1

    def remove_viewer(self) -> None:
        with self._lock:
            self._viewers = max(0, self._viewers - 1)

    def status(self) -> Status:
        """The session as this labeller sees it: the runner's progress (as it last posted
        it), every labeller's answers, and this labeller's own. While the server cannot
        be reached, the last status read, in phase :data:`SERVER_AWAY`."""
        try:
            status = self._read_status()
        except ServerAwayError as err:
            last = self._status or self._empty_status()
            self._away = str(err)
            return dataclasses.replace(last, phase=SERVER_AWAY)
        self._status = status
        return status

    def _empty_status(self) -> Status:
        cfg = self.config
        return Status(phase="created", running=True, paused=False, timesteps=0,
                      total_timesteps=cfg.total_timesteps, fps=0.0, labels=0,
                      label_budget=cfg.label_budget, queue_depth=0, fit=None,
                      true_pred_correlation=None, human_agreement=None,
                      last_true_return=None, error=None, clips_unavailable=None)

    def _read_status(self) -> Status:
        if self._away is not None:  # the labeller's thread found it away: no wait here
            raise ServerAwayError(self._away)
        live = self.db.get_meta(LIVE_KEY) or {}
        phase = str(live.get("phase", "created")) if self._runner else RUNNER_AWAY
        return Status(
            phase=phase, running=not self._closed.is_set(), paused=False,
            timesteps=int(live.get("timesteps", 0)),
            total_timesteps=self.config.total_timesteps, fps=float(live.get("fps", 0.0)),
            labels=self.db.num_comparisons(), label_budget=self.config.label_budget,
            queue_depth=self._pairs.depth(), fit=self._last_fit(),
            true_pred_correlation=None, human_agreement=None, last_true_return=None,
            error=self._error, clips_unavailable=self.clips_unavailable,
            lockstep=self.config.uses_lockstep, own_labels=self.my_answers(),
            explore_steps=self.config.experimental.explore_steps,
        )

    def history(self) -> History:
        """The session's series as the runner last saved them (at its checkpoints)."""
        db = self.db
        return History(
            returns=tuple(tuple(x) for x in db.get_meta("returns", [])),
            eval_returns=tuple(tuple(x) for x in db.get_meta("eval_returns", [])),
            baseline_returns=tuple(tuple(x) for x in db.get_meta("baseline_returns", [])),
            labels=tuple(tuple(x) for x in db.get_meta("label_history", [])),
            fits=tuple(SessionState.fits_from_saved(db.get_meta("fits", []))),
            segment_returns=np.zeros((0, 2)), episode_rewards=np.zeros((0, 2)),
            has_true_reward=self.config.true_reward,
        )

    def panel(self, **kwargs: Any) -> Any:
        """The labelling panel (a Jupyter widget) for this labeller; keyword arguments go
        to :class:`prefrl_nb.ui.panel.Panel`."""
        from prefrl_nb.ui.panel import Panel

        name = self.labeller if self.labeller.startswith("human:") else None
        return Panel(self, **{"labeller": name, **self.config.panel_defaults, **kwargs})

    def pause(self) -> None:
        """Training is the runner's: a labeller cannot pause it."""
        raise RuntimeError("training runs in the session's runner: pause it there "
                           "(wb.pause()); a labeller who joined only labels")

    resume = pause

    # ------------------------------------------------------------------ lifetime
    def stop(self) -> None:
        """Leave the session (the runner trains on): the same as :meth:`close`."""
        self.close()

    def close(self) -> None:
        """Stop answering and give this labeller's pairs back to the pool at once."""
        if self._closed.is_set():
            return
        if self._teacher is not None:
            self._teacher.stop()
            self._teacher = None
        self._closed.set()
        self._thread.join(10.0)
        self._listener.join(5.0)
        try:
            handout.release(self.db, self.labeller,
                            self._pairs.held_ids() | self._pairs.waiting_ids())
        finally:
            self.db.close()

    def __enter__(self) -> Labeller:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Labeller({self.labeller!r} on {self.db.location!r})"

    # ------------------------------------------------------------------ internals
    def _check_open(self) -> None:
        if self._closed.is_set():
            raise RuntimeError(f"the labeller {self.labeller} has left the session; join again")

    def _more_to_come(self) -> bool:
        """Whether pairs may still come: a runner asks them, the pool had some free at the
        last look, or the server is away (and may be back)."""
        return not self._closed.is_set() and (
            self._runner or self._pool_left or self._away is not None)

    def _fail(self, text: str) -> None:
        self._error = text

    def _last_fit(self) -> Any:
        fits = self.db.get_meta("fits", [])
        return SessionState.fits_from_saved(fits[-1:])[0][1] if fits else None

    def _run(self) -> None:
        """Keep ``prefetch`` pairs leased, read and (for a viewer) rendered."""
        lease = self.config.lease_seconds
        renderer: Any = None
        unsure = False  # a round broke off: leases may be held that the queue lacks
        try:
            while not self._closed.is_set():
                try:
                    if unsure:
                        self._take_in_own_leases()
                        unsure = False
                    renderer = self._round(lease, renderer)
                    self._away = None
                except ServerAwayError as err:
                    # The server restarts or the network is gone: say so, and try again
                    # (the pool reconnects by itself); leases held run out meanwhile.
                    self._away = str(err)
                    unsure = True
                    self._closed.wait(1.0)
        except Exception:  # noqa: BLE001 - shown in the panel and by wait()
            self._error = traceback.format_exc()
        finally:
            if renderer is not None:
                renderer.close()

    def _listen(self) -> None:
        """Wake the labeller's thread when the runner announces new pairs; on a connection
        of its own, made again after the server went away."""
        import psycopg
        from psycopg import sql

        server = self.db._connections
        assert isinstance(server, PgConnections)
        while not self._closed.is_set():
            try:
                con = server.dedicated(application_name=f"prefrl-nb {self.labeller}"[:63])
            except DatabaseError:
                self._closed.wait(1.0)
                continue
            try:
                con.execute(sql.SQL("LISTEN {}").format(sql.Identifier(server.channel)))
                while not self._closed.is_set():
                    for _ in con.notifies(timeout=0.5, stop_after=1):
                        self._pairs.poke()
            except psycopg.Error:
                self._closed.wait(1.0)  # the server went away: listen again once it is back
            finally:
                con.close()

    def _take_in_own_leases(self) -> None:
        """Queue the pairs leased to this labeller that its queue does not hold: a lease
        committed as the connection dropped, or one whose segments could not be read
        then. Otherwise nobody would be handed them until their lease ran out."""
        known = self._pairs.held_ids() | self._pairs.waiting_ids()
        lost = sorted(qid for qid, (who, _) in handout.leases(self.db).items()
                      if who == self.labeller and qid not in known)
        for qid in lost:
            query = self.db.get_query(qid)
            left, right = self.db.get_segments([query.left_id, query.right_id])
            self._pairs.put(self._ready(qid, left, right, query.disagreement))

    def _round(self, lease: float, renderer: Any) -> Any:
        """One look at the pool; returns the renderer (made on first use)."""
        self._runner = runner_running(self.db)
        mine = self._pairs.held_ids() | self._pairs.waiting_ids()
        # Not ours any more: its lease ran out and it went to another, or was answered.
        self._pairs.discard(handout.taken_elsewhere(self.db, self.labeller, mine))
        while self._pairs.depth() < self.prefetch and not self._closed.is_set():
            query = handout.lease_next(self.db, self.labeller, lease, skip=sorted(mine))
            self._pool_left = query is not None
            if query is None:
                break
            left, right = self.db.get_segments([query.left_id, query.right_id])
            self._pairs.put(self._ready(query.id, left, right, query.disagreement))
        with self._lock:
            viewers = self._viewers
        if viewers and self.clips_unavailable is None:
            renderer = self._render_waiting(renderer)
        self._pairs.wait_for_change(min(_IDLE_S, lease / 3))
        return renderer

    def _ready(self, qid: int, left: Segment, right: Segment,
               disagreement: float | None) -> ReadyQuery:
        truth = None
        if (self.config.true_reward and left.true_rewards is not None
                and right.true_rewards is not None):
            diff = float(left.true_rewards.sum() - right.true_rewards.sum())
            truth = "left" if diff > 0 else "right" if diff < 0 else "equal"
        unavailable = self.clips_unavailable
        if unavailable is None and self.config.render_clips is False:
            unavailable = "clips are turned off for this session (Config.render_clips=False)"
        k = max(len(left), len(right))
        return ReadyQuery(
            id=qid, left=left, right=right, left_clip=None, right_clip=None,
            fps=float(round(self.config.clip_fps or k / 1.5)), disagreement=disagreement,
            clips_unavailable=unavailable, true_preference=truth,
        )

    def _render_waiting(self, renderer: Any) -> Any:
        """Render the clips of the next waiting pairs, in this thread (GL contexts belong
        to the thread that made them); returns the renderer, made on first use."""
        from prefrl_nb.media.pair import render_pair
        from prefrl_nb.media.render import ClipRenderer, ClipsUnavailable

        for query in self._pairs.unrendered(self.prefetch):
            if self._closed.is_set():
                break
            try:
                if renderer is None:
                    w, h = self.clip_size
                    renderer = ClipRenderer(self.config.env_id, width=w, height=h,
                                            env_kwargs=self.config.env_kwargs)
                clips = render_pair(renderer, query.left, query.right, round(query.fps))
            except ClipsUnavailable as err:
                self.clips_unavailable = str(err)
                for waiting in self._pairs.unrendered(None):
                    self._pairs.set_clips(waiting.id, None, None, self.clips_unavailable)
                break
            self._pairs.set_clips(query.id, clips[0], clips[1], None)
        return renderer
