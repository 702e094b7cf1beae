"""Fresh segments of any policy, and behaviours ranked by r̂ against the true reward."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from prefrl_nb.analysis.behaviours import play_segments, rank_behaviours
from prefrl_nb.analysis.calibration import (
    answers_mu,
)
from prefrl_nb.analysis.refits import fit_offline
from prefrl_nb.envs.info import INFO_ABSORBING
from prefrl_nb.teachers.simulated import PerfectTeacher


def test_play_segments_cuts_real_episodes_with_their_absorbing_tail() -> None:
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


def test_rank_behaviours_finds_a_reward_model_that_would_lead_the_agent_astray() -> None:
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
