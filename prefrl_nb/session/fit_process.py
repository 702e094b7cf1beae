"""Reward fitting in a process of its own, so that it never holds the agent's interpreter;
the agent's evaluations run there too, between fits.

A fit is thousands of small torch calls driven from Python; in a thread it would share the
interpreter lock with SB3's loop (see :mod:`prefrl_nb.session.child`).

The child reads the comparisons from the session's database itself (SQLite in WAL mode
lets another process read while this one writes), so only the reward model crosses the
pipe: the parent sends its current state with each request, the child fits it and sends
the new state back, its tensors as NumPy arrays (:func:`state_to_arrays`), which cross
without a copy in either process's pickle (:func:`prefrl_nb.session.pipe.send`).
The parent stays the one owner of the model: it publishes, normalizes and checkpoints.
A fit that finds a shared session's database server away says so in its reply, and the
parent raises the same :class:`~prefrl_nb.data.errors.ServerAwayError` a read of its own
would: it waits for the server and fits again (:mod:`prefrl_nb.session.outage`).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from prefrl_nb.data.errors import ServerAwayError
from prefrl_nb.data.postgres import PgConnections
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.reward.ensemble import RewardEnsemble
from prefrl_nb.reward.features import segment_features
from prefrl_nb.reward.training import FitReport
from prefrl_nb.session.child import Child

if TYPE_CHECKING:
    from torch import Tensor


def fit_epochs(n_labels: int, batch_size: int = 64) -> int:
    """Epochs per refit: about 200 gradient steps on small data (at most 100 epochs, so
    below one batch of labels 100 steps), 10 epochs on large."""
    return min(100, max(10, math.ceil(200 * batch_size / max(n_labels, 1))))


IMAGE_FIT_EPOCHS = 20
"""Images: epochs of a fit in full (the initial labels, lockstep) at most; an epoch of the
CNN costs what 100 of the MLP do (bench/bench_pixel_fit.py)."""
IMAGE_REFIT_EPOCHS = 8
"""Images: epochs of a refit beside the agent at most, warm from the previous fit ..."""
IMAGE_REFIT_PATIENCE = 1
"""... and stopped at the first epoch that does not improve the held-out loss."""
IMAGE_REFIT_PAIRS = 64
"""... each epoch on at most this many of a member's training pairs (drawn anew each epoch)
..."""
IMAGE_REFIT_HELD_OUT = 32
"""... its held-out loss on at most this many of its held-out pairs: a refit of the paper's
CNN then costs the same at 200 labels as at 2,000, where a pass over all of them grew by
~0.05 CPU-s an epoch with every label (bench/bench_pixel_fit.py)."""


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
    normalization: tuple[np.ndarray, np.ndarray] | None, patience: int | None = None,
    cancelled: Callable[[], bool] | None = None, epochs: int | None = None,
    cache: FrameCache | None = None,
) -> tuple[FitReport, int] | None:
    """Fit ``ensemble`` to every trainable comparison in ``db``; None if fewer than two.

    ``normalization``: recent steps (obs, actions) as the reward model reads them, for
    the normalization statistics after the fit. ``patience`` and ``cancelled``: early
    stopping, and stopping on request (see :meth:`RewardEnsemble.fit`). ``epochs``: at
    most this many; None: :func:`fit_epochs`. ``cache``: image segments' tensors kept
    from fit to fit (:class:`FrameCache`).

    Raises:
        prefrl_nb.reward.training.FitCancelled: ``cancelled()`` said so.
    """
    if cache is not None:
        return cache.fit(ensemble, db, rng, normalization, patience, cancelled, epochs)
    who: list[str] | None = None
    if ensemble.labeller_reliability:  # who gave each answer, read with the answers
        left, right, mu, who = db.training_set_with_labellers()
    else:
        left, right, mu = db.training_set()
    if len(mu) < 2:
        return None
    report = ensemble.fit(
        segment_features(left, flag), segment_features(right, flag), mu,
        epochs=epochs or fit_epochs(len(mu)), rng=rng, patience=patience, cancelled=cancelled,
        labellers=who,
    )
    if normalization is not None:
        ensemble.update_normalization(*normalization)
    return report, len(mu)


@dataclass(frozen=True)
class _Encoded:
    """One segment as a fit reads it."""

    obs: Tensor
    """Encoded observations, ``(k, C, H, W)`` uint8."""
    act: Tensor
    """Encoded actions, ``(k, A)``."""
    key_obs: np.ndarray
    """Its first and last observation, ``(2, *obs_shape)``: part of a pair's key."""
    key_act: np.ndarray
    """Its actions, ``(k, *act_shape)``: the rest of it."""
    true_return: float | None


class FrameCache:
    """Image segments decoded and encoded once, and kept as the tensors a fit reads.

    A fit reads every labelled segment; decoded from the database each time, an Atari
    segment is its deflated frames inflated again, its emulator states and its next
    observations (~1.7 MiB, where the net reads 25 × 4 pooled frames, 0.17 MiB with the
    small CNN). Segments of comparisons no longer in the training set (undone) are dropped.

    Args:
        refit_pairs: A refit beside the agent (one with ``patience``) trains each member on
            at most this many pairs an epoch and measures at most ``refit_held_out`` of
            its held-out ones (None: all; first and lockstep fits always read all).
    """

    def __init__(self, refit_pairs: int | None = IMAGE_REFIT_PAIRS,
                 refit_held_out: int | None = IMAGE_REFIT_HELD_OUT) -> None:
        self._items: dict[int, _Encoded] = {}
        self.refit_pairs, self.refit_held_out = refit_pairs, refit_held_out

    def __len__(self) -> int:
        return len(self._items)

    def fit(
        self, ensemble: RewardEnsemble, db: PreferenceDB, rng: np.random.Generator,
        normalization: tuple[np.ndarray, np.ndarray] | None, patience: int | None,
        cancelled: Callable[[], bool] | None, epochs: int | None,
    ) -> tuple[FitReport, int] | None:
        """:func:`fit_from_db` from the cache (without the absorbing flag: images)."""
        import torch

        from prefrl_nb.reward.encoding import Pairs
        from prefrl_nb.reward.ensemble import EncodedSegments
        from prefrl_nb.reward.splits import pair_keys

        who: list[str] | None = None
        if ensemble.labeller_reliability:
            left, right, mu, who = db.training_labellers()
        else:
            left, right, mu = db.training_ids()
        if len(mu) < 2:
            return None
        if not np.all(np.isfinite(mu)) or mu.min() < 0 or mu.max() > 1:
            raise ValueError("μ must lie in [0, 1]")
        ids = list(dict.fromkeys(np.concatenate([left, right]).tolist()))
        missing = [i for i in ids if i not in self._items]
        for i, seg in zip(missing, db.get_segments(missing), strict=True):
            o, a, _ = ensemble.encode(seg.obs, seg.actions)
            self._items[i] = _Encoded(o, a, seg.obs[[0, -1]].copy(),
                                      np.array(seg.actions), seg.true_return)
        keep = set(ids)
        for i in [i for i in self._items if i not in keep]:
            del self._items[i]
        items = self._items
        shapes = {(items[i].obs.shape, items[i].act.shape) for i in ids}
        if len(shapes) > 1:
            raise ValueError("left and right segments differ in length or shape")
        # Each segment once: the pairs index the fit's segments, which are also its list
        # of distinct segments (normalization window, return correlation).
        row = {i: n for n, i in enumerate(ids)}
        obs = torch.stack([items[i].obs for i in ids])
        act = torch.stack([items[i].act for i in ids])
        pairs = Pairs(obs, act, torch.tensor([row[i] for i in left.tolist()], dtype=torch.int64),
                      torch.tensor([row[i] for i in right.tolist()], dtype=torch.int64),
                      torch.as_tensor(mu, dtype=torch.float32))
        keys = pair_keys(*(np.stack([getattr(items[i], f) for i in side.tolist()])
                           for side, f in ((left, "key_obs"), (left, "key_act"),
                                           (right, "key_obs"), (right, "key_act"))))
        true = [items[i].true_return for i in ids]
        steps = EncodedSegments(
            obs, act, None if any(t is None for t in true) else np.asarray(true, dtype=np.float64))
        refit = patience is not None  # beside the agent
        if patience is not None:
            patience = min(patience, IMAGE_REFIT_PATIENCE)
        report = ensemble.fit_encoded(
            pairs, keys, steps, rng=rng, patience=patience, cancelled=cancelled,
            epochs=epochs or (IMAGE_FIT_EPOCHS if patience is None else IMAGE_REFIT_EPOCHS),
            labellers=who, epoch_pairs=self.refit_pairs if refit else None,
            held_out_pairs=self.refit_held_out if refit else None)
        if normalization is not None:
            ensemble.update_normalization(*normalization)
        return report, len(mu)


def fit_from_state(
    ensemble: RewardEnsemble, db: PreferenceDB, flag: bool, state: dict[str, Any],
    rng_state: Mapping[str, Any], normalization: tuple[np.ndarray, np.ndarray] | None,
    patience: int | None = None, cancelled: Callable[[], bool] | None = None,
    epochs: int | None = None, cache: FrameCache | None = None,
) -> FitResult | None:
    """:func:`fit_from_db` from a given model and generator state, as the fit process
    fits: ``ensemble`` is loaded with ``state`` first (and left fitted)."""
    ensemble.load_state_dict(state)
    return fit_loaded(ensemble, db, flag, rng_state, normalization, patience, cancelled,
                      epochs, cache)


def fit_loaded(
    ensemble: RewardEnsemble, db: PreferenceDB, flag: bool, rng_state: Mapping[str, Any],
    normalization: tuple[np.ndarray, np.ndarray] | None, patience: int | None = None,
    cancelled: Callable[[], bool] | None = None, epochs: int | None = None,
    cache: FrameCache | None = None,
) -> FitResult | None:
    """:func:`fit_from_state` of the state ``ensemble`` holds already."""
    rng = np.random.default_rng()
    rng.bit_generator.state = rng_state
    out = fit_from_db(ensemble, db, flag, rng, normalization, patience, cancelled, epochs,
                      cache)
    if out is None:
        return None
    report, labels = out
    return FitResult(report, ensemble.state_dict(), labels, dict(rng.bit_generator.state))


def state_to_arrays(state: dict[str, Any]) -> dict[str, Any]:
    """A reward model's state dict for the other process: its tensors as NumPy arrays
    (views of them), which cross the pipe out of band and are read in C at the other end
    (:func:`prefrl_nb.session.pipe.send`; ``torch.load`` with ``weights_only=True``
    unpickles in Python: ~1 ms a fit on Hopper, in the agent's interpreter)."""
    import torch

    return _map_leaves(state, lambda v: v.detach().cpu().numpy()
                       if isinstance(v, torch.Tensor) else v)


def state_from_arrays(state: dict[str, Any]) -> dict[str, Any]:
    """What :func:`state_to_arrays` gave, its arrays as tensors on the same memory."""
    import torch

    out: dict[str, Any] = _map_leaves(state, lambda v: torch.from_numpy(v)
                                      if isinstance(v, np.ndarray) else v)
    return out


def _map_leaves(value: Any, fn: Callable[[Any], Any]) -> Any:
    """``value`` with ``fn`` applied to everything that is not a dict, nested dicts kept."""
    if isinstance(value, dict):
        return {k: _map_leaves(v, fn) for k, v in value.items()}
    return fn(value)


_SERVER_AWAY = "server away"
"""A fit's reply that says the database server could not be reached, with its message."""


class FitProcess:
    """A child process that fits a reward ensemble on request.

    Args:
        db_path: The session's database (the child only reads it).
        ensemble_kwargs: Arguments of :class:`RewardEnsemble` (spaces and sizes).
        flag: Whether the reward model reads the absorbing-state flag.
    """

    def __init__(self, db_path: str, ensemble_kwargs: dict[str, Any], flag: bool) -> None:
        self._child = Child("prefrl-fit", "reward fitting", _Fitter,
                            (db_path, ensemble_kwargs, flag))
        self._lock = threading.Lock()  # one request at a time: fits and evaluations

    def fit(
        self, state: dict[str, Any], rng_state: Mapping[str, Any],
        normalization: tuple[np.ndarray, np.ndarray] | None, stop: threading.Event,
        patience: int | None = None,
    ) -> FitResult | None:
        """Fit the ensemble ``state`` to the database's comparisons.

        Returns:
            The result; None when ``stop`` was set first or there was too little data.

        Raises:
            prefrl_nb.session.child.ChildError: the fit raised (with the child's traceback), or
                the child died.
            ServerAwayError: the child could not read the labels: the session's database
                server cannot be reached.
        """
        with self._lock:
            done, payload = self._child.call(
                ("fit", state_to_arrays(state), dict(rng_state), normalization, patience), stop
            )
        if not done or payload is None:
            return None
        if payload[0] == _SERVER_AWAY:
            raise ServerAwayError(payload[1])
        report, data, labels, new_rng_state = payload
        return FitResult(report, state_from_arrays(data), labels, new_rng_state)

    def evaluate(
        self, policy: bytes, config: dict[str, Any], episodes: int, seed: int,
        stop: threading.Event,
    ) -> float | None:
        """Mean true return of ``policy`` (:func:`prefrl_nb.rl.evaluation.policy_bytes`) on
        the task of ``config`` (``Config.to_dict``), as ``evaluate_model`` gives it.
        Waits for a fit in progress. None when ``stop`` was set first.

        Raises:
            prefrl_nb.session.child.ChildError: the evaluation raised, or the child died.
        """
        with self._lock:
            done, payload = self._child.call(("evaluate", policy, config, episodes, seed), stop)
        return float(payload) if done else None

    def close(self) -> None:
        self._child.close()


class _Fitter:
    """The child's side: its own database connection and ensemble."""

    def __init__(self, db_path: str, ensemble_kwargs: dict[str, Any], flag: bool) -> None:
        self.ensemble = RewardEnsemble(**ensemble_kwargs)
        # Images: the fit's own tensors are kept (FrameCache), not the decoded segments.
        self.cache = FrameCache() if self.ensemble.reads_images else None
        self.db = (PreferenceDB(db_path, verify=False) if self.cache is None
                   else PreferenceDB(db_path, verify=False, cache_bytes=0))
        self.flag = flag
        self._evaluator: Any = None
        self._renew = False

    def __call__(self, request: tuple[Any, ...]) -> Any:
        if request[0] == "evaluate":
            return self._evaluate(*request[1:])
        _, data, rng_state, normalization, patience = request
        if self._renew:  # its pool may be waiting out the back-off of its reconnections
            self._renew = False
            if isinstance(self.db._connections, PgConnections):
                self.db._connections.renew()
        self.ensemble.load_state_dict(state_from_arrays(data))
        # Loaded (copied): the model as sent, its window's frames with it, is not kept
        # through the fit (the request is this process's own).
        data.clear()
        try:
            fitted = fit_loaded(self.ensemble, self.db, self.flag, rng_state, normalization,
                                patience, cache=self.cache)
        except ServerAwayError as err:
            self._renew = True
            return _SERVER_AWAY, str(err)
        if fitted is None:
            return None
        return fitted.report, state_to_arrays(fitted.state), fitted.labels, fitted.rng_state

    def _evaluate(self, policy: bytes, config: dict[str, Any], episodes: int, seed: int) -> float:
        # Imported at the first evaluation: a session that makes none starts no simulator.
        from prefrl_nb.config import Config
        from prefrl_nb.rl.evaluation import PolicyEvaluator

        if self._evaluator is None:
            self._evaluator = PolicyEvaluator()
        return self._evaluator(policy, Config.from_dict(config), episodes, seed)

    def close(self) -> None:
        self.db.close()
