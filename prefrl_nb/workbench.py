"""The workbench: one session of learning from preferences, with its worker threads.

It runs the paper's three processes at the same time:

1. **act** (thread ``rl``): the agent trains with stable-baselines3 on r̂, the current
   reward model's normalized prediction; the true reward only goes to plots.
2. **ask** (thread ``queries``): pairs of recent segments are chosen (most ensemble
   disagreement), stored, rendered to clips and queued for whoever labels.
3. **fit** (thread ``fit``, which drives a child process, see :mod:`prefrl_nb.fit_process`):
   the reward ensemble is refitted whenever new labels arrive and the fresh model is
   handed to the agent between rollouts.

A person (through :meth:`Workbench.answer`) and a synthetic teacher (:meth:`teach`) are
both just labellers: they answer queries through the same call, which returns only once
the label is committed to the session's database.
"""

from __future__ import annotations

import math
import os
import queue
import threading
import time
import traceback
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from prefrl_nb.config import Config
from prefrl_nb.database import PreferenceDB
from prefrl_nb.envs import default_segment_length, episode_limit, make_env
from prefrl_nb.reward_features import (
    reward_observation_space,
    segment_features,
    step_features,
    uses_failure_flag,
)
from prefrl_nb.segments import Comparison, Segment, check_labeller, label_to_mu
from prefrl_nb.workers import Workers

if TYPE_CHECKING:
    from prefrl_nb.fit_process import FitProcess
    from prefrl_nb.reward_model import FitReport, RewardEnsemble
    from prefrl_nb.teachers import SimulatedTeacher

os.environ.setdefault("MUJOCO_GL", "egl")

RECENT_SEGMENTS = 300
"""Segments kept for the predicted-vs-true scatter."""


class WorkbenchError(RuntimeError):
    """The session stopped because a worker failed; the message holds the traceback."""


@dataclass(frozen=True)
class ReadyQuery:
    """A pair ready to show: its segments and, when the env renders, its two clips."""

    id: int
    left: Segment
    right: Segment
    left_clip: bytes | None
    """H.264 MP4 of the left segment; same length and size as ``right_clip``."""
    right_clip: bytes | None
    fps: float
    """Playback rate of the clips."""
    disagreement: float | None
    """Ensemble disagreement (variance of P̂ across members): why the pair was asked."""
    clips_unavailable: str | None
    """Why no clips can be shown, or ``None`` when they exist."""
    true_preference: str | None
    """What the env's true reward says (``left``/``right``/``equal``), if it exists."""


@dataclass(frozen=True)
class Status:
    """A snapshot of the session."""

    phase: str
    """``created``, ``collecting``, ``waiting_for_labels``, ``training``, ``paused``,
    ``finished``, ``stopped`` or ``error``."""
    running: bool
    paused: bool
    timesteps: int
    total_timesteps: int
    fps: float
    """RL environment steps per second, recent."""
    labels: int
    """Comparisons answered (can't tell included)."""
    label_budget: int
    queue_depth: int
    """Pairs ready to be shown."""
    fit: FitReport | None
    true_pred_correlation: float | None
    """Correlation of predicted and true returns over recent segments."""
    human_agreement: float | None
    """How often a person's left/right answers agree with the true reward."""
    last_true_return: float | None
    error: str | None
    clips_unavailable: str | None


@dataclass(frozen=True)
class History:
    """Series for the live plots."""

    returns: tuple[tuple[int, float], ...]
    """(timestep, true return) of the agent's training episodes."""
    eval_returns: tuple[tuple[int, float], ...]
    """(timestep, mean true return) of deterministic evaluations."""
    baseline_returns: tuple[tuple[int, float], ...]
    """(timestep, true return) of RL on the true reward, when one was run."""
    labels: tuple[tuple[int, int], ...]
    """(timestep, labels so far)."""
    fits: tuple[tuple[int, FitReport], ...]
    """(labels at fit time, report)."""
    segment_returns: np.ndarray
    """(N, 2): predicted and true return of recent segments."""
    episode_rewards: np.ndarray
    """(T, 2): true and predicted reward per step along a recent episode."""
    has_true_reward: bool


class Workbench:
    """One session: database, reward ensemble, agent and worker threads.

    Args:
        config: The session's settings.
        db_path: The session's database file (created if missing). Checkpoints go to a
            folder beside it, ``<name>.ckpt``.

    Example:
        >>> wb = Workbench(Config(env_id="CartPole-v1"), db_path="runs/cartpole.sqlite")
        >>> wb.start(); wb.teach(PerfectTeacher()); wb.wait(labels=50)  # doctest: +SKIP
    """

    def __init__(self, config: Config, db_path: str | os.PathLike[str], *, _resume: bool = False):
        self.config = config
        self.db_path = Path(db_path)
        self.db_path.parent.mkdir(parents=True, exist_ok=True)
        probe = make_env(config)
        try:
            limit = episode_limit(probe)
            self.segment_length = config.segment_length or default_segment_length(probe)
            if limit is not None and self.segment_length > limit:
                raise ValueError(
                    f"segment_length {self.segment_length} is longer than {config.env_id}'s "
                    f"episode limit of {limit} steps; choose segment_length <= {limit}"
                )
            self.observation_space = probe.observation_space
            self._flag = uses_failure_flag(config.termination, probe.observation_space)
            self.action_space = probe.action_space
            modes = probe.metadata.get("render_modes", [])
            self._can_render = "rgb_array" in modes
        finally:
            probe.close()
        # Encoded at a whole number of frames per second.
        self.clip_fps = float(round(config.clip_fps or self.segment_length / 1.5))
        self.render_clips = self._can_render if config.render_clips is None else config.render_clips
        self.clips_unavailable: str | None = None
        if not self._can_render:
            self.clips_unavailable = (
                f"{config.env_id} cannot render images (no 'rgb_array' render mode), so no "
                "clips can be shown; a synthetic teacher can still answer."
            )
        self.db = PreferenceDB(self.db_path)
        saved = self.db.get_config()
        if saved is None:
            self.db.set_config(config.to_dict())
        elif not _resume:
            raise ValueError(
                f"{self.db_path} already holds a session; continue it with "
                f"Workbench.open({str(self.db_path)!r}) or choose a new db_path"
            )
        self.ckpt_dir = self.db_path.with_suffix(".ckpt")
        # One generator per thread: numpy generators are not thread-safe.
        query_seed, fit_seed = np.random.SeedSequence(config.seed).spawn(2)
        self._rng = np.random.default_rng(query_seed)
        self._fit_rng = np.random.default_rng(fit_seed)
        for rng, key in ((self._rng, "rng_state"), (self._fit_rng, "fit_rng_state")):
            state = self.db.get_meta(key)
            if state is not None:
                rng.bit_generator.state = state
        self._lock = threading.Lock()
        self._ready: queue.Queue[ReadyQuery] = queue.Queue()
        self._requeue_ids: deque[int] = deque()  # asked but not shown: render again first
        self._returned: deque[ReadyQuery] = deque()  # given back unanswered: show first
        self._outstanding: dict[int, ReadyQuery] = {}
        self._answered: dict[int, ReadyQuery] = {}  # comparison id -> query, for undo
        self._workers: Workers | None = None
        self._phase = "created"
        self._paused = threading.Event()
        self._teacher_stop = threading.Event()
        self._teacher_thread: threading.Thread | None = None
        self._timesteps = int(self.db.get_meta("timesteps", 0))
        self._fps = 0.0
        self._returns: deque[tuple[int, float]] = deque(self.db.get_meta("returns", []), 10_000)
        self._eval_returns: list[tuple[int, float]] = list(self.db.get_meta("eval_returns", []))
        self._label_history: list[tuple[int, int]] = list(self.db.get_meta("label_history", []))
        self._fits: list[tuple[int, FitReport]] = []
        self._segment_returns: deque[tuple[float, float]] = deque(maxlen=RECENT_SEGMENTS)
        self._human = [0, 0]  # agreeing, total
        self._error: str | None = None
        self._queries_made = self.db.num_queries()
        self._ensemble: RewardEnsemble | None = None  # owned by the fit thread
        self._published: RewardEnsemble | None = None  # read by the RL and query threads
        self._fitted_labels = -1
        self._rl_started = threading.Event()
        self._collected = threading.Event()  # the untrained policy's clips exist
        self._load_reward_checkpoint()

    # ------------------------------------------------------------------ public API
    @classmethod
    def open(cls, db_path: str | os.PathLike[str], **overrides: Any) -> Workbench:
        """Resume a saved session where it left off: every label and the latest models.

        Args:
            db_path: The session's database file.
            **overrides: Config fields to change (e.g. ``env_factory=...``, which is not
                saved, or a larger ``total_timesteps``).
        """
        path = Path(db_path)
        if not path.exists():
            raise FileNotFoundError(f"no session at {path}: check the path")
        with PreferenceDB(path) as db:
            saved = db.get_config()
        if saved is None:
            raise ValueError(f"{path} is a preference database without a session config")
        return cls(Config.from_dict(saved, **overrides), path, _resume=True)

    def start(self) -> Workbench:
        """Start the worker threads and return at once."""
        if self._workers is not None and self._workers.alive():
            raise RuntimeError("this workbench is already running; call stop() first")
        if self._error is not None:
            raise WorkbenchError(f"this session stopped with an error:\n{self._error}")
        self._phase = "collecting"
        self._paused.clear()
        workers = Workers(self._on_worker_error)
        self._workers = workers
        for pending in self.db.pending_queries():
            # Asked before a stop or crash: ask again first (rendered by the query thread).
            self._requeue_ids.append(pending.id)
        workers.spawn("fit", self._fit_loop)
        workers.spawn("queries", self._query_loop)
        workers.spawn("rl", self._rl_loop)
        return self

    def next_query(self, timeout: float | None = 0.0) -> ReadyQuery | None:
        """The next pair to judge, waiting up to ``timeout`` seconds; ``None`` if none."""
        with self._lock:
            if self._returned:
                q = self._returned.popleft()
                self._outstanding[q.id] = q
                return q
        try:
            q = self._ready.get_nowait() if timeout == 0 else self._ready.get(timeout=timeout)
        except queue.Empty:
            return None
        with self._lock:
            self._outstanding[q.id] = q
        return q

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
            prefrl_nb.database.AlreadyAnsweredError: the query has an answer already.
        """
        label_to_mu(label)
        check_labeller(labeller)
        comparison = self.db.answer(query_id, label, labeller, response_time)
        with self._lock:
            q = self._outstanding.pop(query_id, None)
            if q is not None:
                self._answered[comparison.id or -1] = q
                while len(self._answered) > 20:
                    self._answered.pop(next(iter(self._answered)))
                if (
                    labeller.startswith("human:") and q.true_preference in ("left", "right")
                    and label in ("left", "right")
                ):
                    self._human[0] += int(label == q.true_preference)
                    self._human[1] += 1
            self._label_history.append((self._timesteps, self.num_labels()))
        return comparison

    def undo(self, comparison_id: int) -> ReadyQuery | None:
        """Delete an answer; returns its pair, ready to be judged again, if still recent."""
        query = self.db.undo(comparison_id)
        with self._lock:
            q = self._answered.pop(comparison_id, None)
            self._label_history.append((self._timesteps, self.num_labels()))
            if q is not None:
                self._outstanding[q.id] = q
                return q
        if query is not None:
            self._requeue_ids.append(query.id)
        return None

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
        stop = threading.Event()
        self._teacher_stop = stop

        def run() -> None:
            try:
                answer_queries()
            except BaseException:  # noqa: BLE001 - a teacher's error must reach the person
                self._on_worker_error("teacher", traceback.format_exc())
                if self._workers is not None:
                    self._workers.stop_event.set()

        def answer_queries() -> None:
            done = 0
            while not stop.is_set() and (n is None or done < n):
                q = self.next_query(timeout=0.2)
                if q is None:
                    if self._workers is None or self._workers.stop_event.is_set():
                        break
                    continue
                self.answer(q.id, teacher.judge(q.left, q.right), labeller=teacher.labeller)
                done += 1
                if interval:
                    stop.wait(interval)

        self._teacher_thread = threading.Thread(target=run, name="prefrl-teacher", daemon=True)
        self._teacher_thread.start()

    def wait(
        self, *, labels: int | None = None, timesteps: int | None = None,
        timeout: float | None = None, finished: bool = False,
    ) -> bool:
        """Block until ``labels`` answers, ``timesteps`` RL steps, or the run finished.

        Returns:
            True when the condition was met, False on timeout or when the session ended
            before it could be.

        Raises:
            WorkbenchError: a worker failed.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if self._error is not None:
                raise WorkbenchError(f"the session stopped with an error:\n{self._error}")
            done = (
                (labels is None or self.num_labels() >= labels)
                and (timesteps is None or self._timesteps >= timesteps)
                and (not finished or self._phase == "finished")
            )
            if done:
                return True
            if self._phase in ("finished", "stopped"):
                return False
            if deadline is not None and time.monotonic() > deadline:
                return False
            time.sleep(0.05)

    def pause(self) -> None:
        """Pause RL (labelling and reward fitting go on)."""
        self._paused.set()

    def resume(self) -> None:
        """Resume RL after :meth:`pause`."""
        self._paused.clear()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop every thread (joined within ``timeout`` s) and checkpoint."""
        self._stop_teacher()
        self._paused.clear()
        if self._workers is not None:
            alive = self._workers.stop(timeout)
            if alive:
                raise RuntimeError(f"worker threads did not stop within {timeout} s: {alive}")
        if self._phase not in ("error", "finished", "created"):
            self._phase = "stopped"
        if self._ensemble is not None and self._fitted_labels > 0:
            # The latest normalization statistics, too (refreshed between fits).
            self._checkpoint_reward(self._ensemble, self._fitted_labels)
        self._save_meta()

    def close(self) -> None:
        """Stop and close the database."""
        self.stop()
        self.db.close()

    def __enter__(self) -> Workbench:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def num_labels(self) -> int:
        """Comparisons answered so far (can't tell included)."""
        return self.db.num_comparisons()

    def status(self) -> Status:
        """A snapshot for progress displays."""
        fit = self._fits[-1][1] if self._fits else None
        corr = _correlation(np.array(self._segment_returns)) if self._segment_returns else None
        human = self._human[0] / self._human[1] if self._human[1] else None
        running = self._workers is not None and bool(self._workers.alive())
        phase = "paused" if self._paused.is_set() and running else self._phase
        return Status(
            phase=phase, running=running, paused=self._paused.is_set(),
            timesteps=self._timesteps, total_timesteps=self.config.total_timesteps,
            fps=self._fps, labels=self.num_labels(), label_budget=self.config.label_budget,
            queue_depth=self._ready.qsize() + len(self._returned), fit=fit,
            true_pred_correlation=corr, human_agreement=human,
            last_true_return=self._returns[-1][1] if self._returns else None,
            error=self._error, clips_unavailable=self.clips_unavailable,
        )

    def history(self) -> History:
        """Series for the live plots."""
        seg = np.array(self._segment_returns, dtype=float).reshape(-1, 2)
        return History(
            returns=tuple(self._returns), eval_returns=tuple(self._eval_returns),
            baseline_returns=tuple(tuple(x) for x in self.db.get_meta("baseline_returns", [])),
            labels=tuple(self._label_history), fits=tuple(self._fits),
            segment_returns=seg, episode_rewards=self._episode_rewards(),
            has_true_reward=self.config.true_reward,
        )

    def panel(self, **kwargs: Any) -> Any:
        """The labelling panel for this session (a Jupyter widget).

        Keyword arguments go to :class:`prefrl_nb.panel.Panel`, over
        ``Config.panel_defaults``.
        """
        from prefrl_nb.panel import Panel

        return Panel(self, **{**self.config.panel_defaults, **kwargs})

    def requeue(self, query_id: int) -> bool:
        """Give back a pair taken with :meth:`next_query` but not answered (a closed panel).

        Returns:
            True if the pair was held and is queued again.
        """
        with self._lock:
            q = self._outstanding.pop(query_id, None)
            if q is None:
                return False
            self._returned.append(q)  # shown before newer pairs: it was asked first
        return True

    def evaluate(self, episodes: int = 5) -> float | None:
        """Mean true return of the latest saved policy, deterministic, on the env with its
        own termination (how RL on the true reward is scored); None before any policy."""
        from prefrl_nb.evaluation import evaluate_saved_policy

        return evaluate_saved_policy(self, episodes=episodes)

    # ------------------------------------------------------------------ internals
    def _set_phase(self, phase: str) -> None:
        if self._phase != "error":  # an error stays visible until the session restarts
            self._phase = phase

    def _on_worker_error(self, name: str, text: str) -> None:
        self._error = f"error in the {name} worker:\n{text}"
        self._phase = "error"

    def _stop_teacher(self) -> None:
        self._teacher_stop.set()
        thread = self._teacher_thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(5.0)
        self._teacher_thread = None

    def _allowed_queries(self) -> int:
        """How many queries the label schedule allows by now."""
        cfg = self.config
        initial = cfg.initial_labels
        if not self._rl_started.is_set():
            return initial if self._collected.is_set() else 0
        horizon = cfg.labels_done_at * cfg.total_timesteps
        # Decreasing rate: the number asked grows like √t until the budget is spent.
        frac = min(1.0, math.sqrt(max(self._timesteps, 0) / horizon))
        return min(cfg.label_budget, initial + math.ceil((cfg.label_budget - initial) * frac))

    def _episode_rewards(self) -> np.ndarray:
        ens = self._published
        steps = self._buffer.recent_episode() if hasattr(self, "_buffer") else None
        if not steps or ens is None:
            return np.zeros((0, 2))
        true = np.array([s.true_reward or 0.0 for s in steps])
        pred = ens.predict(*step_features(steps, self._flag))
        return np.stack([true, pred], axis=1)

    def _save_meta(self) -> None:
        self.db.set_meta("timesteps", self._timesteps)
        self.db.set_meta("returns", list(self._returns)[-2000:])
        self.db.set_meta("eval_returns", self._eval_returns)
        self.db.set_meta("label_history", self._label_history[-5000:])
        self.db.set_meta("rng_state", self._rng.bit_generator.state)
        self.db.set_meta("fit_rng_state", self._fit_rng.bit_generator.state)

    # ---- the reward model
    def _ensemble_kwargs(self) -> dict[str, Any]:
        cfg = self.config
        return {
            "observation_space": reward_observation_space(self.observation_space, self._flag),
            "action_space": self.action_space, "n_members": cfg.n_members,
            "hidden_sizes": cfg.reward_hidden_sizes, "dropout": cfg.reward_dropout,
            "lr": cfg.reward_lr, "seed": cfg.seed, "absorbing_flag": self._flag,
        }

    def _new_ensemble(self) -> RewardEnsemble:
        from prefrl_nb.reward_model import RewardEnsemble

        return RewardEnsemble(**self._ensemble_kwargs())

    def _publish(self, ensemble: RewardEnsemble) -> None:
        # The RL and query threads read a separate copy, replaced by one assignment, so a
        # fit in progress never changes the model they score with.
        copy = self._new_ensemble()
        copy.load_state_dict(ensemble.state_dict())
        self._published = copy

    def _load_reward_checkpoint(self) -> None:
        import torch

        ref = self.db.latest_checkpoint("reward")
        if ref is None:
            return
        path = self.resolve_path(ref["path"])
        ensemble = self._new_ensemble()
        ensemble.load_state_dict(torch.load(path, weights_only=True))
        self._ensemble = ensemble
        self._publish(ensemble)

    def resolve_path(self, path: str) -> Path:
        """A checkpoint path from the database (relative to the database's folder)."""
        p = Path(path)
        return p if p.is_absolute() else self.db_path.parent / p

    def _relative(self, path: Path) -> str:
        try:
            return str(path.relative_to(self.db_path.parent))
        except ValueError:
            return str(path)

    def _fit_loop(self, stop: threading.Event) -> None:
        import torch

        from prefrl_nb.fit_process import FitProcess

        torch.set_num_threads(1)
        if self._ensemble is None:
            self._ensemble = self._new_ensemble()
        ensemble = self._ensemble
        # Started now, so that it has imported torch by the time the first labels come.
        process = (
            FitProcess(str(self.db_path), self._ensemble_kwargs(), self._flag)
            if self.config.child_processes else None
        )
        last_norm = 0.0
        try:
            while not stop.is_set():
                n = self.db.num_comparisons(trainable_only=True)
                if n >= 2 and n != self._fitted_labels:
                    beside_rl = self._rl_started.is_set()
                    if process is not None:
                        fitted = self._fit_in(process, ensemble, stop)
                    else:
                        fitted = self._fit_here(ensemble)
                    if fitted is None:
                        stop.wait(0.2)
                        continue
                    report, labels = fitted
                    # Published first: RL, waiting for the initial fit, starts on this model.
                    self._publish(ensemble)
                    self._fitted_labels = labels
                    self._fits.append((labels, report))
                    self._checkpoint_reward(ensemble, labels)
                    if beside_rl and (process is None or _cores() <= 2):
                        # Fitting beside the agent takes at most half a core where the agent
                        # and the clip renderer need the rest (two cores), or where it shares
                        # the agent's interpreter (a thread). Labels that arrive meanwhile
                        # are all in the next fit. A fit that ran while RL waited for it
                        # (the initial labels) is followed at once by the next.
                        stop.wait(report.seconds)
                elif self._fitted_labels > 0 and time.monotonic() - last_norm > 5.0:
                    # Keep r̂'s scale tied to what the agent does now.
                    if self._update_normalization(ensemble):
                        self._publish(ensemble)
                    last_norm = time.monotonic()
                else:
                    stop.wait(0.2)
        finally:
            if process is not None:
                process.close()

    def _fit_here(self, ensemble: RewardEnsemble) -> tuple[FitReport, int] | None:
        from prefrl_nb.fit_process import fit_from_db

        return fit_from_db(ensemble, self.db, self._flag, self._fit_rng, self._recent_features())

    def _fit_in(
        self, process: FitProcess, ensemble: RewardEnsemble, stop: threading.Event,
    ) -> tuple[FitReport, int] | None:
        result = process.fit(
            ensemble.state_dict(), self._fit_rng.bit_generator.state,
            self._recent_features(), stop,
        )
        if result is None:
            return None
        ensemble.load_state_dict(result.state)
        self._fit_rng.bit_generator.state = result.rng_state
        return result.report, result.labels

    def _recent_features(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The agent's recent steps as the reward model reads them (for normalization)."""
        buffer = getattr(self, "_buffer", None)
        steps = buffer.recent_steps(4096) if buffer is not None else []
        if len(steps) < 16:
            return None
        return step_features(steps, self._flag)

    def _update_normalization(self, ensemble: RewardEnsemble) -> bool:
        features = self._recent_features()
        if features is None:
            return False
        ensemble.update_normalization(*features)
        return True

    def _checkpoint_reward(self, ensemble: RewardEnsemble, labels: int) -> None:
        import torch

        self.ckpt_dir.mkdir(parents=True, exist_ok=True)
        path = self.ckpt_dir / "reward_latest.pt"
        tmp = path.with_suffix(".tmp")
        torch.save(ensemble.state_dict(), tmp)
        os.replace(tmp, path)  # a crash mid-write never leaves a half file as "latest"
        self.db.add_checkpoint("reward", self._relative(path), self._timesteps, {"labels": labels})

    # ---- queries and clips
    def _query_loop(self, stop: threading.Event) -> None:
        import torch

        from prefrl_nb.query_selection import select_pairs

        torch.set_num_threads(1)
        renderer = None
        cfg = self.config
        k = self.segment_length
        try:
            while not stop.is_set():
                while self._requeue_ids and not stop.is_set():
                    qid = self._requeue_ids.popleft()
                    query = self.db.get_query(qid)
                    left, right = self.db.get_segments([query.left_id, query.right_id])
                    renderer = self._prepare(
                        renderer, qid, left, right, query.disagreement, stop
                    )
                buffer = getattr(self, "_buffer", None)
                want = min(cfg.prefetch - self._ready.qsize() - len(self._returned),
                           self._allowed_queries() - self._queries_made)
                if buffer is None or want <= 0 or buffer.episodes == 0:
                    stop.wait(0.05)
                    continue
                pool = buffer.sample(min(2 * want * cfg.oversampling, 200), k, self._rng)
                if len(pool) < 2:
                    stop.wait(0.05)
                    continue
                ens = self._published
                self._record_segment_returns(pool, ens)
                choices = select_pairs(
                    segment_features(pool, self._flag), want, ensemble=ens,
                    method=cfg.query_selection, oversampling=cfg.oversampling, rng=self._rng,
                )
                for choice in choices:
                    left, right = pool[choice.left], pool[choice.right]
                    left_id, right_id = self.db.add_segments([left, right])
                    query = self.db.add_query(
                        left_id, right_id, choice.disagreement,
                        max(left.timestep, right.timestep),
                    )
                    self._queries_made += 1
                    renderer = self._prepare(
                        renderer, query.id, left, right, choice.disagreement, stop
                    )
        finally:
            if renderer is not None:
                renderer.close()

    def _record_segment_returns(self, pool: list[Segment], ens: RewardEnsemble | None) -> None:
        if ens is None or pool[0].true_rewards is None or not self.config.true_reward:
            return
        features = segment_features(pool, self._flag)
        obs = np.concatenate([s.obs for s in features])
        act = np.concatenate([s.actions for s in features])
        pred = ens.predict(obs, act).reshape(len(pool), -1).sum(axis=1)
        for p, s in zip(pred, pool, strict=True):
            self._segment_returns.append((float(p), float(s.true_return or 0.0)))

    def _prepare(
        self, renderer: Any, query_id: int, left: Segment, right: Segment,
        disagreement: float | None, stop: threading.Event,
    ) -> Any:
        """Render a pair (in a child process, or in this thread, which then owns the
        renderer) and queue it. Returns the renderer, made on the first call."""
        left_clip = right_clip = None
        if self.render_clips and self.clips_unavailable is None:
            from prefrl_nb.clip_process import ClipProcess
            from prefrl_nb.clips import ClipRenderer, ClipsUnavailable, render_pair

            fps = round(self.clip_fps)
            try:
                if renderer is None:
                    w, h = self.config.clip_size
                    kind = ClipProcess if self.config.child_processes else ClipRenderer
                    renderer = kind(
                        self.config.env_id, width=w, height=h, env_kwargs=self.config.env_kwargs
                    )
                if isinstance(renderer, ClipProcess):
                    clips = renderer.render_pair(left, right, fps, stop)
                    if clips is None:
                        return renderer  # stopping: the query is asked again on restart
                    left_clip, right_clip = clips
                else:
                    left_clip, right_clip = render_pair(renderer, left, right, fps)
            except ClipsUnavailable as err:
                self.clips_unavailable = str(err)
        truth = None
        if (
            self.config.true_reward
            and left.true_rewards is not None and right.true_rewards is not None
        ):
            diff = float(left.true_rewards.sum() - right.true_rewards.sum())
            truth = "left" if diff > 0 else "right" if diff < 0 else "equal"
        self._ready.put(ReadyQuery(
            id=query_id, left=left, right=right, left_clip=left_clip, right_clip=right_clip,
            fps=self.clip_fps, disagreement=disagreement,
            clips_unavailable=self.clips_unavailable if left_clip is None else None,
            true_preference=truth,
        ))
        return renderer

    # ---- reinforcement learning
    def _rl_loop(self, stop: threading.Event) -> None:
        import torch

        from prefrl_nb.rl import SessionCallback, build_agent, build_vec_env, load_agent

        torch.set_num_threads(1)
        cfg = self.config
        venv, buffer, wrapper = build_vec_env(
            cfg, self.segment_length, self._on_episode, failure_flag=self._flag
        )
        self._buffer = buffer
        ref = self.db.latest_checkpoint("policy")
        if ref is not None:
            model = load_agent(cfg, self.resolve_path(ref["path"]), wrapper)
            self._timesteps = int(model.num_timesteps)
        else:
            model = build_agent(cfg, wrapper)
        try:
            if self.num_labels() < cfg.initial_labels or ref is None:
                self._collect_initial(model, wrapper, stop)
            self._collected.set()
            if cfg.wait_for_initial_labels:
                self._set_phase("waiting_for_labels")
                needed = min(cfg.initial_labels, self.config.label_budget)
                while not stop.is_set() and (
                    self.num_labels() < needed
                    or (self.db.num_comparisons(trainable_only=True) >= 2
                        and self._fitted_labels < self.db.num_comparisons(trainable_only=True))
                ):
                    stop.wait(0.05)
            if stop.is_set():
                return
            wrapper.set_predictor(self._published.predict if self._published else None)
            self._set_phase("training")
            self._rl_started.set()
            remaining = cfg.total_timesteps - int(model.num_timesteps)
            if remaining > 0:
                callback = SessionCallback(self, wrapper, stop)
                model.learn(
                    remaining, callback=callback, reset_num_timesteps=ref is None,
                    progress_bar=False,
                )
        finally:
            self._checkpoint_policy(model)
            venv.close()
        if not stop.is_set():
            # Only now: whoever waits for "finished" finds the final policy saved.
            self._set_phase("finished")

    def _collect_initial(self, model: Any, wrapper: Any, stop: threading.Event) -> None:
        """Run the untrained policy so the first labels have clips to be asked on."""
        cfg = self.config
        steps = min(cfg.buffer_steps, max(2048, cfg.initial_labels * self.segment_length))
        obs = wrapper.reset()
        for _ in range(steps):
            if stop.is_set():
                return
            action, _ = model.predict(obs, deterministic=False)
            obs, _, _, _ = wrapper.step(action)

    def _on_episode(self, true_return: float) -> None:
        self._returns.append((self._timesteps, true_return))

    def _checkpoint_policy(self, model: Any) -> None:
        self.ckpt_dir.mkdir(parents=True, exist_ok=True)
        path = self.ckpt_dir / "policy_latest.zip"
        tmp = self.ckpt_dir / "policy_tmp.zip"
        model.save(tmp)
        os.replace(tmp, path)
        self.db.add_checkpoint("policy", self._relative(path), int(model.num_timesteps))
        self._save_meta()


def _cores() -> int:
    """CPU cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _correlation(pairs: np.ndarray) -> float | None:
    if len(pairs) < 3:
        return None
    a, b = pairs[:, 0], pairs[:, 1]
    if a.std() < 1e-12 or b.std() < 1e-12:
        return None
    return float(np.corrcoef(a, b)[0, 1])
