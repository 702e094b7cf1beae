"""Measuring the agent on the true reward, and the baseline trained on it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from prefrl_nb.config import Config
from prefrl_nb.envs import make_env
from prefrl_nb.rl import build_agent, load_agent


def evaluate_model(
    model: Any, config: Config, *, episodes: int = 5, seed: int | None = None,
) -> float:
    """Mean true return of ``model``'s deterministic policy on the env with its own
    termination (the standard task, as RL on the true reward is scored).

    ``seed`` seeds the evaluation env's first reset (default ``config.seed + 20_000``).
    """
    env = Monitor(make_env(config))
    env.reset(seed=config.seed + 20_000 if seed is None else seed)
    mean, _ = evaluate_policy(model, env, n_eval_episodes=episodes, deterministic=True)
    env.close()
    return float(np.asarray(mean))


def evaluate_saved_policy(config: Config, path: Path, *, episodes: int = 5) -> float:
    """Mean true return of the policy saved at ``path`` (an SB3 zip of a session)."""
    venv = DummyVecEnv([lambda: make_env(config)])
    model = load_agent(config, path, venv)
    try:
        return evaluate_model(model, config, episodes=episodes)
    finally:
        venv.close()


def record_video(
    model: Any, config: Config, path: Path, *, episodes: int = 1, fps: float | None = None,
    size: tuple[int, int] = (320, 320), seed: int | None = None,
) -> Path:
    """Write an MP4 of ``model``'s deterministic policy on the true task.

    The episodes run without rendering; their simulator states are then rendered by
    :class:`prefrl_nb.clips.ClipRenderer` (fast settings, the camera following the robot),
    as clips are.

    Args:
        model: An SB3 model (e.g. from ``Workbench.agent()``).
        config: The session's settings (which env, its arguments).
        path: The file to write (folders are created).
        episodes: Episodes, one after the other.
        fps: Frames per second; default the env's own (``render_fps``).
        size: (width, height) in pixels.
        seed: Seed of the first reset (default ``config.seed + 30_000``).

    Raises:
        prefrl_nb.clips.ClipsUnavailable: the env cannot render images here.
    """
    from prefrl_nb.clips import ClipRenderer, encode_mp4
    from prefrl_nb.segments import Segment, Step

    env = make_env(config)
    steps: list[Step] = []
    try:
        u: Any = env.unwrapped
        obs, _ = env.reset(seed=config.seed + 30_000 if seed is None else seed)
        for _ in range(episodes):
            done = False
            while not done:
                action, _ = model.predict(obs, deterministic=True)
                qpos = np.array(u.data.qpos) if hasattr(u, "data") else None
                qvel = np.array(u.data.qvel) if hasattr(u, "data") else None
                state = np.array(u.state) if hasattr(u, "state") else None
                nxt, reward, terminated, truncated, _ = env.step(action)
                steps.append(Step(obs=np.asarray(obs), action=np.asarray(action),
                                  next_obs=np.asarray(nxt), true_reward=float(reward), info={},
                                  qpos=qpos, qvel=qvel, state=state, failed=False))
                obs = nxt
                done = terminated or truncated
            obs, _ = env.reset()
        rate = fps or env.metadata.get("render_fps") or 30
    finally:
        env.close()
    video = Segment.from_steps(steps, env_id=config.env_id, timestep=0, episode=0, start=0)
    renderer = ClipRenderer(config.env_id, width=size[0], height=size[1],
                            env_kwargs=config.env_kwargs)
    try:
        frames = renderer.render(video)
    finally:
        renderer.close()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encode_mp4(frames, round(rate)))
    return path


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
