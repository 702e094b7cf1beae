"""The trained agent for the person: wb.agent() and wb.video()."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from prefrl_nb import Config, Workbench
from prefrl_nb.clips import decode_mp4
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
        assert wb.wait(finished=True, timeout=60), wb.status()
        model = wb.agent()
        assert model.num_timesteps >= 1_500
        env = model.get_env()
        assert env is not None
        obs = env.reset()
        action, _ = model.predict(obs, deterministic=True)
        assert action.shape == (1,)
        out = wb.video(tmp_path / "videos" / "agent.mp4")
    frames = decode_mp4(out.read_bytes())
    assert frames.ndim == 4 and len(frames) >= 8  # one whole episode
    assert frames.mean() > 20 and frames.std() > 5  # a picture, not a black screen
    assert not np.all(frames[0] == frames[-1])  # the cart and pole moved
