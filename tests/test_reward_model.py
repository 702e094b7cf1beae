"""Tests of the reward ensemble: loss, splits, L2 control, normalization, learning, I/O."""

from __future__ import annotations

import math
import threading
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from prefrl_nb.config import Config
from prefrl_nb.data.segments import Segment
from prefrl_nb.reward.ensemble import (
    FitReport,
    RewardEnsemble,
    adapt_l2,
    member_splits,
    pair_keys,
    preference_loss,
    preference_probability,
    stack_segments,
    validation_size,
)
from prefrl_nb.workbench import Workbench

VEC = gym.spaces.Box(-np.inf, np.inf, (4,), np.float64)
ACT = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)


def make_segments(
    n: int, k: int, rng: np.random.Generator, *, obs_dim: int = 4, act_dim: int = 2,
    reward: np.ndarray | None = None,
) -> list[Segment]:
    """Random segments; with ``reward`` (a weight vector), true reward = [o, a] · reward."""
    out = []
    for _ in range(n):
        obs = rng.normal(size=(k, obs_dim))
        act = rng.uniform(-1, 1, size=(k, act_dim)).astype(np.float32)
        true = None if reward is None else np.concatenate([obs, act], axis=1) @ reward
        out.append(Segment(obs=obs, actions=act, next_obs=obs, true_rewards=true))
    return out


def true_labels(left: list[Segment], right: list[Segment]) -> np.ndarray:
    """μ = 1 where the left segment's true return is higher, else 0; shape ``(P,)``."""
    true_l = np.array([s.true_return for s in left], dtype=float)
    true_r = np.array([s.true_return for s in right], dtype=float)
    return (true_l > true_r).astype(float)


def bt_loss(
    ens: RewardEnsemble, left: list[Segment], right: list[Segment], mu: np.ndarray,
) -> float:
    """The mean noisy Bradley–Terry loss of the published model over all pairs and members."""
    lo, la = stack_segments(left)
    ro, ra = stack_segments(right)
    d = torch.as_tensor(ens.segment_returns(lo, la) - ens.segment_returns(ro, ra))
    return float(preference_loss(d, torch.zeros_like(d), torch.as_tensor(mu)))


# ---------------------------------------------------------------------------------------
# The loss, by hand
# ---------------------------------------------------------------------------------------


def test_loss_at_equal_returns_is_log_2() -> None:
    # d = 0: P̂ = sigmoid(0) = 0.5, P = 0.9·0.5 + 0.05 = 0.5, loss = −ln 0.5 = ln 2 for any μ.
    zero = torch.zeros(3, dtype=torch.float64)
    mu = torch.tensor([1.0, 0.0, 0.5], dtype=torch.float64)
    losses = preference_loss(zero, zero, mu, reduction="none")
    assert torch.allclose(losses, torch.full((3,), math.log(2), dtype=torch.float64))


def test_loss_with_the_ten_percent_random_answers() -> None:
    # d = ln 3: P̂ = 3/(3+1) = 0.75, P = 0.9·0.75 + 0.05 = 0.725, 1 − P = 0.275.
    # μ = 1:   −ln 0.725 = 0.3215836
    # μ = 0:   −ln 0.275 = 1.2909842
    # μ = 0.5: −(ln 0.725 + ln 0.275)/2 = 0.8062839 (a tie)
    left = torch.full((3,), math.log(3), dtype=torch.float64)
    right = torch.zeros(3, dtype=torch.float64)
    mu = torch.tensor([1.0, 0.0, 0.5], dtype=torch.float64)
    losses = preference_loss(left, right, mu, reduction="none")
    expected = torch.tensor([0.3215836, 1.2909842, 0.8062839], dtype=torch.float64)
    assert torch.allclose(losses, expected, atol=1e-6)
    # The mean over pairs, and over an (M, P) block with μ broadcast over members.
    assert float(preference_loss(left, right, mu)) == pytest.approx(expected.mean().item())
    block = preference_loss(left.expand(2, 3), right.expand(2, 3), mu, reduction="none")
    assert block.shape == (2, 3) and torch.allclose(block[1], expected, atol=1e-6)
    # Without the noise term: −ln 0.75 = 0.2876821.
    assert float(preference_loss(left[:1], right[:1], mu[:1], noise=0.0)) == pytest.approx(
        0.2876821, abs=1e-6
    )


def test_tie_is_minimised_at_equal_returns() -> None:
    d = torch.linspace(-3, 3, 61, dtype=torch.float64)
    losses = preference_loss(d, torch.zeros_like(d), torch.full_like(d, 0.5), reduction="none")
    assert int(torch.argmin(losses)) == 30  # d = 0
    assert torch.allclose(losses, losses.flip(0))  # symmetric in d


def test_loss_stays_bounded_for_extreme_reward_differences() -> None:
    # d = ±10⁴: P̂ rounds to 1 or 0 but P = 0.95 or 0.05, so a wrong answer costs
    # −ln 0.05 = 2.9957323 and a right one −ln 0.95 = 0.0512933; the gradient stays finite.
    d = torch.tensor([1e4, 1e4, -1e4, -1e4], dtype=torch.float32, requires_grad=True)
    mu = torch.tensor([0.0, 1.0, 1.0, 0.0])
    losses = preference_loss(d, torch.zeros(4), mu, reduction="none")
    assert torch.allclose(losses, torch.tensor([2.9957323, 0.0512933, 2.9957323, 0.0512933]))
    losses.sum().backward()
    assert d.grad is not None and torch.isfinite(d.grad).all()
    # Without the random-answer term the same wrong answer would cost about 10⁴.
    plain = preference_loss(d.detach()[:1], torch.zeros(1), mu[:1], noise=0.0)
    assert float(plain) == pytest.approx(1e4)
    with pytest.raises(ValueError, match="noise"):
        preference_loss(d, d, mu, noise=1.0)


def test_preference_probability_is_a_stable_sigmoid() -> None:
    # sigmoid(ln 3) = 3/4, sigmoid(0) = 1/2, and ±10⁴ saturate without overflow warnings.
    with np.errstate(all="raise"):
        p = preference_probability(np.array([math.log(3), 0.0, 1e4, -1e4]))
    assert np.allclose(p, [0.75, 0.5, 1.0, 0.0])


# ---------------------------------------------------------------------------------------
# Splits, bootstrap, L2 controller
# ---------------------------------------------------------------------------------------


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
        Config(env_id="CartPole-v1", reward_val_fraction=1.5)


def test_pair_keys_follow_content() -> None:
    rng = np.random.default_rng(0)
    segs = make_segments(6, 5, rng)
    lo, la = stack_segments(segs[:3])
    ro, ra = stack_segments(segs[3:])
    keys = pair_keys(lo, la, ro, ra)
    assert keys.dtype == np.uint64 and len(set(keys.tolist())) == 3
    assert np.array_equal(keys, pair_keys(lo.copy(), la.copy(), ro.copy(), ra.copy()))
    assert not np.array_equal(keys, pair_keys(ro, ra, lo, la))  # order matters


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
        Config(reward_l2_max=math.inf)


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
    with Workbench(Config(env_id="CartPole-v1", reward_l2_adapt=False),
                   tmp_path / "s.sqlite") as wb:
        assert wb.reward_model_kwargs()["l2_adaptive"] is False
        assert RewardEnsemble(**wb.reward_model_kwargs()).l2_adaptive is False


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
    masks = ens._crop_masks((3, 200), 9, torch.Generator().manual_seed(0))  # (M, 2B, k)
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
            Config(reward_temporal_crop=bad)  # type: ignore[arg-type]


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


# ---------------------------------------------------------------------------------------
# Normalization and vectorization
# ---------------------------------------------------------------------------------------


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


def test_batched_mlp_equals_each_member_run_alone() -> None:
    ens = RewardEnsemble(VEC, ACT, n_members=4, hidden_sizes=(8, 5), seed=3)
    params = ens.state_dict()["params"]
    rng = np.random.default_rng(0)
    obs, act = rng.normal(size=(6, 7, 4)), rng.uniform(-1, 1, size=(6, 7, 2))
    x = torch.cat([torch.as_tensor(obs), torch.as_tensor(act)], -1).float()  # (P, k, 6)
    raw = ens.raw_rewards(obs, act)
    assert raw.shape == (4, 6, 7)
    for m in range(4):
        h = x
        for layer in ("fcs.0", "fcs.1"):
            h = F.leaky_relu(h @ params[f"{layer}.weight"][m] + params[f"{layer}.bias"][m], 0.01)
        ref = (h @ params["out.weight"][m] + params["out.bias"][m]).squeeze(-1)
        assert torch.allclose(raw[m], ref, atol=1e-6)
    # The training path (each member its own steps) agrees with the shared-input path.
    net = ens._snapshot.net
    enc_o, enc_a, _ = ens._layout.encode(obs, act)
    own = net(enc_o.expand(4, -1, -1), enc_a.expand(4, -1, -1), shared=False)
    assert torch.allclose(own, raw.reshape(4, -1), atol=1e-6)


IMG = gym.spaces.Box(0, 255, (16, 16, 2), np.uint8)


def image_segments(n: int, k: int, rng: np.random.Generator) -> list[Segment]:
    out = []
    for _ in range(n):
        obs = rng.integers(0, 256, size=(k, 16, 16, 2), dtype=np.uint8)
        act = rng.integers(0, 3, size=k)
        # True reward: brightness of the top-left quadrant of channel 0.
        true = obs[:, :8, :8, 0].mean(axis=(1, 2)) / 255.0
        out.append(Segment(obs=obs, actions=act, next_obs=obs, true_rewards=true))
    return out


def test_cnn_shapes_and_reference_equivalence() -> None:
    ens = RewardEnsemble(IMG, gym.spaces.Discrete(3), hidden_sizes=(8,), seed=0)
    rng = np.random.default_rng(0)
    obs = rng.integers(0, 256, size=(2, 3, 16, 16, 2), dtype=np.uint8)
    act = rng.integers(0, 3, size=(2, 3))
    raw = ens.raw_rewards(obs, act)
    assert raw.shape == (3, 2, 3)
    assert ens.predict(obs[0], act[0]).shape == (3,)
    # Member m alone: plain convs with its 16 filters, on channels-first frames.
    p = ens.state_dict()["params"]
    x = torch.as_tensor(obs.reshape(6, 16, 16, 2)).permute(0, 3, 1, 2).float() / 255
    a = F.one_hot(torch.as_tensor(act.reshape(6)), 3).float()
    for m in range(3):
        h = x
        for i, (_, stride) in enumerate(((7, 3), (5, 2), (3, 1), (3, 1))):
            w, b = p[f"convs.{i}.weight"], p[f"convs.{i}.bias"]
            sl = slice(16 * m, 16 * (m + 1))
            h = F.leaky_relu(F.conv2d(h, w[sl], b[sl], stride, w.shape[-1] // 2), 0.01)
        h = torch.cat([h.flatten(1), a], 1)
        h = F.leaky_relu(h @ p["fcs.0.weight"][m] + p["fcs.0.bias"][m], 0.01)
        ref = (h @ p["out.weight"][m] + p["out.bias"][m]).squeeze(-1)
        assert torch.allclose(raw[m].reshape(6), ref, atol=1e-5)
    # Channels-first frames and Atari-sized frames (unpadded, as in the paper) work too.
    chw = RewardEnsemble(gym.spaces.Box(0, 255, (2, 16, 16), np.uint8), gym.spaces.Discrete(3))
    assert chw.raw_rewards(obs[0].transpose(0, 3, 1, 2), act[0]).shape == (3, 3)
    atari = RewardEnsemble(gym.spaces.Box(0, 255, (84, 84, 4), np.uint8), gym.spaces.Discrete(6))
    assert atari._snapshot.net.convs[0].padding == 0
    frames = np.zeros((2, 84, 84, 4), dtype=np.uint8)
    assert atari.predict(frames, np.array([0, 5])).shape == (2,)


def test_discrete_observations_and_actions_are_one_hot() -> None:
    ens = RewardEnsemble(gym.spaces.Discrete(5), gym.spaces.Discrete(2, start=1), seed=0)
    obs, act = np.array([[0, 4, 2]]), np.array([[1, 2, 2]])
    raw = ens.raw_rewards(obs, act)
    assert raw.shape == (3, 1, 3)
    # One-hot inputs: o = 4 and o = 2 with the same action differ; the same step repeats
    # (to rounding: a batch of another size may take another matmul kernel, e.g. on AMD EPYC).
    again = ens.raw_rewards(np.array([[0, 4, 2, 0]]), np.array([[1, 2, 2, 1]]))
    assert torch.allclose(again[:, 0, :3], raw[:, 0], rtol=0, atol=1e-6)
    assert torch.allclose(again[..., 3], raw[..., 0], rtol=0, atol=1e-6)
    assert not torch.equal(raw[:, 0, 1], raw[:, 0, 2])
    with pytest.raises(ValueError, match=r"must lie in \[1, 3\)"):
        ens.predict(np.array([0]), np.array([0]))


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


# ---------------------------------------------------------------------------------------
# Learning, honestly
# ---------------------------------------------------------------------------------------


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


# ---------------------------------------------------------------------------------------
# Bad input, saving, threads
# ---------------------------------------------------------------------------------------


def test_bad_inputs_get_clear_errors() -> None:
    rng = np.random.default_rng(0)
    ens = RewardEnsemble(VEC, ACT)
    good = make_segments(3, 5, rng)
    with pytest.raises(ValueError, match="observation space has shape"):
        ens.predict(np.zeros((5, 3)), np.zeros((5, 2)))
    with pytest.raises(ValueError, match="actions have shape"):
        ens.predict(np.zeros((5, 4)), np.zeros((4, 2)))
    with pytest.raises(ValueError, match="observation space has shape"):
        wrong = make_segments(3, 5, rng, obs_dim=3)
        ens.fit(wrong, wrong, np.ones(3))
    with pytest.raises(ValueError, match="no comparisons"):
        ens.fit([], [], np.zeros(0))
    with pytest.raises(ValueError, match="NaN"):
        ens.predict(np.full((2, 4), np.nan), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="NaN"):
        ens.update_normalization(np.zeros((2, 4)), np.array([[0.0, np.inf]] * 2))
    with pytest.raises(ValueError, match="NaN or inf"):  # a Segment refuses NaN itself
        Segment(obs=np.full((2, 4), np.nan), actions=np.zeros((2, 2)), next_obs=np.zeros((2, 4)))
    with pytest.raises(ValueError, match="float32"):  # finite in float64, inf in float32
        ens.predict(np.full((1, 4), 1e39), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="μ must lie in"):
        ens.fit(good, good, np.array([1.0, np.nan, 0.0]))
    with pytest.raises(ValueError, match="one μ per comparison"):
        ens.fit(good, good, np.ones(2))
    with pytest.raises(ValueError, match="same length"):
        ens.fit(good[:2] + make_segments(1, 6, rng), good, np.ones(3))
    with pytest.raises(ValueError, match="Discrete|discrete"):
        disc = RewardEnsemble(VEC, gym.spaces.Discrete(3))
        disc.predict(np.zeros((2, 4)), np.array([0, 3]))
    with pytest.raises(ValueError, match="not supported"):
        RewardEnsemble(gym.spaces.Dict({"a": VEC}), ACT)


def test_non_finite_loss_raises_and_keeps_the_model() -> None:
    rng = np.random.default_rng(0)
    left, right = make_segments(20, 5, rng), make_segments(20, 5, rng)
    ens = RewardEnsemble(VEC, ACT, lr=1e30)
    probe_o, probe_a = rng.normal(size=(8, 4)), np.zeros((8, 2))
    before = ens.predict(probe_o, probe_a)
    with pytest.raises(FloatingPointError, match="learning rate"):
        ens.fit(left, right, rng.integers(0, 2, 20).astype(float), epochs=5)
    assert np.array_equal(ens.predict(probe_o, probe_a), before) and ens.version == 0


def test_state_dict_round_trip(tmp_path: object) -> None:
    from pathlib import Path

    rng = np.random.default_rng(0)
    w = rng.normal(size=6)
    left, right = make_segments(30, 5, rng, reward=w), make_segments(30, 5, rng, reward=w)
    mu = true_labels(left, right)
    ens = RewardEnsemble(VEC, ACT, seed=1, lr=1e-2, norm_window=32)
    ens.update_normalization(rng.normal(size=(20, 4)), np.zeros((20, 2)))
    ens.update_normalization(rng.normal(size=(30, 4)), np.zeros((30, 2)))  # wraps around
    ens.fit(left, right, mu, epochs=2)
    path = Path(str(tmp_path)) / "reward.pt"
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


def test_stack_segments_checks_shapes() -> None:
    rng = np.random.default_rng(0)
    obs, act = stack_segments(make_segments(3, 5, rng))
    assert obs.shape == (3, 5, 4) and act.shape == (3, 5, 2)
    with pytest.raises(ValueError, match="#1"):
        stack_segments(make_segments(1, 5, rng) + make_segments(1, 4, rng))
    with pytest.raises(ValueError, match="no segments"):
        stack_segments([])


# ---------------------------------------------------------------------------------------
# The absorbing state
# ---------------------------------------------------------------------------------------

FLAGGED = gym.spaces.Box(-np.inf, np.inf, (3,), np.float32)  # two features + the flag


def failing_segments(
    n: int, k: int, rng: np.random.Generator,
) -> list[Segment]:
    """CartPole-like segments: true reward 1 per live step, 0 once absorbed; the absorbed
    steps carry the placeholder action 0, the live ones random actions in {0, 1}."""
    out = []
    for _ in range(n):
        live = int(rng.integers(0, k + 1))
        absorbed = np.arange(k) >= live
        obs = np.concatenate(
            [rng.normal(size=(k, 2)), absorbed[:, None]], axis=1
        ).astype(np.float32)
        act = np.where(absorbed, 0, rng.integers(0, 2, size=k))
        out.append(Segment(obs=obs, actions=act, next_obs=obs,
                           true_rewards=(~absorbed).astype(float)))
    return out


def test_flagged_steps_share_one_learned_reward_per_member() -> None:
    rng = np.random.default_rng(0)
    ens = RewardEnsemble(FLAGGED, gym.spaces.Discrete(2), absorbing_flag=True, seed=0)
    left, right = failing_segments(120, 10, rng), failing_segments(120, 10, rng)
    ens.fit(left, right, true_labels(left, right), epochs=60)
    probe = np.concatenate([rng.normal(size=(50, 2)) * 3, np.ones((50, 1))], axis=1)
    per_member = ens.member_predict(probe, rng.integers(0, 2, size=50))
    # Whatever the frozen observation or the action: one value per member.
    np.testing.assert_allclose(per_member, per_member[:, :1].repeat(50, axis=1), atol=1e-6)
    live = np.concatenate([rng.normal(size=(200, 2)), np.zeros((200, 1))], axis=1)
    r_push_left = ens.predict(live, np.zeros(200, dtype=int)).mean()
    r_push_right = ens.predict(live, np.ones(200, dtype=int)).mean()
    r_abs = ens.predict(probe[:1], np.zeros(1, dtype=int))[0]
    # The labels only say "alive beats absorbed": the live reward must not depend on the
    # action, although action 0 is the one that co-occurs with the absorbing state.
    gap = min(r_push_left, r_push_right) - r_abs
    assert gap > 1.0, (r_push_left, r_push_right, r_abs)
    assert abs(r_push_left - r_push_right) < 0.2 * gap, (r_push_left, r_push_right, r_abs)


def test_absorbing_flag_needs_vector_observations_and_round_trips() -> None:
    with pytest.raises(ValueError, match="absorbing_flag needs vector observations"):
        RewardEnsemble(gym.spaces.Discrete(4), ACT, absorbing_flag=True)
    rng = np.random.default_rng(1)
    ens = RewardEnsemble(FLAGGED, gym.spaces.Discrete(2), absorbing_flag=True, seed=3)
    left, right = failing_segments(20, 6, rng), failing_segments(20, 6, rng)
    ens.fit(left, right, true_labels(left, right), epochs=5)
    other = RewardEnsemble(FLAGGED, gym.spaces.Discrete(2), absorbing_flag=True, seed=4)
    other.load_state_dict(ens.state_dict())
    obs = np.concatenate([rng.normal(size=(8, 2)), rng.integers(0, 2, (8, 1))], axis=1)
    act = rng.integers(0, 2, size=8)
    assert np.array_equal(other.predict(obs, act), ens.predict(obs, act))
    with pytest.raises(ValueError, match="absorbing_flag"):
        RewardEnsemble(FLAGGED, gym.spaces.Discrete(2)).load_state_dict(ens.state_dict())


def test_input_norm_standardizes_by_the_first_fits_steps_and_keeps_that_scale() -> None:
    rng = np.random.default_rng(0)

    def segments(n: int) -> list[Segment]:
        # Entry 0 matters but spans ±0.01; entry 1 is noise spanning ±30.
        out = []
        for _ in range(n):
            obs = rng.normal(size=(10, 4)) * np.array([0.01, 30.0, 1.0, 1.0])
            act = np.zeros((10, 2), dtype=np.float32)
            out.append(Segment(obs=obs, actions=act, next_obs=obs, true_rewards=-np.abs(
                obs[:, 0]) * 100))
        return out

    left, right = segments(300), segments(300)
    mu = true_labels(left, right)
    test_l, test_r = segments(200), segments(200)
    test_mu = true_labels(test_l, test_r)

    def accuracy(ens: RewardEnsemble) -> float:
        d = [ens.predict(a.obs, a.actions).sum() - ens.predict(b.obs, b.actions).sum()
             for a, b in zip(test_l, test_r, strict=True)]
        return float(np.mean((np.array(d) > 0) == (test_mu > 0.5)))

    plain, scaled = (RewardEnsemble(VEC, ACT, seed=0, input_norm=flag) for flag in (False, True))
    for ens in (plain, scaled):
        ens.fit(left, right, mu, epochs=20, rng=np.random.default_rng(1))
    net = scaled._snapshot.net
    obs = np.concatenate([s.obs for s in left + right])
    np.testing.assert_allclose(net.in_shift.numpy(), obs.mean(0), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(net.in_scale.numpy(), 1 / obs.std(0), rtol=1e-4)
    # These actions are all 0: a constant entry is left as it is.
    assert torch.equal(net.act_shift, torch.zeros(2)) and torch.equal(net.act_scale, torch.ones(2))
    assert accuracy(scaled) > accuracy(plain) + 0.1
    # A refit keeps the scale (a changing input scale would move what was learned).
    before = net.in_scale.clone()
    scaled.fit(test_l, test_r, test_mu, epochs=1, rng=np.random.default_rng(2))
    assert torch.equal(scaled._snapshot.net.in_scale, before)
    # Saved and loaded with its scale; an ensemble without the option refuses the state.
    other = RewardEnsemble(VEC, ACT, input_norm=True)
    other.load_state_dict(scaled.state_dict())
    assert np.array_equal(other.predict(obs[:5], np.zeros((5, 2))),
                          scaled.predict(obs[:5], np.zeros((5, 2))))
    with pytest.raises(ValueError, match="does not fit"):
        RewardEnsemble(VEC, ACT).load_state_dict(scaled.state_dict())


def test_input_norm_standardizes_box_actions_and_loads_states_saved_before_that() -> None:
    rng = np.random.default_rng(0)

    def segments(n: int) -> list[Segment]:
        # Only the first action's entry matters, and it spans ±0.01.
        out = []
        for _ in range(n):
            obs = rng.normal(size=(10, 4))
            act = (rng.uniform(-1, 1, size=(10, 2)) * np.array([0.01, 1.0])).astype(np.float32)
            out.append(Segment(obs=obs, actions=act, next_obs=obs,
                               true_rewards=-np.abs(act[:, 0]) * 100))
        return out

    left, right = segments(300), segments(300)
    mu = true_labels(left, right)
    ens = RewardEnsemble(VEC, ACT, seed=0, input_norm=True)
    ens.fit(left, right, mu, epochs=5, rng=np.random.default_rng(1))
    net = ens._snapshot.net
    act = np.concatenate([s.actions for s in left + right])
    np.testing.assert_allclose(net.act_shift.numpy(), act.mean(0), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(net.act_scale.numpy(), 1 / act.std(0), rtol=1e-4)
    # A state saved before actions were standardized has no such buffers: it loads with
    # actions read as they are (shift 0, scale 1), as it was fitted.
    old = ens.state_dict()
    old["params"] = {k: v for k, v in old["params"].items() if not k.startswith("act_")}
    other = RewardEnsemble(VEC, ACT, input_norm=True)
    other.load_state_dict(old)
    loaded = other._snapshot.net
    assert torch.equal(loaded.act_shift, torch.zeros(2)) and torch.equal(loaded.act_scale,
                                                                        torch.ones(2))
    assert torch.equal(loaded.in_scale, net.in_scale)
    # Discrete actions are one-hot: never standardized.
    disc = RewardEnsemble(VEC, gym.spaces.Discrete(3), seed=0, input_norm=True)
    segs = [Segment(obs=rng.normal(size=(10, 4)), actions=rng.integers(0, 3, 10),
                    next_obs=rng.normal(size=(10, 4)), true_rewards=np.zeros(10))
            for _ in range(20)]
    disc.fit(segs[:10], segs[10:], np.full(10, 0.5), epochs=1, rng=np.random.default_rng(0))
    dnet = disc._snapshot.net
    assert bool(dnet.in_set) and torch.equal(dnet.act_scale, torch.ones(3))
