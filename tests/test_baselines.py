"""Agents on the true reward: the library's comparison and the grid's tuned baselines."""

from __future__ import annotations

import inspect

import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from bench.baselines import paper_ppo_hyperparameters, random_policy_return, train_baseline
from prefrl_nb.config import Config
from prefrl_nb.envs.make import make_env
from prefrl_nb.rl.agent import build_agent
from prefrl_nb.rl.baseline import train_on_true_reward
from prefrl_nb.rl.evaluation import evaluate_model
from prefrl_nb.rl.hyperparameters import ppo_kwargs, tuned_ppo_hyperparameters

SMALL_PPO = {"n_steps": 256, "batch_size": 64, "n_epochs": 4}


def test_the_papers_mujoco_settings_are_sb3s_defaults_annealed_behind_vecnormalize() -> None:
    paper = paper_ppo_hyperparameters("Hopper-v5")
    assert paper == paper_ppo_hyperparameters("HalfCheetah-v5") and paper["normalize"] is True
    kwargs = ppo_kwargs(paper)
    # Schulman et al. 2017, Table 3: what SB3's PPO defaults to, bar the annealed step size.
    defaults = {name: p.default for name, p in inspect.signature(PPO).parameters.items()}
    for name in ("n_steps", "batch_size", "n_epochs", "gamma", "gae_lambda", "clip_range",
                 "ent_coef"):
        assert kwargs[name] == defaults[name], name
    assert kwargs["learning_rate"](1.0) == pytest.approx(3e-4)
    assert kwargs["learning_rate"](0.25) == pytest.approx(7.5e-5)


def test_the_true_reward_comparison_trains_as_plain_sb3_does_and_evaluates_on_schedule() -> None:
    cfg = Config(env_id="CartPole-v1", total_timesteps=1_024, algorithm_kwargs=SMALL_PPO,
                 eval_episodes=2, seed=1)
    run = train_on_true_reward(cfg, final_episodes=3)
    # The same agent trained by hand, with no evaluations along the way.
    monitor = Monitor(make_env(cfg))
    venv = DummyVecEnv([lambda: monitor])
    venv.seed(cfg.seed)
    model = build_agent(cfg, venv)
    model.learn(cfg.total_timesteps)
    ends = np.cumsum(monitor.get_episode_lengths())
    assert run.returns == tuple(zip(ends.tolist(), monitor.get_episode_rewards(), strict=True))
    assert run.final_return == evaluate_model(model, cfg, episodes=3)
    # Every 1024 // 10 = 102 steps, as a session evaluates.
    assert [t for t, _ in run.eval_returns] == [102 * k for k in range(1, 11)]
    assert run.hyperparameters == {"n_envs": 1, "normalize": False, "algorithm": "ppo",
                                   **SMALL_PPO}
    # The grid's default baseline is this comparison.
    assert train_baseline(cfg, final_episodes=3).returns == run.returns


def test_the_tuned_baseline_steps_its_envs_together_behind_vecnormalize() -> None:
    cfg = Config(env_id="CartPole-v1", total_timesteps=2_000, eval_episodes=2, seed=0)
    run = train_baseline(cfg, hyperparameters=tuned_ppo_hyperparameters(cfg.env_id),
                         final_episodes=2)
    assert run.hyperparameters["n_envs"] == 8
    # 8 envs step together: every episode ends on a multiple of 8 steps, and the 8 envs'
    # episodes add up to no more than the steps taken (rollouts of 8 x 32 = 256 steps).
    assert all(t % 8 == 0 for t, _ in run.returns)
    assert sum(r for _, r in run.returns) <= 2_048
    assert len(run.eval_returns) == 10 and all(8 <= r <= 500 for _, r in run.eval_returns)

    pendulum = Config(env_id="InvertedPendulum-v5", total_timesteps=320, eval_episodes=2)
    run = train_baseline(pendulum, hyperparameters=tuned_ppo_hyperparameters(pendulum.env_id),
                         final_episodes=2)
    assert run.hyperparameters["normalize"] is True
    assert [t for t, _ in run.eval_returns] == list(range(32, 321, 32))
    assert 1 <= run.final_return <= 1000


def test_a_random_policy_is_evaluated_as_every_agent_is_and_repeats_with_its_seed() -> None:
    config = Config(env_id="CartPole-v1", seed=3)
    first = random_policy_return(config, final_episodes=5)
    # CartPole's random policy falls within a few dozen steps.
    assert 8 <= first <= 60
    assert random_policy_return(config, final_episodes=5) == first
