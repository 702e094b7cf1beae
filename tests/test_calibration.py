"""A reward model's predictions of stored segments: P̂ per pair, reliability, returns."""

from __future__ import annotations

import math

import numpy as np
import pytest

from prefrl_nb.analysis.calibration import (
    answer_probability,
    answers_mu,
    predicted_preferences,
    reliability,
    return_correlation,
)
from prefrl_nb.reward.encoding import stack_segments
from prefrl_nb.reward.ensemble import RewardEnsemble
from prefrl_nb.reward.features import reward_observation_space, segment_features
from tests.analysis_for_tests import ACT, OBS, K, segment


def test_reliability_by_hand() -> None:
    # Bin [0, .5): predicted .1, half the answers left; bin [.5, 1]: predicted .9, all left.
    rel = reliability(np.array([0.1, 0.1, 0.9, 0.9]), np.array([0.0, 1.0, 1.0, 1.0]), bins=2)
    assert rel.counts.tolist() == [2, 2]
    assert np.allclose(rel.predicted, [0.1, 0.9]) and np.allclose(rel.observed, [0.5, 1.0])
    assert rel.ece == pytest.approx(0.5 * 0.4 + 0.5 * 0.1)
    assert rel.edges.tolist() == [0.0, 0.5, 1.0]


def test_reliability_edges_empty_bins_and_cant_tell() -> None:
    rel = reliability(np.array([1.0, 0.0, 0.5]), np.array([1.0, 0.0, np.nan]), bins=4)
    assert rel.counts.tolist() == [1, 0, 0, 1]  # p = 1 in the last bin; the NaN answer dropped
    assert np.isnan(rel.predicted[1]) and rel.ece == 0.0
    with pytest.raises(ValueError, match="can't tell"):
        reliability(np.array([0.5]), np.array([np.nan]))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        reliability(np.array([1.5]), np.array([1.0]))
    with pytest.raises(ValueError, match="shape"):
        reliability(np.array([0.5, 0.5]), np.array([1.0]))


def test_answer_probability_and_mu() -> None:
    assert np.allclose(answer_probability(np.array([0.0, 0.5, 1.0]), 0.1), [0.05, 0.5, 0.95])
    mu = answers_mu(["left", "right", "equal", "cant_tell"])
    assert mu[:3].tolist() == [1.0, 0.0, 0.5] and np.isnan(mu[3])


def test_predicted_preferences_is_the_member_mean() -> None:
    ens = RewardEnsemble(OBS, ACT, n_members=3, hidden_sizes=(8,), seed=1)
    left = [segment([0.0] * K, seed=i) for i in range(4)]
    right = [segment([0.0] * K, seed=10 + i) for i in range(4)]
    p = predicted_preferences(ens, left, right)
    members = ens.preference_probs(*stack_segments(left), *stack_segments(right))  # (M, P)
    assert p.shape == (4,) and np.allclose(p, members.mean(0))
    assert not np.allclose(members[0], members[1])  # really three different members


def test_predicted_preferences_adds_the_absorbing_flag() -> None:
    # A session with absorbing termination fits on observations with the flag appended;
    # stored segments lack it, and predicted_preferences must add it as the fitter does.
    ens = RewardEnsemble(reward_observation_space(OBS, True), ACT, n_members=2,
                         hidden_sizes=(8,), absorbing_flag=True, seed=0)
    left = [segment([0.0] * K, seed=1, absorbing_from=2)]
    right = [segment([0.0] * K, seed=2)]
    flagged = [stack_segments(segment_features(s, True)) for s in (left, right)]
    expected = ens.preference_probs(*flagged[0], *flagged[1]).mean(0)
    assert np.allclose(predicted_preferences(ens, left, right), expected)
    with pytest.raises(ValueError, match="shape"):  # unflagged arrays do not fit this model
        ens.preference_probs(*stack_segments(left), *stack_segments(right))


def test_return_correlation_needs_true_rewards() -> None:
    ens = RewardEnsemble(OBS, ACT, n_members=1, hidden_sizes=(4,), seed=0)
    assert math.isnan(return_correlation(ens, [segment(None), segment(None, seed=1)]))
    assert math.isnan(return_correlation(ens, [segment([1.0] * K), segment([1.0] * K, seed=1)]))


def test_scoring_without_a_reward_model_says_why() -> None:
    from prefrl_nb.analysis.calibration import predicted_returns

    with pytest.raises(ValueError, match="has not fitted one yet"):
        predicted_returns(None, [])  # type: ignore[arg-type]
