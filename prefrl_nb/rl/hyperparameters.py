"""Hyperparameters written as rl-baselines3-zoo writes them, and the zoo's tuned PPO.

``Config.algorithm_kwargs`` and the zoo's tables are JSON-ready dicts (``"lin_<x>"`` for a
linear schedule, ``"relu"``/``"tanh"`` for an activation); :func:`ppo_kwargs` turns one into
SB3 constructor arguments. The zoo's table and :func:`zoo_agent`, which gives a session the
zoo's tuned PPO for a task, live in ``prefrl_nb.zoo`` (data a ``Config`` reads when made) and
are named here too.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import Any

import torch

from prefrl_nb.zoo import ENV_SETTINGS, TUNED_PPO, tuned_ppo_hyperparameters, zoo_agent

__all__ = ["ENV_SETTINGS", "TUNED_PPO", "agent_kwargs", "linear_schedule", "ppo_kwargs",
           "tuned_ppo_hyperparameters", "zoo_agent"]

_ACTIVATIONS: dict[str, type[torch.nn.Module]] = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh}


def linear_schedule(start: float) -> Callable[[float], float]:
    """SB3 schedule going linearly from ``start`` (first update) to 0 (end of training)."""

    def schedule(progress_remaining: float) -> float:
        return progress_remaining * start

    return schedule


def ppo_kwargs(hyperparameters: dict[str, Any]) -> dict[str, Any]:
    """SB3 constructor arguments from a ``TUNED_PPO``-style dict (which stays JSON-ready).

    ``ENV_SETTINGS`` describe the env, not the agent, and are left out. Values already in
    SB3's form (a schedule function, an activation class) pass through.

    Raises:
        ValueError: a ``lin_<x>`` whose x is not a number, or an unknown activation name.
    """
    kwargs: dict[str, Any] = {}
    for name, value in hyperparameters.items():
        if name in ENV_SETTINGS:
            continue
        if isinstance(value, str) and value.startswith("lin_"):
            try:
                value = linear_schedule(float(value[4:]))
            except ValueError:
                raise ValueError(f"{name}={value!r}: a linear schedule is written 'lin_<start>' "
                                 "with a number, e.g. 'lin_0.0003'") from None
        elif name == "policy_kwargs" and isinstance(value.get("activation_fn"), str):
            value = dict(value)
            if value["activation_fn"] not in _ACTIVATIONS:
                raise ValueError(f"policy_kwargs activation_fn={value['activation_fn']!r}: use "
                                 f"one of {', '.join(map(repr, _ACTIVATIONS))} or a torch "
                                 "module class")
            value["activation_fn"] = _ACTIVATIONS[value["activation_fn"]]
        kwargs[name] = value
    return kwargs


def agent_kwargs(algorithm_kwargs: dict[str, Any]) -> dict[str, Any]:
    """``Config.algorithm_kwargs`` as SB3 arguments. They may be written as
    rl-baselines3-zoo writes its hyperparameters, so that they stay JSON-ready:
    ``"lin_<x>"`` for a step size or clip range going linearly from x to 0, and
    ``policy_kwargs.activation_fn`` as ``"relu"`` or ``"tanh"``.

    Raises:
        ValueError: a zoo setting of the env rather than the agent (``n_envs``,
            ``normalize``), which a session does not apply.
    """
    env_settings = sorted(set(ENV_SETTINGS) & set(algorithm_kwargs))
    if env_settings:
        raise ValueError(
            f"algorithm_kwargs {env_settings}: these set up the env, not the agent; a session's "
            "agent steps one env, its observations are standardized with "
            "Config.normalize_observations=True and r̂'s scale is "
            "Config.scale_agent_reward's: leave them out"
        )
    # A copy: SB3's off-policy agents write into their policy_kwargs (use_sde), which
    # would change the Config's own dict for every agent built from it after.
    return ppo_kwargs(copy.deepcopy(algorithm_kwargs))
