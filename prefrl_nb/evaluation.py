"""Measuring the agent on the true reward, and the baseline trained on it."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from prefrl_nb.config import Config
from prefrl_nb.envs import make_env
from prefrl_nb.rl import build_agent, load_agent

if TYPE_CHECKING:
    from prefrl_nb.workbench import Workbench


def evaluate_model(model: Any, config: Config, *, episodes: int = 5) -> float:
    """Mean true return of ``model``'s deterministic policy on the env with its own
    termination (the standard task, as RL on the true reward is scored)."""
    env = Monitor(make_env(config))
    env.reset(seed=config.seed + 20_000)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True)
    env.close()
    return float(np.asarray(mean))


def evaluate_saved_policy(wb: Workbench, *, episodes: int = 5) -> float | None:
    """Evaluate a stopped session's latest saved policy; None if it never trained."""
    ref = wb.db.latest_checkpoint("policy")
    if ref is None:
        return None
    venv = DummyVecEnv([lambda: make_env(wb.config)])
    model = load_agent(wb.config, wb.resolve_path(ref["path"]), venv)
    try:
        return evaluate_model(model, wb.config, episodes=episodes)
    finally:
        venv.close()


def train_on_true_reward(
    config: Config, *, eval_episodes: int = 5, progress: bool = False,
) -> tuple[list[tuple[int, float]], float]:
    """The baseline: the same algorithm and settings trained on the env's own reward.

    Returns:
        (timestep, true return) of every training episode, and the final evaluation.
    """
    from tqdm import tqdm

    returns: list[tuple[int, float]] = []
    venv = DummyVecEnv([lambda: Monitor(make_env(config))])
    venv.seed(config.seed)
    model = build_agent(config, venv)
    bar = tqdm(total=config.total_timesteps, unit="step", disable=not progress,
               desc=f"{config.env_id} on the true reward", dynamic_ncols=True)

    class Record(BaseCallback):
        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    returns.append((self.num_timesteps, float(info["episode"]["r"])))
            if self.num_timesteps % 1024 == 0:
                bar.n = self.num_timesteps
                bar.refresh()
            return True

    model.learn(config.total_timesteps, callback=Record())
    bar.close()
    final = evaluate_model(model, config, episodes=eval_episodes)
    venv.close()
    return returns, final
