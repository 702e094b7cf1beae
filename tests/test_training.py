"""Fitting: early stopping, the report, dropout, temporal crops, and that it learns."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from prefrl_nb.config import Config, Experimental
from prefrl_nb.data.segments import Segment
from prefrl_nb.reward.ensemble import RewardEnsemble
from prefrl_nb.reward.training import FitReport, crop_masks
from tests.reward_for_tests import (
    ACT,
    IMG,
    VEC,
    bt_loss,
    image_segments,
    make_segments,
    true_labels,
)


def test_patience_stops_a_refit_that_no_longer_improves() -> None:
    rng = np.random.default_rng(0)
    w = rng.normal(size=6)
    left, right = make_segments(60, 5, rng, reward=w), make_segments(60, 5, rng, reward=w)
    mu = true_labels(left, right)
    first = RewardEnsemble(VEC, ACT, seed=0)
    first.fit(left, right, mu, epochs=100, rng=np.random.default_rng(1))

    def copy_of_first() -> RewardEnsemble:
        ens = RewardEnsemble(VEC, ACT, seed=0)
        ens.load_state_dict(first.state_dict())
        return ens

    # Warm refits on the same labels: the held-out loss is near its best already.
    full = copy_of_first().fit(left, right, mu, epochs=100, rng=np.random.default_rng(2))
    early = copy_of_first().fit(left, right, mu, epochs=100, rng=np.random.default_rng(2),
                                patience=3)
    assert full.epochs == 100
    assert 3 < early.epochs < 50
    assert early.val_accuracy >= 0.8 and early.seconds < full.seconds
    with pytest.raises(ValueError, match="patience"):
        first.fit(left, right, mu, epochs=5, patience=0)
    with pytest.raises(ValueError, match="fit_patience"):
        Config(fit_patience=0)


def test_fit_report_sizes() -> None:
    rng = np.random.default_rng(0)
    w = rng.normal(size=6)
    left, right = make_segments(100, 5, rng, reward=w), make_segments(100, 5, rng, reward=w)
    mu = true_labels(left, right)
    report = RewardEnsemble(VEC, ACT).fit(left, right, mu, epochs=2)
    assert isinstance(report, FitReport)
    assert (report.n_val, report.n_train, report.epochs) == (37, 63, 2)  # 100/e = 36.8
    assert len(report.l2) == len(report.train_losses) == len(report.val_accuracies) == 3
    assert 0.0 <= report.val_accuracy <= 1.0 and report.seconds > 0
    assert report.return_correlation is not None and report.version == 1
    # One comparison: nothing can be held out, so there is no validation and λ stays put.
    single = RewardEnsemble(VEC, ACT).fit(left[:1], right[:1], mu[:1], epochs=2)
    assert (single.n_train, single.n_val) == (1, 0)
    assert math.isnan(single.val_loss) and math.isnan(single.val_accuracy)
    assert single.l2 == (1e-4,) * 3


def test_dropout_fits_are_reproducible_and_predict_is_deterministic() -> None:
    rng = np.random.default_rng(0)
    w = rng.normal(size=6)
    left, right = make_segments(50, 5, rng, reward=w), make_segments(50, 5, rng, reward=w)
    mu = true_labels(left, right)
    obs, act = rng.normal(size=(16, 4)), np.zeros((16, 2))
    out = []
    for _ in range(2):
        ens = RewardEnsemble(VEC, ACT, dropout=0.5, seed=4)
        ens.fit(left, right, mu, epochs=2, rng=np.random.default_rng(9))
        assert np.array_equal(ens.predict(obs, act), ens.predict(obs, act))  # no dropout here
        out.append(ens.predict(obs, act))
    assert np.array_equal(out[0], out[1])
    plain = RewardEnsemble(VEC, ACT, seed=4)
    plain.fit(left, right, mu, epochs=2, rng=np.random.default_rng(9))
    assert not np.array_equal(plain.predict(obs, act), out[0])  # dropout did act in training


def test_temporal_crops_are_one_random_length_per_pair_at_random_starts() -> None:
    ens = RewardEnsemble(VEC, ACT, temporal_crop=0.5)
    masks = crop_masks((3, 200), 9, ens.temporal_crop, torch.Generator().manual_seed(0))
    assert masks.shape == (3, 400, 9) and masks.dtype == torch.bool
    lengths = masks.sum(-1)
    assert int(lengths.min()) == 5 and int(lengths.max()) == 9  # ceil(0.5 · 9) … 9
    assert torch.equal(lengths[:, :200], lengths[:, 200:])  # a pair's two crops match
    # Each crop is one run of steps; the left and right starts are drawn apart.
    runs = (masks[..., 1:] & ~masks[..., :-1]).sum(-1) + masks[..., 0].long()
    assert bool((runs == 1).all())
    starts = masks.float().argmax(-1)
    assert bool((starts[:, :200] != starts[:, 200:]).any())
    assert set(starts.flatten().tolist()) == set(range(5))
    for bad in (0.0, 1.5, True):
        with pytest.raises(ValueError, match="temporal_crop must be a fraction"):
            RewardEnsemble(VEC, ACT, temporal_crop=bad)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="reward_temporal_crop must be a fraction"):
            Config(experimental=Experimental(reward_temporal_crop=bad))  # type: ignore[arg-type]


def test_a_fit_on_cropped_segments_is_reproducible_and_still_learns() -> None:
    rng = np.random.default_rng(5)
    w = rng.normal(size=6)
    left, right = make_segments(120, 10, rng, reward=w), make_segments(120, 10, rng, reward=w)
    mu = true_labels(left, right)
    obs, act = rng.normal(size=(64, 4)), rng.uniform(-1, 1, size=(64, 2))

    def fit(crop: float | None) -> tuple[np.ndarray, FitReport]:
        ens = RewardEnsemble(VEC, ACT, seed=1, temporal_crop=crop)
        report = ens.fit(left, right, mu, epochs=30, rng=np.random.default_rng(2))
        return ens.predict(obs, act), report

    cropped, report = fit(0.5)
    again, _ = fit(0.5)
    whole, whole_report = fit(None)
    assert np.array_equal(cropped, again) and not np.array_equal(cropped, whole)
    # Held out on whole segments: as good as whole-segment training on this task.
    assert report.val_accuracy > whole_report.val_accuracy - 0.05
    assert report.return_correlation is not None and report.return_correlation > 0.9


def test_non_finite_loss_raises_and_keeps_the_model() -> None:
    rng = np.random.default_rng(0)
    left, right = make_segments(20, 5, rng), make_segments(20, 5, rng)
    ens = RewardEnsemble(VEC, ACT, lr=1e30)
    probe_o, probe_a = rng.normal(size=(8, 4)), np.zeros((8, 2))
    before = ens.predict(probe_o, probe_a)
    with pytest.raises(FloatingPointError, match="learning rate"):
        ens.fit(left, right, rng.integers(0, 2, 20).astype(float), epochs=5)
    assert np.array_equal(ens.predict(probe_o, probe_a), before) and ens.version == 0


def test_cnn_fit_reduces_loss() -> None:
    rng = np.random.default_rng(0)
    left, right = image_segments(40, 4, rng), image_segments(40, 4, rng)
    mu = true_labels(left, right)
    ens = RewardEnsemble(IMG, gym.spaces.Discrete(3), hidden_sizes=(16,), lr=3e-3, batch_size=8)
    before = bt_loss(ens, left, right, mu)
    report = ens.fit(left, right, mu, epochs=3)
    after = bt_loss(ens, left, right, mu)
    assert after < before - 0.02, (before, after)
    assert math.isfinite(report.train_loss)


def pendulum_segments(n: int, k: int, seed: int) -> list[Segment]:
    """Segments of Pendulum-v1 under random actions, with the env's own reward."""
    env = gym.make("Pendulum-v1")
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        obs, _ = env.reset(seed=int(rng.integers(2**31)))
        o, a, r = [], [], []
        for _ in range(k):
            act = rng.uniform(-2, 2, size=(1,)).astype(np.float32)
            nxt, reward, *_ = env.step(act)
            o.append(obs)
            a.append(act)
            r.append(reward)
            obs = nxt
        o_arr = np.array(o)
        out.append(Segment(obs=o_arr, actions=np.array(a), next_obs=o_arr,
                           true_rewards=np.array(r)))
    env.close()
    return out


@pytest.fixture(scope="module")
def pendulum_pairs() -> tuple[list[Segment], list[Segment], np.ndarray]:
    segs = pendulum_segments(600, 20, seed=0)
    left, right = segs[:300], segs[300:]
    mu = true_labels(left, right)
    return left, right, mu


def learns(report: FitReport) -> bool:
    """The bar for "it learned the reward": well above chance on held-out pairs."""
    corr = report.return_correlation
    return report.val_accuracy >= 0.85 and corr is not None and corr >= 0.8


def test_learns_pendulum_reward_from_preferences(
    pendulum_pairs: tuple[list[Segment], list[Segment], np.ndarray],
) -> None:
    left, right, mu = pendulum_pairs
    env = gym.make("Pendulum-v1")
    ens = RewardEnsemble(env.observation_space, env.action_space, lr=1e-3, seed=0)
    report = ens.fit(left, right, mu, epochs=30, rng=np.random.default_rng(0))
    assert learns(report), report


def test_shuffled_labels_do_not_pass_the_learning_bar(
    pendulum_pairs: tuple[list[Segment], list[Segment], np.ndarray],
) -> None:
    left, right, mu = pendulum_pairs
    env = gym.make("Pendulum-v1")
    ens = RewardEnsemble(env.observation_space, env.action_space, lr=1e-3, seed=0)
    shuffled = np.random.default_rng(1).permutation(mu)
    report = ens.fit(left, right, shuffled, epochs=30, rng=np.random.default_rng(0))
    assert not learns(report), report
    assert report.val_accuracy < 0.65
