"""Building the task's env, hiding early termination from the agent, and recording steps.

Early termination leaks the reward (the agent learns "an episode that goes on is good"
without any label saying so) and starves segment sampling (a random Hopper falls within
fifty steps). :class:`SessionEnv` with ``termination="absorb"`` turns every episode into
an unbroken stream for the agent: when the task fails, the env is held in its final
state with true reward 0 for ``absorb_steps`` steps and only then reset. Clips show the
failure and the frozen aftermath; dying never shortens the agent's time, so a learned
reward with any constant offset still gives no incentive to die.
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
        super().__init__(env)
        self.absorb_steps = absorb_steps
        self._absorbing = 0
        self._failed = False
        self._last_obs: Any = None
        self._return = 0.0
        self._has_state = hasattr(env.unwrapped, "state") and _physics(env) is None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self._absorbing = 0
        self._failed = False
        self._return = 0.0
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
            truncated = self.absorb_steps is not None and self._absorbing >= self.absorb_steps
            info: dict[str, Any] = {INFO_TRUE_REWARD: 0.0, INFO_FAILED: True, **pre}
            if truncated:
                info[INFO_EPISODE_RETURN] = self._return
            return self._last_obs, 0.0, False, truncated, info
        obs, reward, terminated, truncated, info = self.env.step(action)
        r = float(reward)
        self._return += r
        info = dict(info)
        info[INFO_TRUE_REWARD] = r
        info[INFO_FAILED] = bool(terminated)
        info.update(pre)
        self._last_obs = obs
        if terminated and self.absorb_steps is not None and self.absorb_steps > 0:
            # Hide the end: the agent keeps acting in the frozen final state.
            self._failed = True
            terminated = False
        elif terminated and self.absorb_steps == 0:
            terminated, truncated = False, True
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
