"""The L2 controller: each member's regularization adapted to its own overfitting (paper §2.2.3).

After every epoch, a member whose validation loss exceeds 1.5 × its training loss gets a
larger L2 coefficient λ, one below 1.1 × a smaller one; so validation loss stays at
1.1–1.5 × training loss.
"""

from __future__ import annotations

import numpy as np

L2_BAND = (1.1, 1.5)
"""Target range of validation loss ÷ training loss for the L2 controller."""
L2_MIN = 1e-6
"""The smallest λ the controller lowers a member's coefficient to (other than 0: off)."""


def adapt_l2(
    l2: np.ndarray, train_loss: np.ndarray, val_loss: np.ndarray, *, factor: float = 1.25,
    bounds: tuple[float, float] = (L2_MIN, 1.0),
) -> np.ndarray:
    """One step of the L2 controller that keeps val loss within 1.1–1.5 × train loss.

    Args:
        l2: λ per member, shape ``(M,)``.
        train_loss: Each member's loss on its training pairs, shape ``(M,)``.
        val_loss: Each member's loss on its held-out pairs, shape ``(M,)``.
        factor: λ is multiplied by it when the member overfits (ratio > 1.5) and divided by
            it when it underfits (ratio < 1.1).
        bounds: λ is clamped to this range; a λ of 0 (regularization off) stays 0.

    Returns:
        The new λ per member, shape ``(M,)``.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.asarray(val_loss, np.float64) / np.asarray(train_loss, np.float64)
    new = np.where(ratio > L2_BAND[1], l2 * factor, np.where(ratio < L2_BAND[0], l2 / factor, l2))
    # λ = 0 means no regularization: it stays off.
    return np.where(np.asarray(l2) > 0, np.clip(new, bounds[0], bounds[1]), 0.0)
