"""Segments for the database tests: every field set, every optional field unset, tiny ones,
and a check that two segments hold the same bits."""

from __future__ import annotations

import numpy as np

from prefrl_nb.data.segments import Comparison, Segment

SEGMENT_FIELDS = ("obs", "actions", "next_obs", "true_rewards", "qpos", "qvel", "state", "failed")


def full_segment(k: int = 4, seed: int = 0) -> Segment:
    """A MuJoCo-like segment with every optional field set and mixed dtypes."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(k + 1, 3)).astype(np.float32)
    obs[1, 0] = -0.0  # bit patterns must survive, not only values
    return Segment(
        obs=obs[:-1],
        actions=rng.normal(size=(k, 2)).astype(np.float32),
        next_obs=obs[1:],
        true_rewards=rng.normal(size=k),
        infos={
            "x_velocity": rng.normal(size=k),
            "contact": rng.normal(size=(k, 2)).astype(np.float32),
            "flag": rng.random(k) > 0.5,
            "count": np.arange(k, dtype=np.int64) * 2**40,
        },
        qpos=rng.normal(size=(k, 6)),
        qvel=rng.normal(size=(k, 6)),
        state=rng.integers(0, 9, size=(k, 2)).astype(np.int64),
        failed=np.array([False] * (k - 1) + [True]),
        env_id="Hopper-v5 ✓",
        timestep=2**40 + 3,
        episode=7,
        start=12,
    )


def sparse_segment(k: int = 3) -> Segment:
    """A discrete-action segment with every optional field ``None`` and next_obs not shifted."""
    return Segment(
        obs=np.arange(k * 4, dtype=np.int64).reshape(k, 4),
        actions=np.array([0, 1, 1][:k], dtype=np.int64),  # 0-d action shape
        next_obs=np.full((k, 4), 9, dtype=np.int64),
        failed=None,
    )


def tiny_segment(value: float = 0.0, k: int = 2) -> Segment:
    obs = np.full((k, 2), value)
    return Segment(obs=obs, actions=np.zeros((k, 1), np.float32), next_obs=obs + 1.0)


def assert_same_segment(a: Segment, b: Segment) -> None:
    for name in SEGMENT_FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        if x is None or y is None:
            assert x is None and y is None, name
            continue
        assert x.dtype == y.dtype and x.shape == y.shape, name
        assert x.tobytes() == y.tobytes(), name
    assert list(a.infos) == list(b.infos)
    for key in a.infos:
        x, y = np.asarray(a.infos[key]), np.asarray(b.infos[key])
        assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), key
    assert (a.env_id, a.timestep, a.episode, a.start) == (b.env_id, b.timestep, b.episode, b.start)


def cid(c: Comparison) -> int:
    """The id of a stored comparison (``Comparison.id`` is optional in the data model)."""
    assert c.id is not None
    return c.id
