"""The agent's reward: r̂ of the current ensemble in place of the env's reward."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from stable_baselines3.common.buffers import RolloutBuffer as SB3RolloutBuffer
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from prefrl_nb.envs import INFO_EPISODE_RETURN, INFO_FAILED, INFO_HOLD_END
from prefrl_nb.reward_features import with_flag
from prefrl_nb.rollouts import RolloutBuffer

Predictor = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``predict(obs (N, *obs_shape), actions (N, *act_shape)) -> r̂ (N,)``."""


class LearnedRewardVecEnv(VecEnvWrapper):
    """Replaces the reward with r̂(o, a) and records every step for segment sampling.

    The env's own reward never reaches the agent: it is kept in ``info["true_reward"]``
    (for plots and evaluation) by :class:`prefrl_nb.envs.SessionEnv`. Steps return reward 0
    and each rollout is scored afterwards in one batched call, :meth:`score_rollout`, from
    :class:`LearnedRewardBuffer` before advantages are computed: one forward pass per
    rollout, where one per step would cost about as much as stepping Hopper itself. One
    rollout is always scored by one reward model, the one set with :meth:`set_predictor`
    when :meth:`begin_rollout` is called. Before any model exists the reward is 0.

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
        self._rollout_predictor: Predictor | None = None
        self._obs: np.ndarray | None = None
        self._actions: np.ndarray | None = None
        self._inputs: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def set_predictor(self, predictor: Predictor | None) -> None:
        """Score rollouts with ``predictor`` from the next :meth:`begin_rollout` on."""
        self._predictor = predictor

    def begin_rollout(self) -> None:
        """Take the newest predictor for the rollout that starts now."""
        self._rollout_predictor = self._predictor
        self._inputs.clear()

    def score_rollout(self, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
        """r̂ of the last ``n_steps`` recorded steps, and which of them end an absorbing
        hold; both of shape (n_steps, n_envs)."""
        if len(self._inputs) < n_steps:
            raise RuntimeError(
                f"asked to score {n_steps} steps but only {len(self._inputs)} were recorded"
            )
        inputs = self._inputs[-n_steps:]
        self._inputs.clear()
        hold_end = np.stack([h for _, _, h in inputs])
        if self._rollout_predictor is None:
            return np.zeros((n_steps, self.num_envs), dtype=np.float32), hold_end
        obs = np.concatenate([o for o, _, _ in inputs])
        act = np.concatenate([a for _, a, _ in inputs])
        rewards = np.asarray(self._rollout_predictor(obs, act), dtype=np.float32)
        if rewards.shape != (len(obs),):
            raise ValueError(
                f"reward predictor returned shape {rewards.shape}, expected ({len(obs)},)"
            )
        return rewards.reshape(n_steps, self.num_envs), hold_end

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
        inputs = prev_obs
        if self.failure_flag:
            inputs = with_flag(prev_obs, np.array([i.get(INFO_FAILED, False) for i in infos]))
        hold_end = np.array([bool(i.get(INFO_HOLD_END, False)) for i in infos])
        self._inputs.append((inputs, actions, hold_end))
        self.buffer.add(prev_obs, actions, np.asarray(obs), dones, infos)
        if self.on_episode is not None:
            for info in infos:
                if INFO_EPISODE_RETURN in info:
                    self.on_episode(float(info[INFO_EPISODE_RETURN]))
        self._obs = np.asarray(obs)
        return obs, np.zeros(len(dones), dtype=np.float32), dones, infos


class LearnedRewardBuffer(SB3RolloutBuffer):
    """SB3's rollout buffer, with the rollout's r̂ added in one batch before advantages.

    The env returned reward 0 for every step; SB3 has already added its time-limit
    bootstrap to those zeros, so r̂ is added on top. On the last step of an absorbing hold
    (an episode that ended in failure) the reward is the absorbing state's value if it
    lasted forever, r̂ / (1 − γ): what follows a failure is worth what the labels say the
    absorbing state is worth, never an implicit 0 for "the episode is over".
    """

    scorer: Callable[[int], tuple[np.ndarray, np.ndarray]] | None = None

    def compute_returns_and_advantage(self, last_values: Any, dones: np.ndarray) -> None:
        if self.scorer is None:
            raise RuntimeError("LearnedRewardBuffer has no scorer: attach the reward wrapper")
        rewards, hold_end = self.scorer(self.buffer_size)
        self.rewards += np.where(hold_end, rewards / (1.0 - self.gamma), rewards)
        super().compute_returns_and_advantage(last_values, dones)
