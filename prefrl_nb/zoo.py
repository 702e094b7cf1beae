"""rl-baselines3-zoo's published tuned PPO hyperparameters, as data: read when a
``Config`` is made (``prefrl_nb.task_defaults``), so this module needs neither torch nor SB3.
``prefrl_nb.rl.hyperparameters`` turns them into SB3 arguments."""

from __future__ import annotations

import copy
from typing import Any

# --------------------------------------------------------------------- tuned PPO baseline
# PPO hyperparameters tuned per task, as published in rl-baselines3-zoo's
# hyperparams/ppo.yml (entries CartPole-v1, InvertedPendulum-v4 (-v2/-v3),
# InvertedDoublePendulum-v4 (-v2/-v3), Hopper-v4 (= -v3), HalfCheetah-v4 (= -v3),
# Walker2d-v4, Swimmer-v4, Reacher-v2; the values are the same in every version of those
# entries; read at commit 208b6fd). Keyed by the task's family, so they apply to -v5 too.
# "lin_<x>" is the zoo's linear schedule from x down to 0 over training; "normalize" is
# VecNormalize on observations and rewards with the agent's gamma, as the zoo builds it.
_ZOO_MUJOCO_POLICY = {
    "log_std_init": -2, "ortho_init": False, "activation_fn": "relu",
    "net_arch": {"pi": [256, 256], "vf": [256, 256]},
}
TUNED_PPO: dict[str, dict[str, Any]] = {
    "CartPole": {
        "n_envs": 8, "normalize": False, "n_steps": 32, "batch_size": 256,
        "gae_lambda": 0.8, "gamma": 0.98, "n_epochs": 20, "ent_coef": 0.0,
        "learning_rate": "lin_0.001", "clip_range": "lin_0.2",
    },
    "InvertedPendulum": {
        "n_envs": 1, "normalize": True, "batch_size": 64, "n_steps": 32, "gamma": 0.999,
        "learning_rate": 0.000222425, "ent_coef": 1.37976e-07, "clip_range": 0.4,
        "n_epochs": 5, "gae_lambda": 0.9, "max_grad_norm": 0.3, "vf_coef": 0.19816,
    },
    "InvertedDoublePendulum": {
        "n_envs": 1, "normalize": True, "batch_size": 512, "n_steps": 128, "gamma": 0.98,
        "learning_rate": 0.000155454, "ent_coef": 1.05057e-06, "clip_range": 0.4,
        "n_epochs": 10, "gae_lambda": 0.8, "max_grad_norm": 0.5, "vf_coef": 0.695929,
    },
    "Hopper": {
        "n_envs": 1, "normalize": True, "batch_size": 32, "n_steps": 512, "gamma": 0.999,
        "learning_rate": 9.80828e-05, "ent_coef": 0.00229519, "clip_range": 0.2,
        "n_epochs": 5, "gae_lambda": 0.99, "max_grad_norm": 0.7, "vf_coef": 0.835671,
        "policy_kwargs": _ZOO_MUJOCO_POLICY,
    },
    "HalfCheetah": {
        "n_envs": 1, "normalize": True, "batch_size": 64, "n_steps": 512, "gamma": 0.98,
        "learning_rate": 2.0633e-05, "ent_coef": 0.000401762, "clip_range": 0.1,
        "n_epochs": 20, "gae_lambda": 0.92, "max_grad_norm": 0.8, "vf_coef": 0.58096,
        "policy_kwargs": _ZOO_MUJOCO_POLICY,
    },
    "Walker2d": {
        "n_envs": 1, "normalize": True, "batch_size": 32, "n_steps": 512, "gamma": 0.99,
        "learning_rate": 5.05041e-05, "ent_coef": 0.000585045, "clip_range": 0.1,
        "n_epochs": 20, "gae_lambda": 0.95, "max_grad_norm": 1, "vf_coef": 0.871923,
    },
    "Swimmer": {
        "n_envs": 4, "normalize": True, "gamma": 0.9999, "n_steps": 1024, "batch_size": 256,
        "learning_rate": 6e-4, "gae_lambda": 0.98,
    },
    "Reacher": {
        "n_envs": 1, "normalize": True, "batch_size": 32, "n_steps": 512, "gamma": 0.9,
        "learning_rate": 0.000104019, "ent_coef": 7.52585e-08, "clip_range": 0.3,
        "n_epochs": 5, "gae_lambda": 1.0, "max_grad_norm": 0.9, "vf_coef": 0.950368,
    },
}

ENV_SETTINGS = ("n_envs", "normalize")
"""Keys of a ``TUNED_PPO``-style dict that set up the env, not the agent."""


def tuned_ppo_hyperparameters(env_id: str) -> dict[str, Any]:
    """The published tuned PPO hyperparameters of ``env_id``'s task (see ``TUNED_PPO``).

    Raises:
        ValueError: none are published for that task.
    """
    family = env_id.split("/")[-1].split("-v")[0]
    if family not in TUNED_PPO:
        raise ValueError(
            f"no tuned PPO hyperparameters for {env_id!r}: known tasks are "
            f"{', '.join(sorted(TUNED_PPO))} (add an entry to TUNED_PPO)"
        )
    return copy.deepcopy(TUNED_PPO[family])


def zoo_agent(env_id: str) -> dict[str, Any]:
    """``Config`` fields that give a session's agent rl-baselines3-zoo's tuned PPO for the
    task: its hyperparameters as ``algorithm_kwargs``, and ``normalize_observations`` where
    the zoo trains behind ``VecNormalize`` (its ``n_envs`` is left out: a session steps one
    env; r̂'s scale stays ``Config.scale_agent_reward``'s). Use as
    ``Config(env_id="Walker2d-v5", **zoo_agent("Walker2d-v5"))``; on HalfCheetah it is
    the default (``prefrl_nb.task_defaults``).

    On HalfCheetah-v5 (300k steps, 700 labels, seeds 10 and 11) a session's agent reached
    4,260 and 4,414 this way, against 885 and 1,496 with SB3's defaults and 733 and 1,073 with
    the zoo's hyperparameters on raw observations (docs/archive/benchmarks-2026-12.md,
    "HalfCheetah with the zoo's agent reading normalized observations"; every seed now in
    table ``halfcheetah`` of docs/results/README.md, variants ``agent-zoo-norm``,
    ``prefrl``, ``agent-zoo``). On Hopper the zoo's entry is weak on the true reward too
    (~1,000 at 1M steps: ``ppo-tuned-1M`` in docs/benchmarks.md, summary, Baselines on the
    true reward).

    Raises:
        ValueError: the zoo publishes no PPO settings for that task.
    """
    zoo = tuned_ppo_hyperparameters(env_id)
    return {"algorithm_kwargs": {k: v for k, v in zoo.items() if k not in ENV_SETTINGS},
            "normalize_observations": bool(zoo.get("normalize", False))}
