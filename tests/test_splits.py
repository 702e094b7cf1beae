"""Each member's 1/e hold-out and bootstrap resample, and the pairs' content keys."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from prefrl_nb.config import Config, Experimental
from prefrl_nb.reward.encoding import stack_segments
from prefrl_nb.reward.ensemble import RewardEnsemble
from prefrl_nb.reward.splits import member_splits, pair_keys, validation_size
from tests.reward_for_tests import make_segments


def test_validation_size_is_one_over_e() -> None:
    # round(n / e): 2/e = 0.74 → 1, 3/e = 1.10 → 1, 10/e = 3.68 → 4, 1000/e = 367.9 → 368.
    assert [validation_size(n) for n in (1, 2, 3, 10, 1000)] == [0, 1, 1, 4, 368]


def test_member_splits_hold_out_and_bootstrap() -> None:
    rng = np.random.default_rng(0)
    keys = rng.integers(0, 2**63, size=1000, dtype=np.uint64)
    train, val = member_splits(keys, 3, salt=0, rng=np.random.default_rng(1))
    assert train.shape == (3, 632) and val.shape == (3, 368)
    for m in range(3):
        assert len(np.unique(val[m])) == 368
        assert not set(train[m]) & set(val[m])  # never trained on its held-out pairs
        # |train| draws with replacement: about (1 − 1/e)·632 ≈ 400 distinct pairs.
        assert 350 < len(np.unique(train[m])) < 450
    assert not np.array_equal(np.sort(val[0]), np.sort(val[1]))  # each member its own split
    # The hold-out depends on the pairs, not the rng: the same in the next fit.
    train2, val2 = member_splits(keys, 3, salt=0, rng=np.random.default_rng(2))
    assert np.array_equal(val, val2) and not np.array_equal(train, train2)


def test_a_smaller_hold_out_leaves_each_member_more_labels() -> None:
    keys = np.random.default_rng(0).integers(0, 2**63, size=1000, dtype=np.uint64)
    train, val = member_splits(keys, 3, salt=0, rng=np.random.default_rng(1), val_fraction=0.15)
    assert train.shape == (3, 850) and val.shape == (3, 150)
    for m in range(3):
        assert not set(train[m]) & set(val[m])
    # The 1/e hold-out is the start of the smaller one's ranking: the same scramble.
    _, val_e = member_splits(keys, 3, salt=0, rng=np.random.default_rng(1))
    assert all(set(val[m]) <= set(val_e[m]) for m in range(3))
    space = gym.spaces.Box(-1.0, 1.0, (3,), np.float32)
    for bad in (0.0, 1.0, -0.1, True):
        with pytest.raises(ValueError, match="val_fraction"):
            RewardEnsemble(space, space, val_fraction=bad)
    with pytest.raises(ValueError, match="reward_val_fraction"):
        Config(env_id="CartPole-v1", experimental=Experimental(reward_val_fraction=1.5))


def test_pair_keys_follow_content() -> None:
    rng = np.random.default_rng(0)
    segs = make_segments(6, 5, rng)
    lo, la = stack_segments(segs[:3])
    ro, ra = stack_segments(segs[3:])
    keys = pair_keys(lo, la, ro, ra)
    assert keys.dtype == np.uint64 and len(set(keys.tolist())) == 3
    assert np.array_equal(keys, pair_keys(lo.copy(), la.copy(), ro.copy(), ra.copy()))
    assert not np.array_equal(keys, pair_keys(ro, ra, lo, la))  # order matters
