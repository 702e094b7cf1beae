"""Process 3 of the paper: fit the reward ensemble to the labels and publish it.

The fit itself runs in a child process beside the agent (see
:mod:`prefrl_nb.session.fit_process`), or in the calling thread with
``Config(child_processes=False)``. This object is the one owner of the ensemble: it
publishes it for the agent and the query process once the first fit is done, keeps r̂'s
normalization tied to what the agent does now, checkpoints, and saves its generator's
state after every fit so a resumed session continues the same stream. A fit, a loaded
state or a new normalization replaces the ensemble's published model in one assignment
(:class:`~prefrl_nb.reward.ensemble.RewardEnsemble` is made to be read while it changes), so
whoever scores with it never sees a model half changed, and the agent's rollouts are each
scored by the model published when they began (``RewardEnsemble.predictor``). No copy is
made: a copy per fit and per normalization refresh cost the agent's interpreter ~110
torch calls each, every one a moment its lock could pass to this thread.
"""

from __future__ import annotations

import dataclasses
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from prefrl_nb.config import OFF_POLICY, Config
from prefrl_nb.data.errors import ServerAwayError
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.reward.features import with_flag
from prefrl_nb.rl.rollouts import RolloutBuffer
from prefrl_nb.session.checkpoints import Checkpoints, session_rng
from prefrl_nb.session.outage import ServerWatch
from prefrl_nb.session.state import SessionState

if TYPE_CHECKING:
    from prefrl_nb.reward.ensemble import RewardEnsemble
    from prefrl_nb.reward.training import FitReport
    from prefrl_nb.session.fit_process import FitProcess, FitResult, FrameCache

RNG_KEY = "fit_rng_state"
"""``meta`` key of the fit generator's state."""
NORMALIZE_EVERY_S = 5.0
"""Between fits, how often r̂'s normalization is refreshed on the agent's recent steps."""
NORMALIZATION_STEPS = 4096
"""Recent agent steps the normalization statistics are computed on."""
IMAGE_NORMALIZATION_STEPS = 512
"""The same for image observations, refreshed at most every ``IMAGE_NORMALIZE_EVERY``
agent steps: a CNN pass over 4,096 frames per rollout held A2C on Pong (5-step rollouts,
lockstep) at ~3 steps/s on a CPU core where it runs ~80 alone."""
IMAGE_NORMALIZE_EVERY = 2048
OFF_POLICY_NORMALIZE_EVERY = 2048
"""Agent steps between refreshes of r̂'s normalization beside an off-policy agent, whose
every step is a rollout: PPO's default rollout, where a refresh at every step held a
lockstep SAC session on Pendulum at ~30 steps/s."""
REFIT_WAIT_S = 5.0
"""Longest wait, after a fit beside the agent, for the agent to take that model up (its
next rollout) before the next fit (see :meth:`RewardFitter.run`)."""
IDLE_WAIT_S = 0.5
"""How often the fit thread looks for new labels when idle (each look is a wake-up that
takes the interpreter lock from the agent, and a database query)."""


@dataclass
class PendingFit:
    """A fit running in the fit process (:meth:`RewardFitter.start_fit`)."""

    thread: threading.Thread | None = None
    result: FitResult | None = None
    error: BaseException | None = None
    due: int = 0
    """The agent's rollout at whose start it is taken up (set by whoever started it)."""


class RewardFitter:
    """Fits, normalizes, publishes and checkpoints the reward ensemble.

    Args:
        config: The session's settings.
        db: The session's database (the labels).
        state: Where fits are reported.
        checkpoints: Where the fitted model is saved.
        ensemble_kwargs: Arguments of :class:`prefrl_nb.reward.ensemble.RewardEnsemble`.
        flag: Whether the reward model reads the absorbing-state flag.
        watch: Whether the session's database server can be reached
            (:mod:`prefrl_nb.session.outage`); None: a session in a file.
    """

    def __init__(
        self, config: Config, db: PreferenceDB, state: SessionState, checkpoints: Checkpoints,
        ensemble_kwargs: dict[str, Any], flag: bool, watch: ServerWatch | None = None,
    ) -> None:
        self.config = config
        self.db = db
        self.state = state
        self.checkpoints = checkpoints
        self.ensemble_kwargs = ensemble_kwargs
        self.flag = flag
        self.watch = watch or ServerWatch()
        self._rng = session_rng(db, config.seed, 1, RNG_KEY)
        self._ensemble: RewardEnsemble | None = None
        self._published: RewardEnsemble | None = None
        self._process: FitProcess | None = None
        self._labelled: tuple[int, np.ndarray, np.ndarray] | None = None
        self.fitted_labels = -1
        """Trainable labels the latest fit used (-1 before any fit in this run)."""
        from prefrl_nb.envs.make import is_image_space

        image = is_image_space(ensemble_kwargs["observation_space"])
        self._norm_steps = IMAGE_NORMALIZATION_STEPS if image else NORMALIZATION_STEPS
        self._norm_every = (IMAGE_NORMALIZE_EVERY if image else
                            OFF_POLICY_NORMALIZE_EVERY if config.algorithm in OFF_POLICY else 0)
        self._norm_at = -IMAGE_NORMALIZE_EVERY  # buffer.total_steps at the last refresh
        # Fits in this process keep image segments' tensors as the fit process does.
        self._frames: FrameCache | None = None
        if image and not config.child_processes:
            from prefrl_nb.session.fit_process import FrameCache

            self._frames = FrameCache()
        saved_state = checkpoints.latest_reward()
        if saved_state is not None:
            self._ensemble = self.new_ensemble()
            self._ensemble.load_state_dict(saved_state)
            self._publish()

    def new_ensemble(self) -> RewardEnsemble:
        """A fresh ensemble of this session's shape."""
        from prefrl_nb.reward.ensemble import RewardEnsemble

        return RewardEnsemble(**self.ensemble_kwargs)

    @property
    def published(self) -> RewardEnsemble | None:
        """The model the agent and the query process use now (None before any fit)."""
        return self._published

    # ------------------------------------------------------------------ one fit
    def fit_now(
        self, buffer: RolloutBuffer | None, stop: threading.Event, *,
        patience: int | None = None,
    ) -> bool:
        """Fit to every trainable label, then publish and checkpoint.

        Args:
            patience: Early stopping of this fit (see :meth:`RewardEnsemble.fit`).

        Returns:
            False when there were fewer than two trainable labels or ``stop`` came first.
        """
        ensemble = self._ensure_ensemble()
        on_labels = self.config.experimental.normalize_on == "labels"
        normalization = None if on_labels else self._normalization_steps(buffer)
        if self.config.child_processes:
            fitted = self._fit_in_child(ensemble, normalization, stop, patience)
        else:
            from prefrl_nb.reward.training import FitCancelled
            from prefrl_nb.session.fit_process import fit_from_db

            try:
                fitted = fit_from_db(ensemble, self.db, self.flag, self._rng, normalization,
                                     patience, stop.is_set, cache=self._frames)
            except FitCancelled:
                return False  # stopped: nothing was published
        if fitted is None:
            return False
        self._adopt(*fitted)
        return True

    def start_fit(self, stop: threading.Event, *, patience: int | None = None) -> PendingFit:
        """Start a fit to every trainable label in the fit process and return at once; the
        model changes only at :meth:`finish_fit` (``Config.lockstep_fit_lag``).

        The fit starts from the model and generator as they are now, so what it gives
        depends on when it started, not on when it is taken up. Without child processes
        the same fit is made here, before this returns, and taken up as late: the same
        session, no time saved.
        """
        ensemble = self._ensure_ensemble()
        pending = PendingFit()
        if not self.config.child_processes:
            from prefrl_nb.reward.training import FitCancelled
            from prefrl_nb.session.fit_process import fit_from_state

            try:
                pending.result = fit_from_state(
                    self.new_ensemble(), self.db, self.flag, ensemble.state_dict(),
                    self._rng.bit_generator.state, None, patience, stop.is_set,
                    cache=self._frames)
            except FitCancelled:
                pass  # stopped: finish_fit takes nothing up
            return pending
        self.open()
        process = self._process
        assert process is not None
        state, rng_state = ensemble.state_dict(), self._rng.bit_generator.state

        def wait() -> None:  # a thread that only waits on the pipe
            try:
                pending.result = process.fit(state, rng_state, None, stop, patience)
            except BaseException as e:  # noqa: BLE001 - raised again by finish_fit
                pending.error = e

        pending.thread = threading.Thread(target=wait, name="prefrl-fit-wait", daemon=True)
        pending.thread.start()
        return pending

    def finish_fit(self, pending: PendingFit, buffer: RolloutBuffer | None,
                   stop: threading.Event) -> bool:
        """Wait for the fit :meth:`start_fit` began, then normalize r̂ on the agent's recent
        steps, publish and checkpoint it.

        Returns:
            False when ``stop`` came first or there were fewer than two labels.

        Raises:
            prefrl_nb.session.child.ChildError: the fit raised, or the fit process died.
        """
        thread = pending.thread
        while thread is not None and thread.is_alive() and not stop.is_set():
            thread.join(0.05)
        if thread is not None and thread.is_alive():
            return False
        if pending.error is not None:
            raise pending.error
        result = pending.result
        if result is None:
            return False
        ensemble = self._ensure_ensemble()
        ensemble.load_state_dict(result.state)
        self._rng.bit_generator.state = result.rng_state
        if self.config.experimental.normalize_on != "labels":
            steps = self._normalization_steps(buffer)
            if steps is not None:
                ensemble.update_normalization(*steps)
        self._adopt(result.report, result.labels)
        return True

    def refresh_normalization(self, buffer: RolloutBuffer | None) -> bool:
        """Keep r̂'s scale tied to what the agent does now (between fits)."""
        if self.config.experimental.normalize_on == "labels":
            return False  # the labelled steps change only with the labels: set at each fit
        if buffer is not None and buffer.total_steps - self._norm_at < self._norm_every:
            return False
        features = self._normalization_steps(buffer)
        if self._ensemble is None or self.fitted_labels <= 0 or features is None:
            return False
        self._ensemble.update_normalization(*features)
        self._publish()
        return True

    # ------------------------------------------------------------------ concurrently
    def run(
        self, stop: threading.Event, buffer: RolloutBuffer, beside_rl: Callable[[], bool],
        rollouts: Callable[[], int | None] | None = None,
    ) -> None:
        """Refit whenever new labels arrive, until ``stop``.

        Args:
            beside_rl: Whether the agent trains now (its refits stop early, see below).
            rollouts: How many rollouts the agent has started, or None while it is held
                (paused). A training agent takes up a model only at the start of its next
                rollout: after a fit beside it, the next one waits for that, or at most
                :data:`REFIT_WAIT_S`. More fits would be thrown away unseen, and each costs
                the agent's interpreter a little; labels that arrive meanwhile are all in
                the next. A held agent takes nothing, but the person labelling sees r̂.
        """
        import torch

        torch.set_num_threads(1)
        self.open()
        last_norm = 0.0
        # The agent's rollout count at the last refit beside it, and when that was.
        published_at: tuple[int, float] | None = None

        def taken() -> bool:
            if published_at is None or rollouts is None or not beside_rl():
                return True
            now = rollouts()
            return (now is None or now > published_at[0]
                    or time.monotonic() - published_at[1] > REFIT_WAIT_S)

        try:
            while not stop.is_set():
                try:
                    n = self.db.num_comparisons(trainable_only=True)
                    if n >= 2 and n != self.fitted_labels and taken():
                        alongside = beside_rl()
                        t0 = time.monotonic()
                        # A refit beside the agent stops when it stops improving; the fit
                        # the agent waits for (the initial labels) runs in full.
                        patience = self.config.fit_patience if alongside else None
                        if not self.fit_now(buffer, stop, patience=patience):
                            stop.wait(IDLE_WAIT_S)
                            continue
                        count = rollouts() if alongside and rollouts is not None else None
                        published_at = None if count is None else (count, time.monotonic())
                        if alongside and (not self.config.child_processes or _cores() <= 2):
                            # Fitting beside the agent takes at most half a core where the
                            # agent and the clip renderer need the rest (two cores), or
                            # where it shares the agent's interpreter (a thread). Labels
                            # that arrive meanwhile are all in the next fit. A fit that ran
                            # while RL waited for it (the initial labels) is followed at
                            # once by the next.
                            stop.wait(time.monotonic() - t0)
                    elif (self.fitted_labels > 0
                          and time.monotonic() - last_norm > NORMALIZE_EVERY_S):
                        self.refresh_normalization(buffer)
                        last_norm = time.monotonic()
                    else:
                        stop.wait(IDLE_WAIT_S)
                except ServerAwayError as err:  # fitted again once it is back
                    self.watch.lost(err)
                    self.watch.wait(stop)
        finally:
            self.close()

    def open(self) -> None:
        """Start the fit process now, so it has imported torch when the first labels come."""
        if self.config.child_processes and self._process is None:
            from prefrl_nb.session.fit_process import FitProcess

            self._process = FitProcess(self.db.source, self.ensemble_kwargs, self.flag)

    @property
    def evaluates(self) -> bool:
        """Whether :meth:`evaluate` can evaluate policies in the fit process: the session
        uses child processes and its env can cross to one (no ``env_factory``)."""
        return self.config.child_processes and self.config.env_factory is None

    def evaluate(self, policy: bytes, episodes: int, seed: int,
                 stop: threading.Event) -> float | None:
        """Mean true return of ``policy`` (:func:`prefrl_nb.rl.evaluation.policy_bytes`),
        evaluated in the fit process between fits; None where it cannot be (not
        :attr:`evaluates`, or this run's fit process is not open) or ``stop`` was set."""
        from prefrl_nb.session.child import ChildError

        process = self._process
        if process is None or not self.evaluates:
            return None
        try:
            return process.evaluate(policy, self.config.to_dict(), episodes, seed, stop)
        except ChildError:
            if stop.is_set() or self._process is None:
                return None  # closed under it: the run is ending
            raise

    def close(self) -> None:
        """End the fit process of this run (a later run starts a new one)."""
        if self._process is not None:
            self._process.close()
            self._process = None

    def save(self) -> None:
        """Checkpoint the latest model, normalization included (on stop)."""
        if self._ensemble is not None and self.fitted_labels > 0:
            self.checkpoints.save_reward(self._ensemble, self.fitted_labels,
                                         self.state.timesteps)

    # ------------------------------------------------------------------ internals
    def _ensure_ensemble(self) -> RewardEnsemble:
        if self._ensemble is None:
            self._ensemble = self.new_ensemble()
        return self._ensemble

    def _adopt(self, report: FitReport, labels: int) -> None:
        """Publish, report and checkpoint the model a fit on ``labels`` labels gave."""
        ensemble = self._ensure_ensemble()
        if self.config.experimental.normalize_on == "labels":
            self._normalize_on_labels(ensemble)
        self.db.set_meta(RNG_KEY, self._rng.bit_generator.state)
        # Published first: an agent waiting for the initial fit starts on this model.
        self._publish()
        self.fitted_labels = labels
        self.state.add_fit(labels, dataclasses.replace(report, timesteps=self.state.timesteps))
        self.checkpoints.save_reward(ensemble, labels, self.state.timesteps)

    def _publish(self) -> None:
        assert self._ensemble is not None
        self._published = self._ensemble

    def _fit_in_child(
        self, ensemble: RewardEnsemble, normalization: tuple[np.ndarray, np.ndarray] | None,
        stop: threading.Event, patience: int | None,
    ) -> tuple[FitReport, int] | None:
        self.open()
        assert self._process is not None
        result = self._process.fit(ensemble.state_dict(), self._rng.bit_generator.state,
                                   normalization, stop, patience)
        if result is None:
            return None
        ensemble.load_state_dict(result.state)
        self._rng.bit_generator.state = result.rng_state
        return result.report, result.labels

    def _normalization_steps(
        self, buffer: RolloutBuffer | None,
    ) -> tuple[np.ndarray, np.ndarray] | None:
        """The steps r̂'s normalization statistics are computed on, as the model reads them.

        The agent's recent steps, and with ``normalize_on="recent+labels"`` as many steps of
        the labelled segments. Recent steps alone lose the scale of failure once the agent
        stops failing: then they are all alive and their spread in r̂ is stretched to unit
        std. On InvertedPendulum (50k steps, 100 labels) the agent reaches a balance and
        loses it again (held-out seeds 10–12: 213 / 156 / 280 at the end); with labelled steps
        mixed in, 257 / 1000 / 1000 (docs/results/quick.jsonl). Off by default until more
        seeds and tasks have measured it.
        """
        recent = buffer.recent_steps(self._norm_steps) if buffer is not None else None
        if recent is None or len(recent[0]) < 16:
            return None
        assert buffer is not None
        self._norm_at = buffer.total_steps
        obs, act, absorbing = recent
        if self.flag:
            obs = with_flag(obs, absorbing)
        if self.config.experimental.normalize_on != "recent+labels":
            return obs, act
        labelled = self._labelled_steps()
        if labelled is None:
            return obs, act
        # A fixed draw per label count: normalization must not use the fit's generator.
        rng = np.random.default_rng([self.config.seed, len(labelled[0])])
        pick = rng.choice(len(labelled[0]), size=min(len(obs), len(labelled[0])), replace=False)
        return np.concatenate([obs, labelled[0][pick]]), np.concatenate([act, labelled[1][pick]])

    def _normalize_on_labels(self, ensemble: RewardEnsemble) -> None:
        """Normalize r̂ on the labelled steps alone (``Config.normalize_on="labels"``).

        The window holds every labelled step, or a fixed sample of ``norm_window`` of
        them when there are more, and nothing else.
        """
        labelled = self._labelled_steps()
        if labelled is None:
            return
        n = len(labelled[0])
        # A fixed draw per label count: normalization must not use the fit's generator.
        rng = np.random.default_rng([self.config.seed, n])
        pick = rng.permutation(n)[:ensemble.norm_window]
        ensemble.update_normalization(labelled[0][pick], labelled[1][pick], replace=True)

    def _labelled_steps(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Every step of the trainable labelled segments (cached per label count)."""
        n = self.db.num_comparisons(trainable_only=True)
        if n == 0:
            return None
        if self._labelled is None or self._labelled[0] != n:
            from prefrl_nb.reward.features import segment_features

            left, right, _ = self.db.training_set()
            segs = segment_features(list(left) + list(right), self.flag)
            self._labelled = (n, np.concatenate([s.obs for s in segs]),
                              np.concatenate([s.actions for s in segs]))
        return self._labelled[1], self._labelled[2]


def _cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1
