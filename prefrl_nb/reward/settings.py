"""The one mapping from a session's ``Config`` to its reward ensemble's arguments."""

from __future__ import annotations

from typing import Any

import gymnasium as gym

from prefrl_nb.config import Config


def ensemble_kwargs(config: Config, observation_space: gym.Space, action_space: gym.Space,
                    absorbing_flag: bool) -> dict[str, Any]:
    """Keyword arguments of :class:`prefrl_nb.reward.ensemble.RewardEnsemble` for a session.

    Args:
        config: The session's settings (``n_members``, ``reward_*`` and the experimental
            reward-model options).
        observation_space: What r̂ reads: the env's observations, with the absorbing flag
            appended where there is one (``reward.features.reward_observation_space``).
        action_space: The env's actions.
        absorbing_flag: Whether the last observation entry flags the absorbing state.
    """
    exp = config.experimental
    return {
        "observation_space": observation_space, "action_space": action_space,
        "n_members": config.n_members, "hidden_sizes": config.reward_hidden_sizes,
        "lr": config.reward_lr, "l2_init": config.reward_l2, "l2_max": exp.reward_l2_max,
        "l2_adaptive": exp.reward_l2_adapt, "seed": config.seed,
        "absorbing_flag": absorbing_flag, "input_norm": exp.reward_input_norm,
        "device": config.torch_device, "temporal_crop": exp.reward_temporal_crop,
        "val_fraction": exp.reward_val_fraction, "cnn": config.reward_cnn,
        "labeller_reliability": exp.labeller_reliability,
    }
