"""Building the task's env, hiding early termination from the agent, and recording steps.

Early termination leaks the reward (the agent learns "an episode that goes on is good"
without any label saying so) and starves segment sampling (a random Hopper falls within
fifty steps). :class:`SessionEnv` with ``termination="absorb"`` makes a failure an
absorbing state instead: the env is held in its final state with true reward 0 for
``absorb_steps`` steps, which clips show, and the episode then ends with the flag
:data:`INFO_HOLD_END`. The agent is scored as if the hold lasted forever: the reward
wrapper adds the absorbing state's whole discounted future, γ·r̂/(1−γ), to that last
step (see :class:`prefrl_nb.reward_wrapper.LearnedRewardBuffer`). So failing is exactly as
good or bad as the labels make the absorbing state, and a learned reward with any constant
offset gives no incentive to die or to live on.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from prefrl_nb.config import Config

INFO_TRUE_REWARD = "true_reward"
"""``info`` key of the env's own reward for the step (the agent sees r̂ instead)."""
INFO_FAILED = "prefrl_failed"
"""``info`` key: the task has failed at or before this step."""
INFO_ABSORBING = "prefrl_absorbing"
"""``info`` key: 1.0 while the env is held in its final state after a failure, else 0.0.
Kept in segments' ``infos``, so that a teacher's ``reward_fn`` scores those steps 0."""
INFO_HOLD_END = "prefrl_hold_end"
"""``info`` key on the last step of an absorbing hold (the episode ends there)."""
INFO_EPISODE_RETURN = "prefrl_episode_true_return"
"""``info`` key present on the last step of an episode: its true return."""
INFO_PRE_QPOS = "prefrl_qpos"
INFO_PRE_QVEL = "prefrl_qvel"
INFO_PRE_STATE = "prefrl_state"


class UnsupportedEnvError(ValueError):
    """The env cannot be used for a session; the message says why and what to do."""


def make_env(config: Config, *, render_mode: str | None = None, **kwargs: Any) -> gym.Env:
    """Build the task's env from ``config.env_factory`` or ``gymnasium.make``."""
    if config.env_factory is not None:
        env = config.env_factory()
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


def check_spaces(env: gym.Env, env_id: str = "") -> None:
    """Refuse observation/action spaces the reward model cannot read, naming the space."""
    name = env_id or type(env.unwrapped).__name__
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(obs_space, gym.spaces.Box):
        raise UnsupportedEnvError(
            f"{name}: observation space {obs_space} is not supported; prefrl-nb needs a Box "
            "(vector or image). Flatten Dict/Tuple observations with "
            "gymnasium.wrappers.FlattenObservation in an env_factory."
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
    """About 1.5 s of the env's own time, kept within [20, 60] steps."""
    fps = env.metadata.get("render_fps") or 30
    return int(np.clip(round(1.5 * float(fps)), 20, 60))


def _physics(env: gym.Env) -> Any | None:
    data = getattr(env.unwrapped, "data", None)
    return data if data is not None and hasattr(data, "qpos") else None


class SessionEnv(gym.Wrapper[Any, Any, Any, Any]):
    """Puts what segments need into ``info`` and, optionally, hides early termination.

    ``info`` of every step gets the true reward, a failure flag, and the simulator state
    *before* the step (MuJoCo ``qpos``/``qvel`` or classic control's ``state``), so that
    clips can be re-rendered later without keeping frames.
    """

    def __init__(self, env: gym.Env, *, absorb_steps: int | None) -> None:
        if absorb_steps is not None and absorb_steps < 1:
            raise ValueError(f"absorb_steps must be at least 1, got {absorb_steps}")
        super().__init__(env)
        self.absorb_steps = absorb_steps
        self._absorbing = 0
        self._failed = False
        self._last_obs: Any = None
        self._return = 0.0
        self._final_info: dict[str, Any] = {}
        self._has_state = hasattr(env.unwrapped, "state") and _physics(env) is None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._absorbing = 0
        self._failed = False
        self._return = 0.0
        self._final_info = {}
        self._last_obs = obs
        return obs, info

    def _pre_state(self) -> dict[str, np.ndarray]:
        data = _physics(self.env)
        if data is not None:
            return {INFO_PRE_QPOS: data.qpos.copy(), INFO_PRE_QVEL: data.qvel.copy()}
        if self._has_state:
            state = self.env.unwrapped.state  # type: ignore[attr-defined]
            if state is not None:
                return {INFO_PRE_STATE: np.array(state, dtype=np.float64)}
        return {}

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        pre = self._pre_state()
        if self._failed:
            # Held in the final state: the physics is not stepped, the true reward is 0.
            self._absorbing += 1
            ended = self.absorb_steps is not None and self._absorbing >= self.absorb_steps
            # The final step's info entries stay readable (a reward_fn finds its keys).
            info: dict[str, Any] = {
                **self._final_info, INFO_TRUE_REWARD: 0.0, INFO_FAILED: True,
                INFO_ABSORBING: 1.0, **pre,
            }
            if ended:
                info[INFO_EPISODE_RETURN] = self._return
                info[INFO_HOLD_END] = True
            # The end of a hold is a termination: the wrapper supplies the value of staying
            # absorbed forever, so the critic need not bootstrap it from a frozen observation.
            return self._last_obs, 0.0, ended, False, info
        obs, reward, terminated, truncated, info = self.env.step(action)
        r = float(reward)
        self._return += r
        info = dict(info)
        if terminated:
            self._final_info = dict(info)
        info[INFO_TRUE_REWARD] = r
        info[INFO_FAILED] = bool(terminated)
        info[INFO_ABSORBING] = 0.0
        info.update(pre)
        self._last_obs = obs
        if terminated and self.absorb_steps is not None:
            # Hide the end: the agent keeps acting in the frozen final state.
            self._failed = True
            terminated = False
        if terminated or truncated:
            info[INFO_EPISODE_RETURN] = self._return
        return obs, reward, terminated, truncated, info


def make_session_env(config: Config, segment_length: int) -> gym.Env:
    """The env the agent acts in: the task wrapped in :class:`SessionEnv`."""
    env = make_env(config)
    absorb: int | None = None
    if config.termination == "absorb":
        absorb = config.absorb_steps
        if absorb is None:
            absorb = max(5, segment_length // 4)
    return SessionEnv(env, absorb_steps=absorb)
