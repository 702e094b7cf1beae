"""The Bradley–Terry loss with the 10 % random answers, by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from prefrl_nb.reward.loss import preference_loss, preference_probability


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
