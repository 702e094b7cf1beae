"""Offline refits of stored labels: folds that keep second opinions together, and
cross-validation."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from prefrl_nb.analysis.calibration import return_correlation
from prefrl_nb.analysis.refits import cross_validate, fit_offline, fold_of_pairs
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.reward.ensemble import RewardEnsemble
from tests.analysis_for_tests import ACT, OBS, toy_pairs


def test_fold_of_pairs_keeps_second_opinions_together() -> None:
    left, right, _ = toy_pairs(12)
    # Comparison 12 repeats pair 0; comparison 13 is pair 1 the other way round.
    left2, right2 = [*left, left[0], right[1]], [*right, right[0], left[1]]
    fold = fold_of_pairs(left2, right2, folds=3, seed=0)
    assert fold.shape == (14,) and set(fold.tolist()) == {0, 1, 2}
    assert fold[12] == fold[0] and fold[13] == fold[1]
    assert np.bincount(fold[:12]).tolist() == [4, 4, 4]  # 12 distinct pairs, evenly
    assert not np.array_equal(fold, fold_of_pairs(left2, right2, folds=3, seed=1))
    with pytest.raises(ValueError, match="distinct pair"):
        fold_of_pairs(left[:2], right[:2], folds=3)


def test_fit_offline_and_cross_validate_learn_a_toy_reward() -> None:
    left, right, mu = toy_pairs(60)
    kwargs = {"observation_space": OBS, "action_space": ACT, "n_members": 2,
              "hidden_sizes": (16,), "lr": 3e-3, "seed": 0}
    model = fit_offline(kwargs, left, right, mu, epochs=30, seed=0)
    assert model.version == 1
    assert return_correlation(model, left + right) > 0.8  # measured 0.89

    cv = cross_validate(kwargs, left, right, mu, folds=3, epochs=30, seed=0)
    assert cv.p_hat.shape == (60,) and np.all(np.isfinite(cv.p_hat))
    assert np.allclose(cv.p_answer, 0.9 * cv.p_hat + 0.05)
    assert cv.accuracy > 0.8 and cv.return_correlation > 0.8  # measured 0.93 and 0.95
    # Held out, a perfect teacher's answers are still predicted far better than a coin.
    assert cv.log_loss < math.log(2)

    # Shuffled answers carry no signal: a model fitted on them predicts held-out ones at chance.
    shuffled = np.random.default_rng(0).permutation(mu)
    chance = cross_validate(kwargs, left, right, shuffled, folds=3, epochs=30, seed=0)
    assert chance.accuracy < 0.7  # measured 0.50


def test_fit_offline_and_cross_validate_on_a_session_with_labeller_reliability(
    tmp_path: Path,
) -> None:
    # A session's answers, stored: 120 pairs, a quarter of them by an adversary who always
    # answers the other way, read back with who gave each (as the live fit reads them).
    n = 120
    left, right, mu = toy_pairs(n)
    who = [("teacher:a", "teacher:a", "teacher:b", "teacher:adversary")[i % 4] for i in range(n)]
    with PreferenceDB(tmp_path / "crowd.sqlite") as db:
        ids = db.add_segments(left + right)
        queries = db.add_queries([(ids[i], ids[n + i], None) for i in range(n)], timestep=0)
        for q, m, w in zip(queries, mu, who, strict=True):
            db.answer(q.id, "left" if (m == 1.0) != (w == "teacher:adversary") else "right", w)
        stored_left, stored_right, stored_mu, stored_who = db.training_set_with_labellers()
    assert stored_who == who and len(stored_left) == len(stored_right) == n
    kwargs = {"observation_space": OBS, "action_space": ACT, "n_members": 2,
              "hidden_sizes": (16,), "lr": 3e-3, "seed": 0, "labeller_reliability": True}
    with pytest.raises(ValueError, match="labellers=.*training_set_with_labellers"):
        fit_offline(kwargs, stored_left, stored_right, stored_mu, epochs=1)

    model = fit_offline(kwargs, stored_left, stored_right, stored_mu, epochs=200, seed=0,
                        labellers=stored_who)
    plain = fit_offline({**kwargs, "labeller_reliability": False}, stored_left, stored_right,
                        stored_mu, epochs=200, seed=0)
    eps = model.labeller_noise()
    # Measured over fit seeds 0-3: the adversary's ε 0.80-0.83, the others' at most 0.0005;
    # r̂'s return correlation 0.99 against 0.68-0.89 for the plain fit of the same answers.
    assert eps["teacher:adversary"] > 0.6 and max(eps["teacher:a"], eps["teacher:b"]) < 0.05
    assert return_correlation(model, left + right) > return_correlation(plain, left + right) + 0.05

    cv = cross_validate(kwargs, stored_left, stored_right, stored_mu, folds=3, epochs=200,
                        seed=0, labellers=stored_who)
    assert np.all(np.isfinite(cv.p_hat)) and cv.return_correlation > 0.7  # measured 0.77-0.99
    with pytest.raises(ValueError, match="119 labellers for 120 comparisons"):
        cross_validate(kwargs, stored_left, stored_right, stored_mu, epochs=1,
                       labellers=stored_who[:-1])


def test_reward_l2_reaches_the_reward_model(tmp_path: Path) -> None:
    from prefrl_nb import Config, Workbench

    with pytest.raises(ValueError, match="reward_l2"):
        Config(reward_l2=-1.0)
    for l2 in (0.0, 1e-3):
        wb = Workbench(Config(env_id="CartPole-v1", reward_l2=l2), db_path=tmp_path / f"{l2}.db")
        try:
            model = RewardEnsemble(**wb.reward_model_kwargs())
        finally:
            wb.close()
        assert model.l2 == (l2,) * model.n_members
