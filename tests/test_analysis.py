"""Tests of the analysis helpers: label table, agreement, calibration, refits, copies."""

from __future__ import annotations

import math
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from prefrl_nb.analysis import (
    LabelRow,
    agreement,
    answer_probability,
    answers_mu,
    compare_labels,
    cross_validate,
    doubly_labelled,
    fit_offline,
    fold_of_pairs,
    label_table,
    predicted_preferences,
    reliability,
    return_correlation,
    table_html,
)
from prefrl_nb.data.segments import Segment
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.envs.info import INFO_ABSORBING
from prefrl_nb.reward.ensemble import RewardEnsemble, stack_segments
from prefrl_nb.reward.features import reward_observation_space, segment_features
from prefrl_nb.teachers import PerfectTeacher

OBS = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
ACT = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
K = 5


def segment(rewards: list[float] | None, *, seed: int = 0, absorbing_from: int | None = None,
            ) -> Segment:
    """A K-step segment; ``rewards`` become its true rewards (None: a task without any)."""
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(K + 1, 2))
    infos = {}
    if absorbing_from is not None:
        infos[INFO_ABSORBING] = (np.arange(K) >= absorbing_from).astype(np.float64)
    return Segment(obs=obs[:-1], actions=rng.uniform(-1, 1, (K, 1)).astype(np.float32),
                   next_obs=obs[1:], infos=infos,
                   true_rewards=None if rewards is None else np.asarray(rewards, float))


def toy_pairs(n: int, seed: int = 0) -> tuple[list[Segment], list[Segment], np.ndarray]:
    """n pairs of random segments whose true reward is the first observation coordinate,
    answered by a perfect teacher."""
    rng = np.random.default_rng(seed)
    segs = []
    for _ in range(2 * n):
        obs = rng.normal(size=(K + 1, 2))
        segs.append(Segment(obs=obs[:-1], actions=rng.uniform(-1, 1, (K, 1)).astype(np.float32),
                            next_obs=obs[1:], true_rewards=obs[:-1, 0].copy()))
    left, right = segs[:n], segs[n:]
    labels = PerfectTeacher().judge_many(list(zip(left, right, strict=True)))
    return left, right, answers_mu(labels)


def db_with_answers(path: Path, answers: list[tuple[list[float] | None, list[float] | None,
                                                     str, str]]) -> PreferenceDB:
    """A database where each (left rewards, right rewards, label, labeller) is answered."""
    db = PreferenceDB(path)
    for i, (r_left, r_right, label, who) in enumerate(answers):
        a, b = db.add_segments([segment(r_left, seed=2 * i), segment(r_right, seed=2 * i + 1)])
        q = db.add_query(a, b, disagreement=0.1 * i, timestep=100 * i)
        db.answer(q.id, label, who, response_time=1.5)
    return db


# ------------------------------------------------------------------ the label table


def test_label_table_gives_true_returns_and_the_true_answer(tmp_path: Path) -> None:
    with db_with_answers(tmp_path / "s.db", [
        ([1, 1, 1, 0, 0], [1, 1, 1, 1, 1], "left", "human:ana"),  # 3 vs 5: truth says right
        ([1, 1, 1, 1, 1], [1, 1, 1, 1, 1], "equal", "human:ben"),
        (None, None, "right", "human:ana"),  # a task without a true reward
    ]) as db:
        rows = label_table(db)
    assert [r.labeller for r in rows] == ["human:ana", "human:ben", "human:ana"]
    assert (rows[0].true_left, rows[0].true_right, rows[0].true_label) == (3.0, 5.0, "right")
    assert rows[0].true_gap == 2.0 and rows[0].label == "left"
    assert rows[0].response_time == 1.5 and rows[1].timestep == 100
    assert rows[1].true_label == "equal" and rows[1].true_gap == 0.0
    assert rows[2].true_left is None and rows[2].true_label is None and rows[2].true_gap is None


def test_label_table_of_chosen_comparisons(tmp_path: Path) -> None:
    with db_with_answers(tmp_path / "s.db", [
        ([1] * 5, [0] * 5, "left", "human:ana"), ([0] * 5, [1] * 5, "right", "human:ben"),
    ]) as db:
        rows = label_table(db, db.comparisons()[1:])
    assert len(rows) == 1 and rows[0].labeller == "human:ben"


def test_table_html_escapes_formats_and_truncates() -> None:
    rows = [LabelRow(id=i, query_id=None, labeller="human:<b>", label="left", left_id=1,
                     right_id=2, timestep=0, response_time=1 / 3, true_left=None,
                     true_right=None, true_label=None) for i in range(3)]
    out = table_html(rows, ["id", "labeller", "response_time", "true_left"], max_rows=2)
    assert out.count("<tr>") == 3  # header and two rows
    assert "human:&lt;b&gt;" in out and "<b>" not in out
    assert "<td>0.333</td>" in out and "<td>–</td>" in out
    assert "1 more" in out
    assert "1 more" not in table_html(rows)
    assert table_html(rows).count("<th>") == 11  # every field by default


# ------------------------------------------------------------------ agreement


def test_agreement_by_hand() -> None:
    # Raw 3 of 4. Chance: P(left) .5 × .25 + P(right) .5 × .75 = .5, so κ = (.75 − .5) / .5.
    a = agreement(["left", "left", "right", "right"], ["left", "right", "right", "right"])
    assert (a.n, a.agree, a.rate) == (4, 3, 0.75)
    assert a.kappa == pytest.approx(0.5)


def test_agreement_edge_cases() -> None:
    assert agreement(["left"] * 3, ["left"] * 3).rate == 1.0
    assert math.isnan(agreement(["left"] * 3, ["left"] * 3).kappa)  # chance is 1
    assert agreement(["left", "right"], ["right", "left"]).kappa == pytest.approx(-1.0)
    empty = agreement([], [])
    assert empty.n == 0 and math.isnan(empty.rate)
    with pytest.raises(ValueError, match="one of each"):
        agreement(["left"], [])


def test_doubly_labelled_mirrors_a_pair_shown_the_other_way_round(tmp_path: Path) -> None:
    with PreferenceDB(tmp_path / "s.db") as db:
        a, b, c = db.add_segments([segment([1] * 5), segment([0] * 5, seed=1),
                                   segment([2] * 5, seed=2)])
        for left, right, label, who in [
            (a, b, "left", "human:ana"),
            (b, a, "right", "human:ben"),  # the same pair, swapped: Ben agrees with Ana
            (a, c, "right", "human:ana"),
            (a, c, "left", "human:ana"),  # Ana twice: not a second labeller
        ]:
            db.answer(db.add_query(left, right, None, 0).id, label, who)
        rows = label_table(db)
    both = doubly_labelled(rows)
    assert len(both) == 1
    first, second = both[0]
    assert (first.labeller, second.labeller) == ("human:ana", "human:ben")
    assert (second.left_id, second.right_id) == (a, b)
    assert second.label == "left" and second.true_label == first.true_label == "left"
    assert (second.true_left, second.true_right) == (5.0, 0.0)
    assert agreement([first.label], [second.label]).rate == 1.0


# ------------------------------------------------------------------ calibration


def test_reliability_by_hand() -> None:
    # Bin [0, .5): predicted .1, half the answers left; bin [.5, 1]: predicted .9, all left.
    rel = reliability(np.array([0.1, 0.1, 0.9, 0.9]), np.array([0.0, 1.0, 1.0, 1.0]), bins=2)
    assert rel.counts.tolist() == [2, 2]
    assert np.allclose(rel.predicted, [0.1, 0.9]) and np.allclose(rel.observed, [0.5, 1.0])
    assert rel.ece == pytest.approx(0.5 * 0.4 + 0.5 * 0.1)
    assert rel.edges.tolist() == [0.0, 0.5, 1.0]


def test_reliability_edges_empty_bins_and_cant_tell() -> None:
    rel = reliability(np.array([1.0, 0.0, 0.5]), np.array([1.0, 0.0, np.nan]), bins=4)
    assert rel.counts.tolist() == [1, 0, 0, 1]  # p = 1 in the last bin; the NaN answer dropped
    assert np.isnan(rel.predicted[1]) and rel.ece == 0.0
    with pytest.raises(ValueError, match="can't tell"):
        reliability(np.array([0.5]), np.array([np.nan]))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        reliability(np.array([1.5]), np.array([1.0]))
    with pytest.raises(ValueError, match="shape"):
        reliability(np.array([0.5, 0.5]), np.array([1.0]))


def test_answer_probability_and_mu() -> None:
    assert np.allclose(answer_probability(np.array([0.0, 0.5, 1.0]), 0.1), [0.05, 0.5, 0.95])
    mu = answers_mu(["left", "right", "equal", "cant_tell"])
    assert mu[:3].tolist() == [1.0, 0.0, 0.5] and np.isnan(mu[3])


def test_predicted_preferences_is_the_member_mean() -> None:
    ens = RewardEnsemble(OBS, ACT, n_members=3, hidden_sizes=(8,), seed=1)
    left = [segment([0.0] * K, seed=i) for i in range(4)]
    right = [segment([0.0] * K, seed=10 + i) for i in range(4)]
    p = predicted_preferences(ens, left, right)
    members = ens.preference_probs(*stack_segments(left), *stack_segments(right))  # (M, P)
    assert p.shape == (4,) and np.allclose(p, members.mean(0))
    assert not np.allclose(members[0], members[1])  # really three different members


def test_predicted_preferences_adds_the_absorbing_flag() -> None:
    # A session with absorbing termination fits on observations with the flag appended;
    # stored segments lack it, and predicted_preferences must add it as the fitter does.
    ens = RewardEnsemble(reward_observation_space(OBS, True), ACT, n_members=2,
                         hidden_sizes=(8,), absorbing_flag=True, seed=0)
    left = [segment([0.0] * K, seed=1, absorbing_from=2)]
    right = [segment([0.0] * K, seed=2)]
    flagged = [stack_segments(segment_features(s, True)) for s in (left, right)]
    expected = ens.preference_probs(*flagged[0], *flagged[1]).mean(0)
    assert np.allclose(predicted_preferences(ens, left, right), expected)
    with pytest.raises(ValueError, match="shape"):  # unflagged arrays do not fit this model
        ens.preference_probs(*stack_segments(left), *stack_segments(right))


# ------------------------------------------------------------------ offline refits


def test_fold_of_pairs_keeps_second_opinions_together() -> None:
    left, right, _ = toy_pairs(12)
    # Comparison 12 repeats pair 0; comparison 13 is pair 1 the other way round.
    left2, right2 = [*left, left[0], right[1]], [*right, right[0], left[1]]
    fold = fold_of_pairs(left2, right2, folds=3, seed=0)
    assert fold.shape == (14,) and set(fold.tolist()) == {0, 1, 2}
    assert fold[12] == fold[0] and fold[13] == fold[1]
    assert np.bincount(fold[:12]).tolist() == [4, 4, 4]  # 12 distinct pairs, evenly
    assert not np.array_equal(fold, fold_of_pairs(left2, right2, folds=3, seed=1))
    with pytest.raises(ValueError, match="distinct pair"):
        fold_of_pairs(left[:2], right[:2], folds=3)


def test_fit_offline_and_cross_validate_learn_a_toy_reward() -> None:
    left, right, mu = toy_pairs(60)
    kwargs = {"observation_space": OBS, "action_space": ACT, "n_members": 2,
              "hidden_sizes": (16,), "lr": 3e-3, "seed": 0}
    model = fit_offline(kwargs, left, right, mu, epochs=30, seed=0)
    assert model.version == 1
    assert return_correlation(model, left + right) > 0.8  # measured 0.89

    cv = cross_validate(kwargs, left, right, mu, folds=3, epochs=30, seed=0)
    assert cv.p_hat.shape == (60,) and np.all(np.isfinite(cv.p_hat))
    assert np.allclose(cv.p_answer, 0.9 * cv.p_hat + 0.05)
    assert cv.accuracy > 0.8 and cv.return_correlation > 0.8  # measured 0.93 and 0.95
    # Held out, a perfect teacher's answers are still predicted far better than a coin.
    assert cv.log_loss < math.log(2)

    # Shuffled answers carry no signal: a model fitted on them predicts held-out ones at chance.
    shuffled = np.random.default_rng(0).permutation(mu)
    chance = cross_validate(kwargs, left, right, shuffled, folds=3, epochs=30, seed=0)
    assert chance.accuracy < 0.7  # measured 0.50


def test_return_correlation_needs_true_rewards() -> None:
    ens = RewardEnsemble(OBS, ACT, n_members=1, hidden_sizes=(4,), seed=0)
    assert math.isnan(return_correlation(ens, [segment(None), segment(None, seed=1)]))
    assert math.isnan(return_correlation(ens, [segment([1.0] * K), segment([1.0] * K, seed=1)]))


# ------------------------------------------------------------------ copies


def test_compare_labels_after_an_export_and_import(tmp_path: Path) -> None:
    answers: list[tuple[list[float] | None, list[float] | None, str, str]] = [
        ([1] * 5, [0] * 5, "left", "human:ana"), ([0] * 5, [0] * 5, "equal", "human:ben"),
        ([0] * 5, [1] * 5, "cant_tell", "teacher:perfect"),
    ]
    with db_with_answers(tmp_path / "a.db", answers) as db, \
            PreferenceDB(tmp_path / "b.db") as copy:
        copy.import_from(db.export(tmp_path / "export"))
        assert compare_labels(db, copy) == []

        # Another answer, another labeller, another segment: each is reported.
        with db_with_answers(tmp_path / "c.db", [
            ([1] * 5, [0] * 5, "right", "human:ana"), ([0] * 5, [0] * 5, "equal", "human:cy"),
            ([0] * 5, [1] * 5, "cant_tell", "teacher:perfect"),
        ]) as other:
            diffs = compare_labels(db, other)
        assert any("#0: label 'left' ≠ 'right'" in d for d in diffs)
        assert any("#1: labeller" in d for d in diffs)
        assert any("created_at" in d for d in diffs)  # answered at other times

        with PreferenceDB(tmp_path / "d.db") as short:
            short.import_from(db.export(tmp_path / "export"))
            short.undo(short.comparisons()[-1].id or -1)
            assert compare_labels(db, short) == ["3 comparisons against 2"]

        with PreferenceDB(tmp_path / "e.db") as moved:
            a, b = moved.add_segments([segment([1] * 5, seed=7), segment([0] * 5, seed=1)])
            orig = db.comparisons()[0]
            moved.add_comparison(
                a, b, orig.label, orig.labeller, response_time=orig.response_time,
                disagreement=orig.disagreement, timestep=orig.timestep,
                created_at=orig.created_at,
            )
            diffs = compare_labels(db, moved)
        assert "comparison #0: the left segments differ" in diffs
        assert "comparison #0: answers a query in one copy only" in diffs
        assert "comparison #0: the right segments differ" not in diffs


def test_play_segments_cuts_real_episodes_with_their_absorbing_tail() -> None:
    from prefrl_nb.analysis import play_segments
    from prefrl_nb.config import Config

    config = Config(env_id="CartPole-v1")  # termination="absorb": frozen steps after a fall
    segs = play_segments(config, None, episodes=3, segment_length=10, seed=3)
    assert segs and all(len(s) == 10 and s.env_id == "CartPole-v1" for s in segs)
    # Random CartPole falls within a few dozen steps; every episode ends in absorbing steps
    # that the true reward scores 0 and the flag marks, after at least one live step.
    absorbing = [np.asarray(s.infos.get(INFO_ABSORBING, np.zeros(10))) > 0.5 for s in segs]
    assert sum(a.any() for a in absorbing) >= 3
    for s, a in zip(segs, absorbing, strict=True):
        assert np.all(s.true_rewards[a] == 0) and np.all(s.true_rewards[~a] == 1)
        assert np.array_equal(s.failed, a)
    again = play_segments(config, None, episodes=3, segment_length=10, seed=3)
    assert [s.true_return for s in again] == [s.true_return for s in segs]
    # The policy is called on each observation; the env's own termination leaves no tail.
    right = play_segments(Config(env_id="CartPole-v1", termination="env"), lambda o: 1,
                          episodes=1, segment_length=5, seed=0)
    assert right and all(np.all(s.actions == 1) and not s.failed.any() for s in right)
    assert sum(len(s) for s in right) < 20  # always pushing right fails fast
    with pytest.raises(ValueError, match="segment_length"):
        play_segments(config, None, episodes=1, segment_length=0)


def test_play_segments_scores_steps_by_a_reward_fn_as_its_teacher_would() -> None:
    from prefrl_nb.analysis import play_segments
    from prefrl_nb.config import Config

    def lean_left(obs, action, next_obs, info):  # a taste the env's reward does not state
        return -float(next_obs[2])

    config = Config(env_id="CartPole-v1")
    segs = play_segments(config, None, episodes=3, segment_length=10, seed=3, reward_fn=lean_left)
    teacher = PerfectTeacher(reward_fn=lean_left)
    assert any(s.failed.any() for s in segs)  # frozen steps after a fall are among them
    for s in segs:
        np.testing.assert_array_equal(s.true_rewards, teacher.segment_rewards(s))
        assert np.all(s.true_rewards[s.failed] == 0)
    assert len({round(s.true_return, 6) for s in segs}) > 3  # not the env's reward of 1 a step
    with pytest.raises(ValueError, match="reward_fn must be a function"):
        play_segments(config, None, episodes=1, segment_length=5, reward_fn=3)  # type: ignore[arg-type]


def test_reward_l2_reaches_the_reward_model(tmp_path: Path) -> None:
    from prefrl_nb import Config, Workbench

    with pytest.raises(ValueError, match="reward_l2"):
        Config(reward_l2=-1.0)
    for l2 in (0.0, 1e-3):
        wb = Workbench(Config(env_id="CartPole-v1", reward_l2=l2), db_path=tmp_path / f"{l2}.db")
        try:
            model = RewardEnsemble(**wb.reward_model_kwargs())
        finally:
            wb.close()
        assert model.l2 == (l2,) * model.n_members


def test_rank_behaviours_finds_a_reward_model_that_would_lead_the_agent_astray() -> None:
    from prefrl_nb.analysis import play_segments, rank_behaviours
    from prefrl_nb.config import Config

    # Reacher never ends; its reward punishes the fingertip's distance and the torque.
    config = Config(env_id="Reacher-v5")
    policies = {"still": lambda o: np.zeros(2, np.float32), "random": None,
                "spin": lambda o: np.ones(2, np.float32)}
    segs = [s for i, p in enumerate(policies.values())
            for s in play_segments(config, p, episodes=10, segment_length=25, seed=10 + i)]
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(segs), size=(300, 2))
    idx = idx[idx[:, 0] != idx[:, 1]]
    left, right = [segs[i] for i in idx[:, 0]], [segs[j] for j in idx[:, 1]]
    mu = answers_mu(PerfectTeacher().judge_many(list(zip(left, right, strict=True))))
    kwargs = {"observation_space": gym.spaces.Box(-np.inf, np.inf, (10,), np.float64),
              "action_space": gym.spaces.Box(-1.0, 1.0, (2,), np.float32), "n_members": 2,
              "hidden_sizes": (32, 32), "seed": 0, "input_norm": True}
    good = fit_offline(kwargs, left, right, mu, epochs=40)
    wrong = fit_offline(kwargs, left, right, 1.0 - mu, epochs=40)  # every answer flipped

    ranked = rank_behaviours(good, config, policies, episodes=5, segment_length=25, seed=100)
    assert [s.name for s in ranked.scores] == ["still", "random", "spin"]
    assert all(s.segments == 10 for s in ranked.scores)  # 5 episodes of 50 steps each
    truth = {s.name: s.true_return for s in ranked.scores}
    assert truth["still"] > truth["random"] > truth["spin"]  # torque costs most
    assert ranked.pooled_correlation > 0.5 and ranked.misordered == ()

    flipped = rank_behaviours(wrong, config, policies, episodes=5, segment_length=25, seed=100)
    assert [s.true_return for s in flipped.scores] == [s.true_return for s in ranked.scores]
    assert flipped.pooled_correlation < -0.5
    assert ("spin", "still") in flipped.misordered and ("spin", "random") in flipped.misordered
    assert "misordered pairs: " in flipped.table() and flipped.table().count("\n") == 4
    with pytest.raises(ValueError, match="at least one policy"):
        rank_behaviours(good, config, {}, episodes=1, segment_length=25)
    with pytest.raises(ValueError, match="no whole segment"):
        rank_behaviours(good, config, {"still": policies["still"]}, episodes=1,
                        segment_length=60)
