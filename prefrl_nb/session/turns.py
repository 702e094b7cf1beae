"""How the three processes take turns: concurrently for a person, in lockstep for a seed.

:class:`Concurrent` is the paper's asynchronous schedule: the query and fit processes run
in threads of their own beside the agent, which only waits for the initial labels (and
for a labeller too far behind). A person labels while the agent trains.

:class:`Lockstep` runs everything in the agent's thread at fixed points: before RL starts
and at the first rollout after each scheduled round (:func:`~prefrl_nb.session.schedule.
lockstep_queries`), the round's queries are made, the agent waits until whoever labels
has answered them all, the fit on that label count finishes and is published, then RL
runs on. Query choices, answers of a synthetic teacher, fits and RL then depend only on
the seed: two runs on one machine (CPU, one torch thread) are bitwise equal. With
``Config.lockstep_fit_lag`` the agent trains on while a round's fit runs in the fit
process, and takes the model up at a fixed later rollout: still a function of the seed.
"""

from __future__ import annotations

import threading
import traceback
from typing import Protocol

from prefrl_nb.config import Config
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.rl.learned_reward import Predictor
from prefrl_nb.rl.rollouts import RolloutBuffer
from prefrl_nb.session.asking import QueryMaker
from prefrl_nb.session.fitting import PendingFit, RewardFitter
from prefrl_nb.session.outage import ServerWatch
from prefrl_nb.session.schedule import lockstep_queries
from prefrl_nb.session.state import SessionState


class Turns(Protocol):
    """What the agent's thread asks of a schedule."""

    def open(self) -> None: ...
    def close(self) -> None: ...
    def predictor(self) -> Predictor | None: ...
    def before_training(self, stop: threading.Event) -> None: ...
    def before_rollout(self, timesteps: int, stop: threading.Event) -> None: ...


class _Shared:
    def __init__(self, config: Config, db: PreferenceDB, state: SessionState,
                 asker: QueryMaker, fitter: RewardFitter, buffer: RolloutBuffer,
                 watch: ServerWatch | None = None) -> None:
        self.config = config
        self.db = db
        self.state = state
        self.asker = asker
        self.fitter = fitter
        self.buffer = buffer
        # Each turn that finds the database server away waits for it, then is taken again.
        self.watch = watch or ServerWatch()

    def predictor(self) -> Predictor | None:
        published = self.fitter.published
        return None if published is None else published.predictor()

    def _fit_due(self) -> bool:
        trainable = self.db.num_comparisons(trainable_only=True)
        return trainable >= 2 and self.fitter.fitted_labels < trainable


class Concurrent(_Shared):
    """The asynchronous schedule: queries and fits run in their own threads."""

    def open(self) -> None:
        pass

    def close(self) -> None:
        pass

    def before_training(self, stop: threading.Event) -> None:
        """Hold RL until the initial labels are answered and r̂ is fitted on them."""
        if not self.config.wait_for_initial_labels:
            return
        self.state.set_phase("waiting_for_labels")
        needed = min(self.config.initial_labels, self.config.label_budget)
        while not stop.is_set() and (self.state.labels < needed
                                     or self.watch.call(self._fit_due, stop)):
            stop.wait(0.05)

    def before_rollout(self, timesteps: int, stop: threading.Event) -> None:
        pass


class Lockstep(_Shared):
    """The reproducible schedule: every process in the agent's thread, in turn.

    With ``Config.lockstep_fit_lag`` a round's fit (after the first) runs in the fit
    process while the agent trains on, and is taken up at a fixed later rollout.
    """

    def __init__(self, config: Config, db: PreferenceDB, state: SessionState,
                 asker: QueryMaker, fitter: RewardFitter, buffer: RolloutBuffer,
                 watch: ServerWatch | None = None) -> None:
        super().__init__(config, db, state, asker, fitter, buffer, watch)
        self.lag = self.config.experimental.lockstep_fit_lag
        self._rollouts = 0
        self._pending: PendingFit | None = None
        self._stop: threading.Event | None = None

    def open(self) -> None:
        self.fitter.open()

    def close(self) -> None:
        pending, self._pending = self._pending, None
        try:
            stop = self._stop
            if pending is not None and stop is not None and not stop.is_set():
                # Training ended before the last fit was due: its labels still make the
                # session's final reward model.
                self.watch.call(lambda: self.fitter.finish_fit(pending, self.buffer, stop),
                                stop)
        except Exception:  # noqa: BLE001 - the policy is still saved after this
            self.state.fail("fit", traceback.format_exc())
        finally:
            self.asker.close()
            self.fitter.close()
            if pending is not None and pending.thread is not None:
                pending.thread.join(5.0)  # returns once its process is closed

    def before_training(self, stop: threading.Event) -> None:
        self._stop = stop
        self.watch.call(lambda: self._round(self.config.initial_labels, stop), stop)

    def before_rollout(self, timesteps: int, stop: threading.Event) -> None:
        self._stop = stop
        self._rollouts += 1
        self.watch.call(lambda: self._turn(timesteps, stop), stop)

    def _turn(self, timesteps: int, stop: threading.Event) -> None:
        target = lockstep_queries(self.config, timesteps)
        round_due = target > self.state.queries_made
        if self._pending is not None:
            if not round_due and self._rollouts < self._pending.due:
                self.fitter.refresh_normalization(self.buffer)
                return
            pending, self._pending = self._pending, None
            self.fitter.finish_fit(pending, self.buffer, stop)
            if not round_due and not self._fit_due():
                return  # r̂ was normalized on the recent steps as it was taken up
        if round_due or self._fit_due():
            self._round(target, stop)
            self.state.set_phase("training")
        else:
            self.fitter.refresh_normalization(self.buffer)

    def _unanswered(self, stop: threading.Event) -> bool:
        """Whether a query waits for its answer still; if so, its pairs are made ready."""
        if self.db.num_queries(pending_only=True) == 0:
            return False
        self.asker.render_pending(stop)  # an answer undone long ago is asked again
        self.asker.render_ahead(stop)  # clips for the pairs a viewer shows next
        return True

    def _round(self, target: int, stop: threading.Event) -> None:
        """Ask up to ``target`` queries in all, wait for every answer, then fit."""
        self.asker.render_pending(stop)
        want = target - self.state.queries_made
        while want > 0 and not stop.is_set():
            asked = self.asker.ask(self.buffer, want, stop)
            if asked == 0:
                break  # no episode to cut segments from yet: asked at a later turn
            want -= asked
        self.state.set_phase("waiting_for_labels")
        # Every query asked is answered (a second opinion on an old pair adds an answer
        # without asking anything of this round, so answers are not counted).
        while not stop.is_set() and self.watch.call(lambda: self._unanswered(stop), stop):
            stop.wait(0.02)
        if not stop.is_set() and self._fit_due():
            # The first fit runs in full; later ones start from the last model, and with
            # lockstep_early_stopping stop once the held-out loss stops improving.
            later = self.fitter.fitted_labels > 0
            early = self.config.experimental.lockstep_early_stopping and later
            patience = self.config.fit_patience if early else None
            if self.lag > 0 and later:
                self._pending = self.fitter.start_fit(stop, patience=patience)
                self._pending.due = self._rollouts + self.lag
            else:
                self.fitter.fit_now(self.buffer, stop, patience=patience)
