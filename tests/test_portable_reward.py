"""A session's learned reward for any agent: loaded on its own, in a gym env and an SB3 VecEnv."""

from __future__ import annotations

import importlib.util
import shutil
from collections.abc import Iterator
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv

from prefrl_nb.config import Config
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.envs.info import INFO_TRUE_REWARD
from prefrl_nb.reward.features import agent_absorbing_reward, with_flag
from prefrl_nb.reward.portable import NoRewardModelError, RewardModel, load_reward
from prefrl_nb.rl.reward_wrappers import (
    INFO_ABSORBING_REWARD,
    LearnedReward,
    LearnedRewardVecWrapper,
)
from prefrl_nb.teachers import PerfectTeacher
from prefrl_nb.workbench import Workbench

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "sac_on_learned_reward.py"


def tiny_config(env_id: str) -> Config:
    return Config(env_id=env_id, total_timesteps=1_024, label_budget=8, segment_length=10,
                  seed=0, lockstep=True, render_clips=False, child_processes=False,
                  n_members=2, reward_hidden_sizes=(8,), eval_episodes=1,
                  eval_every=1_000_000,
                  algorithm_kwargs={"n_steps": 256, "batch_size": 64, "n_epochs": 1})


def run_session(env_id: str, db_path: Path) -> Workbench:
    wb = Workbench(tiny_config(env_id), db_path)
    wb.start()
    wb.teach(PerfectTeacher())
    assert wb.wait(finished=True, timeout=120), wb.status()
    wb.stop()
    return wb


@pytest.fixture(scope="module")
def cartpole(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Workbench]:
    """A finished CartPole session: it fails, so a failure leads to the absorbing state."""
    wb = run_session("CartPole-v1", tmp_path_factory.mktemp("cartpole") / "c.sqlite")
    yield wb
    wb.close()


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """The database of a finished Pendulum session (continuous actions, for SAC)."""
    wb = run_session("Pendulum-v1", tmp_path_factory.mktemp("pendulum") / "p.sqlite")
    wb.close()
    yield wb.db_path


def random_steps(env_id: str, n: int, seed: int = 3) -> tuple[np.ndarray, ...]:
    """n steps of a random policy: obs, actions, next obs, and the final observations of
    the episodes that terminated."""
    env = gym.make(env_id)
    env.action_space.seed(seed)
    obs, _ = env.reset(seed=seed)
    o, a, o2, finals = [], [], [], []
    for _ in range(n):
        act = env.action_space.sample()
        nxt, _, terminated, truncated, _ = env.step(act)
        o.append(obs)
        a.append(act)
        o2.append(nxt)
        if terminated:
            finals.append(nxt)
        obs = env.reset()[0] if terminated or truncated else nxt
    return np.array(o), np.array(a), np.array(o2), np.array(finals)


def test_loaded_from_the_database_the_file_or_the_workbench_it_is_the_sessions_r_hat(
        cartpole: Workbench) -> None:
    obs, act, nxt, finals = random_steps("CartPole-v1", 200)
    assert len(finals) >= 3
    ensemble = cartpole.reward_model
    assert ensemble is not None and ensemble.absorbing_flag
    # What the session's agent is scored by: the live steps flagged 0 (LearnedRewardVecEnv).
    session = ensemble.predict(with_flag(obs, np.zeros(len(obs), dtype=bool)), act)
    assert session.std() > 0.01, "a fitted r̂ varies across states"
    pt = cartpole.db_path.with_suffix(".ckpt") / "reward_latest.pt"
    models = [load_reward(cartpole.db_path), load_reward(str(pt)), load_reward(cartpole)]
    for model in models:
        assert isinstance(model, RewardModel) and model.failure_flag and model.absorbing
        np.testing.assert_array_equal(model.predict(obs, act, nxt), session)
        got = model(*(torch.as_tensor(x) for x in (obs, act, nxt)))
        np.testing.assert_array_equal(got.numpy(), session)
        # r̂_abs as the session's agent takes it: the frozen final state flagged 1, a zero
        # action, at least -agent_absorbing_floor.
        scored = ensemble.predict(with_flag(finals, np.ones(len(finals), dtype=bool)),
                                  np.zeros(len(finals), dtype=np.int64))
        np.testing.assert_array_equal(
            model.absorbing_reward(finals),
            agent_absorbing_reward(scored, floor=cartpole.config.agent_absorbing_floor))
    # The loaded model keeps its weights whatever the session publishes later.
    assert models[2].ensemble is not ensemble


def test_the_gym_wrapper_gives_r_hat_and_the_absorbing_value_and_keeps_the_true_reward(
        cartpole: Workbench) -> None:
    model = load_reward(cartpole.db_path)
    gamma = 0.9
    env = LearnedReward(gym.make("CartPole-v1"), model, gamma=gamma)
    env.action_space.seed(0)
    obs, _ = env.reset(seed=0)
    for _ in range(500):
        act = env.action_space.sample()
        nxt, reward, terminated, truncated, info = env.step(act)
        assert info[INFO_TRUE_REWARD] == 1.0  # CartPole's own reward, kept
        r_hat = float(model.predict(obs[None], np.array([act]))[0])
        if terminated:
            r_abs = float(model.absorbing_reward(nxt[None])[0])
            assert info[INFO_ABSORBING_REWARD] == pytest.approx(r_abs, rel=1e-6)
            assert reward == pytest.approx(r_hat + gamma * r_abs / (1 - gamma), rel=1e-5)
            assert abs(gamma * r_abs / (1 - gamma)) > 1e-3
            break
        assert INFO_ABSORBING_REWARD not in info
        assert reward == pytest.approx(r_hat, rel=1e-5, abs=1e-6)
        obs = nxt
    else:
        pytest.fail("a random CartPole policy fails within 500 steps")
    # gamma=None: r̂ alone; the absorbing reward is left to the agent, in info.
    env = LearnedReward(gym.make("CartPole-v1"), model, gamma=None)
    env.reset(seed=0)
    env.action_space.seed(0)
    for _ in range(500):
        *_, terminated, _, info = env.step(env.action_space.sample())
        if terminated:
            assert INFO_ABSORBING_REWARD in info
            break


def test_the_vec_wrapper_scores_every_env_in_one_call_and_trains_ppo(
        cartpole: Workbench) -> None:
    model = load_reward(cartpole.db_path)
    calls: list[int] = []
    predict = model._predict

    def counted(o: np.ndarray, a: np.ndarray) -> np.ndarray:
        calls.append(len(o))
        return predict(o, a)

    model._predict = counted
    venv = LearnedRewardVecWrapper(DummyVecEnv([lambda: gym.make("CartPole-v1")] * 3), model)
    venv.seed(1)
    obs = venv.reset()
    failures = 0
    for _ in range(60):
        act = np.array([venv.action_space.sample() for _ in range(3)])
        before = len(calls)
        nxt, rewards, dones, infos = venv.step(act)
        failed = sum(INFO_ABSORBING_REWARD in info for info in infos)
        # One forward pass for the step of every env and the absorbing state of each failure.
        assert calls[before:] == [3 + failed]
        final = np.array([info.get("terminal_observation", o)
                          for o, info in zip(nxt, infos, strict=True)])
        expected = model.agent_reward(obs, act, final, dones, 0.99)[0]
        np.testing.assert_array_equal(rewards, expected)
        assert all(info[INFO_TRUE_REWARD] == 1.0 for info in infos)
        failures += failed
        obs = nxt
    assert failures >= 3
    agent = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=1, seed=0,
                policy_kwargs={"net_arch": [8]})
    agent.learn(128)
    assert agent.num_timesteps >= 128


def test_sac_trains_on_a_sessions_learned_reward_with_the_example(
        pendulum: Path, tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location("sac_on_learned_reward", EXAMPLE)
    assert spec is not None and spec.loader is not None
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    out = tmp_path / "sac.zip"
    mean, std = example.main([str(pendulum), "--steps", "200", "--output", str(out),
                              "--episodes", "1", "--net", "16"])
    assert out.is_file()
    assert -2_000 < mean < 0 and std == 0.0  # Pendulum's true return over 200 steps


def test_clear_errors(cartpole: Workbench, tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="no session or reward model at"):
        load_reward(tmp_path / "missing.sqlite")
    assert not (tmp_path / "missing.sqlite").exists()
    with PreferenceDB(tmp_path / "empty.sqlite"):
        pass
    with pytest.raises(ValueError, match="without a session config"):
        load_reward(tmp_path / "empty.sqlite")
    with Workbench(tiny_config("CartPole-v1"), tmp_path / "new.sqlite") as wb:
        for source in (wb.db_path, wb):
            with pytest.raises(NoRewardModelError, match="no reward model yet"):
                load_reward(source)
    # A model file moved away from its session needs the session's settings.
    alone = tmp_path / "elsewhere" / "reward_latest.pt"
    alone.parent.mkdir()
    shutil.copy(cartpole.db_path.with_suffix(".ckpt") / "reward_latest.pt", alone)
    with pytest.raises(FileNotFoundError, match="pass the session's database"):
        load_reward(alone)
    model = load_reward(alone, config=cartpole.config)
    obs, act, nxt, _ = random_steps("CartPole-v1", 5)
    np.testing.assert_array_equal(model.predict(obs, act), load_reward(cartpole).predict(obs, act))
    with pytest.raises(ValueError, match=r"obs must have shape \(N, 4\)"):
        model.predict(obs[:, :3], act)
    with pytest.raises(ValueError, match=r"obs must have shape \(N, 4\)"):
        model.predict(with_flag(obs, np.zeros(5, dtype=bool)), act)  # the flag is ours
    with pytest.raises(ValueError, match=r"act must have shape \(5,\)"):
        model.predict(obs, act[:, None])
    with pytest.raises(ValueError, match="next_obs must have the shape of obs"):
        model.predict(obs, act, nxt[:4])
    with pytest.raises(ValueError, match="does not match the reward model's"):
        LearnedReward(gym.make("Pendulum-v1"), model)
