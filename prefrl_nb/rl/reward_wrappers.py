"""A session's learned reward in any agent's env: a Gymnasium wrapper and an SB3 VecEnv wrapper.

Both replace the env's reward with the agent's reward of the session's
:class:`~prefrl_nb.reward.portable.RewardModel` (from :func:`prefrl_nb.reward.portable.load_reward`)
and keep the env's own reward in ``info["true_reward"]``. A step that terminates (a
failure, not a time limit) in a session with absorbing states gets the absorbing state's
value γ·r̂_abs/(1−γ) on top of its r̂, as the session's agent does, and r̂_abs itself in
``info["learned_absorbing_reward"]``; ``gamma=None`` leaves that value to the agent. See
``docs/learned_reward.md``.

Unlike the session's :class:`~prefrl_nb.rl.learned_reward.LearnedRewardVecEnv`, which
scores a whole rollout in one call for PPO, these score every step as it happens, so that
any agent (an off-policy one, with a replay buffer) sees its reward at once.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from prefrl_nb.envs.info import INFO_TRUE_REWARD
from prefrl_nb.reward.portable import RewardModel
from prefrl_nb.rl.learned_reward import StepInputsWrapper

INFO_ABSORBING_REWARD = "learned_absorbing_reward"
"""``info`` key of r̂_abs on a step that terminated, in a session with absorbing states."""

SB3_GAMMA = 0.99
"""The default discount of SB3's algorithms (and of a session's agent, unless
``Config.algorithm_kwargs`` sets one)."""


def _check_spaces(observation_space: gym.Space, action_space: gym.Space,
                  model: RewardModel) -> None:
    for what, space, theirs in (("observation", observation_space, model.observation_space),
                                ("action", action_space, model.action_space)):
        if type(space) is not type(theirs) or space.shape != theirs.shape:
            raise ValueError(f"the env's {what} space {space} does not match the reward "
                             f"model's {theirs}: wrap an env of the session's task")


class LearnedReward(gym.Wrapper[Any, Any, Any, Any]):
    """An env whose reward is a session's learned reward (``step`` overridden: the reward
    depends on the observation and action, which ``RewardWrapper.reward`` never sees).

    Args:
        env: An env of the session's task, with its own reward and termination (not a
            ``SessionEnv``'s absorbing hold).
        model: The session's reward model (:func:`prefrl_nb.reward.portable.load_reward`).
        gamma: The agent's discount, for the absorbing state's value added on a failing
            step; None: r̂ alone, with r̂_abs in ``info`` for an agent that bootstraps it.

    Example:
        >>> reward = load_reward("runs/cartpole.sqlite")  # doctest: +SKIP
        >>> env = LearnedReward(gym.make("CartPole-v1"), reward)  # doctest: +SKIP
    """

    def __init__(self, env: gym.Env, model: RewardModel, *,
                 gamma: float | None = SB3_GAMMA) -> None:
        super().__init__(env)
        _check_spaces(env.observation_space, env.action_space, model)
        self.model = model
        self.gamma = gamma
        self._obs: Any = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._obs = obs
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        if self._obs is None:
            raise RuntimeError("LearnedReward.step before reset")
        obs, true_reward, terminated, truncated, info = self.env.step(action)
        rewards, tail = self.model.agent_reward(
            np.asarray(self._obs)[None], np.asarray(action)[None], np.asarray(obs)[None],
            np.array([terminated]), self.gamma)
        info = {**info, INFO_TRUE_REWARD: float(true_reward)}
        if terminated and self.model.absorbing:
            info[INFO_ABSORBING_REWARD] = float(tail[0])
        self._obs = obs
        return obs, float(rewards[0]), terminated, truncated, info


class LearnedRewardVecWrapper(StepInputsWrapper):
    """Any SB3 VecEnv with a session's learned reward: one batched call per step, for all
    envs.

    The next observation of an env whose episode ended is its ``terminal_observation``
    (the VecEnv has reset it already); a done step counts as a failure unless its info says
    ``TimeLimit.truncated``.

    Args:
        venv: VecEnvs of the session's task, with their own reward and termination (below
            any ``VecNormalize``, so that the true reward is the env's).
        model: The session's reward model (:func:`prefrl_nb.reward.portable.load_reward`).
        gamma: As for :class:`LearnedReward`: the agent's discount (``model.gamma`` of SB3).
    """

    def __init__(self, venv: VecEnv, model: RewardModel, *,
                 gamma: float | None = SB3_GAMMA) -> None:
        super().__init__(venv)
        _check_spaces(venv.observation_space, venv.action_space, model)
        self.model = model
        self.gamma = gamma

    def step_wait(self) -> VecEnvStepReturn:
        obs, true_rewards, dones, infos = self.venv.step_wait()
        prev_obs, actions = self.step_inputs(obs)
        next_obs = np.array(obs, copy=True)
        terminated = np.zeros(self.num_envs, dtype=bool)
        for i, (done, info) in enumerate(zip(dones, infos, strict=True)):
            if done:
                next_obs[i] = info["terminal_observation"]
                terminated[i] = not info.get("TimeLimit.truncated", False)
        rewards, tail = self.model.agent_reward(prev_obs, actions, next_obs, terminated,
                                                self.gamma)
        for i, info in enumerate(infos):
            info[INFO_TRUE_REWARD] = float(true_rewards[i])
            if terminated[i] and self.model.absorbing:
                info[INFO_ABSORBING_REWARD] = float(tail[i])
        return obs, rewards, dones, infos
