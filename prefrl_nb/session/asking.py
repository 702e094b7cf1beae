"""Process 2 of the paper: choose pairs of recent segments, store, render and queue them.

Candidates are cut from the agent's recent episodes; the pairs the reward ensemble
disagrees about most (or random ones) are stored as queries and queued for whoever labels.
Clips are only for eyes: a synthetic teacher judges segments, so pairs are rendered (in a
child process, see :mod:`prefrl_nb.session.clip_process`) only while a viewer such as the panel is
open, and then only the next few it will show. The query generator belongs to this
process alone and is saved by it after every round, so a resumed session continues the
same stream.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from prefrl_nb.config import Config
from prefrl_nb.data.errors import ServerAwayError
from prefrl_nb.data.segments import Segment
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.reward.features import segment_features
from prefrl_nb.rl.rollouts import RolloutBuffer
from prefrl_nb.session.checkpoints import session_rng
from prefrl_nb.session.outage import ServerWatch
from prefrl_nb.session.pairs import PairQueue, ReadyQuery
from prefrl_nb.session.state import SessionState

if TYPE_CHECKING:
    from prefrl_nb.reward.ensemble import RewardEnsemble

RNG_KEY = "rng_state"
"""``meta`` key of the query generator's state."""
MAX_POOL = 200
"""Candidate segments cut per round at most."""
IDLE_WAIT_S = 0.25
"""Longest wait between rounds when no query is due."""
LIVE_KEY = "live"
"""``meta`` key where a shared session's runner says how it is doing, for labellers."""
SYNC_S = 0.5
"""On a shared session, seconds between two looks at what labellers elsewhere did."""


class QueryMaker:
    """Chooses, stores, renders and queues query pairs.

    Args:
        config: The session's settings.
        db: The session's database.
        state: Where queries asked and segment returns are reported.
        pairs: Where rendered pairs go.
        segment_length: Steps per segment.
        flag: Whether the reward model reads the absorbing-state flag.
        published: The reward model queries are chosen with (None before the first fit).
        clip_fps: Playback rate of the clips.
        clips_unavailable: Why clips cannot be rendered, if known already.
        clips_from_observations: The observations are pictures with no state to replay:
            clips show them (:class:`prefrl_nb.media.render.ObservationClips`).
        watch: Whether the session's database server can be reached
            (:mod:`prefrl_nb.session.outage`); None: a session in a file.
    """

    def __init__(
        self, config: Config, db: PreferenceDB, state: SessionState, pairs: PairQueue, *,
        segment_length: int, flag: bool, published: Callable[[], RewardEnsemble | None],
        clip_fps: float, clips_unavailable: str | None, clips_from_observations: bool = False,
        watch: ServerWatch | None = None,
    ) -> None:
        self.config = config
        self.db = db
        self.state = state
        self.pairs = pairs
        self.segment_length = segment_length
        self.flag = flag
        self.published = published
        self.clip_fps = clip_fps
        self.clips_unavailable = clips_unavailable
        self.clips_from_observations = clips_from_observations
        self.render_clips = (clips_unavailable is None if config.render_clips is None
                             else config.render_clips)
        self._viewers = 0
        self._viewers_lock = threading.Lock()
        self._rng = session_rng(db, config.seed, 0, RNG_KEY)
        self._renderer: Any = None
        # A session on a server is shared: labellers elsewhere take pairs from its pool.
        self.shared = db.engine == "postgresql"
        self._pairs_asked = state.queries_made
        self._next_sync = 0.0
        self.watch = watch or ServerWatch()
        self._unsure = False  # pairs were stored, or not: the server went away meanwhile

    # ------------------------------------------------------------------ one round
    def ask(self, buffer: RolloutBuffer, want: int, stop: threading.Event) -> int:
        """Choose up to ``want`` pairs from ``buffer``'s recent episodes and queue them.

        Returns:
            How many were asked (0 while there are no episodes to cut from).
        """
        cfg = self.config
        if self._unsure:
            self._read_back()
        if want <= 0 or buffer.episodes == 0:
            return 0
        pool = buffer.sample(min(2 * want * cfg.oversampling, MAX_POOL), self.segment_length,
                             self._rng)
        if len(pool) < 2:
            return 0
        from prefrl_nb.reward.encoding import stack_segments
        from prefrl_nb.reward.query_selection import select_pairs

        ensemble = self.published()
        features = segment_features(pool, self.flag)
        member_returns = None
        if ensemble is not None:
            # One pass of the model serves the live plot and the choice of pairs.
            obs, act = stack_segments(features, what="candidate segments")
            member_returns, predicted = ensemble.segment_scores(obs, act)
            self._record_segment_returns(pool, predicted)
        choices = select_pairs(
            features, want, ensemble=ensemble, method=cfg.query_selection,
            oversampling=cfg.oversampling, rng=self._rng, member_returns=member_returns,
        )
        # One transaction for the pairs and the generator that chose them: each write
        # beside a training agent takes the interpreter lock from it a few times.
        pairs = [(pool[c.left], pool[c.right], c.disagreement,
                  max(pool[c.left].timestep, pool[c.right].timestep)) for c in choices]
        twice = self._second_opinions(len(pairs)) if self.shared else [False] * len(pairs)
        try:
            stored = self.db.add_pairs(pairs, meta={RNG_KEY: self._rng.bit_generator.state},
                                       second_opinions=twice)
        except ServerAwayError:
            # Committed or not, as the connection dropped: read back before the next round.
            self._unsure = True
            raise
        queries = iter(stored)
        asked = 0
        for (left, right, dis, _), again in zip(pairs, twice, strict=True):
            for _ in range(2 if again else 1):
                self.state.query_asked()
                self._queue(next(queries).id, left, right, dis)
                asked += 1
        return asked

    def _second_opinions(self, n: int) -> list[bool]:
        """Which of the next ``n`` pairs go to two labellers: a share ``Config.overlap``,
        spread evenly (by count, not by chance: the query generator is not touched)."""
        share, first = self.config.overlap, self._pairs_asked
        self._pairs_asked += n
        return [math.floor((j + 1) * share) > math.floor(j * share)
                for j in range(first, first + n)]

    def _read_back(self) -> None:
        """After pairs whose transaction may or may not have committed (the server went
        away during it): the query count and the generator as the database has them, as a
        resumed session takes them. Pairs that were stored are free in the pool, and come
        to the queue by :meth:`sync_shared`."""
        self._rng = session_rng(self.db, self.config.seed, 0, RNG_KEY)
        self.state.queries_counted(self.db.num_queries())
        self._pairs_asked = self.state.queries_made
        self._next_sync = 0.0
        self._unsure = False

    def render_pending(self, stop: threading.Event) -> None:
        """Render again the pairs asked before a stop (or undone long ago), first."""
        if self._unsure:
            self._read_back()
        if self.shared:
            self.sync_shared()
        while not stop.is_set():
            qid = self.pairs.next_to_render_again()
            if qid is None:
                return
            query = self.db.get_query(qid)
            left, right = self.db.get_segments([query.left_id, query.right_id])
            self._queue(qid, left, right, query.disagreement)

    def sync_shared(self) -> None:
        """On a shared session, take in what labellers elsewhere did (at most every
        :data:`SYNC_S` s): pairs they answered or hold leave the queue here, pairs whose
        lease ran out come back to it (those held here stay held: their labeller may still
        answer first), their answers count in the label schedule, and the runner's
        progress is posted for them."""
        from prefrl_nb.data import handout

        now = time.monotonic()
        if now < self._next_sync:
            return
        self._next_sync = now + SYNC_S
        free = handout.free_ids(self.db)
        waiting, held = self.pairs.waiting_ids(), self.pairs.held_ids()
        self.pairs.discard(waiting - free)
        for qid in sorted(free - waiting - held):
            self.pairs.render_again(qid)
        labels = self.db.num_comparisons()
        if labels != self.state.labels:
            self.state.labels_changed(labels)
        p = self.state.progress()
        self.db.set_meta(LIVE_KEY, {
            "phase": p.phase, "timesteps": p.timesteps, "fps": p.fps, "labels": labels,
            "queries": p.queries_made, "at": time.time(),
        })

    # ------------------------------------------------------------------ clips for eyes
    def viewer_opened(self) -> None:
        """A view that shows clips (the panel) opened: the next pairs get clips."""
        with self._viewers_lock:
            self._viewers += 1

    def viewer_closed(self) -> None:
        with self._viewers_lock:
            self._viewers = max(0, self._viewers - 1)

    def _ahead(self) -> int | None:
        """How many of the next pairs need clips now (None: all of them)."""
        if not self.render_clips or self.clips_unavailable is not None:
            return 0
        if self.config.render_clips:
            return None  # asked for always (e.g. a custom viewer reading next_query)
        with self._viewers_lock:
            viewers = self._viewers
        # Two ahead of the person: the pair on screen is already rendered.
        return max(2, self.config.prefetch) if viewers else 0

    def render_ahead(self, stop: threading.Event) -> None:
        """Render the clips of the next pairs a viewer will show (none without a viewer)."""
        ahead = self._ahead()
        if ahead == 0:
            return
        for query in self.pairs.unrendered(ahead):
            if stop.is_set():
                return
            clips = self._render(query.left, query.right, stop)
            if clips is False:
                return  # stopping: the pair stays queued without clips
            if isinstance(clips, tuple):
                self.pairs.set_clips(query.id, clips[0], clips[1], None)
            else:  # this env cannot be rendered here: no waiting pair will have clips
                for waiting in self.pairs.unrendered(None):
                    self.pairs.set_clips(waiting.id, None, None, self.clips_unavailable)
                return

    # ------------------------------------------------------------------ concurrently
    def run(
        self, stop: threading.Event, buffer: RolloutBuffer, allowed: Callable[[], int],
    ) -> None:
        """Keep ``prefetch`` pairs ready, within what the label schedule ``allowed``."""
        import torch

        torch.set_num_threads(1)
        try:
            while not stop.is_set():
                try:
                    self.render_pending(stop)
                    self.render_ahead(stop)
                    want = min(self.config.prefetch - self.pairs.depth(),
                               allowed() - self.state.queries_made)
                    asked = self.ask(buffer, want, stop)
                except ServerAwayError as err:  # the round is made again once it is back
                    self.watch.lost(err)
                    self.watch.wait(stop)
                    continue
                if asked == 0 and not stop.is_set():
                    # Until a pair is taken (or a while: the schedule allows more queries
                    # as the agent trains, and a viewer may open). Not a fast poll: each
                    # wake-up takes the interpreter lock from the agent.
                    self.pairs.wait_for_change(IDLE_WAIT_S)
        finally:
            self.close()

    def close(self) -> None:
        """Close the renderer (from the thread that rendered with it)."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------ internals
    def _record_segment_returns(self, pool: list[Segment], predicted: np.ndarray) -> None:
        """What r̂ makes of the candidates, beside their true returns (NaN where the task
        has none: the live plot then shows the predicted returns alone)."""
        truth = self.config.true_reward and pool[0].true_rewards is not None
        true = [(s.true_return or 0.0) if truth else math.nan for s in pool]
        self.state.add_segment_returns(predicted, np.array(true))

    def _queue(
        self, query_id: int, left: Segment, right: Segment, disagreement: float | None,
    ) -> None:
        """Queue a pair, without clips: :meth:`render_ahead` adds them when eyes need them."""
        truth = None
        if (
            self.config.true_reward
            and left.true_rewards is not None and right.true_rewards is not None
        ):
            diff = float(left.true_rewards.sum() - right.true_rewards.sum())
            truth = "left" if diff > 0 else "right" if diff < 0 else "equal"
        unavailable = self.clips_unavailable
        if unavailable is None and not self.render_clips:
            unavailable = "clips are turned off for this session (Config.render_clips=False)"
        self.pairs.put(ReadyQuery(
            id=query_id, left=left, right=right, left_clip=None, right_clip=None,
            fps=self.clip_fps, disagreement=disagreement, clips_unavailable=unavailable,
            true_preference=truth,
        ))

    def _render(
        self, left: Segment, right: Segment, stop: threading.Event,
    ) -> tuple[bytes, bytes] | None | bool:
        """(left, right) MP4s; None when the env turned out not to render; False if stopped."""
        from prefrl_nb.media.pair import render_pair
        from prefrl_nb.media.render import ClipRenderer, ClipsUnavailable, ObservationClips
        from prefrl_nb.session.clip_process import ClipProcess

        fps = round(self.clip_fps)
        try:
            if self._renderer is None:
                w, h = self.config.clip_size
                if self.clips_from_observations:
                    self._renderer = ObservationClips(width=w, height=h)
                else:
                    kind = ClipProcess if self.config.child_processes else ClipRenderer
                    self._renderer = kind(self.config.env_id, width=w, height=h,
                                          env_kwargs=self.config.env_kwargs)
            if isinstance(self._renderer, ClipProcess):
                clips = self._renderer.render_pair(left, right, fps, stop)
                return False if clips is None else clips
            return render_pair(self._renderer, left, right, fps)
        except ClipsUnavailable as err:
            self.clips_unavailable = str(err)
            return None
