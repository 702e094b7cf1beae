"""Baselines on the true reward: tuned hyperparameters, VecNormalize, evaluation curves."""

from __future__ import annotations

import inspect
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from prefrl_nb.config import Config
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.envs.make import make_env
from prefrl_nb.rl.evaluation import (
    TUNED_PPO,
    PolicyEvaluator,
    evaluate_model,
    paper_ppo_hyperparameters,
    policy_bytes,
    ppo_kwargs,
    train_baseline,
    train_on_true_reward,
    tuned_ppo_hyperparameters,
)
from prefrl_nb.session.acting import Evaluations
from prefrl_nb.session.fit_process import FitProcess

SMALL_PPO = {"n_steps": 256, "batch_size": 64, "n_epochs": 4}


def test_tuned_hyperparameters_are_the_published_ones_by_task_family() -> None:
    hopper = tuned_ppo_hyperparameters("Hopper-v5")
    # rl-baselines3-zoo hyperparams/ppo.yml, Hopper-v3/-v4.
    assert (hopper["n_steps"], hopper["batch_size"], hopper["gamma"], hopper["n_epochs"]) == (
        512, 32, 0.999, 5)
    assert hopper["normalize"] is True and hopper["learning_rate"] == 9.80828e-05
    hopper["n_steps"] = 1  # a copy: the table stays as published
    assert TUNED_PPO["Hopper"]["n_steps"] == 512
    assert tuned_ppo_hyperparameters("CartPole-v1")["normalize"] is False
    with pytest.raises(ValueError, match="no tuned PPO hyperparameters for 'Pong-v5'.*Hopper"):
        tuned_ppo_hyperparameters("Pong-v5")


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


def test_ppo_kwargs_turn_the_zoo_notation_into_sb3_arguments() -> None:
    kwargs = ppo_kwargs(TUNED_PPO["CartPole"])
    assert "n_envs" not in kwargs and "normalize" not in kwargs
    # lin_0.001: 0.001 at the first update, half of it halfway, 0 at the end.
    assert kwargs["learning_rate"](1.0) == pytest.approx(0.001)
    assert kwargs["learning_rate"](0.5) == pytest.approx(0.0005)
    assert kwargs["clip_range"](0.0) == 0.0
    policy = ppo_kwargs(TUNED_PPO["Hopper"])["policy_kwargs"]
    assert policy["activation_fn"] is torch.nn.ReLU
    assert TUNED_PPO["Hopper"]["policy_kwargs"]["activation_fn"] == "relu"


def test_a_normalized_agent_is_scored_on_frozen_statistics_and_raw_returns() -> None:
    cfg = Config(env_id="InvertedPendulum-v5", seed=3)
    train = VecNormalize(DummyVecEnv([lambda: Monitor(make_env(cfg))]))
    model = PPO("MlpPolicy", train, n_steps=64, batch_size=64, seed=3, device="cpu")
    model.learn(128)
    stats = (train.obs_rms.mean.copy(), train.obs_rms.var.copy(), train.obs_rms.count)
    score = evaluate_model(model, cfg, episodes=3, normalization=train)
    assert (train.obs_rms.mean == stats[0]).all() and train.obs_rms.count == stats[2]

    # The same episodes by hand: reset with the evaluation seed, then episode after
    # episode, the agent reading observations normalized by the training statistics.
    env = make_env(cfg)
    env.reset(seed=cfg.seed + 20_000)
    returns = []
    for _ in range(3):
        obs, _ = env.reset()
        total, done = 0.0, False
        while not done:
            seen = np.clip((obs - stats[0]) / np.sqrt(stats[1] + train.epsilon),
                           -train.clip_obs, train.clip_obs)
            action, _ = model.predict(seen, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    assert score == pytest.approx(np.mean(returns))


def test_the_default_baseline_trains_as_train_on_true_reward_does() -> None:
    cfg = Config(env_id="CartPole-v1", total_timesteps=1_024, algorithm_kwargs=SMALL_PPO,
                 eval_episodes=2, seed=1)
    run = train_baseline(cfg, final_episodes=3)
    returns, final = train_on_true_reward(cfg, eval_episodes=3)
    # Evaluating along the way leaves training as it was: same episodes, same agent.
    assert run.returns == tuple(returns)
    assert run.final_return == final
    # Every 1024 // 10 = 102 steps, as a session evaluates.
    assert [t for t, _ in run.eval_returns] == [102 * k for k in range(1, 11)]
    assert run.hyperparameters == {"n_envs": 1, "normalize": False, "algorithm": "ppo",
                                   **SMALL_PPO}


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


def trained_cartpole(seed: int = 2) -> tuple[Config, Any]:
    cfg = Config(env_id="CartPole-v1", seed=seed, eval_episodes=2)
    model = PPO("MlpPolicy", DummyVecEnv([lambda: make_env(cfg)]), seed=seed, device="cpu",
                **SMALL_PPO)
    model.learn(512)
    return cfg, model


def test_a_policy_sent_as_bytes_scores_as_the_model_it_came_from(tmp_path: Path) -> None:
    cfg, model = trained_cartpole()
    expected = evaluate_model(model, cfg, episodes=3, seed=7)
    evaluator = PolicyEvaluator()
    assert evaluator(policy_bytes(model), cfg, 3, 7) == expected
    # The second policy reuses the first's object: only the weights change.
    model.learn(512)
    assert evaluator(policy_bytes(model), cfg, 3, 7) == evaluate_model(model, cfg, episodes=3,
                                                                       seed=7)
    # And in the fit process, between fits, to the bit.
    db = PreferenceDB(tmp_path / "s.sqlite")
    space = model.observation_space
    process = FitProcess(str(db.path), {"observation_space": space,
                                        "action_space": model.action_space}, False)
    try:
        there = process.evaluate(policy_bytes(model), cfg.to_dict(), 3, 7, threading.Event())
    finally:
        process.close()
        db.close()
    assert there == evaluate_model(model, cfg, episodes=3, seed=7)


def test_evaluations_run_off_the_agents_thread_and_are_reported_in_order() -> None:
    cfg, model = trained_cartpole()
    reported: list[tuple[int, float]] = []
    threads: list[str] = []
    release = threading.Event()

    def remote(policy: bytes, episodes: int, seed: int, stop: threading.Event) -> float | None:
        threads.append(threading.current_thread().name)
        release.wait(10)
        return None if len(threads) == 2 else float(len(threads))  # 2nd: no process now

    errors: list[str] = []
    evals = Evaluations(cfg, lambda t, r: reported.append((t, r)), remote,
                        lambda name, text: errors.append(name))
    evals.submit(100, model)
    evals.submit(200, model)
    evals.submit(300, model)
    assert reported == [], "submit returns before the evaluation is made"
    release.set()
    evals.finish(threading.Event())
    assert threads == ["prefrl-eval"] * 3
    # The second was made in the eval thread itself, from the same bytes.
    here = evaluate_model(model, cfg, episodes=cfg.eval_episodes, seed=cfg.seed + 10_000)
    assert reported == [(100, 1.0), (200, here), (300, 3.0)] and not errors


def test_a_failing_evaluation_is_the_sessions_error_and_stops_the_agent() -> None:
    cfg, model = trained_cartpole()
    errors: list[tuple[str, str]] = []

    def remote(policy: bytes, episodes: int, seed: int, stop: threading.Event) -> float | None:
        raise RuntimeError("the simulator broke")

    evals = Evaluations(cfg, lambda t, r: None, remote,
                        lambda name, text: errors.append((name, text)))
    evals.submit(100, model)
    evals.finish(threading.Event())
    assert errors and errors[0][0] == "eval" and "the simulator broke" in errors[0][1]
    with pytest.raises(RuntimeError, match="evaluation of the policy failed"):
        evals.submit(200, model)
