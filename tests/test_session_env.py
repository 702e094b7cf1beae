"""SessionEnv records what segments need in ``info``; a failure ends the agent's episode and
is followed by frozen steps in segments only."""

from __future__ import annotations

import copy

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

from prefrl_nb.envs.info import (
    FINAL,
    INFO_ABSORBING,
    INFO_EPISODE_RETURN,
    INFO_FAILED,
    INFO_PRE_QPOS,
    INFO_PRE_STATE,
    INFO_TRUE_REWARD,
)
from prefrl_nb.envs.session_env import SessionEnv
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
    # Pendulum and MountainCar make their state at the first reset, after the wrapper:
    # their clips were once never rendered for a person ("no recorded simulator state").
    for env_id in ("Pendulum-v1", "MountainCarContinuous-v0"):
        made = gym.make(env_id)
        assert not hasattr(made.unwrapped, "state")
        env = SessionEnv(made)
        env.reset(seed=0)
        before = np.array(env.unwrapped.state)
        _, _, _, _, info = env.step(env.action_space.sample())
        np.testing.assert_array_equal(info[INFO_PRE_STATE], before)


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
