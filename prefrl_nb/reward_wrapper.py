"""The agent's reward: r̂ of the current ensemble in place of the env's reward."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from prefrl_nb.envs import INFO_EPISODE_RETURN, INFO_FAILED
from prefrl_nb.reward_features import with_flag
from prefrl_nb.rollouts import RolloutBuffer

Predictor = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``predict(obs (N, *obs_shape), actions (N, *act_shape)) -> r̂ (N,)``."""


class LearnedRewardVecEnv(VecEnvWrapper):
    """Replaces the reward with r̂(o, a) and records every step for segment sampling.

    The env's own reward never reaches the agent: it is kept in ``info["true_reward"]``
    (for plots and evaluation) by :class:`prefrl_nb.envs.SessionEnv`. The predictor is
    swapped with :meth:`set_predictor`, which the RL loop calls between rollouts, so one
    rollout is always scored by one reward model. Before any model exists the reward is 0.
    With ``failure_flag`` the predictor reads each observation with the step's failure
    flag appended (see :mod:`prefrl_nb.reward_features`).
    """

    def __init__(
        self, venv: VecEnv, buffer: RolloutBuffer,
        on_episode: Callable[[float], None] | None = None, *, failure_flag: bool = False,
    ) -> None:
        super().__init__(venv)
        self.buffer = buffer
        self.on_episode = on_episode
        self.failure_flag = failure_flag
        self._predictor: Predictor | None = None
        self._obs: np.ndarray | None = None
        self._actions: np.ndarray | None = None

    def set_predictor(self, predictor: Predictor | None) -> None:
        """Use ``predictor`` for the agent's reward from now on."""
        self._predictor = predictor

    def reset(self) -> Any:
        obs = self.venv.reset()
        self._obs = np.asarray(obs)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)
        self.venv.step_async(actions)

    def step_wait(self) -> VecEnvStepReturn:
        obs, _true_reward, dones, infos = self.venv.step_wait()
        assert self._obs is not None and self._actions is not None, "step before reset"
        prev_obs, actions = self._obs, self._actions
        predictor = self._predictor
        if predictor is None:
            rewards = np.zeros(len(dones), dtype=np.float32)
        else:
            inputs = prev_obs
            if self.failure_flag:
                inputs = with_flag(prev_obs, np.array([i.get(INFO_FAILED, False) for i in infos]))
            rewards = np.asarray(predictor(inputs, actions), dtype=np.float32)
            if rewards.shape != (len(dones),):
                raise ValueError(
                    f"reward predictor returned shape {rewards.shape}, expected ({len(dones)},)"
                )
        self.buffer.add(prev_obs, actions, np.asarray(obs), dones, infos)
        if self.on_episode is not None:
            for info in infos:
                if INFO_EPISODE_RETURN in info:
                    self.on_episode(float(info[INFO_EPISODE_RETURN]))
        self._obs = np.asarray(obs)
        return obs, rewards, dones, infos
