"""Reward fitting in a process of its own, so that it never holds the agent's interpreter.

A fit is thousands of small torch calls driven from Python. In a thread it shares the
interpreter lock with SB3's loop, which is Python too: on two cores a fit thread cost the
agent about a third of its env steps (see docs/benchmarks.md). In a child process the
two run truly side by side.

The child reads the comparisons from the session's database itself (SQLite in WAL mode
lets another process read while this one writes), so only the reward model crosses the
pipe: the parent sends its current state with each request, the child fits it and sends
the new state back, serialized with ``torch.save`` and loaded with ``weights_only=True``.
The parent stays the one owner of the model: it publishes, normalizes and checkpoints.

Children are forked from a ``forkserver`` that has imported torch once, so starting one
takes milliseconds and never forks a process that runs threads. A child exits when its
parent goes away (the pipe closes), and ignores Ctrl-C, which is meant for the notebook.
"""

from __future__ import annotations

import io
import math
import multiprocessing
import signal
import threading
import traceback
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from prefrl_nb.database import PreferenceDB
from prefrl_nb.reward_features import segment_features
from prefrl_nb.reward_model import FitReport, RewardEnsemble

_POLL_S = 0.1


def fit_epochs(n_labels: int, batch_size: int = 64) -> int:
    """Epochs per refit: at least ~200 gradient steps on small data, 10 on large."""
    return min(100, max(10, math.ceil(200 * batch_size / max(n_labels, 1))))


@dataclass(frozen=True)
class FitResult:
    """What one fit gives back."""

    report: FitReport
    state: dict[str, Any]
    """The fitted ensemble's :meth:`RewardEnsemble.state_dict`."""
    labels: int
    """Trainable comparisons it was fitted on."""
    rng_state: dict[str, Any]
    """The fit generator's state afterwards (saved with checkpoints)."""


def fit_from_db(
    ensemble: RewardEnsemble, db: PreferenceDB, flag: bool, rng: np.random.Generator,
    normalization: tuple[np.ndarray, np.ndarray] | None,
) -> tuple[FitReport, int] | None:
    """Fit ``ensemble`` to every trainable comparison in ``db``; None if fewer than two.

    ``normalization``: recent steps (obs, actions) as the reward model reads them, for
    the normalization statistics after the fit.
    """
    left, right, mu = db.training_set()
    if len(mu) < 2:
        return None
    report = ensemble.fit(
        segment_features(left, flag), segment_features(right, flag), mu,
        epochs=fit_epochs(len(mu)), rng=rng,
    )
    if normalization is not None:
        ensemble.update_normalization(*normalization)
    return report, len(mu)


def state_to_bytes(state: dict[str, Any]) -> bytes:
    import torch

    buf = io.BytesIO()
    torch.save(state, buf)
    return buf.getvalue()


def state_from_bytes(data: bytes) -> dict[str, Any]:
    import torch

    state: dict[str, Any] = torch.load(io.BytesIO(data), weights_only=True)
    return state


class FitProcessError(RuntimeError):
    """The fitting process failed or died; the message says how."""


class FitProcess:
    """A child process that fits a reward ensemble on request.

    Args:
        db_path: The session's database (opened read-only in spirit: the child never
            writes to it).
        ensemble_kwargs: Arguments of :class:`RewardEnsemble` (spaces and sizes).
        flag: Whether the reward model reads the absorbing-state flag.
    """

    def __init__(self, db_path: str, ensemble_kwargs: dict[str, Any], flag: bool) -> None:
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload([__name__])
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(
            target=_serve, args=(child, db_path, ensemble_kwargs, flag),
            name="prefrl-fit", daemon=True,
        )
        self._proc.start()
        child.close()
        self._busy = False

    @property
    def pid(self) -> int | None:
        return self._proc.pid

    def fit(
        self, state: dict[str, Any], rng_state: Mapping[str, Any],
        normalization: tuple[np.ndarray, np.ndarray] | None, stop: threading.Event,
    ) -> FitResult | None:
        """Fit the ensemble ``state`` to the database's comparisons.

        Returns:
            The result; None when ``stop`` was set first or there was too little data.

        Raises:
            FitProcessError: the fit raised (with the child's traceback), or the child died.
        """
        self._conn.send(("fit", state_to_bytes(state), rng_state, normalization))
        self._busy = True
        while not self._conn.poll(_POLL_S):
            if stop.is_set():
                return None
            if not self._proc.is_alive():
                raise self._died()
        try:
            kind, payload = self._conn.recv()
        except (EOFError, OSError) as err:
            raise self._died() from err
        self._busy = False
        if kind == "error":
            raise FitProcessError(f"reward fitting failed (in its own process):\n{payload}")
        if payload is None:
            return None
        report, data, labels, new_rng_state = payload
        return FitResult(report, state_from_bytes(data), labels, new_rng_state)

    def _died(self) -> FitProcessError:
        self._busy = False
        self._proc.join(1.0)
        return FitProcessError(
            f"the reward-fitting process (pid {self._proc.pid}) died with exit code "
            f"{self._proc.exitcode}; the session's labels are safe in its database: "
            "reopen it with Workbench.open to go on"
        )

    def close(self, timeout: float = 2.0) -> None:
        """End the child: at once if it is idle, by signal if it is mid-fit."""
        if self._proc.is_alive() and not self._busy:
            try:
                self._conn.send(None)
            except (BrokenPipeError, OSError):
                pass
            self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.terminate()  # mid-fit: nothing of it is kept, the parent decides
            self._proc.join(timeout)
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(timeout)
        self._conn.close()


def _serve(conn: Any, db_path: str, ensemble_kwargs: dict[str, Any], flag: bool) -> None:
    """The child's loop: one fit per request until told to stop or the parent is gone."""
    import torch

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(1)
    db = PreferenceDB(db_path, verify=False)
    ensemble = RewardEnsemble(**ensemble_kwargs)
    try:
        while True:
            try:
                message = conn.recv()
            except (EOFError, OSError):
                return  # the parent is gone
            if message is None:
                return
            _, data, rng_state, normalization = message
            try:
                ensemble.load_state_dict(state_from_bytes(data))
                rng = np.random.default_rng()
                rng.bit_generator.state = rng_state
                out = fit_from_db(ensemble, db, flag, rng, normalization)
                if out is None:
                    reply: tuple[str, Any] = ("ok", None)
                else:
                    report, labels = out
                    reply = ("ok", (report, state_to_bytes(ensemble.state_dict()), labels,
                                    rng.bit_generator.state))
            except Exception:  # noqa: BLE001 - sent to the parent, which shows it
                reply = ("error", traceback.format_exc())
            try:
                conn.send(reply)
            except (BrokenPipeError, OSError):
                return
    finally:
        db.close()
