"""The keys the session's env adds to each step's ``info``, and reading an ``info``'s numbers.

:class:`prefrl_nb.envs.session_env.SessionEnv` writes the ``INFO_*`` keys;
:func:`numeric_info` gives the numeric entries a teacher's ``reward_fn`` may read, and
:class:`StepInfo` is the dict a step's ``info`` comes in.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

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
:func:`prefrl_nb.envs.make.ale_state`)."""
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


class StepInfo(dict[str, Any]):
    """One step's ``info``: a new dict with new arrays every step, so a copy may share them.

    SB3's ``DummyVecEnv`` deep-copies every step's infos (for envs that reuse theirs);
    with the simulator state in them that copy cost about half as much as Hopper's own
    step. A shallow copy is as safe here and costs next to nothing.
    """

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any]) -> StepInfo:
        return StepInfo(self)
