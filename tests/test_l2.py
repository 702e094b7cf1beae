"""The L2 controller: its rule, and what it does to a fit."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from prefrl_nb.config import Config, Experimental
from prefrl_nb.reward.ensemble import RewardEnsemble
from prefrl_nb.reward.l2 import adapt_l2
from prefrl_nb.workbench import Workbench
from tests.reward_for_tests import ACT, VEC, make_segments


def test_adapt_l2_rule() -> None:
    l2 = np.array([1e-3, 1e-3, 1e-3, 1e-3])
    train = np.array([1.0, 1.0, 1.0, 1.0])
    val = np.array([2.0, 1.3, 1.0, 1.6])  # ratios 2.0 (over 1.5), 1.3 (in band), 1.0 (under 1.1)
    assert np.allclose(adapt_l2(l2, train, val, factor=2.0), [2e-3, 1e-3, 5e-4, 2e-3])
    assert np.allclose(adapt_l2(np.array([1.0, 1e-6]), np.ones(2), np.array([9.0, 0.1])),
                       [1.0, 1e-6])  # clamped to the bounds
    # λ = 0 (Config.reward_l2=0: no regularization) stays 0 however much a member overfits.
    assert np.array_equal(adapt_l2(np.array([0.0, 1e-3]), np.ones(2), np.array([9.0, 9.0])),
                          [0.0, 1.25e-3])


def test_l2_goes_up_when_a_member_overfits_and_down_when_it_cannot() -> None:
    rng = np.random.default_rng(0)
    left, right = make_segments(40, 10, rng), make_segments(40, 10, rng)
    kwargs = dict(hidden_sizes=(128, 128), lr=3e-3, l2_init=1e-4, batch_size=16)
    # Random labels on 40 pairs: a big net memorizes them, val loss ≫ train loss.
    ens = RewardEnsemble(VEC, ACT, **kwargs)  # type: ignore[arg-type]
    report = ens.fit(left, right, rng.integers(0, 2, 40).astype(float), epochs=25)
    assert all(v / t > 1.5 for v, t in zip(report.val_losses, report.train_losses, strict=True))
    assert min(report.l2) > 10 * 1e-4
    assert ens.l2 == report.l2  # λ persists for the next fit
    # All ties: train and val loss both sit at ln 2, nothing to overfit, λ goes down.
    ens = RewardEnsemble(VEC, ACT, **kwargs)  # type: ignore[arg-type]
    report = ens.fit(left, right, np.full(40, 0.5), epochs=25)
    assert max(report.l2) < 1e-4 / 10


def test_l2_max_caps_the_controller() -> None:
    rng = np.random.default_rng(0)
    left, right = make_segments(40, 10, rng), make_segments(40, 10, rng)
    mu = rng.integers(0, 2, 40).astype(float)  # random labels: every member overfits
    kwargs = dict(hidden_sizes=(128, 128), lr=3e-3, l2_init=1e-4, batch_size=16)
    free = RewardEnsemble(VEC, ACT, **kwargs).fit(left, right, mu, epochs=60)  # type: ignore[arg-type]
    capped = RewardEnsemble(VEC, ACT, **kwargs, l2_max=2e-4).fit(  # type: ignore[arg-type]
        left, right, mu, epochs=60)
    assert min(free.l2) > 20 * 2e-4  # left alone, λ climbs far (1.25× per overfitting epoch)
    assert capped.l2 == (2e-4,) * 3
    with pytest.raises(ValueError, match="l2_max"):
        RewardEnsemble(VEC, ACT, l2_max=0.0)
    with pytest.raises(ValueError, match="reward_l2_max"):
        Config(experimental=Experimental(reward_l2_max=math.inf))


def test_without_adaptation_l2_stays_where_it_started(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    left, right = make_segments(40, 10, rng), make_segments(40, 10, rng)
    mu = rng.integers(0, 2, 40).astype(float)  # random labels: the adaptive λ would climb
    kwargs = dict(hidden_sizes=(128, 128), lr=3e-3, l2_init=1e-4, batch_size=16)
    fixed = RewardEnsemble(VEC, ACT, **kwargs, l2_adaptive=False).fit(  # type: ignore[arg-type]
        left, right, mu, epochs=25)
    assert fixed.l2 == (1e-4,) * 3
    assert all(v / t > 1.5 for v, t in zip(fixed.val_losses, fixed.train_losses, strict=True))
    # A session passes the Config field on to its reward model (and the fit process).
    with Workbench(Config(env_id="CartPole-v1", experimental=Experimental(reward_l2_adapt=False)),
                   tmp_path / "s.sqlite") as wb:
        assert wb.reward_model_kwargs()["l2_adaptive"] is False
        assert RewardEnsemble(**wb.reward_model_kwargs()).l2_adaptive is False
