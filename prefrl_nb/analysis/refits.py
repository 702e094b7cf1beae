"""Offline refits: would other reward-model settings have fitted the same labels better?

:func:`fit_offline` fits a fresh ensemble on stored comparisons; :func:`cross_validate`
refits one setting with every pair predicted by a model that never saw it (the folds of
:func:`fold_of_pairs` keep two answers about one pair together).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from prefrl_nb.analysis.calibration import (
    answer_probability,
    predicted_preferences,
    reliability,
    return_correlation,
)
from prefrl_nb.data.codec import encode_segment
from prefrl_nb.data.segments import Segment
from prefrl_nb.reward.ensemble import RewardEnsemble
from prefrl_nb.reward.features import segment_features


def fit_offline(
    ensemble_kwargs: Mapping[str, Any], left: Sequence[Segment], right: Sequence[Segment],
    mu: np.ndarray, *, epochs: int, seed: int = 0, labellers: Sequence[str] | None = None,
) -> RewardEnsemble:
    """A fresh ensemble fitted from scratch on stored comparisons.

    On a session with ``Experimental(labeller_reliability=True)`` the ensemble learns each
    labeller's rate of flipped answers with r̂, as the live fit does, and needs to know who
    gave each answer: read both at once with ``db.training_set_with_labellers()``.

    Args:
        ensemble_kwargs: Arguments of :class:`RewardEnsemble`, e.g.
            ``{**wb.reward_model_kwargs(), "n_members": 1}``.
        left: Left segments as stored in the database (``db.training_set()[0]``).
        right: Right segments, likewise.
        mu: μ per pair, shape ``(P,)``.
        epochs: Passes over the data.
        seed: Seeds the bootstrap draws and the batch order.
        labellers: Who gave each answer, ``(P,)`` labeller ids; needed with
            ``labeller_reliability`` in ``ensemble_kwargs``, ignored without.

    Raises:
        ValueError: ``labeller_reliability`` without ``labellers`` (or as many as pairs).
    """
    ensemble = RewardEnsemble(**ensemble_kwargs)
    flag = ensemble.absorbing_flag
    ensemble.fit(segment_features(left, flag), segment_features(right, flag), mu,
                 epochs=epochs, rng=np.random.default_rng(seed), warm_start=False,
                 labellers=labellers)
    return ensemble


@dataclass(frozen=True)
class CrossValidation:
    """Out-of-fold predictions of one reward-model setting."""

    p_hat: np.ndarray
    """P̂[left ≻ right] of every pair by the model that did not see it, shape ``(P,)``."""
    p_answer: np.ndarray
    """The same with the random-answer term of the setting's ``noise``, shape ``(P,)``."""
    accuracy: float
    """Share of non-tie answers (μ ≠ ½) whose side P̂ predicts (P̂ = ½ counts as wrong)."""
    log_loss: float
    """Mean cross-entropy of ``p_answer`` against μ (lower is better)."""
    ece: float
    """Expected calibration error of ``p_answer`` (:func:`reliability`, 5 bins)."""
    return_correlation: float
    """Mean over folds of the correlation of predicted and true returns of the held-out
    pairs' segments (NaN without true rewards)."""


def fold_of_pairs(
    left: Sequence[Segment], right: Sequence[Segment], *, folds: int, seed: int = 0,
) -> np.ndarray:
    """Cut pairs into ``folds`` parts at random, keeping answers about one pair together.

    Two comparisons of the same two segments (by content, either way round) are one pair:
    a second opinion must not be tested by a model fitted on the first.

    Args:
        left: Left segments, P of them.
        right: Right segments, likewise.
        folds: Number of parts, at least 2 and at most the number of distinct pairs.
        seed: Seeds the shuffle.

    Returns:
        The part of every comparison, shape ``(P,)``, values in ``[0, folds)``; the parts'
        sizes in distinct pairs differ by at most one.
    """
    keys = [frozenset((encode_segment(a), encode_segment(b)))
            for a, b in zip(left, right, strict=True)]
    groups = list(dict.fromkeys(keys))  # distinct pairs, in first-seen order
    if folds < 2 or len(groups) < folds:
        raise ValueError(
            f"need at least 2 folds and one distinct pair per fold; got {folds} folds and "
            f"{len(groups)} distinct pairs"
        )
    order = np.random.default_rng(seed).permutation(len(groups))
    fold_of_group = {groups[g]: i % folds for i, g in enumerate(order)}
    return np.array([fold_of_group[k] for k in keys], dtype=np.int64)


def cross_validate(
    ensemble_kwargs: Mapping[str, Any], left: Sequence[Segment], right: Sequence[Segment],
    mu: np.ndarray, *, folds: int = 3, epochs: int, seed: int = 0,
    labellers: Sequence[str] | None = None,
) -> CrossValidation:
    """Fit one setting ``folds`` times, each time holding out a share of the pairs.

    The pairs are shuffled once with ``seed`` and cut into ``folds`` parts; every part is
    predicted by a model fitted on the others. Two answers about the same two segments
    (a second opinion) always fall in one part, so that no model is tested on a pair it
    was fitted on.

    Args:
        ensemble_kwargs: Arguments of :class:`RewardEnsemble`.
        left: Left segments as stored in the database, P of them.
        right: Right segments, likewise.
        mu: μ per pair, shape ``(P,)``, in [0, 1] (no "can't tell").
        folds: Parts, at least 2.
        epochs: Passes over the data per fit.
        seed: Seeds the split and every fit.
        labellers: Who gave each answer, ``(P,)``, as :func:`fit_offline` takes them (each
            fold's fit gets those of its pairs).
    """
    mu = np.asarray(mu, dtype=np.float64)
    n = len(mu)
    if labellers is not None and len(labellers) != n:
        raise ValueError(f"{len(labellers)} labellers for {n} comparisons: give one each")
    fold = fold_of_pairs(left, right, folds=folds, seed=seed)
    p_hat = np.full(n, np.nan)
    corrs = []
    noise = 0.0
    for f in range(folds):
        train, test = np.flatnonzero(fold != f).tolist(), np.flatnonzero(fold == f)
        model = fit_offline(
            ensemble_kwargs, [left[i] for i in train], [right[i] for i in train], mu[train],
            epochs=epochs, seed=seed + f,
            labellers=None if labellers is None else [labellers[i] for i in train],
        )
        test_left, test_right = [left[i] for i in test.tolist()], [right[i] for i in test.tolist()]
        p_hat[test] = predicted_preferences(model, test_left, test_right)
        corrs.append(return_correlation(model, test_left + test_right))
        noise = model.noise
    p_answer = answer_probability(p_hat, noise)
    decided = mu != 0.5
    accuracy = float(np.mean((p_hat[decided] > 0.5) == (mu[decided] > 0.5)))
    q = np.clip(p_answer, 1e-12, 1 - 1e-12)
    log_loss = float(np.mean(-(mu * np.log(q) + (1 - mu) * np.log(1 - q))))
    return CrossValidation(
        p_hat=p_hat, p_answer=p_answer, accuracy=accuracy, log_loss=log_loss,
        ece=reliability(p_answer, mu).ece,
        return_correlation=float(np.nanmean(corrs)) if np.any(np.isfinite(corrs)) else math.nan,
    )
