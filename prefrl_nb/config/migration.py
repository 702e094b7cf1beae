"""Configs saved by older versions (:meth:`Config.to_dict`), read in today's structure."""

from __future__ import annotations

from typing import Any

from prefrl_nb.config.experimental import EXPERIMENTAL_FIELDS


def migrated(data: dict[str, Any]) -> dict[str, Any]:
    """A saved config (:meth:`Config.to_dict`) in today's structure:

    - ``Experimental``'s fields, flat keys before the group existed, go into
      ``experimental`` (before 2026-12-23);
    - ``reward_dropout``, never used, is dropped (it was always 0);
    - ``normalize_on_labels=True`` (before 2026-12-15) is ``normalize_on="recent+labels"``;
    - without ``reward_cnn`` (before 2026-12-24) an Atari game's r̂ had the paper's CNN
      (the field means nothing to vector observations, so their configs stay as saved).
    """
    data = dict(data)
    if "reward_cnn" not in data and str(data.get("env_id", "")).startswith("ALE/"):
        data["reward_cnn"] = "paper"
    experimental = dict(data.pop("experimental", None) or {})
    if "normalize_on_labels" in data:
        if data.pop("normalize_on_labels"):
            experimental["normalize_on"] = "recent+labels"
    dropout = data.pop("reward_dropout", 0.0)
    if dropout:
        raise ValueError(f"reward_dropout={dropout!r}: dropout in the reward model is no longer "
                         "a Config option; open this session with a version that had it")
    for name in EXPERIMENTAL_FIELDS & set(data):
        experimental[name] = data.pop(name)
    data["experimental"] = experimental
    return data


def flat(data: dict[str, Any]) -> dict[str, Any]:
    """A saved config, of any age, with the ``Experimental`` fields as top-level keys: the
    form in which configs are compared field by field (``bench/grid.py``)."""
    data = migrated(data)
    return {**{k: v for k, v in data.items() if k != "experimental"}, **data["experimental"]}
