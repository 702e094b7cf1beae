"""RolloutBuffer cuts segments: never across episodes, short ones padded honestly, long
episodes kept step for step, memory bounded."""

from __future__ import annotations

import numpy as np

from prefrl_nb.envs.info import INFO_FAILED, INFO_TRUE_REWARD
from prefrl_nb.rl.rollouts import RolloutBuffer


def _fill(buffer: RolloutBuffer, episode_lengths: list[int]) -> None:
    for length in episode_lengths:
        for t in range(length):
            done = t == length - 1
            info = {INFO_TRUE_REWARD: float(t), INFO_FAILED: done, "x_velocity": 0.5}
            if done:
                info["terminal_observation"] = np.array([t + 1.0])
            buffer.add(np.array([[float(t)]]), np.array([0]), np.array([[t + 1.0]]),
                       np.array([done]), [info])


def test_segments_never_cross_episodes_and_short_ones_are_padded_honestly() -> None:
    buffer = RolloutBuffer(1, max_steps=1000, env_id="x")
    _fill(buffer, [30, 8])
    rng = np.random.default_rng(0)
    segments = buffer.sample(200, 10, rng)
    assert all(len(s) == 10 for s in segments)
    for s in segments:
        steps = s.obs[:, 0]
        if s.episode == 0:
            # consecutive steps of one episode
            np.testing.assert_array_equal(np.diff(steps), 1.0)
        else:
            # the 8-step episode, padded with its final state marked failed, reward 0
            assert s.failed is not None and s.failed[8:].all()
            np.testing.assert_array_equal(s.true_rewards[8:], 0.0)
            np.testing.assert_array_equal(s.obs[8:, 0], 8.0)
        assert "x_velocity" in s.infos
    assert {s.episode for s in segments} == {0, 1}


def test_long_episodes_keep_every_step_as_recorded() -> None:
    # A piece grows past the rows it was first made for; every step stays as recorded,
    # its observation kept once and shared with the step before.
    buffer = RolloutBuffer(1, max_steps=5000, env_id="x", hold_steps=3)
    _fill(buffer, [700])
    episode = buffer.recent_episode()
    assert episode is not None and len(episode) == 703
    assert episode.true_rewards is not None and episode.failed is not None
    np.testing.assert_array_equal(episode.obs[:700, 0], np.arange(700.0))
    np.testing.assert_array_equal(episode.next_obs[:700, 0], np.arange(1.0, 701.0))
    np.testing.assert_array_equal(episode.true_rewards, [*range(700), 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(episode.failed, [False] * 699 + [True] * 4)
    np.testing.assert_array_equal(episode.obs[700:, 0], 700.0)  # the frozen final state
    np.testing.assert_array_equal(episode.infos["x_velocity"], 0.5)  # held: the last info
    (segment,) = buffer.sample(1, 703, np.random.default_rng(0))
    np.testing.assert_array_equal(segment.obs, episode.obs)
    assert segment.episode == 0 and segment.timestep == 700
    # A segment's observations are copied once, shared with its next observations.
    (short,) = buffer.sample(1, 50, np.random.default_rng(1))
    np.testing.assert_array_equal(short.next_obs[:-1], short.obs[1:])
    assert np.shares_memory(short.obs[1:], short.next_obs[:-1])
    assert not np.shares_memory(short.obs, buffer._done[-1].frames)  # a copy of its own


def test_an_info_entry_a_step_lacks_is_dropped_only_from_segments_over_that_step() -> None:
    buffer = RolloutBuffer(1, max_steps=1000, env_id="x")
    obs = np.array([[0.0]])
    for t in range(20):
        info = {INFO_TRUE_REWARD: 1.0, INFO_FAILED: False, "x_velocity": float(t)}
        if t == 12:
            del info["x_velocity"]
        nxt = np.array([[t + 1.0]])
        buffer.add(obs, np.array([0]), nxt, np.array([False]), [info])
        obs = nxt
    for seg in buffer.sample(100, 5, np.random.default_rng(0)):
        covers = seg.start <= 12 < seg.start + 5
        assert ("x_velocity" in seg.infos) != covers
        if not covers:
            np.testing.assert_array_equal(seg.infos["x_velocity"], seg.obs[:, 0])


def test_a_step_that_does_not_continue_the_last_starts_a_new_piece() -> None:
    buffer = RolloutBuffer(1, max_steps=1000, env_id="x")
    info = {INFO_TRUE_REWARD: 1.0, INFO_FAILED: False}
    for t in range(10):  # observations 0..9, then a jump to 100..109
        start = t if t < 5 else 95 + t
        buffer.add(np.array([[float(start)]]), np.array([0]), np.array([[start + 1.0]]),
                   np.array([False]), [dict(info)])
    assert buffer.episodes == 1 and len(buffer) == 10
    for seg in buffer.sample(50, 5, np.random.default_rng(0)):
        np.testing.assert_array_equal(np.diff(seg.obs[:, 0]), 1.0)
        np.testing.assert_array_equal(seg.next_obs[:, 0], seg.obs[:, 0] + 1.0)


def test_buffer_memory_is_bounded() -> None:
    buffer = RolloutBuffer(1, max_steps=100, env_id="x")
    _fill(buffer, [40] * 10)
    assert len(buffer) <= 100 + 40
    assert buffer.episodes == 10
