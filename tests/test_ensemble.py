"""The published model: segment scores, and predictions while a fit runs."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from prefrl_nb.reward.encoding import stack_segments
from prefrl_nb.reward.ensemble import RewardEnsemble
from tests.reward_for_tests import ACT, VEC, make_segments, true_labels


def test_segment_scores_give_both_views_of_segments_from_one_pass() -> None:
    rng = np.random.default_rng(1)
    w = rng.normal(size=6)
    left, right = make_segments(40, 7, rng, reward=w), make_segments(40, 7, rng, reward=w)
    ens = RewardEnsemble(VEC, ACT, seed=2)
    ens.fit(left, right, true_labels(left, right), epochs=3, rng=np.random.default_rng(3))
    ens.update_normalization(rng.normal(size=(300, 4)) * 2 + 1, rng.uniform(-1, 1, (300, 2)))
    obs, act = stack_segments(left)
    member, predicted = ens.segment_scores(obs, act)
    # The members' raw returns exactly as segment_returns gives them (query selection's
    # scores, so seeded runs choose the same pairs), and r̂'s return as predict sums it.
    assert member.shape == (3, 40) and np.array_equal(member, ens.segment_returns(obs, act))
    summed = ens.predict(obs.reshape(-1, 4), act.reshape(-1, 2)).reshape(40, 7).sum(1)
    np.testing.assert_allclose(predicted, summed, rtol=1e-5, atol=1e-4)
    assert np.std(predicted) > 0.1
    with pytest.raises(ValueError, match=r"segments must have shape \(S, k"):
        ens.segment_scores(obs[0], act[0])


def test_predict_during_fit_sees_old_or_new_model_only() -> None:
    rng = np.random.default_rng(0)
    w = rng.normal(size=6)
    left, right = make_segments(200, 10, rng, reward=w), make_segments(200, 10, rng, reward=w)
    mu = true_labels(left, right)
    ens = RewardEnsemble(VEC, ACT, lr=1e-2)
    obs, act = rng.normal(size=(32, 4)), rng.uniform(-1, 1, size=(32, 2))
    old = ens.predict(obs, act)
    seen: list[np.ndarray] = []
    done = threading.Event()

    def reader() -> None:
        while not done.is_set():
            seen.append(ens.predict(obs, act))

    thread = threading.Thread(target=reader)
    thread.start()
    try:
        ens.fit(left, right, mu, epochs=4)
    finally:
        done.set()
        thread.join()
    new = ens.predict(obs, act)
    assert not np.array_equal(old, new) and len(seen) > 1
    assert all(np.array_equal(s, old) or np.array_equal(s, new) for s in seen)


def test_a_predictor_keeps_the_model_published_when_it_was_taken() -> None:
    rng = np.random.default_rng(0)
    w = rng.normal(size=6)
    left, right = make_segments(40, 5, rng, reward=w), make_segments(40, 5, rng, reward=w)
    ens = RewardEnsemble(VEC, ACT, lr=1e-2)
    obs, act = rng.normal(size=(32, 4)), rng.uniform(-1, 1, size=(32, 2))
    first = ens.predictor()
    before = ens.predict(obs, act)
    assert np.array_equal(first(obs, act), before)
    ens.update_normalization(rng.normal(loc=2.0, size=(64, 4)), act[:1].repeat(64, 0))
    ens.fit(left, right, true_labels(left, right), epochs=2)
    ens.load_state_dict(ens.state_dict())
    # The ensemble moved on (a new scale, a fit, a load); the predictor did not.
    assert not np.array_equal(ens.predict(obs, act), before)
    assert np.array_equal(first(obs, act), before)
    assert np.array_equal(ens.predictor()(obs, act), ens.predict(obs, act))
