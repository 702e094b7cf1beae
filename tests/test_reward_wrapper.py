"""The agent's reward is r̂, scored per rollout; a failure is worth the absorbing state forever."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv

from prefrl_nb.config import Config, Experimental
from prefrl_nb.envs.session_env import SessionEnv
from prefrl_nb.rl.agent import build_agent
from prefrl_nb.rl.learned_reward import LearnedRewardVecEnv
from prefrl_nb.rl.rollouts import RolloutBuffer


class BeginRollout(BaseCallback):
    def __init__(self, wrapper: LearnedRewardVecEnv) -> None:
        super().__init__()
        self.wrapper = wrapper

    def _on_rollout_start(self) -> None:
        self.wrapper.begin_rollout()

    def _on_step(self) -> bool:
        return True


def test_a_failure_is_followed_by_the_absorbing_value_forever() -> None:
    venv = DummyVecEnv([lambda: SessionEnv(gym.make("CartPole-v1"))])
    wrapper = LearnedRewardVecEnv(
        venv, RolloutBuffer(1, max_steps=1000, env_id="CartPole-v1"), absorbing=True
    )
    wrapper.set_predictor(lambda obs, act: np.full(len(obs), 2.0, dtype=np.float32))
    model = build_agent(Config(algorithm_kwargs={"n_steps": 256, "batch_size": 64}), wrapper)
    model.learn(256, callback=BeginRollout(wrapper))
    rewards = model.rollout_buffer.rewards[:, 0]
    ends = model.rollout_buffer.episode_starts[1:, 0].astype(bool)  # step t ended an episode
    assert ends.sum() >= 3, "a random CartPole policy fails every ~20 steps"
    gamma = model.gamma
    # Every episode here ends in a failure (no time limit within 256 steps): its last
    # reward is followed by r̂_abs forever: 2 + γ·2/(1−γ) = 2/(1−γ).
    np.testing.assert_allclose(rewards[:-1][ends], 2.0 / (1 - gamma), rtol=1e-5)
    np.testing.assert_allclose(rewards[:-1][~ends], 2.0, rtol=1e-6)


def test_the_absorbing_floor_bounds_what_a_failure_costs_the_agent() -> None:

    def run(floor: float | None, value: float | None = None,
            ) -> tuple[np.ndarray, np.ndarray, float]:
        nonlocal lowest
        venv = DummyVecEnv([lambda: SessionEnv(gym.make("CartPole-v1"))])
        wrapper = LearnedRewardVecEnv(
            venv, RolloutBuffer(1, max_steps=1000, env_id="CartPole-v1"), absorbing=True,
            failure_flag=True, absorbing_floor=floor, absorbing_value=value,
        )
        # Live steps 2, the absorbing state (flag 1) −50.
        wrapper.set_predictor(lambda obs, act: np.where(obs[:, -1] > 0.5, -50.0, 2.0))
        model = build_agent(Config(algorithm_kwargs={"n_steps": 256, "batch_size": 64}),
                            wrapper)
        assert wrapper.lowest_absorbing is None  # no failure scored yet
        model.learn(256, callback=BeginRollout(wrapper))
        ends = model.rollout_buffer.episode_starts[1:, 0].astype(bool)
        assert ends.sum() >= 3, "a random CartPole policy fails every ~20 steps"
        lowest = wrapper.lowest_absorbing
        # Saved and restored with the return statistics (a resumed session).
        again = LearnedRewardVecEnv(DummyVecEnv([lambda: SessionEnv(gym.make("CartPole-v1"))]),
                                    RolloutBuffer(1, max_steps=10, env_id="CartPole-v1"))
        again.load_scale_state(wrapper.scale_state())
        assert again.lowest_absorbing == lowest
        return model.rollout_buffer.rewards[:-1, 0], ends, model.gamma

    lowest: float | None = None
    # A fixed value (the ablation) replaces what was fitted, floored or not.
    for floor, value, r_abs in ((None, None, -50.0), (5.0, None, -5.0), (100.0, None, -50.0),
                                (5.0, 0.0, 0.0), (None, -8.0, -8.0)):
        rewards, ends, gamma = run(floor, value)
        np.testing.assert_allclose(rewards[ends], 2.0 + gamma * r_abs / (1 - gamma), rtol=1e-5)
        np.testing.assert_allclose(rewards[~ends], 2.0, rtol=1e-6)
        assert lowest == -50.0  # what was fitted, whatever the floor made of it
    import pytest

    for bad in (0.0, -1.0):
        with pytest.raises(ValueError, match="absorbing_floor must be a positive number"):
            LearnedRewardVecEnv(DummyVecEnv([lambda: SessionEnv(gym.make("CartPole-v1"))]),
                                RolloutBuffer(1, max_steps=10, env_id="CartPole-v1"),
                                absorbing_floor=bad)
    for bad_config in (0, -2.0, True, "5"):
        with pytest.raises(ValueError, match="agent_absorbing_floor must be a positive"):
            Config(agent_absorbing_floor=bad_config)  # type: ignore[arg-type]
    for bad_value in (float("nan"), float("inf"), True, "0"):
        with pytest.raises(ValueError, match="agent_absorbing_value must be a finite number"):
            Experimental(agent_absorbing_value=bad_value)  # type: ignore[arg-type]


def test_no_model_means_zero_reward_and_the_env_reward_never_leaks() -> None:
    venv = DummyVecEnv([lambda: SessionEnv(gym.make("CartPole-v1"))])
    wrapper = LearnedRewardVecEnv(venv, RolloutBuffer(1, max_steps=1000, env_id="CartPole-v1"))
    model = build_agent(Config(algorithm_kwargs={"n_steps": 128, "batch_size": 64}), wrapper)
    model.learn(128, callback=BeginRollout(wrapper))
    np.testing.assert_array_equal(model.rollout_buffer.rewards, 0.0)
    _, reward, *_ = wrapper.step(np.array([0]))
    np.testing.assert_array_equal(reward, 0.0)  # CartPole pays 1 per step; the agent sees 0


def test_the_agent_acts_in_live_states_and_only_the_tail_is_absorbing() -> None:
    venv = DummyVecEnv([lambda: SessionEnv(gym.make("CartPole-v1"))])
    wrapper = LearnedRewardVecEnv(
        venv, RolloutBuffer(1, max_steps=1000, env_id="CartPole-v1"), absorbing=True,
        failure_flag=True,
    )
    seen: list[np.ndarray] = []

    def predictor(obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        seen.append(obs.copy())
        return np.where(obs[:, -1] > 0.5, -1.0, 1.0).astype(np.float32)

    wrapper.set_predictor(predictor)
    model = build_agent(Config(algorithm_kwargs={"n_steps": 256, "batch_size": 64}), wrapper)
    model.learn(256, callback=BeginRollout(wrapper))
    (obs,) = seen
    ends = model.rollout_buffer.episode_starts[1:, 0].astype(bool)
    n_tails = int(ends.sum())
    assert obs.shape == (256 + n_tails, 5)
    # The agent's 256 steps, the failing one included, are live; one flagged tail per failure.
    np.testing.assert_array_equal(obs[:256, -1], 0.0)
    np.testing.assert_array_equal(obs[256:, -1], 1.0)
    rewards = model.rollout_buffer.rewards[:, 0]
    np.testing.assert_allclose(rewards[:-1][ends], 1.0 - model.gamma / (1 - model.gamma),
                               rtol=1e-5)


def test_a_reset_ends_the_episode_in_progress_so_no_segment_crosses_it() -> None:
    from tests.envs_for_tests import make_line_env

    venv = DummyVecEnv([lambda: SessionEnv(make_line_env())])
    buffer = RolloutBuffer(1, max_steps=1000, env_id="Line")
    wrapper = LearnedRewardVecEnv(venv, buffer)
    wrapper.reset()
    for _ in range(7):
        wrapper.step(np.array([1]))  # right: positions rise from the start
    assert buffer.episodes == 0
    wrapper.reset()  # as SB3's learn() does after the initial collection
    for _ in range(7):
        wrapper.step(np.array([0]))  # left
    assert buffer.episodes == 1
    first = buffer.recent_episode()
    assert first is not None and len(first) == 7
    np.testing.assert_array_equal(first.actions, 1)
    for seg in buffer.sample(50, 3, np.random.default_rng(0)):
        # Every window lies in one episode: its actions are all right or all left.
        assert len(set(seg.actions.tolist())) == 1


def test_scaled_rewards_are_divided_by_the_running_std_of_the_discounted_return() -> None:
    venv = DummyVecEnv([lambda: SessionEnv(gym.make("CartPole-v1"))])
    wrapper = LearnedRewardVecEnv(
        venv, RolloutBuffer(1, max_steps=1000, env_id="CartPole-v1"), absorbing=True,
        scale_returns=True,
    )
    wrapper.set_predictor(lambda obs, act: np.full(len(obs), 2.0, dtype=np.float32))
    model = build_agent(Config(algorithm_kwargs={"n_steps": 256, "batch_size": 64}), wrapper)
    model.learn(256, callback=BeginRollout(wrapper))
    rewards = model.rollout_buffer.rewards[:, 0]
    ends = model.rollout_buffer.episode_starts[1:, 0].astype(bool)
    gamma = model.gamma
    # The unscaled rewards, as in the absorbing test above, and their discounted returns.
    raw = np.where(np.append(ends, False), 2.0 / (1 - gamma), 2.0)
    returns, g = [], 0.0
    for r, end in zip(raw, np.append(ends, False), strict=True):
        g = g * gamma + r
        returns.append(g)
        if end:
            g = 0.0
    scale = np.sqrt(np.var(returns) + 1e-8)
    assert scale > 10, "failures make the return vary by far more than one step's reward"
    np.testing.assert_allclose(rewards[:-1], raw[:-1] / scale, rtol=1e-3)
    assert wrapper.return_stats.count > 256


def _rollout_rewards(env_id: str, scale: bool | str) -> tuple[np.ndarray, LearnedRewardVecEnv]:
    venv = DummyVecEnv([lambda: SessionEnv(gym.make(env_id))])
    venv.seed(0)
    wrapper = LearnedRewardVecEnv(
        venv, RolloutBuffer(1, max_steps=1000, env_id=env_id), absorbing=True,
        scale_returns=scale,  # type: ignore[arg-type]
    )
    wrapper.set_predictor(lambda obs, act: np.full(len(obs), 2.0, dtype=np.float32))
    model = build_agent(Config(algorithm_kwargs={"n_steps": 256, "batch_size": 64}, seed=0),
                        wrapper)
    model.learn(256, callback=BeginRollout(wrapper))
    return model.rollout_buffer.rewards[:, 0].copy(), wrapper


def test_auto_scales_from_the_first_rollout_with_a_failure_and_never_without_one() -> None:
    # CartPole fails within the first rollout: "auto" scales it as True does.
    auto, wrapper = _rollout_rewards("CartPole-v1", "auto")
    always, _ = _rollout_rewards("CartPole-v1", True)
    assert wrapper.scaling
    np.testing.assert_allclose(auto, always)
    assert np.median(auto) < 0.2, "scaled: a step's reward of 2 is divided by a std > 10"
    # Pendulum never fails (it only ends at its time limit): the rewards stay as they are,
    # the statistics are kept all the same, and a resumed session keeps not scaling.
    raw, wrapper = _rollout_rewards("Pendulum-v1", "auto")
    assert not wrapper.scaling and wrapper.return_stats.count > 256
    unscaled, _ = _rollout_rewards("Pendulum-v1", False)
    np.testing.assert_allclose(raw, unscaled)
    assert np.median(raw) == 2.0
    saved = wrapper.scale_state()
    wrapper.scaling = True
    wrapper.load_scale_state(saved)
    assert not wrapper.scaling


def test_scale_agent_reward_must_be_auto_or_a_bool() -> None:
    import pytest

    for bad in ("no", 1, None):
        with pytest.raises(ValueError, match="scale_agent_reward must be 'auto', True or False"):
            Config(scale_agent_reward=bad)  # type: ignore[arg-type]
    assert Config().scale_agent_reward == "auto"


def test_the_absorbing_ceiling_makes_a_failure_cost_at_least_so_much() -> None:
    def failure_reward(fitted: float, ceiling: float | None) -> tuple[np.ndarray, float]:
        venv = DummyVecEnv([lambda: SessionEnv(gym.make("CartPole-v1"))])
        wrapper = LearnedRewardVecEnv(
            venv, RolloutBuffer(1, max_steps=1000, env_id="CartPole-v1"), absorbing=True,
            failure_flag=True, absorbing_floor=5.0, absorbing_ceiling=ceiling,
        )
        wrapper.set_predictor(lambda obs, act: np.where(obs[:, -1] > 0.5, fitted, 2.0))
        model = build_agent(Config(algorithm_kwargs={"n_steps": 256, "batch_size": 64}),
                            wrapper)
        model.learn(256, callback=BeginRollout(wrapper))
        ends = model.rollout_buffer.episode_starts[1:, 0].astype(bool)
        assert ends.sum() >= 3, "a random CartPole policy fails every ~20 steps"
        return model.rollout_buffer.rewards[:-1, 0][ends], model.gamma

    # Fitted −1 (close to an average step): taken as −3; −4 and −50 are below the ceiling
    # and stay as the floor leaves them.
    for fitted, ceiling, r_abs in ((-1.0, 3.0, -3.0), (-1.0, None, -1.0), (-4.0, 3.0, -4.0),
                                   (-50.0, 3.0, -5.0), (1.0, 5.0, -5.0)):
        rewards, gamma = failure_reward(fitted, ceiling)
        np.testing.assert_allclose(rewards, 2.0 + gamma * r_abs / (1 - gamma), rtol=1e-5)
    import pytest

    for bad in (0.0, -1.0, 6.0, float("inf")):
        with pytest.raises(ValueError, match="absorbing_ceiling must be a positive number"):
            LearnedRewardVecEnv(DummyVecEnv([lambda: SessionEnv(gym.make("CartPole-v1"))]),
                                RolloutBuffer(1, max_steps=10, env_id="CartPole-v1"),
                                absorbing_floor=5.0, absorbing_ceiling=bad)
    for bad_config in (0, -2.0, 6.0, True, "3"):
        with pytest.raises(ValueError, match="agent_absorbing_ceiling must be a positive"):
            Config(experimental=Experimental(
                agent_absorbing_ceiling=bad_config))  # type: ignore[arg-type]
    assert Config(agent_absorbing_floor=None,
                  experimental=Experimental(agent_absorbing_ceiling=8.0))


def test_an_exploring_rollout_is_scored_by_novelty_and_a_failure_adds_nothing() -> None:
    from prefrl_nb.rl.learned_reward import novelty

    venv = DummyVecEnv([lambda: SessionEnv(gym.make("CartPole-v1"))])
    wrapper = LearnedRewardVecEnv(
        venv, RolloutBuffer(1, max_steps=1000, env_id="CartPole-v1"), absorbing=True,
        scale_returns="auto")
    # A model is published, but the explorer's rollouts never see it.
    wrapper.set_predictor(lambda obs, act: np.full(len(obs), 2.0, dtype=np.float32))
    wrapper.set_exploring(True)
    model = build_agent(Config(algorithm_kwargs={"n_steps": 256, "batch_size": 64}), wrapper)
    model.learn(256, callback=BeginRollout(wrapper))
    rewards = model.rollout_buffer.rewards[:, 0]
    ends = model.rollout_buffer.episode_starts[1:, 0].astype(bool)
    assert ends.sum() >= 3, "a random CartPole policy fails every ~20 steps"
    # Each step's reward is its observation's novelty among the rollout's; the failing
    # steps get no absorbing value (a failure ends the stream of positive rewards).
    # (SB3 flattened the buffer's observations for training: one env, the same order.)
    expected = novelty(model.rollout_buffer.observations.reshape(256, -1))
    np.testing.assert_allclose(rewards, expected, rtol=1e-5)
    assert rewards.min() > 0 and abs(rewards.mean() - 1.0) < 1e-4
    assert rewards[:-1][ends].max() < 10, "no γ·r̂_abs/(1−γ) after a failure"
    # r̂'s return statistics are left for r̂'s rollouts.
    assert not wrapper.scaling and wrapper.return_stats.count < 1
    wrapper.set_exploring(False)
    model.learn(256, callback=BeginRollout(wrapper), reset_num_timesteps=False)
    assert wrapper.scaling, "r̂'s rollouts are scaled from the first failure on"


def test_novelty_rewards_the_states_far_from_the_rest_in_any_units() -> None:
    from prefrl_nb.rl.learned_reward import NOVELTY_REFERENCE, novelty

    rng = np.random.default_rng(0)
    crowd = rng.normal(size=(300, 3))
    lone = np.array([[8.0, 8.0, 8.0]])
    r = novelty(np.concatenate([crowd, lone]))
    assert r.shape == (301,) and r.dtype == np.float32
    assert r[-1] > 3 * np.median(r[:-1])
    # Units do not decide: a coordinate measured in thousandths changes nothing.
    scaled = np.concatenate([crowd, lone]) * np.array([1.0, 1000.0, 1.0])
    np.testing.assert_allclose(novelty(scaled), r, rtol=1e-4)
    # A copy of a state is not its neighbour; a long rollout is searched in part.
    assert np.isfinite(novelty(np.repeat(crowd, 2, axis=0))).all()
    long = novelty(rng.normal(size=(NOVELTY_REFERENCE + 1000, 3)))
    assert long.shape == (NOVELTY_REFERENCE + 1000,) and long.min() > 0


def test_exploring_needs_vector_observations() -> None:
    import ale_py
    import pytest

    gym.register_envs(ale_py)
    venv = DummyVecEnv([lambda: gym.make("ALE/Pong-v5")])
    wrapper = LearnedRewardVecEnv(venv, RolloutBuffer(1, max_steps=100, env_id="ALE/Pong-v5"))
    with pytest.raises(ValueError, match=r"explore_steps needs vector observations.*"
                                         r"explore_steps=0"):
        wrapper.set_exploring(True)
    venv.close()
