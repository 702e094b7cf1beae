"""Which comparisons each ensemble member trains on and which it holds out (paper §2.2.3).

Each member holds out **1/e of the comparisons** for validation, chosen by a member-specific
scramble of the pairs' content keys (so the hold-out is the same in every fit), and trains on
a **bootstrap resample** of the rest: as many draws with replacement as it has pairs.
"""

from __future__ import annotations

import math

import numpy as np

VAL_FRACTION = 1.0 / math.e
"""Share of the comparisons each member holds out for validation (the paper's 1/e)."""


def validation_size(n: int, fraction: float = VAL_FRACTION) -> int:
    """How many of ``n`` comparisons a member holds out: round(n · fraction) (the paper's
    1/e by default), at least 1 if n ≥ 2."""
    if n < 2:
        return 0
    return max(1, round(n * fraction))


_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


def _mix64(z: np.ndarray) -> np.ndarray:
    """splitmix64's finalizer: scrambles uint64 keys so that every bit depends on every bit."""
    z = z ^ (z >> np.uint64(30))
    z = z * _MIX1
    z = z ^ (z >> np.uint64(27))
    z = z * _MIX2
    return z ^ (z >> np.uint64(31))


def pair_keys(
    left_obs: np.ndarray, left_act: np.ndarray, right_obs: np.ndarray, right_act: np.ndarray,
) -> np.ndarray:
    """A 64-bit content key per pair, the same for the same pair in every fit.

    The key hashes each segment's first and last observation and all its actions,
    vectorized over pairs (a multiply–add over 32-bit words, then a 64-bit mix).

    Args:
        left_obs: Shape ``(P, k, *obs_shape)``; the others alike.

    Returns:
        Keys of shape ``(P,)``, dtype uint64.
    """
    p = len(left_obs)
    parts = [left_obs[:, [0, -1]], left_act, right_obs[:, [0, -1]], right_act]
    raw = np.concatenate(
        [np.ascontiguousarray(x).reshape(p, -1).view(np.uint8) for x in parts], axis=1
    )
    pad = -raw.shape[1] % 4
    if pad:
        raw = np.concatenate([raw, np.zeros((p, pad), dtype=np.uint8)], axis=1)
    words = raw.view(np.uint32).astype(np.uint64)  # (P, W)
    weights = np.random.default_rng(0x9E3779B9).integers(
        1, 2**63, size=words.shape[1], dtype=np.uint64
    ) | np.uint64(1)
    # uint64 arithmetic on arrays wraps modulo 2**64, which is what a hash wants.
    return _mix64((words * weights).sum(axis=1, dtype=np.uint64))


def member_splits(
    keys: np.ndarray, n_members: int, *, salt: int, rng: np.random.Generator,
    val_fraction: float = VAL_FRACTION,
) -> tuple[np.ndarray, np.ndarray]:
    """Each member's validation hold-out and bootstrap resample of the rest.

    Member m ranks the pairs by a member-specific scramble of their content keys and holds
    out the first round(n · val_fraction), n/e by default. The hold-out is therefore random
    per member but *the same in every fit*: fits warm-start from the previous weights, and
    a split drawn afresh each fit would soon put pairs a member was trained on into its
    validation set, making validation loss look like training loss and the L2 controller
    useless. The bootstrap (|train| draws with replacement from the member's training
    pairs) is drawn anew from ``rng``.

    Args:
        keys: Content keys of the pairs, shape ``(P,)`` uint64 (:func:`pair_keys`).
        n_members: M.
        salt: Makes the ranking specific to this ensemble (its seed).
        rng: Source of the bootstrap draws.
        val_fraction: The share of pairs each member holds out (:func:`validation_size`).

    Returns:
        ``train`` of shape ``(M, P - n_val)`` (indices, with repeats) and ``val`` of shape
        ``(M, n_val)`` (distinct indices, disjoint from that member's training pairs).
    """
    n = len(keys)
    n_val = validation_size(n, val_fraction)
    salts = _mix64(np.arange(n_members, dtype=np.uint64) + np.uint64(salt * 1_000_003 + 1))
    ranked = np.argsort(_mix64(keys[None, :] ^ salts[:, None]), axis=1, kind="stable")
    val, rest = ranked[:, :n_val], ranked[:, n_val:]
    draws = rng.integers(0, rest.shape[1], size=rest.shape)
    return np.take_along_axis(rest, draws, axis=1), val
