"""SessionEnv hides early termination and records what segments need; RolloutBuffer cuts them."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

from prefrl_nb.config import Config
from prefrl_nb.envs.make import (
    FINAL,
    INFO_ABSORBING,
    INFO_EPISODE_RETURN,
    INFO_FAILED,
    INFO_PRE_QPOS,
    INFO_PRE_STATE,
    INFO_TRUE_REWARD,
    SessionEnv,
    UnsupportedEnvError,
    default_segment_length,
    make_env,
)
from prefrl_nb.reward.features import segment_features, step_features
from prefrl_nb.rl.rollouts import RolloutBuffer


def test_session_env_keeps_the_env_termination_and_records_the_final_state() -> None:
    env = SessionEnv(gym.make("InvertedPendulum-v5"))
    env.reset(seed=0)
    total = 0.0
    for _ in range(200):
        _, reward, terminated, truncated, info = env.step(np.ones(1, dtype=np.float32))
        assert info[INFO_TRUE_REWARD] == reward
        total += float(reward)
        if terminated:
            assert info[INFO_FAILED]
            np.testing.assert_array_equal(info[INFO_PRE_QPOS + FINAL], env.unwrapped.data.qpos)
            assert info[INFO_EPISODE_RETURN] == pytest.approx(total)
            return
        assert not info[INFO_FAILED] and INFO_PRE_QPOS + FINAL not in info
    pytest.fail("a pendulum pushed one way must fall")


def test_a_failure_is_followed_by_frozen_steps_in_segments_only() -> None:
    venv = DummyVecEnv([lambda: SessionEnv(gym.make("CartPole-v1"))])
    buffer = RolloutBuffer(1, max_steps=1000, env_id="CartPole-v1", hold_steps=5)
    obs = venv.reset()
    agent_steps = 0
    while buffer.episodes == 0:
        action = np.array([1])  # always push right: the pole falls
        new_obs, _, dones, infos = venv.step(action)
        buffer.add(obs, action, new_obs, dones, infos)
        obs, agent_steps = new_obs, agent_steps + 1
    steps = buffer.recent_episode()
    assert steps is not None and len(steps) == agent_steps + 5
    last, held = agent_steps - 1, slice(agent_steps, None)
    assert steps.failed is not None and steps.true_rewards is not None
    assert steps.failed[last] and steps.infos[INFO_ABSORBING][last] == 0.0
    assert not steps.failed[:last].any()
    assert steps.failed[held].all() and (steps.true_rewards[held] == 0.0).all()
    np.testing.assert_array_equal(steps.infos[INFO_ABSORBING][held], 1.0)
    np.testing.assert_array_equal(steps.obs[held], np.broadcast_to(steps.next_obs[last], (5, 4)))
    np.testing.assert_array_equal(steps.next_obs[held], steps.obs[held])
    np.testing.assert_array_equal(steps.actions[held], 0)
    # CartPole's state is its obs: the frozen steps hold the state after the failing step.
    assert steps.state is not None
    np.testing.assert_allclose(steps.state[held], steps.obs[held])
    np.testing.assert_allclose(steps.state[:agent_steps], steps.obs[:agent_steps])
    # What the reward model reads: only the frozen steps carry the absorbing flag.
    (segment,) = buffer.sample(1, len(steps), np.random.default_rng(0))
    (features,) = segment_features([segment], flag=True)
    assert features.obs.shape == (len(steps), 5)
    np.testing.assert_array_equal(features.obs[:, -1], [0.0] * agent_steps + [1.0] * 5)
    obs_in, _ = step_features(steps, flag=True)
    np.testing.assert_array_equal(obs_in, features.obs)


def test_pre_step_state_is_recorded_for_mujoco_and_classic_control() -> None:
    env = SessionEnv(gym.make("InvertedPendulum-v5"))
    env.reset(seed=0)
    qpos0 = env.unwrapped.data.qpos.copy()
    _, _, _, _, info = env.step(np.zeros(1, dtype=np.float32))
    np.testing.assert_array_equal(info[INFO_PRE_QPOS], qpos0)
    cart = SessionEnv(gym.make("CartPole-v1"))
    obs, _ = cart.reset(seed=0)
    _, _, _, _, info = cart.step(0)
    np.testing.assert_allclose(info[INFO_PRE_STATE], obs)


def test_a_vecenv_step_keeps_each_steps_own_state_without_deep_copies() -> None:
    # SB3's DummyVecEnv deep-copies infos every step; a step's info is new each step, so
    # the copy may share its arrays, and every step still keeps the state before it.
    venv = DummyVecEnv([lambda: SessionEnv(gym.make("InvertedPendulum-v5"))])
    venv.seed(0)
    venv.reset()
    data = venv.envs[0].unwrapped.data
    before = data.qpos.copy()
    _, _, _, infos = venv.step(np.zeros((1, 1), dtype=np.float32))
    after = data.qpos.copy()
    _, _, _, infos2 = venv.step(np.zeros((1, 1), dtype=np.float32))
    np.testing.assert_array_equal(infos[0][INFO_PRE_QPOS], before)
    np.testing.assert_array_equal(infos2[0][INFO_PRE_QPOS], after)
    assert infos[0][INFO_PRE_QPOS] is not infos2[0][INFO_PRE_QPOS]
    copied = copy.deepcopy(infos[0])
    assert copied is not infos[0] and copied == infos[0]
    assert copied[INFO_PRE_QPOS] is infos[0][INFO_PRE_QPOS]


def test_unsupported_spaces_and_unknown_ids_are_refused_clearly() -> None:
    with pytest.raises(UnsupportedEnvError, match="Check the id"):
        make_env(Config(env_id="NoSuchEnv-v0"))

    class DictEnv(gym.Env):  # type: ignore[type-arg]
        observation_space = gym.spaces.Dict({"a": gym.spaces.Box(-1, 1, (2,))})
        action_space = gym.spaces.Discrete(2)

    with pytest.raises(UnsupportedEnvError, match="FlattenObservation"):
        make_env(Config(env_factory=DictEnv))


def test_segment_length_follows_the_env_clock() -> None:
    assert default_segment_length(gym.make("CartPole-v1")) == 60  # 50 fps x 1.5 s = 75 -> 60
    assert default_segment_length(gym.make("InvertedPendulum-v5")) == 38  # 25 fps x 1.5 s
    # Reacher: 50 fps x 1.5 s = 75, but its episodes end after 50 steps: half of them.
    assert default_segment_length(gym.make("Reacher-v5")) == 25
    assert default_segment_length(gym.make("Reacher-v5", max_episode_steps=30)) == 15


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


def test_mujoco_warnings_go_through_python_and_gymnasiums_own_noise_is_dropped(
    capfd: pytest.CaptureFixture[str],
) -> None:
    import warnings

    import mujoco

    from prefrl_nb.envs.make import make_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        make_env(Config(env_id="HalfCheetah-v5")).close()  # its XML uses a deprecated attribute
        handler = mujoco.get_mju_user_warning()
        assert handler is not None
        handler("something else went wrong")
    assert "settotalmass" not in capfd.readouterr().out
    assert [str(w.message) for w in caught] == ["MuJoCo: something else went wrong"]
