"""Each member normalized on the window of recent steps, and again after a fit."""

from __future__ import annotations

import numpy as np
import torch

from prefrl_nb.reward.ensemble import RewardEnsemble
from tests.reward_for_tests import ACT, VEC, make_segments, true_labels


def test_members_are_normalized_on_the_statistics_data() -> None:
    rng = np.random.default_rng(0)
    ens = RewardEnsemble(VEC, ACT, norm_window=500)
    obs, act = rng.normal(size=(500, 4)), rng.uniform(-1, 1, size=(500, 2))
    ens.update_normalization(obs, act)
    z = ens.member_predict(obs, act)
    assert z.shape == (3, 500)
    assert np.allclose(z.mean(axis=1), 0, atol=1e-4) and np.allclose(z.std(axis=1), 1, atol=1e-4)
    raw = ens.raw_rewards(torch.as_tensor(obs), torch.as_tensor(act)).numpy()
    expected = (raw - raw.mean(1, keepdims=True)) / raw.std(1, keepdims=True)
    assert np.allclose(z, expected, atol=1e-4)
    assert np.allclose(ens.predict(obs, act), expected.mean(axis=0), atol=1e-5)
    # The window keeps only the latest steps: after 500 new ones the old are forgotten.
    obs2 = rng.normal(loc=3.0, size=(500, 4))
    ens.update_normalization(obs2, act)
    z2 = ens.member_predict(obs2, act)
    assert np.allclose(z2.mean(axis=1), 0, atol=1e-4) and np.allclose(z2.std(1), 1, atol=1e-4)


def test_fit_renormalizes_with_the_new_weights() -> None:
    rng = np.random.default_rng(1)
    w = rng.normal(size=6)
    left, right = make_segments(60, 5, rng, reward=w), make_segments(60, 5, rng, reward=w)
    mu = true_labels(left, right)
    ens = RewardEnsemble(VEC, ACT, lr=1e-2)
    obs, act = rng.normal(size=(300, 4)), rng.uniform(-1, 1, size=(300, 2))
    ens.update_normalization(obs, act)
    ens.fit(left, right, mu, epochs=3)
    z = ens.member_predict(obs, act)
    assert np.allclose(z.mean(1), 0, atol=1e-4) and np.allclose(z.std(1), 1, atol=1e-4)
    # A fit with an empty window normalizes on the fitted segments' steps instead.
    fresh = RewardEnsemble(VEC, ACT)
    fresh.fit(left, right, mu, epochs=1)
    seg_obs = np.concatenate([s.obs for s in left + right])
    seg_act = np.concatenate([s.actions for s in left + right])
    z = fresh.member_predict(seg_obs, seg_act)
    assert np.allclose(z.mean(1), 0, atol=1e-4) and np.allclose(z.std(1), 1, atol=1e-4)
