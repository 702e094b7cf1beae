"""Small statistics shared by the reward model, the status line and the plots."""

from __future__ import annotations

import numpy as np


def correlation(a: np.ndarray, b: np.ndarray, *, min_points: int = 3) -> float | None:
    """Pearson correlation of the finite pairs of ``a`` and ``b`` (each shape (N,)).

    None when fewer than ``min_points`` pairs are finite or either side is constant
    (a correlation would be undefined or meaningless).

    >>> correlation(np.array([1.0, 2.0, 3.0]), np.array([2.0, 4.0, 7.0])) > 0.98
    True
    >>> correlation(np.array([1.0, 1.0, 1.0]), np.array([1.0, 2.0, 3.0])) is None
    True
    """
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    b = np.asarray(b, dtype=np.float64).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"correlation needs two series of one length, got {a.shape}, {b.shape}")
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < min_points or a[ok].std() < 1e-12 or b[ok].std() < 1e-12:
        return None
    return float(np.corrcoef(a[ok], b[ok])[0, 1])
