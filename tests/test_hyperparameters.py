"""Hyperparameters in the zoo's notation, and the zoo's tuned PPO for a session's agent."""

from __future__ import annotations

import pytest
import torch
from stable_baselines3.common.vec_env import DummyVecEnv

from prefrl_nb.config import Config
from prefrl_nb.envs.make import make_env
from prefrl_nb.rl.agent import build_agent, observation_normalizers
from prefrl_nb.rl.hyperparameters import TUNED_PPO, ppo_kwargs, tuned_ppo_hyperparameters, zoo_agent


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


def test_the_agent_takes_hyperparameters_in_the_zoos_notation() -> None:
    zoo = {k: v for k, v in TUNED_PPO["Hopper"].items() if k not in ("n_envs", "normalize")}
    cfg = Config(env_id="Hopper-v5", algorithm_kwargs={**zoo, "clip_range": "lin_0.2"})
    model = build_agent(cfg, DummyVecEnv([lambda: make_env(cfg)]))
    assert (model.n_steps, model.batch_size, model.gamma) == (512, 32, 0.999)
    assert model.clip_range(1.0) == pytest.approx(0.2) and model.clip_range(0.5) == 0.1
    policy = model.policy
    assert policy.activation_fn is torch.nn.ReLU and not policy.ortho_init
    assert float(policy.log_std.detach().mean()) == pytest.approx(-2.0)
    assert cfg.to_dict()["algorithm_kwargs"]["policy_kwargs"]["activation_fn"] == "relu"
    with pytest.raises(ValueError, match=r"\['n_envs', 'normalize'\].*leave them out"):
        build_agent(Config(env_id="Hopper-v5", algorithm_kwargs=TUNED_PPO["Hopper"]),
                    DummyVecEnv([lambda: make_env(cfg)]))


def test_algorithm_kwargs_in_sb3s_own_form_pass_and_bad_notation_is_named() -> None:
    cfg = Config(env_id="CartPole-v1", algorithm_kwargs={
        "n_steps": 64, "batch_size": 32, "policy_kwargs": {"activation_fn": torch.nn.ReLU}})
    model = build_agent(cfg, DummyVecEnv([lambda: make_env(cfg)]))
    assert model.policy.activation_fn is torch.nn.ReLU
    for bad, match in (({"learning_rate": "lin_fast"}, r"learning_rate='lin_fast'.*lin_<start>"),
                       ({"policy_kwargs": {"activation_fn": "gelu"}}, r"'gelu'.*'relu', 'tanh'")):
        with pytest.raises(ValueError, match=match):
            build_agent(Config(env_id="CartPole-v1", algorithm_kwargs=bad),
                        DummyVecEnv([lambda: make_env(cfg)]))


def test_zoo_agent_gives_the_zoos_ppo_with_its_observation_normalization() -> None:
    fields = zoo_agent("HalfCheetah-v5")
    assert fields["normalize_observations"] is True
    assert "n_envs" not in fields["algorithm_kwargs"]
    assert "normalize" not in fields["algorithm_kwargs"]
    assert fields["algorithm_kwargs"]["n_steps"] == TUNED_PPO["HalfCheetah"]["n_steps"]
    cfg = Config(env_id="HalfCheetah-v5", **fields)
    model = build_agent(cfg, DummyVecEnv([lambda: make_env(cfg)]))
    assert (model.n_steps, model.n_epochs, model.gamma) == (512, 20, 0.98)
    assert len(observation_normalizers(model)) == 1
    with pytest.raises(ValueError, match="no tuned PPO hyperparameters for 'Pong"):
        zoo_agent("Pong-v5")
