"""Videos of a policy on the true task."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from prefrl_nb.config import Config
from prefrl_nb.data.segments import Segment, Step
from prefrl_nb.envs.make import make_env
from prefrl_nb.media.frames import fit_frame
from prefrl_nb.media.mp4 import encode_mp4
from prefrl_nb.media.render import ClipRenderer, ClipsUnavailable
from prefrl_nb.rl.episodes import play


def record_video(
    model: Any, config: Config, path: Path, *, episodes: int = 1, fps: float | None = None,
    size: tuple[int, int] = (320, 320), seed: int | None = None,
) -> Path:
    """Write an MP4 of ``model``'s deterministic policy on the true task.

    Where the simulator state can be restored (MuJoCo ``qpos``/``qvel``, classic control's
    ``state``), the episodes run without rendering and their states are then rendered by
    :class:`prefrl_nb.media.render.ClipRenderer` (fast settings, the camera following the robot),
    as clips are. Other envs (Box2D's LunarLander, whose physics cannot be set back to a
    recorded state) render each frame as they play, with ``render_mode="rgb_array"``.

    Args:
        model: An SB3 model (e.g. from ``Workbench.agent()``).
        config: The session's settings (which env, its arguments).
        path: The file to write (folders are created).
        episodes: Episodes, one after the other.
        fps: Frames per second; default the env's own (``render_fps``).
        size: (width, height) in pixels.
        seed: Seed of the first reset (default ``config.seed + 30_000``).

    Raises:
        prefrl_nb.media.render.ClipsUnavailable: the env cannot render images here.
    """
    from prefrl_nb.media.render import ClipsUnavailable

    seed = config.seed + 30_000 if seed is None else seed
    probe = make_env(config)
    try:
        u: Any = probe.unwrapped
        restorable = hasattr(u, "data") or hasattr(u, "state")
        modes = probe.metadata.get("render_modes", [])
        rate = fps or probe.metadata.get("render_fps") or 30
    finally:
        probe.close()
    if "rgb_array" not in modes:
        raise ClipsUnavailable(
            f"{config.env_id} cannot render images (its render modes are {modes or 'none'}, "
            "'rgb_array' is needed), so no video can be made of it"
        )
    record = _frames_from_states if restorable else _frames_as_played
    frames = record(model, config, episodes=episodes, seed=seed, size=size)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(encode_mp4(frames, round(rate)))
    return path


def _frames_from_states(
    model: Any, config: Config, *, episodes: int, seed: int, size: tuple[int, int],
) -> np.ndarray:
    """Play without rendering, then re-render the recorded states, (k, H, W, 3)."""
    env = make_env(config)
    u: Any = env.unwrapped

    def state() -> tuple[np.ndarray | None, ...]:
        return (np.array(u.data.qpos) if hasattr(u, "data") else None,
                np.array(u.data.qvel) if hasattr(u, "data") else None,
                np.array(u.state) if hasattr(u, "state") else None)

    try:
        steps = [Step(obs=t.obs, action=t.action, next_obs=t.next_obs, true_reward=t.reward,
                      info={}, qpos=t.before[0], qvel=t.before[1], state=t.before[2],
                      failed=False)
                 for t in play(env, _deterministic(model), seeds=_seeds(seed, episodes),
                               before_step=state)]
    finally:
        env.close()
    video = Segment.from_steps(steps, env_id=config.env_id, timestep=0, episode=0, start=0)
    renderer = ClipRenderer(config.env_id, width=size[0], height=size[1],
                            env_kwargs=config.env_kwargs)
    try:
        return renderer.render(video)
    finally:
        renderer.close()


def _frames_as_played(
    model: Any, config: Config, *, episodes: int, seed: int, size: tuple[int, int],
) -> np.ndarray:
    """Play in an env that renders, one frame before each step, (k, H, W, 3)."""
    env = make_env(config, render_mode="rgb_array")

    def frame() -> np.ndarray:
        image = env.render()
        if not isinstance(image, np.ndarray) or image.ndim != 3:
            raise ClipsUnavailable(
                f"{config.env_id} returned no image from render() (got "
                f"{type(image).__name__}), so no video can be made of it"
            )
        return fit_frame(np.asarray(image, dtype=np.uint8), size[1], size[0])

    try:
        return np.stack([t.before for t in play(env, _deterministic(model),
                                                 seeds=_seeds(seed, episodes),
                                                 before_step=frame)])
    finally:
        env.close()


def _deterministic(model: Any) -> Any:
    return lambda obs: model.predict(obs, deterministic=True)[0]


def _seeds(seed: int, episodes: int) -> list[int | None]:
    """The first episode seeded, the rest continuing from it."""
    return [seed] + [None] * (episodes - 1)
