"""SessionEnv hides early termination and records what segments need; RolloutBuffer cuts them."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from prefrl_nb.config import Config
from prefrl_nb.envs import (
    INFO_EPISODE_RETURN,
    INFO_FAILED,
    INFO_HOLD_END,
    INFO_PRE_QPOS,
    INFO_PRE_STATE,
    INFO_TRUE_REWARD,
    SessionEnv,
    UnsupportedEnvError,
    default_segment_length,
    make_env,
)
from prefrl_nb.rollouts import RolloutBuffer


def test_absorbing_hides_termination_and_holds_the_final_state() -> None:
    env = SessionEnv(gym.make("CartPole-v1"), absorb_steps=5)
    env.reset(seed=0)
    rewards, failed_at, obs_after = [], None, None
    for t in range(200):
        obs, reward, terminated, truncated, info = env.step(1)  # always push right: falls
        assert not truncated
        rewards.append(info[INFO_TRUE_REWARD])
        if info[INFO_FAILED] and failed_at is None:
            failed_at, obs_after = t, obs
        if failed_at is not None and t > failed_at:
            assert np.array_equal(obs, obs_after), "absorbing state must stay frozen"
            assert reward == 0.0
        if terminated:
            # Only at the end of the hold, flagged so the value of staying absorbed is added.
            assert failed_at is not None and t == failed_at + 5
            assert info[INFO_HOLD_END]
            assert info[INFO_EPISODE_RETURN] == pytest.approx(failed_at + 1)
            break
    else:
        pytest.fail("episode never ended")
    assert sum(rewards) == failed_at + 1


def test_env_termination_option_ends_episodes() -> None:
    env = SessionEnv(gym.make("CartPole-v1"), absorb_steps=None)
    env.reset(seed=0)
    for _ in range(200):
        _, _, terminated, _, info = env.step(1)
        if terminated:
            assert INFO_EPISODE_RETURN in info
            return
    pytest.fail("CartPole pushed right must terminate")


def test_pre_step_state_is_recorded_for_mujoco_and_classic_control() -> None:
    env = SessionEnv(gym.make("InvertedPendulum-v5"), absorb_steps=10)
    env.reset(seed=0)
    qpos0 = env.unwrapped.data.qpos.copy()
    _, _, _, _, info = env.step(np.zeros(1, dtype=np.float32))
    np.testing.assert_array_equal(info[INFO_PRE_QPOS], qpos0)
    cart = SessionEnv(gym.make("CartPole-v1"), absorb_steps=10)
    obs, _ = cart.reset(seed=0)
    _, _, _, _, info = cart.step(0)
    np.testing.assert_allclose(info[INFO_PRE_STATE], obs)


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


def test_buffer_memory_is_bounded() -> None:
    buffer = RolloutBuffer(1, max_steps=100, env_id="x")
    _fill(buffer, [40] * 10)
    assert len(buffer) <= 100 + 40
    assert buffer.episodes == 10


def test_absorbing_steps_keep_the_final_info_and_are_marked() -> None:
    from prefrl_nb.envs import INFO_ABSORBING

    env = SessionEnv(gym.make("Hopper-v5"), absorb_steps=3)
    env.reset(seed=0)
    seen = []
    for _ in range(300):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        seen.append(info)
        if terminated or truncated:
            break
    final = next(i for i in seen if i[INFO_FAILED])
    absorbing = [i for i in seen if i[INFO_ABSORBING] == 1.0]
    assert len(absorbing) == 3
    assert final[INFO_ABSORBING] == 0.0  # the failing step is a real step
    assert all(i["x_velocity"] == final["x_velocity"] for i in absorbing)
