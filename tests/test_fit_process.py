"""The fit process's side of a fit: image segments encoded once and held once."""

from __future__ import annotations

import gc
import weakref
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

from prefrl_nb.data.segments import Comparison, Segment
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.reward.ensemble import RewardEnsemble
from prefrl_nb.session import fit_process
from prefrl_nb.session.fit_process import FrameCache, _Fitter, fit_from_db, state_to_arrays

SPACE = gym.spaces.Box(0, 255, (8, 8, 1), np.uint8)
KWARGS: dict[str, Any] = {"observation_space": SPACE, "action_space": gym.spaces.Discrete(3),
                          "n_members": 2, "hidden_sizes": (4,), "cnn": "small", "seed": 0}


def _segments(n: int) -> list[Segment]:
    rng = np.random.default_rng(0)
    return [Segment(obs=rng.integers(0, 256, (5, 8, 8, 1), dtype=np.uint8),
                    actions=rng.integers(0, 3, 5), next_obs=np.zeros((5, 8, 8, 1), np.uint8),
                    true_rewards=np.full(5, float(i)))
            for i in range(n)]


def test_a_cached_fit_holds_each_segment_once_for_its_pairs_and_its_steps(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    segs = _segments(6)
    ens = RewardEnsemble(**KWARGS)
    seen: dict[str, Any] = {}
    fit_encoded = ens.fit_encoded

    def spy(pairs: Any, keys: Any, steps: Any, **kwargs: Any) -> Any:
        seen.update(pairs=pairs, steps=steps)
        return fit_encoded(pairs, keys, steps, **kwargs)

    monkeypatch.setattr(ens, "fit_encoded", spy)
    with PreferenceDB(tmp_path / "s.sqlite") as db:
        ids = db.add_segments(segs)
        # Segment 0 is in three comparisons, on both sides.
        db.add_comparisons([Comparison(ids[a], ids[b], "left", "teacher:perfect", 0.0)
                            for a, b in ((0, 1), (2, 0), (0, 3), (4, 5))])
        out = fit_from_db(ens, db, False, np.random.default_rng(1), None, epochs=1,
                          cache=FrameCache())
    assert out is not None and out[1] == 4
    pairs, steps = seen["pairs"], seen["steps"]
    assert pairs.obs.shape == (6, 5, 1, 4, 4)  # six distinct segments (pooled frames)
    assert pairs.obs is steps.obs and pairs.act is steps.act  # not a copy for each use
    # Rows in the order first seen, the left sides first: segments 0, 2, 4, 1, 3, 5.
    assert pairs.left.tolist() == [0, 1, 0, 2] and pairs.right.tolist() == [3, 0, 4, 5]
    for row, seg in zip([0, 1, 2, 3, 4, 5], [0, 2, 4, 1, 3, 5], strict=True):
        assert (pairs.obs[row] == ens.encode(segs[seg].obs, segs[seg].actions)[0]).all()
    left, _ = pairs.sides(pairs.left.new_tensor([[0, 1]]))  # member 0's pairs 0 and 1
    assert left.shape == (1, 4, 5, 1, 4, 4)
    assert (left[0, 0] == pairs.obs[0]).all() and (left[0, 3] == pairs.obs[0]).all()


def test_the_fit_process_lets_go_of_the_model_it_was_sent_before_it_fits(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    segs = _segments(4)
    with PreferenceDB(tmp_path / "s.sqlite") as db:
        ids = db.add_segments(segs)
        db.add_comparisons([Comparison(ids[0], ids[1], "left", "teacher:perfect", 0.0),
                            Comparison(ids[2], ids[3], "right", "teacher:perfect", 0.0)])
    parent = RewardEnsemble(**KWARGS)
    parent.update_normalization(np.concatenate([s.obs for s in segs]),
                                np.concatenate([s.actions for s in segs]))
    data = state_to_arrays(parent.state_dict())
    sent = weakref.ref(data["window_obs"])  # the normalization window's frames, as sent
    request = ("fit", data, np.random.default_rng(0).bit_generator.state, None, None)
    del data
    during: list[bool] = []
    fit = fit_process.fit_from_db

    def spy(*args: Any, **kwargs: Any) -> Any:
        gc.collect()
        during.append(sent() is not None)
        return fit(*args, **kwargs)

    monkeypatch.setattr(fit_process, "fit_from_db", spy)
    fitter = _Fitter(str(tmp_path / "s.sqlite"), KWARGS, False)
    try:
        out = fitter(request)
    finally:
        fitter.close()
    assert out is not None and out[2] == 2  # fitted on both labels
    assert during == [False]  # loaded, then let go of: not held through the fit
