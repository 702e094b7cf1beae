"""Tests of query selection: disagreement scores by hand, top-variance choice, random pairs."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from prefrl_nb.data.segments import Segment
from prefrl_nb.reward.ensemble import RewardEnsemble
from prefrl_nb.reward.query_selection import (
    PairChoice,
    _unrank_pairs,
    candidate_pairs,
    disagreement,
    select_pairs,
)

OBS = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
ACT = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)


def linear_ensemble(slopes: tuple[float, ...]) -> RewardEnsemble:
    """Members with r̂_m(o, a) = slopes[m] · o[0] exactly (no hidden layers, zero bias)."""
    ens = RewardEnsemble(OBS, ACT, n_members=len(slopes), hidden_sizes=())
    state = ens.state_dict()
    weight = torch.zeros(len(slopes), 3, 1)  # (M, obs 2 + act 1, 1)
    weight[:, 0, 0] = torch.tensor(slopes)
    state["params"] = {"out.weight": weight, "out.bias": torch.zeros(len(slopes), 1, 1)}
    ens.load_state_dict(state)
    return ens


def segment(total: float, k: int = 4) -> Segment:
    """A segment whose o[0] sums to ``total`` over its k steps."""
    obs = np.zeros((k, 2))
    obs[:, 0] = total / k
    obs[:, 1] = np.arange(k)  # ignored by the linear members
    return Segment(obs=obs, actions=np.zeros((k, 1)), next_obs=obs)


def sigmoid(x: float) -> float:
    return 1.0 / (1.0 + math.exp(-x))


def test_disagreement_by_hand() -> None:
    # Slopes (−1, 0, 1): for return difference Δ of o[0] the members predict
    # P̂ = σ(−Δ), σ(0) = 0.5, σ(Δ). Their mean is 0.5 (σ(−Δ) = 1 − σ(Δ)), so the variance is
    # 2·(σ(Δ) − 0.5)² / 3. Δ = ln 3: σ = 0.75 → 2·0.0625/3 = 0.0416667. Δ = 0 → 0.
    ens = linear_ensemble((-1.0, 0.0, 1.0))
    left = [segment(math.log(3)), segment(1.0), segment(-2.0)]
    right = [segment(0.0), segment(1.0), segment(0.0)]
    scores = disagreement(ens, left, right)
    expected = [2 * (sigmoid(d) - 0.5) ** 2 / 3 for d in (math.log(3), 0.0, -2.0)]
    assert scores.shape == (3,)
    assert np.allclose(scores, expected, atol=1e-7)
    assert scores[0] == pytest.approx(1 / 24, abs=1e-7)
    # Members that agree never disagree, whatever the returns.
    assert np.allclose(disagreement(linear_ensemble((1.0, 1.0, 1.0)), left, right), 0.0)


def test_selects_the_highest_variance_pairs() -> None:
    # o[0] sums: four segments at 0, one at 1, one at 3. Variance grows with |Δ|, so the top
    # four of all 15 pairs are segment 5 against each of segments 0–3 (|Δ| = 3).
    ens = linear_ensemble((-1.0, 0.0, 1.0))
    segs = [segment(t) for t in (0.0, 0.0, 0.0, 0.0, 1.0, 3.0)]
    chosen = select_pairs(segs, 4, ensemble=ens, oversampling=10, rng=np.random.default_rng(0))
    assert len(chosen) == 4
    assert {frozenset((c.left, c.right)) for c in chosen} == {frozenset((5, i)) for i in range(4)}
    top = 2 * (sigmoid(3.0) - 0.5) ** 2 / 3
    assert all(c.disagreement == pytest.approx(top, abs=1e-7) for c in chosen)
    # Next in line: |Δ| = 2 (segment 5 against 4), then |Δ| = 1 (segment 4 against 0–3).
    ranked = select_pairs(segs, 15, ensemble=ens, rng=np.random.default_rng(0))
    scores = [c.disagreement for c in ranked]
    assert scores == sorted(scores, reverse=True)  # type: ignore[type-var]
    assert frozenset((ranked[4].left, ranked[4].right)) == frozenset((4, 5))
    # Random selection on the same case does not find the same pairs, but still scores them.
    rand = select_pairs(segs, 4, ensemble=ens, method="random", rng=np.random.default_rng(0))
    assert {frozenset((c.left, c.right)) for c in rand} != {
        frozenset((c.left, c.right)) for c in chosen
    }
    assert all(c.disagreement is not None for c in rand)
    # Returns scored beforehand (the query thread's one pass) choose the same pairs; the
    # wrong number of them is named.
    from prefrl_nb.reward.encoding import stack_segments

    member, _ = ens.segment_scores(*stack_segments(segs))
    again = select_pairs(segs, 4, ensemble=ens, oversampling=10, rng=np.random.default_rng(0),
                         member_returns=member)
    assert again == chosen
    with pytest.raises(ValueError, match=r"member_returns has shape \(3, 5\), expected"):
        select_pairs(segs, 4, ensemble=ens, rng=np.random.default_rng(0),
                     member_returns=member[:, :5])


def test_without_a_model_selection_is_random_and_unscored() -> None:
    rng = np.random.default_rng(0)
    segs = [segment(float(t)) for t in range(10)]
    chosen = select_pairs(segs, 5, ensemble=None, rng=rng)
    assert len(chosen) == 5 and all(isinstance(c, PairChoice) for c in chosen)
    assert all(c.disagreement is None for c in chosen)
    assert len({frozenset((c.left, c.right)) for c in chosen}) == 5  # no pair twice


def test_never_pairs_a_segment_with_itself() -> None:
    rng = np.random.default_rng(0)
    ens = linear_ensemble((-1.0, 0.5, 1.0))
    segs = [segment(float(t)) for t in range(3)]
    for _ in range(50):
        for c in select_pairs(segs, 2, ensemble=ens, oversampling=2, rng=rng):
            assert c.left != c.right and 0 <= c.left < 3 and 0 <= c.right < 3
    # Three segments make three distinct pairs; asking for more gives those three.
    assert len(select_pairs(segs, 10, ensemble=None, rng=rng)) == 3


def test_candidate_pairs_are_distinct_and_randomly_oriented() -> None:
    rng = np.random.default_rng(0)
    left, right = candidate_pairs(30, 435, rng)  # all 30·29/2 pairs
    assert np.all(left != right)
    pairs = {(min(a, b), max(a, b)) for a, b in zip(left.tolist(), right.tolist(), strict=True)}
    assert len(pairs) == 435
    assert 150 < int(np.sum(left < right)) < 285  # left/right order is a coin flip
    i, j = _unrank_pairs(np.arange(435))
    assert np.all(i < j) and len(set(zip(i.tolist(), j.tolist(), strict=True))) == 435
    # Large pools: unranking stays exact far from the origin.
    big = np.array([0, 1, 2, 10**11, 10**11 + 1, 4_999_950_000 - 1])
    bi, bj = _unrank_pairs(big)
    assert np.array_equal(bj * (bj - 1) // 2 + bi, big) and np.all(bi < bj)


def test_bad_requests_get_clear_errors() -> None:
    rng = np.random.default_rng(0)
    segs = [segment(0.0), segment(1.0)]
    with pytest.raises(ValueError, match="at least 1 pair"):
        select_pairs(segs, 0, ensemble=None, rng=rng)
    with pytest.raises(ValueError, match="at least 2 segments"):
        select_pairs(segs[:1], 1, ensemble=None, rng=rng)
    with pytest.raises(ValueError, match="unknown query selection method"):
        select_pairs(segs, 1, ensemble=None, method="entropy", rng=rng)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="same length"):
        select_pairs([segment(0.0), segment(1.0, k=5)], 1, ensemble=linear_ensemble((1.0,)),
                     rng=rng)
