"""Making the task's env: a gymnasium id, an Atari game or the config's ``env_factory``.

Also what the session needs to know of an env: whether its spaces can be read by the
reward model, its time limit and the default segment length, and the simulator state a
clip is re-rendered from (MuJoCo's ``qpos``/``qvel``, the Atari emulator's state).
"""

from __future__ import annotations

import importlib
import sys
import threading
import warnings
from typing import Any

import gymnasium as gym
import numpy as np

from prefrl_nb.config import Config

ATARI_FRAME_SKIP = 4
"""Emulator frames per agent step on Atari (the paper's, and SB3's, frame skip)."""
ATARI_FRAME_STACK = 4
"""Frames the agent and the reward model see per Atari observation (the paper's 4)."""
ATARI_SEGMENT_LENGTH = 25
"""The paper's Atari segments: 25 steps, about 1.7 s of play at 15 steps per second."""
ATARI_EXTRA = "pip install 'prefrl-nb[atari]'"


class UnsupportedEnvError(ValueError):
    """The env cannot be used for a session; the message says why and what to do."""


def is_atari(env_id: str) -> bool:
    """Whether ``env_id`` names an Arcade Learning Environment game (``ALE/Pong-v5``)."""
    return env_id.startswith("ALE/")


def _needs_atari_extra(env_id: str, err: ImportError) -> UnsupportedEnvError:
    return UnsupportedEnvError(
        f"{env_id} needs ale-py and opencv ({err}); install them with {ATARI_EXTRA}"
    )


def make_ale_game(env_id: str, *, render_mode: str | None = None, **kwargs: Any) -> gym.Env:
    """An ALE game as the emulator plays it, frame by frame (``frameskip=1``), without
    the paper's preprocessing: what :func:`make_atari_env` wraps, and what clips replay.

    It imports ale-py and gymnasium only (not SB3, nor torch behind it), so that a process
    that replays clips holds the emulator and not a deep-learning library.

    Raises:
        UnsupportedEnvError: ale-py is missing, or the id is unknown.
    """
    try:
        import ale_py
    except ImportError as err:
        raise _needs_atari_extra(env_id, err) from err
    gym.register_envs(ale_py)
    try:
        # frameskip=1: SB3's wrapper skips frames itself (and max-pools the last two), and
        # clips replay each frame.
        return gym.make(env_id, frameskip=1, render_mode=render_mode, **kwargs)
    except gym.error.Error as err:
        raise UnsupportedEnvError(
            f"cannot make env {env_id!r}: {err}. Atari ids look like 'ALE/Pong-v5' or "
            "'ALE/Breakout-v5'."
        ) from err


def make_atari_env(env_id: str, *, render_mode: str | None = None, **kwargs: Any) -> gym.Env:
    """An ALE game with the paper's preprocessing, through SB3's Atari wrappers.

    No-op starts, a frame skip of 4 (max over the last two frames), 84×84 grey frames,
    and the last 4 of them stacked channels-first: observations of shape (4, 84, 84),
    uint8. The env's score is kept unclipped (it is the true reward, for plots and
    evaluation only: the agent never sees it), and losing a life does not end the
    episode, which would tell the agent the score without a label (see
    :mod:`prefrl_nb.envs.session_env`'s notes on termination); game over does.

    Args:
        env_id: An ALE id, e.g. ``"ALE/Pong-v5"``.
        render_mode: ``"rgb_array"`` renders the game's colour screen.
        **kwargs: Passed to ``gymnasium.make`` (e.g. ``repeat_action_probability``).

    Raises:
        UnsupportedEnvError: ale-py is missing, or the id is unknown.
    """
    from gymnasium.wrappers import FrameStackObservation, ReshapeObservation

    try:
        from stable_baselines3.common.atari_wrappers import AtariWrapper
    except ImportError as err:
        raise _needs_atari_extra(env_id, err) from err
    env = make_ale_game(env_id, render_mode=render_mode, **kwargs)
    env = AtariWrapper(env, frame_skip=ATARI_FRAME_SKIP, terminal_on_life_loss=False,
                       clip_reward=False)
    env = FrameStackObservation(env, ATARI_FRAME_STACK)  # (4, 84, 84, 1)
    shape = env.observation_space.shape
    assert shape is not None
    return ReshapeObservation(env, (ATARI_FRAME_STACK, *shape[1:3]))


_MUJOCO_UPSTREAM_NOISE = ("compiler attribute 'settotalmass' is deprecated",)
"""MuJoCo warnings about gymnasium's own model files (HalfCheetah's), which a user cannot
act on: printed each time the env is made, they would bury a notebook's output."""


def _mujoco_warning(message: str) -> None:
    if not message.startswith(_MUJOCO_UPSTREAM_NOISE):
        warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=2)


def _import_mujoco() -> Any:
    """``mujoco``, imported the first time in a thread of its own.

    PyOpenGL, which mujoco imports, keeps the ImportError of its optional accelerator
    (``OpenGL_accelerate``) with its traceback, and a traceback keeps every frame of the
    stack that raised it: imported under ``Workbench(...)``, the first workbench of a
    process, its agent, its recent steps and its reward model (~230 MiB on Atari) stayed
    alive after it was closed, for as long as the process lived. A thread's stack starts
    afresh.

    Raises:
        ImportError: mujoco is not installed.
    """
    if "mujoco" not in sys.modules:
        thread = threading.Thread(target=_try_import, args=("mujoco",), name="prefrl-import")
        thread.start()
        thread.join()
    import mujoco

    return mujoco


def _try_import(name: str) -> None:
    try:
        importlib.import_module(name)
    except ImportError:
        pass  # raised again, without a stack of ours, where it is needed


def route_mujoco_warnings() -> None:
    """MuJoCo prints its warnings to the terminal itself; send them through Python's
    ``warnings`` instead (shown once, filterable), without gymnasium's upstream noise."""
    try:
        mujoco = _import_mujoco()
    except ImportError:
        return
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_mujoco_warning)


def make_env(config: Config, *, render_mode: str | None = None, **kwargs: Any) -> gym.Env:
    """Build the task's env from ``config.env_factory``, or an Atari game, or ``gymnasium.make``."""
    if config.env_factory is not None or not is_atari(config.env_id):
        route_mujoco_warnings()  # (an Atari game needs no MuJoCo: 14 MiB not imported)
    if config.env_factory is not None:
        env = config.env_factory()
    elif is_atari(config.env_id):
        env = make_atari_env(config.env_id, render_mode=render_mode, **config.env_kwargs,
                             **kwargs)
    else:
        try:
            env = gym.make(config.env_id, render_mode=render_mode, **config.env_kwargs, **kwargs)
        except gym.error.Error as err:
            raise UnsupportedEnvError(
                f"cannot make env {config.env_id!r}: {err}. Check the id against "
                "`gymnasium.registry` (e.g. 'CartPole-v1', 'Hopper-v5')."
            ) from err
    check_spaces(env, config.env_id)
    return env


def is_image_space(space: gym.Space) -> bool:
    """A uint8 ``Box`` of shape (H, W), (H, W, C) or (C, H, W): frames, possibly stacked."""
    return (
        isinstance(space, gym.spaces.Box) and space.dtype == np.uint8
        and len(space.shape) in (2, 3)
    )


def check_spaces(env: gym.Env, env_id: str = "") -> None:
    """Refuse observation/action spaces the reward model cannot read, naming the space.

    Observations must be vectors (a 1-D ``Box``) or images (:func:`is_image_space`).
    """
    name = env_id or type(env.unwrapped).__name__
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, gym.spaces.Box):
        raise UnsupportedEnvError(
            f"{name}: observation space {obs_space} is not supported; prefrl-nb needs a Box "
            "(vector or image). Flatten Dict/Tuple observations with "
            "gymnasium.wrappers.FlattenObservation in an env_factory."
        )
    if len(obs_space.shape) != 1 and not is_image_space(obs_space):
        raise UnsupportedEnvError(
            f"{name}: observation space {obs_space} is neither a vector (a 1-D Box) nor an "
            "image (a uint8 Box of shape (H, W), (H, W, C) or (C, H, W)). Flatten other "
            "arrays with gymnasium.wrappers.FlattenObservation, or give images as uint8 "
            "0-255, in an env_factory."
        )
    if not isinstance(act_space, gym.spaces.Box | gym.spaces.Discrete):
        raise UnsupportedEnvError(
            f"{name}: action space {act_space} is not supported; use a Box or Discrete action "
            "space (wrap the env in an env_factory to convert it)."
        )


def episode_limit(env: gym.Env) -> int | None:
    """The env's time limit in steps, if it has one."""
    spec = env.spec
    if spec is not None and spec.max_episode_steps is not None:
        return int(spec.max_episode_steps)
    return None


def default_segment_length(env: gym.Env) -> int:
    """About 1.5 s of the env's own time, kept within [20, 60] steps and at most half an
    episode's time limit; 25 on Atari.

    Half an episode at most: a segment as long as the episode is the whole episode, whose
    return the task's random start decides as much as the agent. On Reacher (50-step
    episodes) a Bradley–Terry MLP fitted to 600 labels of whole-episode segments correlated
    0.41 with the true reward after 30 epochs and 0.85 after 100; on 25-step windows of the
    same episodes, 0.76 and 0.93 (on 10-step windows 0.51 and 0.93).
    """
    if _ale(env) is not None:
        return ATARI_SEGMENT_LENGTH
    fps = env.metadata.get("render_fps") or 30
    length = int(np.clip(round(1.5 * float(fps)), 20, 60))
    limit = episode_limit(env)
    return length if limit is None else max(2, min(length, limit // 2))


def _physics(env: gym.Env) -> Any | None:
    data = getattr(env.unwrapped, "data", None)
    return data if data is not None and hasattr(data, "qpos") else None


def _ale(env: gym.Env) -> Any | None:
    ale = getattr(env.unwrapped, "ale", None)
    return ale if ale is not None and hasattr(ale, "cloneState") else None


def ale_state(ale: Any) -> np.ndarray:
    """The emulator's whole state, random generator included, as uint8 bytes.

    With the generator, replaying the recorded actions from it repeats the game frame for
    frame, sticky actions included (~14 KB a step; ~45 µs). The bytes are padded to a
    multiple of 1 KiB after a 4-byte length, so that a segment's states stack.
    """
    raw = ale.cloneState(include_rng=True).serialize()
    size = len(raw) + 4
    out = np.zeros(-(-size // 1024) * 1024, dtype=np.uint8)
    out[:4] = np.frombuffer(np.uint32(len(raw)).tobytes(), dtype=np.uint8)
    out[4:size] = np.frombuffer(raw, dtype=np.uint8)
    return out


def ale_state_bytes(state: np.ndarray) -> bytes:
    """Inverse of :func:`ale_state`: the serialized emulator state."""
    n = int(np.frombuffer(np.ascontiguousarray(state[:4]).tobytes(), dtype=np.uint32)[0])
    return np.ascontiguousarray(state[4:4 + n]).tobytes()
