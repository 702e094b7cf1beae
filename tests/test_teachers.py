"""Tests for the synthetic teachers."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from prefrl_nb.data.segments import Segment
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.teachers import (
    BoltzmannTeacher,
    EqualTeacher,
    MistakeTeacher,
    MyopicTeacher,
    PerfectTeacher,
    SimulatedTeacher,
    SkipTeacher,
    StochasticTeacher,
    make_teacher,
)


def _seg(rewards: list[float] | np.ndarray | None, k: int | None = None, **infos: np.ndarray
         ) -> Segment:
    n = len(rewards) if rewards is not None else int(k or 1)
    return Segment(
        obs=np.zeros((n, 2)),
        actions=np.zeros((n, 1)),
        next_obs=np.zeros((n, 2)),
        true_rewards=None if rewards is None else np.asarray(rewards, dtype=np.float64),
        infos={key: np.asarray(v, dtype=np.float64) for key, v in infos.items()},
        env_id="Toy-v0",
    )


def _random_pairs(n: int, k: int = 5, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, k)), rng.normal(size=(n, k))


def _within_binomial(count: int, n: int, p: float, sigmas: float = 4.0) -> bool:
    return abs(count - n * p) <= sigmas * math.sqrt(n * p * (1 - p))


def test_perfect_agrees_with_sign_of_return_difference() -> None:
    rl, rr = _random_pairs(300)
    pairs = [(_seg(a), _seg(b)) for a, b in zip(rl, rr, strict=True)]
    labels = np.asarray(PerfectTeacher().judge_many(pairs))
    expected = np.where(rl.sum(1) > rr.sum(1), "left", "right")
    np.testing.assert_array_equal(labels, expected)


def test_perfect_exact_tie_is_equal() -> None:
    t = PerfectTeacher()
    assert t.judge(_seg([1.0, 2.0]), _seg([2.0, 1.0])) == "equal"
    assert t.judge(_seg([1.0, 2.0]), _seg([2.0, 1.5])) == "right"


def test_hand_worked_small_cases() -> None:
    t = PerfectTeacher()
    assert t.judge(_seg([1.0, 2.0]), _seg([0.0, 0.5])) == "left"
    # Segments of different lengths are fine: returns 3 vs 2.
    assert t.judge(_seg([1.0, 2.0]), _seg([1.0, 0.5, 0.5])) == "left"


def test_boltzmann_large_beta_approaches_perfect() -> None:
    rl, rr = _random_pairs(1000)
    perfect = PerfectTeacher().judge_rewards(rl, rr)
    sharp = BoltzmannTeacher(beta=1e4, seed=3).judge_rewards(rl, rr)
    # Only pairs whose returns are within ~1e-3 of each other could disagree.
    gap = np.abs(rl.sum(1) - rr.sum(1))
    assert np.all(sharp[gap > 1e-3] == perfect[gap > 1e-3])
    assert np.mean(sharp == perfect) > 0.99


def test_boltzmann_small_beta_is_a_coin_flip() -> None:
    n = 4000
    rl, rr = _random_pairs(n, seed=2)
    labels = BoltzmannTeacher(beta=1e-4, seed=4).judge_rewards(rl, rr)
    assert set(labels) <= {"left", "right"}
    assert _within_binomial(int(np.sum(labels == "left")), n, 0.5)


def test_boltzmann_matches_sigmoid_probability() -> None:
    # Δ = 1, β = 1: P[left] = 1 / (1 + e^-1) ≈ 0.731.
    n = 4000
    rl = np.ones((n, 2)) * 0.75  # return 1.5
    rr = np.ones((n, 2)) * 0.25  # return 0.5
    labels = BoltzmannTeacher(beta=1.0, seed=5).judge_rewards(rl, rr)
    p = 1.0 / (1.0 + math.exp(-1.0))
    assert _within_binomial(int(np.sum(labels == "left")), n, p)
    assert not _within_binomial(int(np.sum(labels == "left")), n, 0.5)


def test_stochastic_is_boltzmann() -> None:
    assert StochasticTeacher is BoltzmannTeacher
    t = make_teacher("stochastic", beta=2.0)
    assert isinstance(t, BoltzmannTeacher)
    assert t.labeller == "teacher:stochastic(beta=2)"
    assert make_teacher("boltzmann", beta=2.0).labeller == "teacher:boltzmann(beta=2)"


@pytest.mark.parametrize("eps", [0.1, 0.3])
def test_mistake_flips_about_eps_of_answers(eps: float) -> None:
    n = 4000
    rl, rr = _random_pairs(n, seed=6)
    perfect = PerfectTeacher().judge_rewards(rl, rr)
    noisy = MistakeTeacher(eps=eps, seed=7).judge_rewards(rl, rr)
    flips = int(np.sum(noisy != perfect))
    assert _within_binomial(flips, n, eps)
    assert set(noisy) <= {"left", "right"}


def test_mistake_extremes_and_ties() -> None:
    rl, rr = _random_pairs(200, seed=8)
    perfect = PerfectTeacher().judge_rewards(rl, rr)
    np.testing.assert_array_equal(MistakeTeacher(eps=0.0).judge_rewards(rl, rr), perfect)
    flipped = MistakeTeacher(eps=1.0).judge_rewards(rl, rr)
    assert np.all(flipped != perfect)
    # A mistake flips a preference, never an exact tie.
    assert MistakeTeacher(eps=1.0).judge(_seg([1.0]), _seg([1.0])) == "equal"


def test_myopic_weighs_late_steps_more() -> None:
    early = _seg([4.0, 0.0, 0.0])  # return 4, all early
    late = _seg([0.0, 0.0, 3.0])  # return 3, all late
    assert PerfectTeacher().judge(early, late) == "left"
    # γ = 0.5: R^γ(early) = 4 · 0.25 = 1 < R^γ(late) = 3.
    t = MyopicTeacher(gamma=0.5)
    assert t.returns(early) == (4.0, 1.0)
    assert t.returns(late) == (3.0, 3.0)
    assert t.judge(early, late) == "right"
    # γ = 0.9: 4 · 0.81 = 3.24 > 3, the early segment still wins.
    assert MyopicTeacher(gamma=0.9).judge(early, late) == "left"


def test_skip_threshold() -> None:
    t = SkipTeacher(threshold=1.0)
    assert t.judge(_seg([0.5]), _seg([-0.5])) == "cant_tell"
    assert t.judge(_seg([0.5]), _seg([2.0])) == "right"
    assert t.judge(_seg([-3.0]), _seg([0.2])) == "right"
    assert SkipTeacher(threshold=0.0).judge(_seg([0.0]), _seg([0.0])) == "equal"


def test_equal_threshold() -> None:
    t = EqualTeacher(threshold=1.0)
    assert t.judge(_seg([3.0]), _seg([3.5])) == "equal"
    assert t.judge(_seg([3.0]), _seg([2.1])) == "equal"
    assert t.judge(_seg([3.0]), _seg([5.0])) == "right"
    assert t.judge(_seg([3.0]), _seg([1.0])) == "left"


def test_combined_knobs_follow_bpref_order() -> None:
    # Skip wins over equal; equal wins over a (certain) mistake.
    t = SimulatedTeacher(eps=1.0, skip_threshold=1.0, equal_threshold=0.5)
    assert t.judge(_seg([0.1]), _seg([0.2])) == "cant_tell"
    assert t.judge(_seg([3.0]), _seg([3.2])) == "equal"
    assert t.judge(_seg([3.0]), _seg([5.0])) == "left"  # flipped
    assert t.labeller == (
        "teacher:mistake(eps=1)+skip(threshold=1)+equal(threshold=0.5)"
    )


def test_reward_fn_is_used_instead_of_true_reward() -> None:
    # The true reward prefers moving forward; the user wants the agent to go backwards.
    forward = _seg([1.0, 1.0], x_velocity=np.array([1.0, 1.2]))
    backward = _seg([-1.0, -1.0], x_velocity=np.array([-0.8, -1.1]))
    assert PerfectTeacher().judge(forward, backward) == "left"

    seen: list[tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...], dict[str, Any]]] = []

    def backwards(obs: np.ndarray, action: np.ndarray, next_obs: np.ndarray,
                  info: Mapping[str, Any]) -> float:
        seen.append((obs.shape, action.shape, next_obs.shape, dict(info)))
        return -info["x_velocity"]

    t = PerfectTeacher(reward_fn=backwards)
    assert t.labeller == "teacher:perfect[backwards]"
    assert t.judge(forward, backward) == "right"
    np.testing.assert_allclose(t.segment_rewards(backward), [0.8, 1.1])
    assert seen[0] == ((2,), (1,), (2,), {"x_velocity": 1.0})


def test_reward_fn_works_without_true_rewards() -> None:
    a = _seg(None, k=3, x_position=np.array([0.0, -1.0, -2.0]))
    b = _seg(None, k=3, x_position=np.array([0.0, 1.0, 2.0]))
    t = MistakeTeacher(eps=0.0, reward_fn=lambda o, a, n, info: -info["x_position"])
    assert t.labeller == "teacher:perfect[reward_fn]"
    assert t.judge(a, b) == "left"


def test_missing_reward_gives_clear_error() -> None:
    with pytest.raises(ValueError, match="no true rewards.*reward_fn"):
        PerfectTeacher().judge(_seg(None, k=2), _seg([1.0, 2.0]))


def test_judge_many_matches_sequential_judge_and_seed_reproduces() -> None:
    rl, rr = _random_pairs(50, seed=9)
    pairs = [(_seg(a), _seg(b)) for a, b in zip(rl, rr, strict=True)]
    batch = SimulatedTeacher(beta=1.0, eps=0.2, seed=11).judge_many(pairs)
    one_by_one_teacher = SimulatedTeacher(beta=1.0, eps=0.2, seed=11)
    one_by_one = [one_by_one_teacher.judge(left, right) for left, right in pairs]
    assert batch == one_by_one
    vectorized = SimulatedTeacher(beta=1.0, eps=0.2, seed=11).judge_rewards(rl, rr)
    assert list(vectorized) == batch
    other_seed = SimulatedTeacher(beta=1.0, eps=0.2, seed=12).judge_many(pairs)
    assert other_seed != batch
    assert PerfectTeacher().judge_many([]) == []


def test_labeller_ids() -> None:
    assert PerfectTeacher().labeller == "teacher:perfect"
    assert MistakeTeacher(eps=0.1).labeller == "teacher:mistake(eps=0.1)"
    assert MyopicTeacher(gamma=0.9).labeller == "teacher:myopic(gamma=0.9)"
    assert SkipTeacher(threshold=2).labeller == "teacher:skip(threshold=2)"
    assert EqualTeacher(threshold=0.5).labeller == "teacher:equal(threshold=0.5)"
    assert PerfectTeacher(name="oracle").labeller == "teacher:oracle"


def test_teacher_parameters_out_of_range() -> None:
    with pytest.raises(ValueError, match="beta must be > 0"):
        BoltzmannTeacher(beta=float("nan"))
    with pytest.raises(ValueError, match=r"gamma must be in \(0, 1\]"):
        MyopicTeacher(gamma=0.0)
    with pytest.raises(ValueError, match="equal_threshold must be >= 0"):
        EqualTeacher(threshold=-0.5)
    with pytest.raises(TypeError, match="reward_fn must be a function"):
        PerfectTeacher(reward_fn=3.0)  # type: ignore[arg-type]


def test_judge_rewards_checks_shapes() -> None:
    with pytest.raises(ValueError, match="same shape"):
        PerfectTeacher().judge_rewards(np.zeros((3, 2)), np.zeros((3, 4)))


def test_answer_query_writes_through_the_database(tmp_path: Path) -> None:
    with PreferenceDB(tmp_path / "prefs.sqlite") as db:
        low, high = db.add_segments([_seg([0.0, 1.0]), _seg([2.0, 3.0])])
        q1 = db.add_query(low, high, disagreement=0.3, timestep=100)
        q2 = db.add_query(high, low, disagreement=None, timestep=100)
        teacher = MistakeTeacher(eps=0.0)
        c1 = teacher.answer_query(db, q1)
        c2 = teacher.answer_query(db, q2)
        assert (c1.label, c2.label) == ("right", "left")
        assert c1.labeller == "teacher:perfect" and c1.query_id == q1.id
        stored = db.comparisons()
        assert [(c.query_id, c.label, c.labeller) for c in stored] == [
            (q1.id, "right", "teacher:perfect"), (q2.id, "left", "teacher:perfect"),
        ]
        assert db.pending_queries() == []


def test_reward_fn_returning_nan_gives_clear_error() -> None:
    t = PerfectTeacher(reward_fn=lambda o, a, n, info: float("nan"))
    with pytest.raises(ValueError, match="reward_fn returned nan at step 0"):
        t.judge(_seg([1.0]), _seg([2.0]))


def test_reward_fn_scores_absorbing_steps_zero() -> None:
    # Held in the final state after a failure, the episode is over: nothing more to earn.
    k = 4
    seg = _seg(None, k=k, position=np.full(k, 3.0), prefrl_absorbing=np.array([0, 0, 1, 1.0]))
    teacher = PerfectTeacher(reward_fn=lambda obs, act, nxt, info: info["position"])
    np.testing.assert_array_equal(teacher.segment_rewards(seg), [3.0, 3.0, 0.0, 0.0])
