"""The agent: stable-baselines3 on the learned reward, plugged in at SB3's own seams."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from stable_baselines3 import A2C, PPO
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from prefrl_nb.config import Config
from prefrl_nb.envs import hold_steps, make_env, make_session_env
from prefrl_nb.reward_wrapper import LearnedRewardBuffer, LearnedRewardVecEnv
from prefrl_nb.rollouts import RolloutBuffer

if TYPE_CHECKING:
    from prefrl_nb.workbench import Workbench


def algorithm_class(name: str) -> type[BaseAlgorithm]:
    """The SB3 class of ``ppo``, ``a2c`` or ``trpo`` (the paper's choice on MuJoCo)."""
    if name == "ppo":
        return PPO
    if name == "a2c":
        return A2C
    if name == "trpo":
        from sb3_contrib import TRPO

        return TRPO
    raise ValueError(f"unknown algorithm {name!r}: use 'ppo', 'a2c' or 'trpo'")


def build_vec_env(
    config: Config, segment_length: int, on_episode: Callable[[float], None] | None = None,
    *, failure_flag: bool = False,
) -> tuple[DummyVecEnv, RolloutBuffer, LearnedRewardVecEnv]:
    """The agent's VecEnv: one session env, scored by r̂, every step recorded."""
    venv = DummyVecEnv([lambda: make_session_env(config)])
    venv.seed(config.seed)
    buffer = RolloutBuffer(
        venv.num_envs, max_steps=config.buffer_steps, env_id=config.env_id,
        has_true_reward=config.true_reward, hold_steps=hold_steps(config, segment_length),
    )
    wrapper = LearnedRewardVecEnv(
        venv, buffer, on_episode, failure_flag=failure_flag,
        absorbing=config.termination == "absorb",
    )
    return venv, buffer, wrapper


def build_agent(config: Config, env: Any) -> BaseAlgorithm:
    """A fresh agent with the algorithm's usual hyperparameters (SB3's defaults).

    On a :class:`LearnedRewardVecEnv`, the agent's rollout buffer adds the rollout's r̂
    in one batch.
    """
    cls = algorithm_class(config.algorithm)
    kwargs: dict[str, Any] = {"seed": config.seed, "verbose": 0, "device": "cpu"}
    if isinstance(env, LearnedRewardVecEnv):
        kwargs["rollout_buffer_class"] = LearnedRewardBuffer
    kwargs.update(config.algorithm_kwargs)
    return _attach(cls("MlpPolicy", env, **kwargs), env)


def load_agent(config: Config, path: Path, env: Any) -> BaseAlgorithm:
    """An agent saved by a session, attached to ``env``."""
    cls = algorithm_class(config.algorithm)
    return _attach(cls.load(path, env=env, device="cpu"), env)


def _attach(model: BaseAlgorithm, env: Any) -> BaseAlgorithm:
    # Loaded only to act (evaluation), an agent needs no scorer; training it without one
    # raises a clear error in LearnedRewardBuffer.
    buffer = getattr(model, "rollout_buffer", None)
    if isinstance(buffer, LearnedRewardBuffer) and isinstance(env, LearnedRewardVecEnv):
        buffer.scorer = env.score_rollout
    return model


class SessionCallback(BaseCallback):
    """Connects SB3's loop to the workbench: reward swaps, pause, stop, evaluation, checkpoints."""

    def __init__(self, wb: Workbench, wrapper: LearnedRewardVecEnv, stop: threading.Event):
        super().__init__()
        self.wb = wb
        self.wrapper = wrapper
        self.stop = stop
        cfg = wb.config
        self.eval_every = cfg.eval_every or max(1, cfg.total_timesteps // 10)
        self._next_eval = self.eval_every
        self._last_ckpt = time.monotonic()
        self._t0 = time.monotonic()
        self._n0 = 0
        self._eval_env: Any = None

    def _on_training_start(self) -> None:
        self._n0 = self.num_timesteps
        self._t0 = time.monotonic()
        self._next_eval = (self.num_timesteps // self.eval_every + 1) * self.eval_every

    def _on_rollout_start(self) -> None:
        # Between rollouts: the newest reward model scores the whole next rollout.
        published = self.wb._published
        self.wrapper.set_predictor(published.predict if published is not None else None)
        self.wrapper.begin_rollout()

    def _on_step(self) -> bool:
        wb = self.wb
        wb._timesteps = self.num_timesteps
        elapsed = time.monotonic() - self._t0
        if elapsed > 1.0:
            wb._fps = (self.num_timesteps - self._n0) / elapsed
            if elapsed > 10.0:
                self._t0, self._n0 = time.monotonic(), self.num_timesteps
        behind = wb.config.max_labels_behind
        while not self.stop.is_set() and (
            wb._paused.is_set()
            or (behind is not None and wb._queries_made - wb.num_labels() > behind
                and wb._queries_made < wb.config.label_budget)
        ):
            self.stop.wait(0.05)
        if self.num_timesteps >= self._next_eval:
            self._next_eval += self.eval_every
            self._evaluate()
        return not self.stop.is_set()

    def _on_rollout_end(self) -> None:
        if time.monotonic() - self._last_ckpt > self.wb.config.checkpoint_every:
            self._last_ckpt = time.monotonic()
            self.wb._checkpoint_policy(self.model)

    def _evaluate(self) -> None:
        if self._eval_env is None:
            self._eval_env = Monitor(make_env(self.wb.config))
            self._eval_env.reset(seed=self.wb.config.seed + 10_000)
        mean, _ = evaluate_policy(
            self.model, self._eval_env, n_eval_episodes=self.wb.config.eval_episodes,
            deterministic=True,
        )
        self.wb._eval_returns.append((self.num_timesteps, float(np.asarray(mean))))

    def _on_training_end(self) -> None:
        if self._eval_env is not None:
            self._eval_env.close()
