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


def _pairs_read(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, labels: int,
                patience: int | None, cache: FrameCache) -> int:
    """How many pairs a fit of ``labels`` comparisons ran the net on (summed over epochs,
    training and held-out, counted per member), two epochs at most."""
    from prefrl_nb.reward import training

    read = [0]
    pair_returns = training.pair_returns

    def spy(net: Any, pairs: Any, idx: Any, *args: Any) -> Any:
        read[0] += int(idx.shape[1])
        return pair_returns(net, pairs, idx, *args)

    monkeypatch.setattr(training, "pair_returns", spy)
    segs = _segments(2 * labels)
    with PreferenceDB(tmp_path / f"s{len(list(tmp_path.iterdir()))}.sqlite") as db:
        ids = db.add_segments(segs)
        db.add_comparisons([Comparison(ids[2 * i], ids[2 * i + 1], "right", "teacher:perfect",
                                       0.0) for i in range(labels)])
        ens = RewardEnsemble(**KWARGS)
        out = fit_from_db(ens, db, False, np.random.default_rng(1), None, patience=patience,
                          epochs=2, cache=cache)
    assert out is not None and out[0].epochs == 2 and out[1] == labels
    return read[0]


def test_an_image_refit_beside_the_agent_reads_as_many_pairs_at_60_labels_as_at_20(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    def reads(labels: int, patience: int | None) -> int:
        return _pairs_read(tmp_path, monkeypatch, labels, patience,
                           FrameCache(refit_pairs=8, refit_held_out=4))

    # Beside the agent (patience given): 8 training and 4 held-out pairs an epoch, however
    # many there are (with the training pairs evaluated as well, 8 more).
    refit_20, refit_60 = reads(20, 3), reads(60, 3)
    assert refit_20 == refit_60 <= 2 * (8 + 8 + 4)
    # The first fit (and a lockstep fit, patience None) reads every pair: more with more.
    first_20, first_60 = reads(20, None), reads(60, None)
    assert refit_20 < first_20 < first_60
    # Uncapped, a refit reads what the first fit reads.
    uncapped = _pairs_read(tmp_path, monkeypatch, 60, 3, FrameCache(None, None))
    assert uncapped == first_60
