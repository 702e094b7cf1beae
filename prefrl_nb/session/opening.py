"""Opening a session: its env probed and checked, its database made or resumed.

What :class:`~prefrl_nb.workbench.Workbench` reads once, before any worker runs: the
task's spaces and segment length from one instance of the env (settings that cannot work
are refused here, not later in a thread), and the database, which holds one session.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym

from prefrl_nb.config import Config
from prefrl_nb.data.postgres import is_url
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.envs.make import default_segment_length, episode_limit, is_image_space, make_env
from prefrl_nb.envs.session_env import step_nbytes
from prefrl_nb.reward.features import uses_failure_flag
from prefrl_nb.rl.agent import check_agent_settings

IMAGE_CACHE_BYTES = 32 * 2**20
"""The session's cache of decoded segments on images (``PreferenceDB(cache_bytes=...)``)."""


@dataclass(frozen=True)
class Probe:
    """What one instance of the session's env tells of the task."""

    segment_length: int
    """``Config.segment_length``, or the env's default."""
    observation_space: gym.Space[Any]
    action_space: gym.Space[Any]
    flag: bool
    """Whether the reward model sees a failure flag (``Config.termination``)."""
    can_render: bool
    """Whether the env has an ``rgb_array`` render mode."""
    step_nbytes: int
    """Bytes one step takes in the rollout buffer."""


def probe_task(config: Config) -> Probe:
    """Make the env once and read the task from it.

    Raises:
        ValueError: the segments are longer than an episode, or the agent's settings do
            not suit the spaces.
    """
    probe = make_env(config)
    try:
        limit = episode_limit(probe)
        segment_length = config.segment_length or default_segment_length(probe)
        if limit is not None and segment_length > limit:
            raise ValueError(
                f"segment_length {segment_length} is longer than {config.env_id}'s "
                f"episode limit of {limit} steps; choose segment_length <= {limit}"
            )
        # Not later, in a thread.
        check_agent_settings(config, probe.observation_space, probe.action_space)
        flag = uses_failure_flag(config.termination, probe.observation_space)
        can_render = "rgb_array" in probe.metadata.get("render_modes", [])
        probe.reset(seed=config.seed)
        return Probe(segment_length, probe.observation_space, probe.action_space, flag,
                     can_render, step_nbytes(probe))
    finally:
        probe.close()


def open_database(
    where: str | os.PathLike[str], config: Config, observation_space: gym.Space[Any], *,
    resume: bool, location: str, shared: bool,
) -> PreferenceDB:
    """The session's database; a new one gets ``config``, one that holds a session
    already is refused unless resumed (:func:`saved_config`)."""
    # A decoded Atari segment is ~1 MiB: the few the queries and clips in flight read.
    db = (PreferenceDB(where, cache_bytes=IMAGE_CACHE_BYTES)
          if is_image_space(observation_space) else PreferenceDB(where))
    saved = db.get_config()
    if saved is None:
        db.set_config(config.to_dict())
    elif not resume:
        db.close()
        raise ValueError(
            f"{location} already holds a session; continue it with "
            f"Workbench.open({location!r}) or choose a new "
            + ("session name" if shared else "db_path")
        )
    return db


def saved_config(db_path: str | os.PathLike[str]) -> tuple[dict[str, Any], str | Path]:
    """The config a saved session was made with, and where to open it.

    Raises:
        FileNotFoundError: no file at ``db_path``.
        ValueError: the database holds no session config.
    """
    if is_url(db_path):
        with PreferenceDB(db_path, create=False) as db:
            saved, where = db.get_config(), db.location
        if saved is None:
            raise ValueError(f"{where} is a preference database without a session config")
        return saved, str(db_path)
    path = Path(db_path)
    if not path.exists():
        raise FileNotFoundError(f"no session at {path}: check the path")
    with PreferenceDB(path) as db:
        saved = db.get_config()
    if saved is None:
        raise ValueError(f"{path} is a preference database without a session config")
    return saved, path
