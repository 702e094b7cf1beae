"""The workbench: one session of learning from preferences, the one public object.

It runs the paper's three processes (:mod:`prefrl_nb.session`):

1. **act** (:class:`~prefrl_nb.session.acting.Actor`): the agent trains with
   stable-baselines3 on r̂, the current reward model's normalized prediction; the true
   reward only goes to plots;
2. **ask** (:class:`~prefrl_nb.session.asking.QueryMaker`): pairs of recent segments are
   chosen (most ensemble disagreement), stored, rendered to clips and queued;
3. **fit** (:class:`~prefrl_nb.session.fitting.RewardFitter`, with a child process): the
   reward ensemble is refitted on the labels and handed to the agent between rollouts.

For a person they run at the same time (a thread each); with ``Config(lockstep=True)``
they take turns at fixed points, so a seeded session with a synthetic teacher is
reproducible (:mod:`prefrl_nb.session.turns`). A person (through :meth:`Workbench.answer`)
and a synthetic teacher (:meth:`Workbench.teach`) are both just labellers: they answer
through the same call, which returns only once the label is committed to the database.
"""

from __future__ import annotations

import os
import threading
import warnings
from pathlib import Path
from typing import TYPE_CHECKING, Any

from prefrl_nb.config import Config
from prefrl_nb.data import handout
from prefrl_nb.data.errors import AlreadyAnsweredError, ServerAwayError
from prefrl_nb.data.postgres import PgConnections, is_url, parse_url
from prefrl_nb.data.segments import Comparison, check_labeller, label_to_mu
from prefrl_nb.envs.make import is_atari, is_image_space, make_env
from prefrl_nb.reward.features import reward_observation_space
from prefrl_nb.reward.settings import ensemble_kwargs
from prefrl_nb.rl.agent import make_rollout_buffer, short_budget_warning
from prefrl_nb.session.acting import Actor
from prefrl_nb.session.allocator import share_one_arena
from prefrl_nb.session.asking import QueryMaker
from prefrl_nb.session.blocking import wait_for
from prefrl_nb.session.checkpoints import Checkpoints, NoPolicyError
from prefrl_nb.session.fitting import RewardFitter
from prefrl_nb.session.labellers import TeacherThread
from prefrl_nb.session.leases import take_leased
from prefrl_nb.session.opening import IMAGE_CACHE_BYTES as IMAGE_CACHE_BYTES  # its old path
from prefrl_nb.session.opening import open_database, probe_task, saved_config
from prefrl_nb.session.outage import ServerWatch
from prefrl_nb.session.pairs import PairQueue, ReadyQuery
from prefrl_nb.session.runner_lock import RunnerLock, ServerRunnerLock, SessionBusyError
from prefrl_nb.session.schedule import labeller_behind, queries_allowed
from prefrl_nb.session.state import RECENT_SEGMENTS, SessionState
from prefrl_nb.session.tensorboard import TensorBoardLog, require_tensorboard, run_folder
from prefrl_nb.session.turns import Concurrent, Lockstep
from prefrl_nb.session.views import History, Status, episode_rewards, predicted_returns
from prefrl_nb.session.workers import WorkbenchError, Workers

if TYPE_CHECKING:
    from matplotlib.figure import Figure
    from stable_baselines3.common.base_class import BaseAlgorithm

    from prefrl_nb.analysis.crowd import LabellerStats
    from prefrl_nb.reward.ensemble import RewardEnsemble
    from prefrl_nb.teachers.simulated import SimulatedTeacher


__all__ = [
    "RECENT_SEGMENTS", "History", "NoPolicyError", "ReadyQuery", "SessionBusyError",
    "Status", "Workbench", "WorkbenchError",
]


class Workbench:
    """One session: database, reward ensemble, agent and the processes that train them.

    Args:
        config: The session's settings.
        db_path: The session's database file (created if missing). Checkpoints go to a
            folder beside it, ``<name>.ckpt``. Or a session on a PostgreSQL server,
            ``postgresql://user:password@host/dbname?session=NAME``, that other kernels
            join to label (:func:`prefrl_nb.join`); its checkpoints go to ``NAME.ckpt`` in
            the working folder.

    Example:
        >>> wb = Workbench(Config(env_id="CartPole-v1"), db_path="runs/cartpole.sqlite")
        >>> wb.start(); wb.teach(PerfectTeacher()); wb.wait(labels=50)  # doctest: +SKIP
    """

    def __init__(self, config: Config, db_path: str | os.PathLike[str], *, _resume: bool = False):
        self.config = config
        shared = is_url(db_path)
        # db_path: the database file, or for a session on a server <working folder>/NAME,
        # from which its local files (checkpoints, TensorBoard run) are named. location:
        # where the database is, for messages (a URL without its password).
        if shared:
            _, session, self.location = parse_url(str(db_path))
            self.db_path = Path.cwd() / session
        else:
            self.db_path = Path(db_path)
            self.location = str(self.db_path)
        self.tensorboard_folder: Path | None = None
        """The session's TensorBoard run (``Config.tensorboard_log``), or None."""
        if config.tensorboard_log is not None:
            require_tensorboard()  # now, not in a worker
            self.tensorboard_folder = run_folder(config.tensorboard_log, self.db_path)
        self.db_path.parent.mkdir(parents=True, exist_ok=True)
        task = probe_task(config)
        self.segment_length = task.segment_length
        self.observation_space = task.observation_space
        self.action_space = task.action_space
        flag, can_render = task.flag, task.can_render
        self._step_nbytes = task.step_nbytes
        self.db = open_database(db_path if shared else self.db_path, config,
                                self.observation_space, resume=_resume,
                                location=self.location, shared=shared)
        self.ckpt_dir = self.db_path.with_suffix(".ckpt")
        # A server session's checkpoints are on this machine, not beside the database:
        # their paths are kept whole, so a runner started elsewhere finds them or says so.
        self.checkpoints = Checkpoints(self.db, self.db_path, relative=not shared)
        self._lock: RunnerLock | ServerRunnerLock = (
            ServerRunnerLock(self.db) if shared
            else RunnerLock(self.ckpt_dir / "runner.lock", self.db_path))
        self._state = SessionState(
            labels=self.db.num_comparisons(), queries_made=self.db.num_queries(),
            timesteps=int(self.db.get_meta("timesteps", 0)),
            returns=self.db.get_meta("returns", []),
            eval_returns=self.db.get_meta("eval_returns", []),
            label_history=self.db.get_meta("label_history", []),
            fits=SessionState.fits_from_saved(self.db.get_meta("fits", [])),
        )
        self._pairs = PairQueue()
        # Whether a shared session's server can be reached (inert on a file).
        self._watch = ServerWatch(self.location, config.server_away_seconds)
        self._flag = flag
        self._atari = is_atari(config.env_id) and config.env_factory is None
        # Pictures with no emulator to replay are their own clips.
        self._observation_clips = is_image_space(self.observation_space) and not self._atari
        self._fitter = RewardFitter(config, self.db, self._state, self.checkpoints,
                                    self.reward_model_kwargs(), flag, watch=self._watch)
        # Encoded at a whole number of frames per second.
        self.clip_fps = float(round(config.clip_fps or self.segment_length / 1.5))
        self._asker = QueryMaker(
            config, self.db, self._state, self._pairs, segment_length=self.segment_length,
            flag=flag, published=lambda: self._fitter.published, clip_fps=self.clip_fps,
            clips_unavailable=None if can_render or self._observation_clips else (
                f"{config.env_id} cannot render images (no 'rgb_array' render mode), so no "
                "clips can be shown; a synthetic teacher can still answer."
            ),
            clips_from_observations=self._observation_clips, watch=self._watch,
        )
        self._tensorboard: TensorBoardLog | None = None
        self._actor: Actor | None = None  # this run's agent (made by start())
        self._workers: Workers | None = None
        self._paused = threading.Event()
        self._teacher: TeacherThread | None = None
        self._baseline: tuple[tuple[Any, ...], ...] = ()  # History.baseline_returns

    # ------------------------------------------------------------------ public API
    @classmethod
    def open(cls, db_path: str | os.PathLike[str], **overrides: Any) -> Workbench:
        """Resume a saved session where it left off: every label and the latest models.

        Opening a session that runs elsewhere is allowed (to read its labels, status or
        export them); only :meth:`start` needs it to be stopped there.

        Args:
            db_path: The session's database file.
            **overrides: Config fields to change (e.g. ``env_factory=...``, which is not
                saved, or a larger ``total_timesteps``).
        """
        saved, where = saved_config(db_path)
        return cls(Config.from_dict(saved, **overrides), where, _resume=True)

    @property
    def render_clips(self) -> bool:
        """Whether queries get clips (the env renders, and the config asks for them)."""
        return self._asker.render_clips

    @property
    def clip_size(self) -> tuple[int, int]:
        """(width, height) of the clips: ``Config.clip_size``, or on Atari the screen at
        a whole scale of at least 2 (:func:`prefrl_nb.media.render.atari_clip_size`)."""
        if self._atari:
            from prefrl_nb.media.render import atari_clip_size

            return atari_clip_size(*self.config.clip_size)
        return self.config.clip_size

    @property
    def clips_unavailable(self) -> str | None:
        """Why no clips can be shown, or None."""
        return self._asker.clips_unavailable

    @property
    def lockstep(self) -> bool:
        """Whether the processes take turns (``Config.lockstep``, resolved)."""
        return self.config.uses_lockstep

    def start(self) -> Workbench:
        """Start training and return at once (the work runs in background threads).

        Raises:
            SessionBusyError: another workbench (in this process or another) runs this
                session now.
            WorkbenchError: the session stopped with an error before.
        """
        if self._workers is not None and self._workers.alive():
            raise RuntimeError("this workbench is already running; call stop() first")
        if self._state.error is not None:
            raise WorkbenchError(f"this session stopped with an error:\n{self._state.error}")
        if (short := short_budget_warning(self.config)) is not None:
            warnings.warn(short, UserWarning, stacklevel=2)
        self._lock.acquire()
        self._watch.reset()
        try:
            self._start_workers()
        except BaseException:
            self._lock.release()
            raise
        return self

    def _start_workers(self) -> None:
        cfg = self.config
        self._count_labels()
        self._state.set_phase("collecting")
        self._paused.clear()
        self._pairs.restart([q.id for q in self.db.pending_queries()])
        if is_image_space(self.observation_space):
            share_one_arena()  # before the threads: their freed frames kept in one place
        # Made here, before any thread, so every process cuts from this run's steps.
        buffer = make_rollout_buffer(cfg, self.segment_length, self._step_nbytes,
                                     image=is_image_space(self.observation_space))
        turns = (Lockstep if self.lockstep else Concurrent)(
            cfg, self.db, self._state, self._asker, self._fitter, buffer, self._watch)
        actor = Actor(cfg, self._state, self.checkpoints, buffer,
                      segment_length=self.segment_length, flag=self._flag, turns=turns,
                      hold=self._hold_rl,
                      remote_eval=self._fitter.evaluate if self._fitter.evaluates else None,
                      tensorboard=self.tensorboard_folder, watch=self._watch)
        self._actor = actor
        workers = Workers(self._state.fail)
        self._workers = workers
        lock = self._lock
        if isinstance(lock, ServerRunnerLock):
            # Keeps the runner's lock, and says when the server is away and back.
            server = self.db._connections
            assert isinstance(server, PgConnections)
            workers.spawn("server", lambda stop: self._watch.run(stop, lock, server))
        if self.tensorboard_folder is not None:
            self._tensorboard = TensorBoardLog(
                self.tensorboard_folder, self._state, self._pairs.depth,
                true_reward=cfg.true_reward, config=cfg.to_dict())
            workers.spawn("tensorboard", self._tensorboard.run)
        if not self.lockstep:
            workers.spawn("fit", lambda stop: self._fitter.run(
                stop, actor.buffer,
                # Beside the agent while it trains; once it has finished, labels that still
                # come are fitted in full, at once.
                lambda: actor.started.is_set() and self._state.phase != "finished",
                lambda: None if self._hold_rl() else actor.rollouts))
            workers.spawn("queries", lambda stop: self._asker.run(
                stop, actor.buffer, lambda: queries_allowed(
                    cfg, self._state.timesteps, rl_started=actor.started.is_set(),
                    collected=actor.collected.is_set())))
        workers.spawn("rl", actor.run)

    def next_query(
        self, timeout: float | None = 0.0, *, with_clips: bool = False,
        labeller: str = "human:user",
    ) -> ReadyQuery | None:
        """The next pair to judge, waiting up to ``timeout`` seconds; ``None`` if none.

        Args:
            timeout: Seconds to wait (None: until one is ready).
            with_clips: Only a pair whose clips are rendered, or cannot be (what a viewer
                shows). Clips are rendered only while a viewer is open
                (:meth:`add_viewer`) or with ``Config(render_clips=True)``.
            labeller: Who will judge it. On a shared session the pair is leased to them
                for ``Config.lease_seconds``, and a pair they answered already (the other
                copy of a second opinion) goes to others.
        """
        if not self._asker.shared:
            return self._pairs.take(timeout, viewable=with_clips)
        return take_leased(self._pairs, self.db, self._watch, labeller,
                           self.config.lease_seconds, timeout, with_clips)

    def add_viewer(self) -> None:
        """Say that a view showing clips is open (the panel does): from now on the next
        pairs get clips, rendered ahead of the person. Without a viewer, no clip is
        rendered: a synthetic teacher judges segments, not videos."""
        self._asker.viewer_opened()

    def remove_viewer(self) -> None:
        """The view of :meth:`add_viewer` closed."""
        self._asker.viewer_closed()

    def answer(
        self, query_id: int, label: str, *, labeller: str = "human:user",
        response_time: float | None = None,
    ) -> Comparison:
        """Record an answer; it is committed to the database before this returns.

        Args:
            query_id: ``ReadyQuery.id``.
            label: ``"left"``, ``"right"``, ``"equal"`` or ``"cant_tell"``.
            labeller: ``kind:name``, e.g. ``human:ana`` or ``teacher:perfect``.
            response_time: Seconds from showing the pair to the answer.

        Raises:
            prefrl_nb.data.errors.AlreadyAnsweredError: the query has an answer already.
        """
        label_to_mu(label)
        check_labeller(labeller)
        try:
            comparison = self.db.answer(query_id, label, labeller, response_time)
        except ServerAwayError as err:
            self._watch.lost(err)
            raise
        q = self._pairs.answered(query_id, comparison.id or -1)
        if (
            q is not None and labeller.startswith("human:")
            and q.true_preference in ("left", "right") and label in ("left", "right")
        ):
            self._state.human_answered(label == q.true_preference)
        try:
            labels = self.db.num_comparisons()
        except ServerAwayError as err:  # committed already: counted again once it is back
            self._watch.lost(err)
            labels = self._state.labels + 1
        self._state.labels_changed(labels)
        return comparison

    def _answer_patiently(self, query_id: int, label: str, **kwargs: Any) -> Comparison | None:
        """A synthetic teacher's answer, given again once the server is back if it was
        away (a person sees the error in the panel and answers again)."""
        again = False
        while True:
            try:
                return self.answer(query_id, label, **kwargs)
            except AlreadyAnsweredError:
                if not again:
                    raise
                self._pairs.discard({query_id})  # committed as the connection dropped
                return None
            except ServerAwayError:
                again = True
                workers = self._workers
                if not self._watch.wait(None if workers is None else workers.stop_event):
                    return None  # the session stops: the pair stays unanswered

    def undo(self, comparison_id: int) -> ReadyQuery | None:
        """Delete an answer; returns its pair, ready to be judged again, if still recent."""
        query = self.db.undo(comparison_id)
        self._state.labels_changed(self.db.num_comparisons())
        q = self._pairs.undone(comparison_id)
        if q is None and query is not None:
            self._pairs.render_again(query.id)
        return q

    def requeue(self, query_id: int) -> bool:
        """Give back a pair taken with :meth:`next_query` but not answered (a closed panel).

        Returns:
            True if the pair was held and is queued again.
        """
        if self._asker.shared:
            handout.release(self.db, None, [query_id])
        return self._pairs.give_back(query_id)

    def teach(
        self, teacher: SimulatedTeacher | None, *, n: int | None = None,
        interval: float = 0.0,
    ) -> None:
        """Let a synthetic teacher answer queries in a background thread.

        Args:
            teacher: The teacher, or ``None`` to stop the one answering now.
            n: Answer only the next ``n`` pairs, then stop.
            interval: Seconds to wait between answers (to mimic a person).
        """
        self._stop_teacher()
        if teacher is None:
            return
        who = teacher.labeller
        self._teacher = TeacherThread(
            teacher, take=lambda t: self.next_query(t, labeller=who),
            answer=self._answer_patiently,
            n=n, interval=interval,
            running=lambda: self._workers is not None and not self._workers.stop_event.is_set(),
            on_error=self._on_teacher_error,
        )

    def wait(
        self, *, labels: int | None = None, timesteps: int | None = None,
        timeout: float | None = None, finished: bool = False, progress: bool = True,
    ) -> bool:
        """Block until ``labels`` answers, ``timesteps`` RL steps, or the run finished.

        In a notebook the labelling panel stays live meanwhile: you can label while this
        cell runs (the kernel keeps handling the panel's messages).

        Args:
            progress: Show the agent's steps and the labels as progress bars (widgets in
                a notebook, text in a terminal), against ``timesteps`` and ``labels`` or
                the session's budgets.

        Returns:
            True when the condition was met, False on timeout or when the session ended
            before it could be.

        Raises:
            WorkbenchError: a worker failed.
        """
        return wait_for(self._state, labels=labels, timesteps=timesteps, timeout=timeout,
                        finished=finished, progress=progress,
                        total_timesteps=self.config.total_timesteps,
                        label_budget=self.config.label_budget)

    def pause(self) -> None:
        """Pause RL (labelling and reward fitting go on)."""
        self._paused.set()

    def resume(self) -> None:
        """Resume RL after :meth:`pause`."""
        self._paused.clear()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop every thread (joined within ``timeout`` s), checkpoint, release the session.

        A reward fit in progress is ended, in its child process or in a thread, and what it
        had not finished is discarded: the published model stays the last one fitted, and
        every acknowledged answer is in the database. It returns within a second or so.
        """
        self._stop_teacher()
        self._paused.clear()
        if self._workers is not None:
            alive = self._workers.stop(timeout)
            if alive:
                raise RuntimeError(f"worker threads did not stop within {timeout} s: {alive}")
        if self._state.phase not in ("error", "finished", "created"):
            self._state.set_phase("stopped")
        if self._tensorboard is not None:
            self._tensorboard.close()  # everything reported until the workers stopped
            self._tensorboard = None
        if self._lock.held:
            # Not while the server is away: the files and index of the last checkpoint
            # stand, and the normalization is computed again on the next start.
            self._watch.call(self._save_on_stop, None)
        self._lock.release()

    def _save_on_stop(self) -> None:
        self._fitter.save()  # the latest normalization statistics, too
        self.checkpoints.save_progress(self._state.saved())

    def close(self) -> None:
        """Stop and close the database."""
        self.stop()
        self.db.close()

    def __enter__(self) -> Workbench:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def num_labels(self) -> int:
        """Comparisons answered so far (can't tell included), those imported into
        :attr:`db` too (``wb.db.import_parquet``)."""
        if (self._workers is None or not self._workers.alive()) and not self.db.closed:
            try:
                self._count_labels()  # a running session's workers keep the count
            except ServerAwayError as err:  # the count last read, until it is back
                self._watch.lost(err)
        return self._state.labels

    def _count_labels(self) -> None:
        """Take up labels the database holds that the session has not counted (imported
        with ``wb.db.import_parquet`` or ``import_from``, with the queries they answered):
        the label budget counts them, as it counts a resumed session's."""
        labels = self.db.num_comparisons()
        if labels != self._state.labels:
            self._state.labels_changed(labels)
            self._state.queries_counted(self.db.num_queries())

    def status(self) -> Status:
        """A snapshot for progress displays."""
        p = self._state.progress()
        running = self._workers is not None and bool(self._workers.alive())
        paused = self._paused.is_set()
        return Status(
            phase="paused" if paused and running else p.phase, running=running, paused=paused,
            timesteps=p.timesteps, total_timesteps=self.config.total_timesteps, fps=p.fps,
            labels=p.labels, label_budget=self.config.label_budget,
            queue_depth=self._pairs.depth(), fit=p.last_fit,
            true_pred_correlation=self._state.segment_correlation(),
            human_agreement=p.human_agreement,
            # Where the task's reward is not the task (Config.true_reward=False), the env's
            # return is no measure of it: show none.
            last_true_return=p.last_true_return if self.config.true_reward else None,
            error=p.error, clips_unavailable=self.clips_unavailable, lockstep=self.lockstep,
            server_away=self._watch.notice(),
            explore_steps=self.config.experimental.explore_steps,
        )

    def history(self) -> History:
        """Series for the live plots."""
        s = self._state.series()
        if not self._watch.away:
            try:
                self._baseline = tuple(tuple(x) for x in self.db.get_meta("baseline_returns", []))
            except ServerAwayError as err:  # the last ones read, until it is back
                self._watch.lost(err)
        return History(
            returns=s.returns, eval_returns=s.eval_returns,
            baseline_returns=self._baseline,
            labels=s.labels, fits=s.fits, segment_returns=s.segment_returns,
            episode_rewards=episode_rewards(self._actor, self._fitter.published, self._flag),
            has_true_reward=self.config.true_reward,
        )

    def labellers(self) -> list[LabellerStats]:
        """Every labeller's answers, rate, agreement with the others on pairs both answered
        (``Config.overlap``) and with the published reward model, and a flag for those far
        below the rest, with the reason (:mod:`prefrl_nb.analysis.crowd`); ``stats_html``
        there shows it. With ``Experimental(labeller_reliability=True)``, also each
        labeller's flip rate ε as the published model learned it, and a flag for one far
        above the rest's.
        For pandas: ``pd.DataFrame(map(dataclasses.asdict, wb.labellers()))``."""
        from prefrl_nb.analysis.crowd import labeller_stats

        comparisons = self.db.comparisons()
        ensemble = self._fitter.published
        predicted = (None if ensemble is None
                     else predicted_returns(self.db, comparisons, ensemble, self._flag))
        noise = ensemble.labeller_noise() if ensemble is not None else {}
        return labeller_stats(comparisons, predicted, noise or None)

    def panel(self, **kwargs: Any) -> Any:
        """The labelling panel for this session (a Jupyter widget).

        Keyword arguments go to :class:`prefrl_nb.ui.panel.Panel`, over
        ``Config.panel_defaults``.
        """
        from prefrl_nb.ui.panel import Panel

        return Panel(self, **{**self.config.panel_defaults, **kwargs})

    def plot(self, *, dpi: int = 80) -> Figure:
        """The live plots as a matplotlib figure (for a static record in a notebook)."""
        from prefrl_nb.ui.plots import plot_figure

        return plot_figure(self.history(), dpi=dpi)

    @property
    def reward_model(self) -> RewardEnsemble | None:
        """The published reward ensemble (what the agent trains on now), or None.

        It is the session's own ensemble, not a copy: the session's later fits show in it.
        ``RewardEnsemble.predictor()`` keeps the model of one moment."""
        return self._fitter.published

    def reward_model_kwargs(self) -> dict[str, Any]:
        """Arguments of :class:`prefrl_nb.reward.ensemble.RewardEnsemble` for this session's
        spaces and settings (to fit one offline, e.g. with other settings)."""
        return ensemble_kwargs(self.config,
                               reward_observation_space(self.observation_space, self._flag),
                               self.action_space, self._flag)

    def evaluate(self, episodes: int = 5) -> float | None:
        """Mean true return of the latest saved policy, deterministic, on the env with its
        own termination (how RL on the true reward is scored); None before any policy."""
        from prefrl_nb.rl.evaluation import evaluate_saved_policy

        path = self.checkpoints.policy_path()
        if path is None:
            return None
        return evaluate_saved_policy(self.config, path, episodes=episodes)

    def agent(self) -> BaseAlgorithm:
        """The SB3 model of the latest saved policy, attached to a fresh env of the task
        (the env's own reward and termination): ``predict``, evaluate or save it.

        Raises:
            NoPolicyError: the session has not saved a policy yet.
        """
        from stable_baselines3.common.vec_env import DummyVecEnv

        from prefrl_nb.rl.agent import load_agent

        path = self.checkpoints.require_policy()
        return load_agent(self.config, path, DummyVecEnv([lambda: make_env(self.config)]))

    def video(
        self, path: str | os.PathLike[str], *, episodes: int = 1,
        size: tuple[int, int] = (320, 320), fps: float | None = None, seed: int | None = None,
    ) -> Path:
        """Write an MP4 of the latest saved policy acting on the true task.

        In a notebook, show it with ``IPython.display.Video(path, embed=True)``.

        Args:
            path: The file to write (folders are created).
            episodes: Episodes, one after the other.
            size: (width, height) in pixels.
            fps: Frames per second; default the env's own.
            seed: Seed of the first reset (default the session's seed + 30,000).

        Raises:
            NoPolicyError: the session has not saved a policy yet.
            prefrl_nb.media.render.ClipsUnavailable: the env cannot render images here.
        """
        from prefrl_nb.rl.video import record_video

        model = self.agent()
        try:
            return record_video(model, self.config, Path(path), episodes=episodes,
                                size=(int(size[0]), int(size[1])), fps=fps, seed=seed)
        finally:
            env = model.get_env()
            if env is not None:
                env.close()

    def resolve_path(self, path: str) -> Path:
        """A checkpoint path from the database (relative to the database's folder)."""
        return self.checkpoints.resolve(path)

    # ------------------------------------------------------------------ internals
    def _hold_rl(self) -> bool:
        """Whether RL must wait now: paused, or the labeller too far behind."""
        if self._paused.is_set():
            return True
        return labeller_behind(self.config, self._state.queries_made, self._state.labels)

    def _on_teacher_error(self, text: str) -> None:
        self._state.fail("teacher", text)
        if self._workers is not None:
            self._workers.stop_event.set()

    def _stop_teacher(self) -> None:
        if self._teacher is not None:
            self._teacher.stop()
            self._teacher = None
