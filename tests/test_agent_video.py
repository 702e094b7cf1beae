"""The trained agent for the person: wb.agent() and wb.video()."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from prefrl_nb import Config, Workbench
from prefrl_nb.media.mp4 import decode_mp4
from prefrl_nb.media.render import ClipsUnavailable
from prefrl_nb.rl.video import record_video
from prefrl_nb.session.checkpoints import NoPolicyError
from prefrl_nb.teachers import PerfectTeacher


def test_agent_and_video_of_the_latest_policy(tmp_path: Path) -> None:
    cfg = Config(env_id="CartPole-v1", total_timesteps=1_500, label_budget=6, seed=0,
                 render_clips=False, lockstep=True, lockstep_rounds=1, eval_episodes=1,
                 algorithm_kwargs={"n_steps": 256, "batch_size": 64, "n_epochs": 2})
    with Workbench(cfg, tmp_path / "s.sqlite") as wb:
        with pytest.raises(NoPolicyError, match="no policy yet"):
            wb.agent()
        with pytest.raises(NoPolicyError, match="start it"):
            wb.video(tmp_path / "v.mp4")
        wb.start()
        wb.teach(PerfectTeacher())
        assert wb.wait(finished=True, timeout=180), wb.status()
        model = wb.agent()
        assert model.num_timesteps >= 1_500
        env = model.get_env()
        assert env is not None
        obs = env.reset()
        action, _ = model.predict(obs, deterministic=True)
        assert action.shape == (1,)
        out = wb.video(tmp_path / "videos" / "agent.mp4")
        small = wb.video(tmp_path / "small.mp4", size=(160, 96))
    frames = decode_mp4(out.read_bytes())
    assert frames.ndim == 4 and len(frames) >= 8  # one whole episode
    assert frames.shape[1:3] == (320, 320)
    assert decode_mp4(small.read_bytes()).shape[1:3] == (96, 160)  # (height, width)
    assert frames.mean() > 20 and frames.std() > 5  # a picture, not a black screen
    assert not np.all(frames[0] == frames[-1])  # the cart and pole moved


def test_a_video_of_an_env_whose_state_cannot_be_restored_is_rendered_as_it_plays(
    tmp_path: Path,
) -> None:
    # Box2D's LunarLander keeps no state to set back, so its frames are drawn while it plays.
    import gymnasium as gym
    from stable_baselines3 import PPO

    cfg = Config(env_id="LunarLanderContinuous-v3", seed=0)
    model = PPO("MlpPolicy", gym.make(cfg.env_id), seed=0, device="cpu")
    out = record_video(model, cfg, tmp_path / "lander.mp4", size=(120, 80), seed=5)
    env = gym.make(cfg.env_id)
    obs, _ = env.reset(seed=5)
    steps, done = 0, False
    while not done:  # the same deterministic episode, counted
        obs, _, terminated, truncated, _ = env.step(model.predict(obs, deterministic=True)[0])
        steps, done = steps + 1, terminated or truncated
    frames = decode_mp4(out.read_bytes())
    assert frames.shape == (steps, 80, 120, 3)  # one frame per step, fitted to the size
    assert frames.std() > 5  # a picture, not a blank screen
    assert np.abs(frames[0].astype(int) - frames[-1]).mean() > 0.5  # the lander moved


def test_no_video_of_an_env_that_cannot_render(tmp_path: Path) -> None:
    from tests.envs_for_tests import make_line_env

    cfg = Config(env_id="Line", env_factory=make_line_env)
    with pytest.raises(ClipsUnavailable, match="cannot render images"):
        record_video(None, cfg, tmp_path / "line.mp4")
    assert not (tmp_path / "line.mp4").exists()
