"""How segments and steps become the net's inputs: checks, one-hot, input normalization."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from prefrl_nb.data.segments import Segment
from prefrl_nb.reward.encoding import stack_segments
from prefrl_nb.reward.ensemble import RewardEnsemble
from tests.reward_for_tests import ACT, VEC, make_segments, true_labels


def test_stack_segments_checks_shapes() -> None:
    rng = np.random.default_rng(0)
    obs, act = stack_segments(make_segments(3, 5, rng))
    assert obs.shape == (3, 5, 4) and act.shape == (3, 5, 2)
    with pytest.raises(ValueError, match="#1"):
        stack_segments(make_segments(1, 5, rng) + make_segments(1, 4, rng))
    with pytest.raises(ValueError, match="no segments"):
        stack_segments([])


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
