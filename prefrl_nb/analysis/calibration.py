"""What a reward model predicts of stored segments, against what is known of them.

- **does the reward model know how sure to be?** :func:`predicted_preferences` gives the
  ensemble's P̂[left ≻ right] for stored pairs and :func:`reliability` bins it against the
  answers (a reliability diagram and its expected calibration error);
- **does it order segments as the true reward does?** :func:`predicted_returns` and
  :func:`return_correlation`.

Every function takes segments as they are stored in the database; the absorbing-state
flag the session's reward model reads (:mod:`prefrl_nb.reward.features`) is added here,
from the ensemble's own ``absorbing_flag``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from prefrl_nb.data.segments import Segment, label_to_mu
from prefrl_nb.reward.encoding import stack_segments
from prefrl_nb.reward.ensemble import RewardEnsemble
from prefrl_nb.reward.features import segment_features
from prefrl_nb.reward.stats import correlation


def _inputs(
    ensemble: RewardEnsemble, segments: Sequence[Segment],
) -> tuple[np.ndarray, np.ndarray]:
    """Stacked (obs, actions) of stored segments as ``ensemble`` reads them: (S, k, ...)."""
    if ensemble is None:
        raise ValueError("no reward model to score segments with: the session has not fitted "
                         "one yet (it stopped before its first fit); give it more labels and "
                         "wait for a fit (wb.status().fit), or pass a fitted RewardEnsemble")
    return stack_segments(segment_features(segments, ensemble.absorbing_flag))


def predicted_preferences(
    ensemble: RewardEnsemble, left: Sequence[Segment], right: Sequence[Segment],
) -> np.ndarray:
    """The ensemble's P̂[left ≻ right] per pair: the mean of its members' Bradley–Terry
    probabilities (without the random-answer term).

    Args:
        ensemble: A fitted reward ensemble (e.g. ``wb.reward_model``).
        left: Left segments as stored in the database, P of them, of one length.
        right: Right segments, likewise.

    Returns:
        P̂, shape ``(P,)``, float64.
    """
    lo, la = _inputs(ensemble, left)
    ro, ra = _inputs(ensemble, right)
    return ensemble.preference_probs(lo, la, ro, ra).mean(axis=0)


def answer_probability(p_hat: np.ndarray, noise: float) -> np.ndarray:
    """P[a labeller answers left] = (1 − noise) · P̂ + noise / 2: the model the ensemble is
    fitted with, where a labeller answers at random with probability ``noise``."""
    return (1.0 - noise) * np.asarray(p_hat, dtype=np.float64) + noise / 2.0


def answers_mu(labels: Sequence[str]) -> np.ndarray:
    """μ per answer (1 left, 0 right, 0.5 equal; NaN for can't tell), shape ``(n,)``."""
    return np.array([np.nan if (m := label_to_mu(lab)) is None else m for lab in labels])


@dataclass(frozen=True)
class Reliability:
    """Predicted probabilities against answer frequencies, in equal-width bins."""

    edges: np.ndarray
    """Bin edges, shape ``(B + 1,)``, from 0 to 1."""
    counts: np.ndarray
    """Pairs per bin, shape ``(B,)``."""
    predicted: np.ndarray
    """Mean predicted probability per bin, shape ``(B,)`` (NaN for an empty bin)."""
    observed: np.ndarray
    """Mean μ per bin, shape ``(B,)``: the frequency of ``left`` answers, an ``equal``
    counting one half (NaN for an empty bin)."""
    ece: float
    """Expected calibration error Σ_b (n_b / n) · |predicted_b − observed_b|."""


def reliability(p: np.ndarray, mu: np.ndarray, *, bins: int = 5) -> Reliability:
    """Bin predicted probabilities and compare each bin's mean with its answers' mean.

    Args:
        p: Predicted P[left ≻ right] per pair, shape ``(n,)``, in [0, 1].
        mu: The answers as μ, shape ``(n,)``; NaN entries ("can't tell") are left out.
        bins: Number of equal-width bins on [0, 1].
    """
    p, mu = np.asarray(p, dtype=np.float64), np.asarray(mu, dtype=np.float64)
    if p.shape != mu.shape or p.ndim != 1:
        raise ValueError(f"p and mu must be of one shape (n,), got {p.shape} and {mu.shape}")
    keep = ~np.isnan(mu)
    p, mu = p[keep], mu[keep]
    if len(p) == 0:
        raise ValueError("no answers to compare with: every μ is NaN (can't tell)")
    if np.any((p < 0) | (p > 1)):
        raise ValueError("predicted probabilities must lie in [0, 1]")
    edges = np.linspace(0.0, 1.0, bins + 1)
    # p = 1 falls in the last bin, not in a bin of its own.
    idx = np.minimum(np.searchsorted(edges, p, side="right") - 1, bins - 1)
    counts = np.bincount(idx, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        predicted = np.bincount(idx, weights=p, minlength=bins) / counts
        observed = np.bincount(idx, weights=mu, minlength=bins) / counts
    filled = counts > 0
    ece = float(np.sum(counts[filled] * np.abs(predicted[filled] - observed[filled])) / len(p))
    return Reliability(edges, counts, predicted, observed, ece)


def predicted_returns(ensemble: RewardEnsemble, segments: Sequence[Segment]) -> np.ndarray:
    """Predicted return Σ_t r̂(o_t, a_t) of stored segments (normalized r̂), shape ``(S,)``."""
    obs, act = _inputs(ensemble, segments)
    return ensemble.predict(obs, act).sum(axis=-1).astype(np.float64)


def return_correlation(ensemble: RewardEnsemble, segments: Sequence[Segment]) -> float:
    """Pearson correlation of predicted and true segment returns (NaN if either is
    constant or a segment has no true reward)."""
    true = [s.true_return for s in segments]
    if len(segments) < 2 or any(t is None for t in true):
        return math.nan
    r = correlation(predicted_returns(ensemble, segments), np.asarray(true, dtype=np.float64),
                    min_points=2)
    return math.nan if r is None else r
