"""The saved form of a reward ensemble: what :meth:`RewardEnsemble.state_dict
<prefrl_nb.reward.ensemble.RewardEnsemble.state_dict>` writes and loading checks.

A state is a dict of plain tensors and Python values, loadable with
``torch.load(path, weights_only=True)``: the format version, the ensemble's shape
(``config``), the published net's parameters and buffers, λ per member, the normalization
statistics, the normalization window (oldest step first) with the net's raw rewards on it,
and the model's version. States saved by earlier versions of the package still load.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from prefrl_nb.reward.encoding import InputLayout
from prefrl_nb.reward.normalization import NormalizationWindow, Snapshot

FORMAT = 1
"""Version of the state's layout."""


def model_config(
    layout: InputLayout, *, n_members: int, hidden_sizes: Sequence[int], norm_window: int,
    absorbing_flag: bool, input_norm: bool, cnn: str = "paper",
) -> dict[str, Any]:
    """The ensemble's shape, as saved: a state loads only into an ensemble of the same.
    (``cnn`` is saved only where it is not the paper's, which states saved before the
    choice existed all used.)"""
    extra = {} if cnn == "paper" or layout.image is None else {"cnn": cnn}
    return {**extra,
        "n_members": n_members,
        "hidden_sizes": list(hidden_sizes),
        "obs_shape": list(layout.obs_shape),
        "obs_dim": layout.obs_dim,
        "image": None if layout.image is None else list(layout.image),
        "act_shape": list(layout.act_shape),
        "act_dim": layout.act_dim,
        "norm_window": norm_window,
        "absorbing_flag": absorbing_flag,
        "input_norm": input_norm,
    }


def ensemble_state(
    config: dict[str, Any], snapshot: Snapshot, l2: np.ndarray, window: NormalizationWindow,
) -> dict[str, Any]:
    """The state of an ensemble of shape ``config`` that publishes ``snapshot``."""
    window_obs, window_act, window_raw = window.oldest_first()
    return {
        "format": FORMAT,
        "config": config,
        "params": {k: v.detach().cpu().clone() for k, v in snapshot.net.state_dict().items()},
        "l2": torch.as_tensor(l2, dtype=torch.float64),
        "norm_mean": snapshot.mean.clone(),
        "norm_std": snapshot.std.clone(),
        "window_obs": window_obs,
        "window_act": window_act,
        # r̂ of the window by this net: loading need not compute it again.
        "window_raw": window_raw,
        "version": snapshot.version,
    }


def check_fits(state: Mapping[str, Any], config: dict[str, Any]) -> None:
    """Raise ValueError unless ``state`` is of a known format and of shape ``config``."""
    if state.get("format") != FORMAT:
        raise ValueError(f"unknown reward-model state format {state.get('format')!r}")
    saved = dict(state["config"])
    saved.setdefault("absorbing_flag", False)  # saved before the option existed
    saved.setdefault("input_norm", False)
    if saved != config:
        diff = {k: (saved.get(k), config.get(k)) for k in sorted({*config, *saved})
                if saved.get(k) != config.get(k)}
        raise ValueError(
            "the saved reward model does not fit this ensemble (saved, here): "
            f"{diff}; build the ensemble with the same spaces and sizes"
        )


def net_params(state: Mapping[str, Any], input_norm: bool, act_dim: int) -> dict[str, Any]:
    """The saved net's parameters and buffers, completed for states saved before some
    buffers existed."""
    params = dict(state["params"])
    if input_norm and "act_shift" not in params:
        # Saved before actions were standardized too: they were read as they are.
        params["act_shift"] = torch.zeros(act_dim)
        params["act_scale"] = torch.ones(act_dim)
    return params
