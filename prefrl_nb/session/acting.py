"""Process 1 of the paper: the agent acts in the env and learns on r̂.

The agent is a stable-baselines3 algorithm (see :mod:`prefrl_nb.rl.agent`) whose VecEnv replaces
the env's reward by the published reward model's prediction, scored once per rollout. It
first runs untrained (or, with ``Config.explore_steps``, trains on novelty) so that the
first labels have clips to be asked on, then lets the session's turns
(:mod:`prefrl_nb.session.turns`) decide when it may train and, in lockstep, when it must
wait for a round of labels and its fit.
"""

from __future__ import annotations

import gc
import queue
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback

from prefrl_nb.config import Config
from prefrl_nb.data.errors import ServerAwayError
from prefrl_nb.rl.agent import (
    build_agent,
    build_vec_env,
    load_agent,
    observation_normalizers,
    update_observation_stats,
)
from prefrl_nb.rl.evaluation import EvalSchedule
from prefrl_nb.rl.learned_reward import LearnedRewardVecEnv, Predictor
from prefrl_nb.rl.rollouts import RolloutBuffer
from prefrl_nb.session.checkpoints import Checkpoints, Saved
from prefrl_nb.session.outage import ServerWatch
from prefrl_nb.session.state import SessionState

CHECK_EVERY = 8
"""The agent reports its progress, and looks whether it must wait (paused, the labeller
behind), every this many steps and at the end of each rollout: each look takes the
session state's locks, a few microseconds that every step paid before."""

RETURN_STATS_KEY = "agent_return_stats"
"""Meta key of the agent's running return statistics (``Config.scale_agent_reward``)."""

if TYPE_CHECKING:
    from prefrl_nb.session.turns import Turns


@dataclass(frozen=True)
class TrainingHooks:
    """What the SB3 callback may do to the session: these callables, nothing else."""

    predictor: Callable[[], Predictor | None]
    """The newest published r̂ (taken at the start of each rollout)."""
    before_rollout: Callable[[int, threading.Event], None]
    """Called with the timestep before each rollout (lockstep takes its turns here)."""
    hold: Callable[[], bool]
    """Whether RL must wait now (paused, or the labeller too far behind); asked every
    :data:`CHECK_EVERY` steps."""
    report: Callable[[int, float | None], None]
    """(timesteps, steps per second or None), every :data:`CHECK_EVERY` steps and at the
    end of each rollout."""
    evaluate: Callable[[int, BaseAlgorithm], None]
    """Evaluate the model's deterministic policy as it is at that timestep (the return is
    reported when known, see :class:`Evaluations`)."""
    checkpoint: Callable[[BaseAlgorithm], bool]
    """Save a checkpoint; False when none could be saved now (the next rollout's end tries
    again)."""
    explored: Callable[[threading.Event], None]
    """Called once, at the first rollout from ``explore_until`` on, if the agent explored:
    the initial labels are asked and r̂ takes over (``Config.explore_steps``)."""
    explore_until: int
    evaluations: Callable[[int], EvalSchedule]
    """The evaluation schedule of a run whose agent starts at that timestep."""
    checkpoint_every: float
    """Seconds between checkpoints."""


class SessionCallback(BaseCallback):
    """Connects SB3's loop to the session: reward swaps, turns, pause, evaluation, checkpoints."""

    def __init__(
        self, wrapper: LearnedRewardVecEnv, stop: threading.Event, hooks: TrainingHooks,
    ) -> None:
        super().__init__()
        self.wrapper = wrapper
        self.stop = stop
        self.hooks = hooks
        self._last_ckpt = time.monotonic()
        self._t0 = time.monotonic()
        self._n0 = 0
        self._trained_on: Any = None  # the last rollout's observations, for normalizers
        self._normalizes = False  # the policy standardizes its observations
        self._exploring = False  # rollouts are scored by novelty (Config.explore_steps)
        self._off_policy = False  # the agent replays steps (SAC, TD3)

    def _on_training_start(self) -> None:
        self._normalizes = bool(observation_normalizers(self.model))
        self._off_policy = hasattr(self.model, "replay_buffer")
        self._n0 = self.num_timesteps
        self._t0 = time.monotonic()
        self._exploring = self.num_timesteps < self.hooks.explore_until
        self._evals = self.hooks.evaluations(self.num_timesteps)

    def _on_rollout_start(self) -> None:
        if self._trained_on is not None:
            # After PPO trained on the last rollout with the statistics it was collected
            # with: only now may they change (Config.normalize_observations).
            update_observation_stats(self.model, self._trained_on)
            self._trained_on = None
        if self._exploring:
            if self.num_timesteps < self.hooks.explore_until:
                self.wrapper.begin_rollout()
                return
            self._exploring = False
            self.hooks.explored(self.stop)
            if self.stop.is_set():
                return  # the next step ends learn()
        self.hooks.before_rollout(self.num_timesteps, self.stop)
        # Between rollouts: the newest reward model scores the whole next rollout.
        self.wrapper.set_predictor(self.hooks.predictor())
        self.wrapper.begin_rollout()

    def _on_step(self) -> bool:
        if self.n_calls % CHECK_EVERY == 0:
            self._report()
            while not self.stop.is_set() and self.hooks.hold():
                self.stop.wait(0.05)
        if self._evals.due(self.num_timesteps):
            self.hooks.evaluate(self.num_timesteps, self.model)
        return not self.stop.is_set()

    def _report(self) -> None:
        elapsed = time.monotonic() - self._t0
        fps = None
        if elapsed > 1.0:
            fps = (self.num_timesteps - self._n0) / elapsed
            if elapsed > 10.0:
                self._t0, self._n0 = time.monotonic(), self.num_timesteps
        self.hooks.report(self.num_timesteps, fps)

    def _on_rollout_end(self) -> None:
        self._report()  # the steps since the last report: the count is exact between rollouts
        if self._off_policy:
            # An off-policy agent trains now, on replayed steps that its buffer scores when
            # sampled: with the model published now, never an older one.
            self.wrapper.set_predictor(self.hooks.predictor())
            self.wrapper.begin_rollout()
        elif self._normalizes:
            # SB3 gives the next rollout new arrays: this one stays as it is.
            self._trained_on = self.model.rollout_buffer.observations  # type: ignore[attr-defined]
        if self.logger.output_formats and not self._off_policy:  # only with a training log
            # The rewards PPO trains on (r̂, scaled, with SB3's time-limit bootstraps).
            rewards = self.model.rollout_buffer.rewards  # type: ignore[attr-defined]
            for name, value in (("mean", rewards.mean()), ("std", rewards.std()),
                                ("min", rewards.min()), ("max", rewards.max())):
                self.logger.record(f"reward/{name}", float(value))
        now = time.monotonic()
        if now - self._last_ckpt > self.hooks.checkpoint_every and self.hooks.checkpoint(
                self.model):
            self._last_ckpt = now


Remote = Callable[[bytes, int, int, threading.Event], "float | None"]
"""Evaluates a policy (:func:`prefrl_nb.rl.evaluation.policy_bytes`, episodes, seed) in
another process; None where it cannot (or was stopped)."""


class Evaluations:
    """The agent's deterministic evaluations, off its thread where another process can
    make them.

    The agent's thread only copies the policy (a millisecond for an MLP); a thread of its
    own, ``prefrl-eval``, sends the copy to ``remote`` (the fit process, between fits) and
    reports the return at the timestep the copy was taken, in order. Without ``remote``
    the agent's thread evaluates, as before. The returns are the same either way.

    Args:
        config: The task, ``eval_episodes`` and the seed (evaluations start from
            ``seed + 10_000``).
        report: Called with (timestep, mean return) of each evaluation.
        remote: Evaluates in another process, or None.
        on_error: Called with (name, traceback) if an evaluation fails.
    """

    def __init__(self, config: Config, report: Callable[[int, float], None],
                 remote: Remote | None, on_error: Callable[[str, str], object]) -> None:
        self.config = config
        self.report = report
        self.remote = remote
        self.on_error = on_error
        self._queue: queue.Queue[tuple[int, bytes] | None] = queue.Queue()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._failed = False

    def submit(self, timesteps: int, model: BaseAlgorithm) -> None:
        """Evaluate ``model``'s policy as it is now, at ``timesteps``."""
        from prefrl_nb.rl.evaluation import evaluate_model, policy_bytes

        cfg = self.config
        if self._failed:
            raise RuntimeError("an evaluation of the policy failed: the session's error has "
                               "its traceback")
        if self.remote is None:
            self.report(timesteps, evaluate_model(model, cfg, episodes=cfg.eval_episodes,
                                                  seed=cfg.seed + 10_000))
            return
        self._queue.put((timesteps, policy_bytes(model)))
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="prefrl-eval", daemon=True)
            self._thread.start()

    def finish(self, stop: threading.Event) -> None:
        """Wait until every evaluation asked for is reported (those still waiting when
        ``stop`` is set are dropped), then end the thread."""
        while self._queue.unfinished_tasks and not stop.is_set():
            stop.wait(0.02)
        self._stop.set()
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join(5.0)

    def _run(self) -> None:
        from prefrl_nb.rl.evaluation import PolicyEvaluator

        cfg = self.config
        here = None
        while True:
            item = self._queue.get()
            try:
                if item is None:
                    return
                if self._stop.is_set():
                    continue
                timesteps, policy = item
                assert self.remote is not None
                value = self.remote(policy, cfg.eval_episodes, cfg.seed + 10_000, self._stop)
                if value is None and not self._stop.is_set():
                    here = here or PolicyEvaluator()  # no process now: this thread
                    value = here(policy, cfg, cfg.eval_episodes, cfg.seed + 10_000)
                if value is not None:
                    self.report(timesteps, value)
            except BaseException:  # noqa: BLE001 - reaches the person as the session's error
                self.on_error("eval", traceback.format_exc())
                self._failed = True  # the agent's next submit raises: the session stops
                self._stop.set()
            finally:
                self._queue.task_done()


@contextmanager
def _frozen_heap() -> Iterator[None]:
    """While the agent trains, the objects that existed before it started (torch, SB3, the
    notebook's own: ~200,000 with a session open) are left out of the interpreter's full
    collections, which otherwise scan them all every few thousand steps (~9 ms per Hopper
    rollout in the agent's thread, ``bench/bench_profile.py``). Garbage is collected first,
    so none is kept, and everything is handed back to the collector afterwards."""
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


class Actor:
    """Runs the agent for one start of a session.

    Args:
        config: The session's settings.
        state: Where progress, episode returns and evaluations are reported.
        checkpoints: Where the policy is saved (and resumed from).
        buffer: This run's rollout buffer (made before any thread runs, so every process
            cuts segments from this run's steps).
        segment_length: Steps per segment.
        flag: Whether the reward model reads the absorbing-state flag.
        turns: When the agent may train (concurrently or in lockstep).
        hold: Whether RL must wait now (paused, or the labeller too far behind).
        remote_eval: Evaluates the policy in another process (see :class:`Evaluations`);
            None: in the agent's thread.
        tensorboard: The session's TensorBoard run folder, for SB3's own scalars; None:
            none are written.
        watch: Whether the session's database server can be reached
            (:mod:`prefrl_nb.session.outage`); None: a session in a file.
    """

    def __init__(
        self, config: Config, state: SessionState, checkpoints: Checkpoints,
        buffer: RolloutBuffer, *, segment_length: int, flag: bool, turns: Turns,
        hold: Callable[[], bool], remote_eval: Remote | None = None,
        tensorboard: Path | None = None, watch: ServerWatch | None = None,
    ) -> None:
        self.config = config
        self.state = state
        self.checkpoints = checkpoints
        self.buffer = buffer
        self.segment_length = segment_length
        self.flag = flag
        self.turns = turns
        self.hold = hold
        self.remote_eval = remote_eval
        self.tensorboard = tensorboard
        self.watch = watch or ServerWatch()
        self._wrapper: LearnedRewardVecEnv | None = None
        self.rollouts = 0
        """Rollouts started on r̂ in this run (each takes the newest published model)."""
        self.collected = threading.Event()
        """The untrained policy's steps exist: the initial queries can be cut."""
        self.started = threading.Event()
        """The agent trains on r̂ now."""

    def run(self, stop: threading.Event) -> None:
        import torch

        torch.set_num_threads(1)
        cfg = self.config
        venv, wrapper = build_vec_env(cfg, self.buffer, self.state.add_return,
                                      failure_flag=self.flag)
        self._wrapper = wrapper
        path = self.checkpoints.policy_path()
        saved_scale = self.checkpoints.db.get_meta(RETURN_STATS_KEY)
        if path is not None:
            model = load_agent(cfg, path, wrapper, tensorboard=self.tensorboard,
                               replay=self.checkpoints.replay_path())
            if saved_scale is not None:
                wrapper.load_scale_state(saved_scale)
            self.state.report_timesteps(int(model.num_timesteps))
        else:
            model = build_agent(cfg, wrapper, tensorboard=self.tensorboard)
        self.turns.open()
        evaluations = Evaluations(cfg, self.state.add_eval, self.remote_eval, self.state.fail)
        try:
            if int(model.num_timesteps) < cfg.experimental.explore_steps:
                # The labels wait until the agent has explored: asked on its clips.
                wrapper.set_exploring(True)
                self.state.set_phase("exploring")
            else:
                if self.state.labels < cfg.initial_labels or path is None:
                    self._collect_initial(model, wrapper, stop)
                self._begin_learning(stop)
                if stop.is_set():
                    return
            remaining = cfg.total_timesteps - int(model.num_timesteps)
            if remaining > 0:
                callback = SessionCallback(wrapper, stop, self._hooks(evaluations))
                with _frozen_heap():
                    model.learn(remaining, callback=callback,
                                reset_num_timesteps=path is None, progress_bar=False)
        finally:
            evaluations.finish(stop)  # before the fit process may close
            self.turns.close()
            self._last_checkpoint(model, stop)
            venv.close()
        if not stop.is_set():
            # Only now: whoever waits for "finished" finds the final policy saved.
            self.state.set_phase("finished")

    def _begin_learning(self, stop: threading.Event) -> None:
        """The initial labels (their clips are in the buffer now), then r̂ as the reward."""
        assert self._wrapper is not None
        self._wrapper.set_exploring(False)
        self.collected.set()
        self.turns.before_training(stop)
        if stop.is_set():
            return
        self._wrapper.set_predictor(self.turns.predictor())
        self.state.set_phase("training")
        self.started.set()

    def _hooks(self, evaluations: Evaluations) -> TrainingHooks:
        cfg = self.config
        return TrainingHooks(
            predictor=self.turns.predictor, before_rollout=self._before_rollout,
            hold=self.hold, report=self.state.report_timesteps,
            evaluate=evaluations.submit, checkpoint=self._checkpoint,
            explored=self._begin_learning, explore_until=cfg.experimental.explore_steps,
            evaluations=lambda timesteps: EvalSchedule(
                cfg, timesteps, evaluated=self.state.last_evaluated()),
            checkpoint_every=cfg.checkpoint_every,
        )

    def _before_rollout(self, timesteps: int, stop: threading.Event) -> None:
        self.turns.before_rollout(timesteps, stop)
        self.rollouts += 1

    def _collect_initial(self, model: Any, wrapper: LearnedRewardVecEnv,
                         stop: threading.Event) -> None:
        """Run the untrained policy so the first labels have clips to be asked on."""
        cfg = self.config
        steps = min(cfg.buffer_steps, max(2048, cfg.initial_labels * self.segment_length))
        obs = wrapper.reset()
        # The first statistics of Config.normalize_observations: the untrained policy's.
        seen: list[Any] | None = [obs] if observation_normalizers(model) else None
        for _ in range(steps):
            if stop.is_set():
                return
            action, _ = model.predict(obs, deterministic=False)
            obs, _, _, _ = wrapper.step(action)
            if seen is not None:
                seen.append(obs)
        if seen is not None:
            update_observation_stats(model, np.concatenate(seen))

    def _checkpoint(self, model: BaseAlgorithm) -> bool:
        """A checkpoint while the agent trains: its files, then their index and the
        session's progress in the database. False, with nothing written, while the
        database server cannot be reached: the agent trains on, and tries again at the end
        of a later rollout."""
        if self.watch.away:
            return False
        saved = self._write_files(model)
        try:
            self._record(saved)
        except ServerAwayError as err:
            self.watch.lost(err)
            return False
        return True

    def _last_checkpoint(self, model: BaseAlgorithm, stop: threading.Event) -> None:
        """The checkpoint at the end of a run: its files at once, their index once the
        database server can be reached (waited for, unless the session is stopping: the
        index then keeps the previous checkpoint's, and the files are newer)."""
        if self.watch.taken:
            return  # another runner holds the session: its checkpoints are not to be touched
        saved = self._write_files(model)
        self.watch.call(lambda: self._record(saved), stop)

    def _write_files(self, model: BaseAlgorithm) -> tuple[Saved | None, Saved]:
        # The replay buffer before the policy it goes with.
        saved = (self.checkpoints.write_replay(model), self.checkpoints.write_policy(model))
        # The agent reports its timesteps every few steps: saved with its own count, a
        # resumed session's status starts where the policy does.
        self.state.report_timesteps(int(model.num_timesteps))
        return saved

    def _record(self, saved: tuple[Saved | None, Saved]) -> None:
        if self._wrapper is not None and self._wrapper.scale_returns:
            self.checkpoints.db.set_meta(RETURN_STATS_KEY, self._wrapper.scale_state())
        self.checkpoints.record(*saved)
        self.checkpoints.save_progress(self.state.saved())
