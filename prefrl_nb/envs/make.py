"""Building the task's env, recording what segments need, and how failures are treated.

Early termination leaks the reward (an episode that ends early is implicitly worth 0 from
then on, so with a learned reward of either sign the agent learns "live on" or "die
early" without any label saying so) and starves segment sampling (a random Hopper falls
within fifty steps). With ``termination="absorb"`` a failure leads to an *absorbing
state* instead, whose worth the labels decide:

- the agent's episode ends at the failure, and its last reward is followed by the
  absorbing state's value if it lasted forever, γ·r̂_abs/(1−γ) (see
  :class:`prefrl_nb.reward_wrapper.LearnedRewardVecEnv`). That return equals the one of
  a fixed-horizon stream held in the final state, so termination carries no reward of its
  own, and no agent step is spent in a frozen state (holding the env for real cost the
  agent two thirds of its Hopper return at 300k steps, even on the true reward);
- for segments, :class:`prefrl_nb.rollouts.RolloutBuffer` appends ``absorb_steps``
  steps of the frozen final state (true reward 0, flagged), so clips show the fall and
  what follows, and the reward model learns r̂_abs from labels.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from prefrl_nb.config import Config

INFO_TRUE_REWARD = "true_reward"
"""``info`` key of the env's own reward for the step (the agent sees r̂ instead)."""
INFO_FAILED = "prefrl_failed"
"""``info`` key: the task has failed at or before this step."""
INFO_ABSORBING = "prefrl_absorbing"
"""Segment ``infos`` key: 1.0 on the frozen steps after a failure, else 0.0; a teacher's
``reward_fn`` scores those steps 0, as the true reward does."""
INFO_EPISODE_RETURN = "prefrl_episode_true_return"
"""``info`` key present on the last step of an episode: its true return."""
INFO_PRE_QPOS = "prefrl_qpos"
INFO_PRE_QVEL = "prefrl_qvel"
INFO_PRE_STATE = "prefrl_state"
"""``info`` key of the restorable simulator state before the step: classic control's
``state`` (float64) or the Atari emulator's serialized state (uint8 bytes, see
:func:`ale_state`)."""
FINAL = "_final"
"""Suffix of the ``info`` keys of the state after a failing step (``prefrl_qpos_final``)."""


_SKIP_INFO = {
    INFO_TRUE_REWARD, INFO_FAILED, INFO_PRE_QPOS, INFO_PRE_QVEL, INFO_PRE_STATE,
    "terminal_observation", "TimeLimit.truncated", "episode",
}


def numeric_info(info: Mapping[str, Any]) -> dict[str, float | np.ndarray]:
    """The numeric entries of an ``info`` dict (what a ``reward_fn`` may read)."""
    out: dict[str, float | np.ndarray] = {}
    for key, scalar in info_plan(info):
        value = info[key]
        if scalar and isinstance(value, bool | int | float | np.number):
            out[key] = float(value)
        elif not scalar and _small_numeric_array(value):
            out[key] = value.astype(np.float64, copy=True)
        else:  # this key changed kind: decide again for this step
            return _numeric_info_slow(info)
    return out


def info_plan(info: Mapping[str, Any]) -> tuple[tuple[str, bool], ...]:
    """(key, is a scalar) of the entries of ``info`` that :func:`numeric_info` keeps,
    worked out once per set of keys (an env's infos have the same few sets, step after
    step)."""
    keys = tuple(info)
    plan = _INFO_PLANS.get(keys)
    if plan is None:
        plan = _info_plan(info)
        if len(_INFO_PLANS) < 64:
            _INFO_PLANS[keys] = plan
    return plan


def _small_numeric_array(value: Any) -> bool:
    return isinstance(value, np.ndarray) and value.dtype.kind in "biuf" and value.size <= 16


def _info_plan(info: Mapping[str, Any]) -> tuple[tuple[str, bool], ...]:
    """(key, is a scalar) of the entries :func:`numeric_info` keeps."""
    plan = []
    for key, value in info.items():
        if key in _SKIP_INFO or (key.startswith("prefrl_") and key != INFO_ABSORBING):
            continue
        if isinstance(value, bool | int | float | np.number):
            plan.append((key, True))
        elif _small_numeric_array(value):
            plan.append((key, False))
    return tuple(plan)


def _numeric_info_slow(info: Mapping[str, Any]) -> dict[str, float | np.ndarray]:
    out: dict[str, float | np.ndarray] = {}
    for key, scalar in _info_plan(info):
        value = info[key]
        out[key] = float(value) if scalar else value.astype(np.float64, copy=True)
    return out


_INFO_PLANS: dict[tuple[str, ...], tuple[tuple[str, bool], ...]] = {}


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


def make_atari_env(env_id: str, *, render_mode: str | None = None, **kwargs: Any) -> gym.Env:
    """An ALE game with the paper's preprocessing, through SB3's Atari wrappers.

    No-op starts, a frame skip of 4 (max over the last two frames), 84×84 grey frames,
    and the last 4 of them stacked channels-first: observations of shape (4, 84, 84),
    uint8. The env's score is kept unclipped (it is the true reward, for plots and
    evaluation only: the agent never sees it), and losing a life does not end the
    episode, which would tell the agent the score without a label (see
    :mod:`prefrl_nb.envs.make`'s notes on termination); game over does.

    Args:
        env_id: An ALE id, e.g. ``"ALE/Pong-v5"``.
        render_mode: ``"rgb_array"`` renders the game's colour screen.
        **kwargs: Passed to ``gymnasium.make`` (e.g. ``repeat_action_probability``).

    Raises:
        UnsupportedEnvError: ale-py is missing, or the id is unknown.
    """
    from gymnasium.wrappers import FrameStackObservation, ReshapeObservation

    try:
        import ale_py
        from stable_baselines3.common.atari_wrappers import AtariWrapper
    except ImportError as err:
        raise UnsupportedEnvError(
            f"{env_id} needs ale-py and opencv ({err}); install them with {ATARI_EXTRA}"
        ) from err
    gym.register_envs(ale_py)
    try:
        # frameskip=1: the wrapper skips frames itself (and max-pools the last two).
        env = gym.make(env_id, frameskip=1, render_mode=render_mode, **kwargs)
    except gym.error.Error as err:
        raise UnsupportedEnvError(
            f"cannot make env {env_id!r}: {err}. Atari ids look like 'ALE/Pong-v5' or "
            "'ALE/Breakout-v5'."
        ) from err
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


def route_mujoco_warnings() -> None:
    """MuJoCo prints its warnings to the terminal itself; send them through Python's
    ``warnings`` instead (shown once, filterable), without gymnasium's upstream noise."""
    try:
        import mujoco
    except ImportError:
        return
    if mujoco.get_mju_user_warning() is None:
        mujoco.set_mju_user_warning(_mujoco_warning)


def make_env(config: Config, *, render_mode: str | None = None, **kwargs: Any) -> gym.Env:
    """Build the task's env from ``config.env_factory``, or an Atari game, or ``gymnasium.make``."""
    route_mujoco_warnings()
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


class StepInfo(dict[str, Any]):
    """One step's ``info``: a new dict with new arrays every step, so a copy may share them.

    SB3's ``DummyVecEnv`` deep-copies every step's infos (for envs that reuse theirs);
    with the simulator state in them that copy cost about half as much as Hopper's own
    step. A shallow copy is as safe here and costs next to nothing.
    """

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any]) -> StepInfo:
        return StepInfo(self)


class SessionEnv(gym.Wrapper[Any, Any, Any, Any]):
    """Puts what segments need into ``info``.

    ``info`` of every step gets the true reward, a failure flag (the env terminated), the
    simulator state *before* the step (MuJoCo ``qpos``/``qvel`` or classic control's
    ``state``, or the Atari emulator's state, :func:`ale_state`) and, on a failure, the
    final state after it, so that clips can be re-rendered later without keeping frames.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._return = 0.0
        self._ale = _ale(env)
        self._has_state = hasattr(env.unwrapped, "state") and _physics(env) is None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._return = 0.0
        return obs, info

    def _state(self, suffix: str = "") -> dict[str, np.ndarray]:
        data = _physics(self.env)
        if data is not None:
            return {INFO_PRE_QPOS + suffix: data.qpos.copy(),
                    INFO_PRE_QVEL + suffix: data.qvel.copy()}
        if self._ale is not None:
            return {INFO_PRE_STATE + suffix: ale_state(self._ale)}
        if self._has_state:
            state = self.env.unwrapped.state  # type: ignore[attr-defined]
            if state is not None:
                return {INFO_PRE_STATE + suffix: np.array(state, dtype=np.float64)}
        return {}

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        pre = self._state()
        obs, reward, terminated, truncated, info = self.env.step(action)
        r = float(reward)
        self._return += r
        info = StepInfo(info)
        info[INFO_TRUE_REWARD] = r
        info[INFO_FAILED] = bool(terminated)
        info[INFO_ABSORBING] = 0.0
        info.update(pre)
        if terminated:
            info.update(self._state(FINAL))
        if terminated or truncated:
            info[INFO_EPISODE_RETURN] = self._return
        return obs, reward, terminated, truncated, info


def step_nbytes(env: gym.Env) -> int:
    """About how much memory one recorded step of ``env`` takes: its observation (kept
    once, see :class:`prefrl_nb.rollouts.RolloutBuffer`) and the emulator state on Atari."""
    space = env.observation_space
    obs = int(np.prod(space.shape or ())) * np.dtype(space.dtype or np.float32).itemsize
    ale = _ale(env)
    return obs + (len(ale_state(ale)) if ale is not None else 0) + 512


def hold_steps(config: Config, segment_length: int) -> int | None:
    """Frozen steps appended after a failure for segments; None with the env's termination."""
    if config.termination != "absorb":
        return None
    # A whole segment: some windows then lie mostly in the absorbing state, and their labels
    # pin r̂_abs down against living states. The agent's value of failing is r̂_abs/(1−γ),
    # so a weakly identified r̂_abs (a hold of a quarter segment on Hopper) taught it to dive
    # forward and fall.
    return config.absorb_steps if config.absorb_steps is not None else segment_length


def make_session_env(config: Config) -> gym.Env:
    """The env the agent acts in: the task wrapped in :class:`SessionEnv`."""
    return SessionEnv(make_env(config))
