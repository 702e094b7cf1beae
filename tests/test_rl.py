"""prefrl_nb.rl.agent: agents write no log folders."""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from stable_baselines3.common.vec_env import DummyVecEnv

from bench.baselines import train_baseline
from prefrl_nb import Config
from prefrl_nb.envs.make import make_env
from prefrl_nb.rl.agent import SessionVecEnv, build_agent, load_agent

TINY_PPO = {"n_steps": 64, "batch_size": 32, "n_epochs": 1}


def test_learning_and_resuming_make_no_sb3_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    """SB3's default logger makes /tmp/SB3-<date> at every learn(); here the temporary
    folder is a fresh one, so any folder made would be seen."""
    temp = tmp_path / "tmp"
    temp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(temp))
    cfg = Config(env_id="CartPole-v1", total_timesteps=64, algorithm_kwargs=TINY_PPO)
    venv = DummyVecEnv([lambda: make_env(cfg)])
    model = build_agent(cfg, venv)
    model.learn(64)
    model.save(tmp_path / "agent.zip")
    resumed = load_agent(cfg, tmp_path / "agent.zip", venv)
    resumed.learn(64, reset_num_timesteps=False)
    assert resumed.num_timesteps == 128
    train_baseline(cfg, hyperparameters={"n_envs": 1, "normalize": True, **TINY_PPO},
                   final_episodes=1)  # the tuned path builds its own PPO
    # (torch keeps a cache folder of its own there: not SB3's.)
    assert [p.name for p in temp.iterdir() if p.name.startswith("SB3")] == []
    assert model.logger.dir is None and resumed.logger.output_formats == []


def test_the_training_log_receives_ppos_statistics_and_nothing_by_default() -> None:
    from stable_baselines3.common.logger import KVWriter

    from prefrl_nb.rl.agent import set_training_log

    class Keep(KVWriter):
        def __init__(self) -> None:
            self.keys: list[set[str]] = []

        def write(self, key_values: Any, key_excluded: Any, step: int = 0) -> None:
            self.keys.append(set(key_values))

    cfg = Config(algorithm_kwargs={"n_steps": 128, "batch_size": 64, "n_epochs": 1})
    keep = Keep()
    set_training_log(keep)
    try:
        model = build_agent(cfg, DummyVecEnv([lambda: make_env(cfg)]))
    finally:
        set_training_log(None)
    quiet = build_agent(cfg, DummyVecEnv([lambda: make_env(cfg)]))
    model.learn(384)
    quiet.learn(384)
    assert any("train/value_loss" in k and "train/explained_variance" in k for k in keep.keys)
    assert quiet.logger.output_formats == []


@pytest.mark.parametrize("env_id", ["Hopper-v5", "CartPole-v1"])
def test_the_session_vecenv_returns_what_sb3s_returns_as_arrays_of_its_own(env_id: str) -> None:
    cfg = Config(env_id=env_id, seed=4)
    theirs = DummyVecEnv([lambda: make_env(cfg)])
    ours = SessionVecEnv([lambda: make_env(cfg)])
    theirs.seed(4)
    ours.seed(4)
    a, b = theirs.reset(), ours.reset()
    rng = np.random.default_rng(0)
    previous = []
    previous_infos: list[dict[str, Any]] | None = None
    for _ in range(300):  # through episode ends and auto-resets
        np.testing.assert_array_equal(a, b)
        assert a.dtype == b.dtype and a.shape == b.shape
        previous.append((b, b.copy()))
        action = np.array([theirs.action_space.sample() for _ in range(1)])
        if env_id == "Hopper-v5":
            action = rng.uniform(-1, 1, size=(1, 3)).astype(np.float32)
        a, _, done_a, info_a = theirs.step(action)
        b, _, done_b, info_b = ours.step(action)
        assert (done_a == done_b).all()
        assert info_a[0].keys() == info_b[0].keys() and type(info_b) is list
        assert previous_infos is None or previous_infos[0] is not info_b[0]
        previous_infos = info_b
        if done_b[0]:
            np.testing.assert_array_equal(info_a[0]["terminal_observation"],
                                          info_b[0]["terminal_observation"])
    # Every observation handed out is a copy: later steps left them as they were.
    assert all(np.array_equal(seen, kept) for seen, kept in previous)
    assert len({id(seen) for seen, _ in previous}) == len(previous)


def test_the_observation_normalizer_keeps_running_moments_as_sb3s_and_reads_raw_inputs() -> None:
    from stable_baselines3.common.running_mean_std import RunningMeanStd

    from prefrl_nb.rl.agent import ObservationNormalizer, observation_normalizers

    cfg = Config(env_id="Hopper-v5", normalize_observations=True, algorithm_kwargs=TINY_PPO)
    model = build_agent(cfg, DummyVecEnv([lambda: make_env(cfg)]))
    (normalizer,) = observation_normalizers(model)
    assert isinstance(normalizer, ObservationNormalizer)
    rng = np.random.default_rng(0)
    reference = RunningMeanStd(shape=(11,))
    for n in (2048, 7, 500):
        batch = rng.normal(3.0, [0.1 * (i + 1) for i in range(11)], size=(n, 11))
        normalizer.update(batch)
        reference.update(batch)
    np.testing.assert_allclose(normalizer.mean.numpy(), reference.mean, rtol=1e-12)
    np.testing.assert_allclose(normalizer.var.numpy(), reference.var, rtol=1e-10)
    obs = rng.normal(3.0, 1.0, size=(4, 11)).astype(np.float32)
    expected = np.clip((obs - reference.mean) / np.sqrt(reference.var + 1e-8), -10, 10)
    features = normalizer(torch.as_tensor(obs)).numpy()
    np.testing.assert_allclose(features, expected, rtol=1e-4, atol=1e-5)
    # The statistics travel with the policy: saved and loaded with it.
    with tempfile.TemporaryDirectory() as tmp:
        model.save(Path(tmp) / "agent.zip")
        loaded = load_agent(cfg, Path(tmp) / "agent.zip", DummyVecEnv([lambda: make_env(cfg)]))
    (again,) = observation_normalizers(loaded)
    np.testing.assert_array_equal(again.mean.numpy(), normalizer.mean.numpy())
    np.testing.assert_array_equal(again(torch.as_tensor(obs)).numpy(), features)
    # Without the setting there is none, and image observations are refused by name.
    assert observation_normalizers(build_agent(
        Config(env_id="Hopper-v5", algorithm_kwargs=TINY_PPO),
        DummyVecEnv([lambda: make_env(cfg)]))) == []
    from tests.envs_for_tests import make_square_env

    image = Config(env_id="Square-v0", env_factory=make_square_env, normalize_observations=True)
    with pytest.raises(ValueError, match="normalize_observations.*vector observations"):
        build_agent(image, DummyVecEnv([make_square_env]))


def test_a_workbench_refuses_bad_agent_settings_when_made_not_later_in_a_thread(
    tmp_path: Path,
) -> None:
    from prefrl_nb import Workbench
    from tests.envs_for_tests import make_square_env

    with pytest.raises(ValueError, match=r"\['n_step'\]: PPO takes no such.*n_steps"):
        Workbench(Config(env_id="CartPole-v1", algorithm_kwargs={"n_step": 64}),
                  tmp_path / "a.sqlite")
    with pytest.raises(ValueError, match=r"\['normalize'\].*normalize_observations"):
        Workbench(Config(env_id="CartPole-v1", algorithm_kwargs={"normalize": True}),
                  tmp_path / "b.sqlite")
    with pytest.raises(ValueError, match="normalize_observations standardizes vector"):
        Workbench(Config(env_id="Square-v0", env_factory=make_square_env,
                         normalize_observations=True), tmp_path / "c.sqlite")
    assert not (tmp_path / "a.sqlite").exists()
    with Workbench(Config(env_id="CartPole-v1", normalize_observations=True,
                          algorithm_kwargs={"n_steps": 64}), tmp_path / "d.sqlite") as wb:
        assert wb.config.normalize_observations


def test_a_budget_below_one_rollout_is_warned_of_with_a_shorter_one_to_give(
    tmp_path: Path,
) -> None:
    from prefrl_nb import Workbench
    from prefrl_nb.rl.agent import short_budget_warning

    # SB3's PPO takes rollouts of 2,048 steps: a budget of 500 would train 2,048.
    text = short_budget_warning(Config(env_id="CartPole-v1", total_timesteps=500))
    assert text is not None and "the agent will take 2,048 steps" in text
    assert "algorithm_kwargs={'n_steps': 500} (and a batch_size that divides it)" in text
    for fine in (Config(env_id="CartPole-v1", total_timesteps=2_048),
                 Config(env_id="CartPole-v1", total_timesteps=500,
                        algorithm_kwargs={"n_steps": 500, "batch_size": 50}),
                 Config(env_id="CartPole-v1", total_timesteps=5, algorithm="a2c"),
                 Config(env_id="Pendulum-v1", total_timesteps=100, algorithm="sac")):
        assert short_budget_warning(fine) is None, fine
    # A2C's rollouts are SB3's 5 steps.
    assert "A2C (5 steps)" in (short_budget_warning(
        Config(env_id="CartPole-v1", total_timesteps=4, algorithm="a2c")) or "")
    # The person sees it where they start the session, not from the agent's thread.
    cfg = Config(env_id="CartPole-v1", total_timesteps=500, label_budget=2, lockstep=True,
                 render_clips=False, segment_length=10)
    with Workbench(cfg, tmp_path / "s.sqlite") as wb:
        with pytest.warns(UserWarning, match="less than one rollout of PPO") as caught:
            wb.start()
        wb.stop()
    assert caught[0].filename == __file__
