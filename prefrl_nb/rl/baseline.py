"""The true-reward comparison: the session's algorithm and settings on the env's own reward.

What ``prefrl-nb run --baseline`` and notebook 03 compare a session with
(:func:`train_on_true_reward`); the benchmark grid's tuned and converged baselines build on
the same pieces (``bench/baselines.py``).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from prefrl_nb.config import Config
from prefrl_nb.envs.make import make_env
from prefrl_nb.rl.agent import build_agent
from prefrl_nb.rl.evaluation import EvalSchedule, evaluate_model


@dataclass(frozen=True)
class BaselineRun:
    """An agent trained on the true reward, and how it scored."""

    returns: tuple[tuple[int, float], ...]
    """(timestep, true return) of every training episode, in order of timestep."""
    eval_returns: tuple[tuple[int, float], ...]
    """(timestep, mean true return) of the deterministic evaluations during training,
    on the session's schedule (``Config.eval_every``, ``Config.eval_episodes``)."""
    final_return: float
    """Mean true return of the final deterministic evaluation."""
    hyperparameters: dict[str, Any]
    """What the agent was built with, JSON-ready: ``n_envs``, ``normalize`` and the
    algorithm's arguments (schedules as ``"lin_<start>"``)."""
    model: Any = field(default=None, repr=False, compare=False)
    """The trained agent (an SB3 model). With ``normalize`` it reads observations as
    :attr:`normalization` scales them."""
    normalization: VecNormalize | None = field(default=None, repr=False, compare=False)
    """The observation scaling the agent was trained behind, or ``None``."""


def train_on_true_reward(
    config: Config, *, final_episodes: int = 10, progress: bool = False,
    tensorboard: Path | None = None,
) -> BaselineRun:
    """Train the session's algorithm, with its settings (``build_agent``: SB3's defaults
    plus ``config.algorithm_kwargs``) and seed, on the env's own reward.

    Args:
        config: The task, seed, steps and evaluation schedule (``eval_every``,
            ``eval_episodes``: the curve is evaluated where a session's is).
        final_episodes: Episodes of the final evaluation.
        progress: Show a progress bar (tqdm).
        tensorboard: A TensorBoard run folder for SB3's scalars and the evaluations
            (``eval/true_return``, the tag a session's run uses); None: no log.
    """
    from tqdm.auto import tqdm

    monitor = Monitor(make_env(config))
    venv = DummyVecEnv([lambda: monitor])
    venv.seed(config.seed)
    model = build_agent(config, venv, tensorboard=tensorboard)
    curve = EvalCurve(config, None)
    bar = tqdm(total=config.total_timesteps, unit="step", disable=not progress,
               desc=f"{config.env_id} on the true reward", dynamic_ncols=True)
    model.learn(config.total_timesteps, callback=CallbackList([curve, _Progress(bar)]))
    bar.close()
    curve.close()
    final = evaluate_model(model, config, episodes=final_episodes)
    venv.close()
    hyperparameters = {"n_envs": 1, "normalize": False, "algorithm": config.algorithm,
                       **config.algorithm_kwargs}
    return BaselineRun(returns=training_returns([monitor]), eval_returns=tuple(curve.points),
                       final_return=final, hyperparameters=hyperparameters, model=model)


class _Progress(BaseCallback):
    def __init__(self, bar: Any) -> None:
        super().__init__()
        self.bar = bar

    def _on_step(self) -> bool:
        if self.num_timesteps % 1024 == 0:
            self.bar.n = self.num_timesteps
            self.bar.refresh()
        return True


def training_returns(monitors: list[Monitor]) -> tuple[tuple[int, float], ...]:
    # DummyVecEnv steps its envs together, so after k steps of one env the agent has taken
    # k x n_envs steps: an episode ending at an env's k-th step ends at timestep k x n_envs.
    n = len(monitors)
    out: list[tuple[int, float]] = []
    for m in monitors:
        ends = np.cumsum(m.get_episode_lengths()) * n
        out.extend((int(t), float(r)) for t, r in zip(ends, m.get_episode_rewards(), strict=True))
    return tuple(sorted(out))


class EvalCurve(BaseCallback):
    """Deterministic evaluations every ``eval_every`` steps, as a session makes them."""

    def __init__(self, config: Config, normalization: VecNormalize | None) -> None:
        super().__init__()
        self.config = config
        self.normalization = normalization
        self.schedule = EvalSchedule(config)
        self.points: list[tuple[int, float]] = []
        self._env: Any = None
        self._frozen: VecNormalize | None = None

    def _on_step(self) -> bool:
        if self.schedule.due(self.num_timesteps):
            self.points.append((self.num_timesteps, self._evaluate()))
            # Into SB3's log (written with its next dump, where one is configured).
            self.logger.record("eval/true_return", self.points[-1][1])
        return True

    def _evaluate(self) -> float:
        cfg = self.config
        if self._env is None:
            # One env for the whole curve, seeded once, as the session's evaluations are.
            self._env = Monitor(make_env(cfg))
            self._env.reset(seed=cfg.seed + 10_000)
            if self.normalization is not None:
                self._frozen = VecNormalize(
                    DummyVecEnv([lambda: self._env]), training=False, norm_reward=False,
                    clip_obs=self.normalization.clip_obs,
                )
        target: Any = self._env
        if self._frozen is not None and self.normalization is not None:
            self._frozen.obs_rms = copy.deepcopy(self.normalization.obs_rms)
            target = self._frozen
        mean, _ = evaluate_policy(
            self.model, target, n_eval_episodes=cfg.eval_episodes, deterministic=True,
        )
        return float(np.asarray(mean))

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
