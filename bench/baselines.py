"""Baselines: agents trained on the true reward, with the settings they are compared under.

The library's own comparison (``prefrl-nb run --baseline``, notebook 03) is
:func:`prefrl_nb.rl.baseline.train_on_true_reward`; what is here serves the benchmark grid
(``bench/reproduce.py``): PPO with the zoo's tuned or the PPO paper's settings, on several
envs behind ``VecNormalize``, with an evaluation curve on the session's schedule.
"""

from __future__ import annotations

import copy
import warnings
from typing import Any

from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecNormalize

from prefrl_nb.config import Config
from prefrl_nb.envs.make import make_env
from prefrl_nb.rl.agent import silent_logger
from prefrl_nb.rl.baseline import BaselineRun, EvalCurve, train_on_true_reward, training_returns
from prefrl_nb.rl.evaluation import evaluate_model
from prefrl_nb.rl.hyperparameters import ppo_kwargs

PAPER_MUJOCO_PPO: dict[str, Any] = {
    "n_envs": 1, "normalize": True, "n_steps": 2048, "batch_size": 64, "n_epochs": 10,
    "learning_rate": "lin_0.0003", "gamma": 0.99, "gae_lambda": 0.95, "clip_range": 0.2,
    "ent_coef": 0.0,
}
"""PPO's published MuJoCo settings, the same for every task: the PPO paper's Table 3
(Schulman et al. 2017: horizon 2048, Adam 3e-4, 10 epochs, minibatches of 64, gamma 0.99,
lambda 0.95, clip 0.2) as openai/baselines' ``ppo2`` ``mujoco()`` defaults and CleanRL's
``ppo_continuous_action`` run them: the step size annealed linearly to 0 and VecNormalize
on observations and rewards. The policy is SB3's default (64×64 tanh, separate value net),
as in those. Used on tasks where the zoo's per-task entry does not learn (its Hopper entry
stands still at a return of about 1,000: rl-baselines3-zoo issue #376, and our own runs)."""


def paper_ppo_hyperparameters(env_id: str) -> dict[str, Any]:
    """``PAPER_MUJOCO_PPO``, for any task with a continuous action space (it does not
    depend on ``env_id``; the argument keeps the signature of the zoo's lookup)."""
    del env_id
    return copy.deepcopy(PAPER_MUJOCO_PPO)


def train_baseline(
    config: Config, *, hyperparameters: dict[str, Any] | None = None, final_episodes: int = 10,
) -> BaselineRun:
    """Train on the env's own reward, with an evaluation curve.

    Args:
        config: The task, seed, steps and evaluation schedule. With ``hyperparameters``
            None the agent is the session's own algorithm with its usual settings
            (``build_agent``: SB3's defaults plus ``config.algorithm_kwargs``).
        hyperparameters: A ``TUNED_PPO``-style dict: PPO with those settings on
            ``n_envs`` copies of the env (stepped in one process), behind VecNormalize
            when ``normalize`` is set. ``config.algorithm_kwargs`` is then not used.
        final_episodes: Episodes of the final evaluation.
    """
    if hyperparameters is None:
        return train_on_true_reward(config, final_episodes=final_episodes)
    hp = hyperparameters
    n_envs = int(hp.get("n_envs", 1))
    monitors = [Monitor(make_env(config)) for _ in range(n_envs)]
    venv: VecEnv = DummyVecEnv([lambda m=m: m for m in monitors])  # type: ignore[misc]
    venv.seed(config.seed)
    normalization = None
    if hp.get("normalize"):
        normalization = VecNormalize(venv, gamma=float(hp.get("gamma", 0.99)))
        venv = normalization
    with warnings.catch_warnings():
        # The zoo's InvertedPendulum entry asks for minibatches of 64 from rollouts of
        # 32 steps: SB3 warns and uses the whole rollout, as the zoo's runs did.
        warnings.filterwarnings("ignore", message="You have specified a mini-batch size")
        model = silent_logger(PPO("MlpPolicy", venv, seed=config.seed, verbose=0,
                                  device="cpu", **ppo_kwargs(hyperparameters)))
    curve = EvalCurve(config, normalization)
    model.learn(config.total_timesteps, callback=curve)
    curve.close()
    final = evaluate_model(model, config, episodes=final_episodes, normalization=normalization)
    venv.close()
    return BaselineRun(
        returns=training_returns(monitors), eval_returns=tuple(curve.points),
        final_return=final, hyperparameters=hp, model=model, normalization=normalization,
    )


class RandomPolicy:
    """Uniformly random actions, seeded, behind SB3's ``predict``: the floor of a normalized
    score, (R − R_random) ÷ (R_PPO − R_random), on tasks whose returns are negative."""

    def __init__(self, action_space: Any, seed: int) -> None:
        self.action_space = copy.deepcopy(action_space)
        self.action_space.seed(seed)

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = False) -> tuple[Any, None]:
        import numpy as np

        n = len(observation) if isinstance(observation, np.ndarray) else 1
        return np.stack([self.action_space.sample() for _ in range(n)]), None


def random_policy_return(config: Config, *, final_episodes: int = 10) -> float:
    """Mean true return of uniformly random actions on the standard task, evaluated as
    every agent's final return is (:func:`evaluate_model`, the same reset seeds)."""
    env = make_env(config)
    space = env.action_space
    env.close()
    return evaluate_model(RandomPolicy(space, config.seed), config, episodes=final_episodes)
