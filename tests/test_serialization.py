"""Saving and loading an ensemble."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from prefrl_nb.reward.ensemble import RewardEnsemble
from tests.reward_for_tests import ACT, VEC, make_segments, true_labels


def test_state_dict_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    w = rng.normal(size=6)
    left, right = make_segments(30, 5, rng, reward=w), make_segments(30, 5, rng, reward=w)
    mu = true_labels(left, right)
    ens = RewardEnsemble(VEC, ACT, seed=1, lr=1e-2, norm_window=32)
    ens.update_normalization(rng.normal(size=(20, 4)), np.zeros((20, 2)))
    ens.update_normalization(rng.normal(size=(30, 4)), np.zeros((30, 2)))  # wraps around
    ens.fit(left, right, mu, epochs=2)
    path = tmp_path / "reward.pt"
    torch.save(ens.state_dict(), path)
    other = RewardEnsemble(VEC, ACT, seed=2, norm_window=32)
    other.load_state_dict(torch.load(path, weights_only=True))
    obs, act = rng.normal(size=(64, 4)), rng.uniform(-1, 1, size=(64, 2))
    assert np.array_equal(other.predict(obs, act), ens.predict(obs, act))
    assert other.l2 == ens.l2 and other.version == ens.version
    # The normalization window came along: the next update gives identical statistics.
    ens.update_normalization(obs[:10], act[:10])
    other.update_normalization(obs[:10], act[:10])
    assert np.array_equal(other.member_predict(obs, act), ens.member_predict(obs, act))
    with pytest.raises(ValueError, match="does not fit"):
        RewardEnsemble(VEC, ACT, hidden_sizes=(32,)).load_state_dict(ens.state_dict())


def test_a_state_carries_the_windows_reward_so_loading_computes_no_pass() -> None:
    rng = np.random.default_rng(0)
    ens = RewardEnsemble(VEC, ACT, seed=1, norm_window=32)
    ens.update_normalization(rng.normal(size=(40, 4)), np.zeros((40, 2)))
    state = ens.state_dict()
    # Computed again from the window, r̂ is the same to the bit.
    old = dict(state, window_raw=None)  # a state saved before it carried r̂
    recomputed, carried = RewardEnsemble(VEC, ACT, norm_window=32), RewardEnsemble(
        VEC, ACT, norm_window=32)
    recomputed.load_state_dict(old)
    passes = []
    carried._raw = lambda *a: passes.append(a)  # type: ignore[method-assign]
    carried.load_state_dict(state)
    assert passes == []
    obs, act = rng.normal(size=(16, 4)), np.zeros((16, 2))
    recomputed.update_normalization(obs, act)
    del carried._raw
    carried.update_normalization(obs, act)
    assert np.array_equal(carried.member_predict(obs, act), recomputed.member_predict(obs, act))


SAVED = (Path(__file__).parent / "data" / "saved-2026-12-23" / "session-2026-12-23.ckpt"
         / "reward_latest.pt")
"""A CartPole session's reward model (2 members, one hidden layer of 8, the absorbing flag),
saved by the code of 2026-12-23 (``tests/data/saved-2026-12-23/make_session.py``)."""


def same_state(a: object, b: object) -> bool:
    """Same keys in the same order, same types, and tensors of one dtype and shape, equal to
    the bit."""
    if type(a) is not type(b):
        return False
    if isinstance(a, dict):
        assert isinstance(b, dict)
        return list(a) == list(b) and all(same_state(a[k], b[k]) for k in a)
    if isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor)
        return a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
    return a == b


def test_a_state_saved_by_earlier_code_loads_and_saves_back_unchanged() -> None:
    saved = torch.load(SAVED, weights_only=True)
    obs_space = gym.spaces.Box(-np.inf, np.inf, (5,), np.float32)
    ens = RewardEnsemble(obs_space, gym.spaces.Discrete(2), n_members=2, hidden_sizes=(8,),
                         absorbing_flag=True, seed=7)
    assert not same_state(ens.state_dict(), saved)
    ens.load_state_dict(saved)
    assert same_state(ens.state_dict(), saved)
    assert ens.version == saved["version"] == 6 and ens.l2 == (0.5, 0.5)
    # The loaded net scores the saved window as the net that saved it did.
    obs, act = saved["window_obs"].numpy(), saved["window_act"].numpy().argmax(1)
    np.testing.assert_allclose(ens.raw_rewards(obs, act).numpy(), saved["window_raw"].numpy(),
                               rtol=0, atol=1e-6)
