"""The env the agent acts in: what segments need, recorded in ``info``, and how failures are
treated.

Early termination leaks the reward (an episode that ends early is implicitly worth 0 from
then on, so with a learned reward of either sign the agent learns "live on" or "die
early" without any label saying so) and starves segment sampling (a random Hopper falls
within fifty steps). With ``termination="absorb"`` a failure leads to an *absorbing
state* instead, whose worth the labels decide:

- the agent's episode ends at the failure, and its last reward is followed by the
  absorbing state's value if it lasted forever, γ·r̂_abs/(1−γ) (see
  :class:`prefrl_nb.rl.learned_reward.LearnedRewardVecEnv`). That return equals the one of
  a fixed-horizon stream held in the final state, so termination carries no reward of its
  own, and no agent step is spent in a frozen state (holding the env for real cost the
  agent two thirds of its Hopper return at 300k steps, even on the true reward);
- for segments, :class:`prefrl_nb.rl.rollouts.RolloutBuffer` appends ``absorb_steps``
  steps of the frozen final state (true reward 0, flagged), so clips show the fall and
  what follows, and the reward model learns r̂_abs from labels.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np

from prefrl_nb.config import Config
from prefrl_nb.envs.info import (
    FINAL,
    INFO_ABSORBING,
    INFO_EPISODE_RETURN,
    INFO_FAILED,
    INFO_PRE_QPOS,
    INFO_PRE_QVEL,
    INFO_PRE_STATE,
    INFO_TRUE_REWARD,
    StepInfo,
)
from prefrl_nb.envs.make import _ale, _physics, ale_state, make_env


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
        # Classic control's restorable state, where the env has one: read at each step,
        # since some envs make the attribute only at their first reset (Pendulum,
        # MountainCar), after this wrapper is made.
        self._classic = _physics(env) is None and self._ale is None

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
        if self._classic:
            state = getattr(self.env.unwrapped, "state", None)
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
    once, see :class:`prefrl_nb.rl.rollouts.RolloutBuffer`) and the emulator state on Atari."""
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
