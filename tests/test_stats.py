"""The shared correlation: finite pairs only, None where it is undefined."""

from __future__ import annotations

import doctest

import numpy as np
import pytest

import prefrl_nb.reward.stats as stats
from prefrl_nb.reward.stats import correlation


def test_the_docstring_examples_hold() -> None:
    result = doctest.testmod(stats)
    assert result.attempted >= 2 and result.failed == 0


def test_correlation_skips_non_finite_pairs_and_refuses_unequal_lengths() -> None:
    a = np.array([1.0, 2.0, np.nan, 3.0, 4.0])
    b = np.array([2.0, 4.0, 5.0, np.inf, 8.0])
    assert correlation(a, b) == pytest.approx(1.0)  # (1,2), (2,4), (4,8) remain
    assert correlation(a[:2], b[:2]) is None  # two points are not enough by default
    assert correlation(a[:2], b[:2], min_points=2) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="one length"):
        correlation(a, b[:3])
