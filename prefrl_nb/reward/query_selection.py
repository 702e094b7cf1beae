"""Which pairs of segments to ask about (paper §2.2.4).

Many candidate pairs are drawn from recent segments; every ensemble member predicts
P̂[left ≻ right] for each, and the pairs on which the members disagree most (the highest
variance of P̂ across members) become queries. Random selection stays available: the
paper's ablations show it sometimes does as well.

Each segment's predicted return is computed once per member, so scoring a candidate pair
costs one subtraction and a sigmoid, vectorized over all candidates.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from prefrl_nb.data.segments import Segment
from prefrl_nb.reward.encoding import stack_segments
from prefrl_nb.reward.ensemble import RewardEnsemble
from prefrl_nb.reward.loss import preference_probability

Method = Literal["disagreement", "random"]
METHODS: tuple[Method, ...] = ("disagreement", "random")


@dataclass(frozen=True)
class PairChoice:
    """One pair chosen to be asked about."""

    left: int
    """Index of the left segment in the candidate list."""
    right: int
    """Index of the right segment (never equal to ``left``)."""
    disagreement: float | None
    """Variance of P̂[left ≻ right] across ensemble members; ``None`` without a model."""


def _variance_of_probs(returns: np.ndarray, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """Variance across members of sigmoid(R̂_left − R̂_right).

    Args:
        returns: Predicted returns per member, shape ``(M, S)``.
        left: Segment indices, shape ``(P,)``; ``right`` alike.

    Returns:
        Shape ``(P,)``.
    """
    return preference_probability(returns[:, left] - returns[:, right]).var(axis=0)


def disagreement(
    ensemble: RewardEnsemble, left: Sequence[Segment], right: Sequence[Segment],
) -> np.ndarray:
    """Variance across ensemble members of P̂[left ≻ right] for each pair.

    Args:
        ensemble: The reward model.
        left: Left segments, P of them; ``right`` the same count.

    Returns:
        Disagreement per pair, shape ``(P,)``, float64, each in [0, 0.25].
    """
    if len(left) != len(right):
        raise ValueError(f"{len(left)} left segments but {len(right)} right ones")
    lo, la = stack_segments(left, what="left segments")
    ro, ra = stack_segments(right, what="right segments")
    probs = ensemble.preference_probs(lo, la, ro, ra)  # (M, P)
    return probs.var(axis=0)


def _unrank_pairs(ranks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pair number r ↦ (i, j) with i < j, numbering pairs by j then i: r = j(j−1)/2 + i."""
    j = np.floor((1.0 + np.sqrt(1.0 + 8.0 * ranks)) / 2.0).astype(np.int64)
    # Float rounding can put j one off near a triangular number; fix it exactly.
    j = np.where(j * (j - 1) // 2 > ranks, j - 1, j)
    j = np.where((j + 1) * j // 2 <= ranks, j + 1, j)
    i = ranks - j * (j - 1) // 2
    return i, j


def candidate_pairs(
    n_segments: int, n_candidates: int, rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Distinct unordered pairs of different segments, each in random left/right order.

    Args:
        n_segments: S ≥ 2.
        n_candidates: How many pairs wanted; capped at S(S−1)/2, all of them.
        rng: Source of randomness.

    Returns:
        ``left`` and ``right`` indices, each of shape ``(min(n_candidates, S(S−1)/2),)``.
    """
    total = n_segments * (n_segments - 1) // 2
    count = min(n_candidates, total)
    ranks = rng.choice(total, size=count, replace=False)
    i, j = _unrank_pairs(ranks.astype(np.int64))
    # Which segment is shown on the left should carry no information (e.g. its age).
    swap = rng.random(count) < 0.5
    return np.where(swap, j, i), np.where(swap, i, j)


def select_pairs(
    segments: Sequence[Segment], n: int, *, ensemble: RewardEnsemble | None,
    method: Method = "disagreement", oversampling: int = 10, rng: np.random.Generator,
    member_returns: np.ndarray | None = None,
) -> list[PairChoice]:
    """Choose ``n`` pairs of segments to ask about.

    ``disagreement`` draws ``oversampling · n`` distinct candidate pairs and keeps the ``n``
    with the highest variance of P̂ across members; ``random`` keeps ``n`` candidates at
    random (still scored, for the record, when a model exists). Without a model
    (``ensemble=None``) selection is random and every score is ``None``.

    Args:
        segments: Candidate segments, all of one length and shape when a model scores them.
        n: Pairs wanted; fewer come back only when fewer distinct pairs exist.
        ensemble: The reward model, or ``None`` before one exists.
        method: ``"disagreement"`` or ``"random"``.
        oversampling: Candidate pairs considered per pair wanted.
        rng: Source of randomness.
        member_returns: Each member's raw return of every segment ``(M, S)``, where the
            caller has them already (:meth:`RewardEnsemble.segment_scores`); None: the
            ensemble scores the segments here.

    Returns:
        Chosen pairs, highest disagreement first for ``disagreement``.
    """
    if method not in METHODS:
        raise ValueError(f"unknown query selection method {method!r}: use one of {METHODS}")
    if n < 1:
        raise ValueError(f"n must be at least 1 pair, got {n}")
    if oversampling < 1:
        raise ValueError(f"oversampling must be at least 1, got {oversampling}")
    if len(segments) < 2:
        raise ValueError(
            f"need at least 2 segments to form a pair, got {len(segments)}; "
            "collect more of the agent's steps first"
        )
    want = n * oversampling if (method == "disagreement" and ensemble is not None) else n
    left, right = candidate_pairs(len(segments), want, rng)
    scores: np.ndarray | None = None
    if ensemble is not None:
        if member_returns is None:
            obs, act = stack_segments(segments, what="candidate segments")
            member_returns = ensemble.segment_returns(obs, act)
        elif member_returns.shape != (ensemble.n_members, len(segments)):
            raise ValueError(f"member_returns has shape {member_returns.shape}, expected "
                             f"({ensemble.n_members}, {len(segments)})")
        scores = _variance_of_probs(member_returns, left, right)
        if method == "disagreement":
            # Stable sort on the negated score: ties keep the (random) candidate order.
            top = np.argsort(-scores, kind="stable")[:n]
            left, right, scores = left[top], right[top], scores[top]
    return [
        PairChoice(int(i), int(j), None if scores is None else float(scores[p]))
        for p, (i, j) in enumerate(zip(left, right, strict=True))
    ]
