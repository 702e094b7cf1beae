"""The session's TensorBoard run (``Config.tensorboard_log``): what it reports, as scalars.

One run folder per session, ``<tensorboard_log>/<database name>``. Two writers share it:
the agent's SB3 logger (``train/*``, ``time/fps``, and ``reward/*``, the r̂ of each rollout;
see :func:`prefrl_nb.rl.agent.build_agent`) and this module's :class:`TensorBoardLog`,
which a thread of the session calls every few seconds with what the session reported
since the last call (:meth:`prefrl_nb.session.state.SessionState.news`). It reads; it
never waits on the agent, so a lockstep session repeats to the last digit with or without
a log. A resumed session writes new event files into the same folder, continuing at its
own timesteps: TensorBoard shows one run.

Every scalar's step is the agent's timestep at which it happened; the tags are listed in
``docs/tensorboard.md``. The true-reward tags are left out where the task's reward is not the
task (``Config.true_reward=False``).
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from prefrl_nb.session.state import Cursor, SessionState

if TYPE_CHECKING:
    from torch.utils.tensorboard import SummaryWriter

WRITE_EVERY = 5.0
"""Seconds between writes (and one when the session stops)."""


def run_folder(tensorboard_log: str | Path, db_path: str | Path) -> Path:
    """The session's run folder: ``<tensorboard_log>/<database file name without suffix>``."""
    return Path(tensorboard_log) / Path(db_path).stem


def require_tensorboard() -> None:
    """Raise now, in the caller's thread, what the first write would raise later.

    Raises:
        ImportError: the ``tensorboard`` package is missing, with the command that installs it.
    """
    try:
        import tensorboard  # noqa: F401
    except ImportError as e:
        raise ImportError(
            "Config.tensorboard_log writes TensorBoard event files, which needs the "
            "'tensorboard' package: pip install 'prefrl-nb[tensorboard]' (or set "
            "tensorboard_log=None)"
        ) from e


class TensorBoardLog:
    """Writes what a session reports to its TensorBoard run.

    Args:
        folder: The run folder (:func:`run_folder`).
        state: The session's state; only what it reports from now on is written (a
            resumed session's earlier series were written by its earlier runs).
        queue_depth: Pairs ready to be shown, now.
        true_reward: Whether the task's own reward measures the task (else no
            true-reward tags).
        config: Written once as text (``config``), for the record.
    """

    def __init__(
        self, folder: Path, state: SessionState, queue_depth: Callable[[], int], *,
        true_reward: bool = True, config: dict[str, Any] | None = None,
    ) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.folder = Path(folder)
        self.state = state
        self.queue_depth = queue_depth
        self.true_reward = true_reward
        _, self._cursor = state.news(Cursor())  # from now on
        self._last_step = -1
        self._writer: SummaryWriter | None = SummaryWriter(str(self.folder), flush_secs=30)
        self._lock = threading.Lock()  # the thread's writes and the final one on stop
        if config is not None:
            self._writer.add_text("config", "```\n" + json.dumps(config, indent=1, default=str)
                                  + "\n```", global_step=max(0, state.timesteps))

    def run(self, stop: threading.Event) -> None:
        """Write every :data:`WRITE_EVERY` seconds until ``stop`` is set (a session worker)."""
        while not stop.wait(WRITE_EVERY):
            self.write()

    def write(self) -> None:
        """Write what was reported since the last write, and flush it to disk."""
        with self._lock:
            writer = self._writer
            if writer is None:
                return
            news, self._cursor = self.state.news(self._cursor)
            scalar = writer.add_scalar
            for t, n in news.labels:
                scalar("session/labels", n, t)
            for n, r in news.fits:
                t = news.timesteps if r.timesteps is None else r.timesteps
                for tag, value in (("train_loss", r.train_loss), ("val_loss", r.val_loss),
                                   ("val_accuracy", r.val_accuracy), ("seconds", r.seconds),
                                   ("labels", n)):
                    if _finite(value):
                        scalar(f"fit/{tag}", value, t)
                if self.true_reward and _finite(r.return_correlation):
                    scalar("fit/return_correlation", r.return_correlation, t)
            if self.true_reward:
                for t, value in news.eval_returns:
                    scalar("eval/true_return", value, t)
                for t, value in news.returns:
                    scalar("episode/true_return", value, t)
            if news.timesteps > self._last_step:  # once per step: not while paused
                t = self._last_step = news.timesteps
                scalar("session/queries_asked", news.queries_made, t)
                scalar("session/queue_depth", self.queue_depth(), t)
                if news.fps > 0:
                    scalar("session/steps_per_second", news.fps, t)
                correlation = self.state.segment_correlation() if self.true_reward else None
                if _finite(correlation):
                    scalar("session/segment_correlation", correlation, t)
            writer.flush()

    def close(self) -> None:
        """Write what is left and close the event file (later writes do nothing)."""
        self.write()
        with self._lock:
            if self._writer is not None:
                self._writer.close()
                self._writer = None


def _finite(value: float | None) -> bool:
    return value is not None and math.isfinite(value)
