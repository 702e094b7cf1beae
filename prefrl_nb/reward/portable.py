"""A session's learned reward on its own: loaded from its checkpoint, for any agent.

:func:`load_reward` reads the latest reward model a session saved (from its database, a
``reward_latest.pt`` file beside it, or an open ``Workbench``) into a :class:`RewardModel`,
without a workbench and without writing to the database. The model gives the r̂ the
session's agent trains on, to the last digit, and the value the agent gives a failure;
:mod:`prefrl_nb.rl.reward_wrappers` puts it into a Gymnasium env or an SB3 VecEnv. See
``docs/learned_reward.md``.

Example:
    >>> reward = load_reward("runs/cartpole.sqlite")  # doctest: +SKIP
    >>> rewards = reward.predict(obs, act, next_obs)  # doctest: +SKIP
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor, nn

from prefrl_nb.config import Config
from prefrl_nb.data.postgres import is_url
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.envs.make import make_env
from prefrl_nb.reward.ensemble import RewardEnsemble
from prefrl_nb.reward.features import (
    agent_absorbing_reward,
    reward_observation_space,
    uses_failure_flag,
    with_flag,
)
from prefrl_nb.reward.settings import ensemble_kwargs

if TYPE_CHECKING:
    from prefrl_nb.workbench import Workbench

REWARD_FILE = "reward_latest.pt"
"""The name of a session's saved reward model in its ``<name>.ckpt/`` folder."""


class NoRewardModelError(RuntimeError):
    """The session has not saved a reward model yet; the message says what to do."""


class RewardModel(nn.Module):
    """A session's r̂, frozen: the mean of its ensemble's normalized members.

    What it reads: the observation o_t and the action a_t of each step, nothing else.
    ``next_obs`` and ``done`` are accepted for the ``RewardNet(state, action, next_state,
    done)`` convention of imitation, and their shapes are checked, but r̂ does not read
    them. Where the session's reward model reads the absorbing-state flag
    (:mod:`prefrl_nb.reward.features`: ``termination="absorb"`` on vector observations),
    the model appends it itself: 0 for every step given to :meth:`predict`, since an agent
    only acts in live states (the failing step included), and 1 in
    :meth:`absorbing_reward`. Observations are the env's own, without the flag.

    The rewards are normalized (zero mean and unit std per member on the session's recent
    steps) as the session's agent gets them, before its own return scaling
    (``Config.scale_agent_reward``, which a user's agent may redo with SB3's
    ``VecNormalize(norm_reward=True)``).

    It is a ``torch.nn.Module`` so that torch code can hold it and call it on tensors
    (:meth:`forward`); it has no trainable parameters of its own, and computes on the
    device it was loaded for (``load_reward(..., device=...)``).

    Args:
        ensemble: The reward ensemble, its state loaded; its model of now is kept, whatever
            it publishes later.
        observation_space: The env's observations (without the flag).
        config: The session's settings: whether a failure leads to an absorbing state
            (``termination``) and how the agent takes its value (``agent_absorbing_floor``,
            the experimental ceiling and value).
    """

    def __init__(self, ensemble: RewardEnsemble, observation_space: gym.Space,
                 config: Config) -> None:
        super().__init__()
        self.ensemble = ensemble
        self.observation_space = observation_space
        self.action_space = ensemble.action_space
        self.config = config
        """The session's settings (``make_env(model.config)`` makes its task's env)."""
        self.failure_flag = ensemble.absorbing_flag
        """Whether r̂ reads the absorbing-state flag (appended here, never by the caller)."""
        self.absorbing = config.termination == "absorb"
        """Whether a failure leads to an absorbing state (:meth:`absorbing_reward`)."""
        self.absorbing_floor = config.agent_absorbing_floor
        self.absorbing_ceiling = config.experimental.agent_absorbing_ceiling
        self.absorbing_value = config.experimental.agent_absorbing_value
        self.obs_shape: tuple[int, ...] = tuple(observation_space.shape or ())
        """Shape of one observation."""
        self.act_shape: tuple[int, ...] = tuple(self.action_space.shape or ())
        """Shape of one action (``()`` for discrete actions)."""
        self._predict = ensemble.predictor()  # this model, whatever is published later

    @classmethod
    def from_state(
        cls, state: dict[str, Any], config: Config, observation_space: gym.Space,
        action_space: gym.Space, *, device: str | torch.device = "cpu",
    ) -> RewardModel:
        """The model of a saved ensemble state (:meth:`RewardEnsemble.state_dict`) of a
        session with ``config`` on an env with these spaces.

        Raises:
            ValueError: the state does not fit the ensemble the config describes.
        """
        flag = uses_failure_flag(config.termination, observation_space)
        kwargs = ensemble_kwargs(config, reward_observation_space(observation_space, flag),
                                 action_space, flag)
        ensemble = RewardEnsemble(**{**kwargs, "device": device})
        ensemble.load_state_dict(state)
        return cls(ensemble, observation_space, config)

    def _check(self, obs: Any, act: Any, next_obs: Any = None,
               done: Any = None) -> tuple[np.ndarray, np.ndarray]:
        o, a = np.asarray(obs), np.asarray(act)
        if o.ndim != len(self.obs_shape) + 1 or o.shape[1:] != self.obs_shape:
            raise ValueError(
                f"obs must have shape (N, {', '.join(map(str, self.obs_shape))}) "
                f"(N steps of the env's observations, without any absorbing flag); "
                f"got {o.shape}")
        n = len(o)
        if a.shape != (n, *self.act_shape):
            raise ValueError(f"act must have shape {(n, *self.act_shape)} for {n} observations "
                             f"of {self.action_space}; got {a.shape}")
        if next_obs is not None and np.shape(next_obs) != o.shape:
            raise ValueError(f"next_obs must have the shape of obs, {o.shape}; "
                             f"got {np.shape(next_obs)}")
        if done is not None and np.shape(done) != (n,):
            raise ValueError(f"done must have shape ({n},); got {np.shape(done)}")
        return o, a

    def predict(self, obs: Any, act: Any, next_obs: Any = None, done: Any = None) -> np.ndarray:
        """r̂(o_t, a_t) of each step.

        Args:
            obs: Observations o_t, shape ``(N, *obs_shape)``.
            act: Actions a_t, shape ``(N, *act_shape)``.
            next_obs: o_{t+1}, shape of ``obs``, or None; not read.
            done: Whether each step ended its episode, shape ``(N,)``, or None; not read
                (a failing step is a live step: see :meth:`absorbing_reward` for what follows).

        Returns:
            Rewards, shape ``(N,)``, float32.

        Raises:
            ValueError: an input of the wrong shape.
        """
        o, a = self._check(obs, act, next_obs, done)
        if self.failure_flag:
            o = with_flag(o, np.zeros(len(o), dtype=bool))
        return self._predict(o, a)

    def forward(self, obs: Tensor, act: Tensor, next_obs: Tensor | None = None,
                done: Tensor | None = None) -> Tensor:
        """:meth:`predict` on tensors: rewards ``(N,)`` float32 on the CPU, no gradients."""
        return torch.from_numpy(self.predict(
            obs.detach().cpu().numpy(), act.detach().cpu().numpy(),
            None if next_obs is None else next_obs.detach().cpu().numpy(),
            None if done is None else done.detach().cpu().numpy()))

    def absorbing_reward(self, final_obs: Any) -> np.ndarray:
        """r̂_abs: the reward of each step of the absorbing state that follows a failure in
        ``final_obs``, as the session's agent takes it (``Config.agent_absorbing_floor``
        and the experimental ceiling or value applied).

        With the flag, r̂_abs is one learned value whatever the final observation; without
        it (image observations) it is r̂ of the frozen final observation with a zero action.

        Args:
            final_obs: The observations the env terminated in, shape ``(K, *obs_shape)``.

        Returns:
            r̂_abs, shape ``(K,)``, float32.

        Raises:
            ValueError: the session used the env's own termination (a failure is worth 0
                there, and nothing follows it), or ``final_obs`` of the wrong shape.
        """
        if not self.absorbing:
            raise ValueError("this session ends episodes as the env does (termination='env'): "
                             "a failure is worth 0 and has no absorbing state")
        zero = np.zeros((len(np.asarray(final_obs)), *self.act_shape),
                        dtype=self.action_space.dtype)
        o, a = self._check(final_obs, zero)
        if self.failure_flag:
            o = with_flag(o, np.ones(len(o), dtype=bool))
        return agent_absorbing_reward(self._predict(o, a), floor=self.absorbing_floor,
                                      ceiling=self.absorbing_ceiling, value=self.absorbing_value)

    def agent_reward(
        self, obs: Any, act: Any, next_obs: Any, terminated: Any, gamma: float | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The session's agent's reward for a batch of steps, in one forward pass.

        r̂(o_t, a_t), and on a step that failed (``terminated``, with an absorbing state)
        plus the absorbing state's value if it lasted forever, γ·r̂_abs/(1−γ), with r̂_abs of
        ``next_obs`` (the final observation): the episode then ends with no reward of its
        own, as in the session (:mod:`prefrl_nb.envs.session_env`).

        Args:
            obs: o_t, shape ``(N, *obs_shape)``.
            act: a_t, shape ``(N, *act_shape)``.
            next_obs: o_{t+1}, the final observation where a step terminated.
            terminated: Whether each step ended its episode in a failure (not a time
                limit), shape ``(N,)``.
            gamma: The agent's discount; None: r̂ alone (r̂_abs is still returned).

        Returns:
            Rewards ``(N,)`` float32, and r̂_abs ``(N,)`` float32: NaN on the steps that did
            not fail, and everywhere without an absorbing state.
        """
        if gamma is not None and not 0.0 <= gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1) or None, got {gamma!r}")
        o, a = self._check(obs, act, next_obs, terminated)
        failed = np.asarray(terminated, dtype=bool) & self.absorbing
        n, k = len(o), int(failed.sum())
        final = np.asarray(next_obs)[failed]
        zero = np.zeros((k, *self.act_shape), dtype=a.dtype)
        if self.failure_flag:
            o = with_flag(o, np.zeros(n, dtype=bool))
            final = with_flag(final, np.ones(k, dtype=bool))
        scored = self._predict(np.concatenate([o, final]), np.concatenate([a, zero]))
        rewards = scored[:n].copy()
        tail = np.full(n, np.nan, dtype=np.float32)
        tail[failed] = agent_absorbing_reward(
            scored[n:], floor=self.absorbing_floor, ceiling=self.absorbing_ceiling,
            value=self.absorbing_value)
        if gamma is not None:
            rewards[failed] += gamma * tail[failed] / (1.0 - gamma)
        return rewards, tail

    def extra_repr(self) -> str:
        return (f"obs_shape={self.obs_shape}, act_shape={self.act_shape}, "
                f"members={self.ensemble.n_members}, failure_flag={self.failure_flag}, "
                f"absorbing={self.absorbing}")


def load_reward(
    source: str | os.PathLike[str] | Workbench, *, config: Config | None = None,
    device: str | torch.device = "cpu", **overrides: Any,
) -> RewardModel:
    """A session's latest saved reward model, on its own: no workbench, no database writes.

    Args:
        source: The session's database (``runs/x.sqlite``: its latest reward checkpoint),
            a saved model (``runs/x.ckpt/reward_latest.pt``: its settings come from the
            database beside the folder, or from ``config``), or an open ``Workbench``
            (the model it publishes now, copied).
        config: The session's settings, for a ``.pt`` file whose database is elsewhere.
        device: Where r̂ computes.
        **overrides: ``Config`` fields to change, as for ``Workbench.open`` (the
            ``env_factory``, which is not saved, for a session on an env of one's own).

    Raises:
        FileNotFoundError: no such file, or a ``.pt`` file with no database beside it and
            no ``config``.
        NoRewardModelError: the session has not saved a reward model yet.
        ValueError: the file holds no session, or the model does not fit its settings.
    """
    if not isinstance(source, (str, os.PathLike)):
        return _from_workbench(source, device)
    if is_url(source):  # a session on a server: its checkpoints are the runner's files
        config, ref = _saved(str(source), overrides)
        if ref is None:
            raise NoRewardModelError(_no_model(str(source)) + "; a model is saved after "
                                     "every fit")
        ckpt = Path(ref["path"])
        if not ckpt.is_file():
            raise FileNotFoundError(
                f"{ckpt}: the session's reward model is a file on its runner's machine; load "
                "it there, or copy it here and pass its path with config=Config.from_dict("
                "PreferenceDB(url).get_config())")
        return _from_state(torch.load(ckpt, weights_only=True), config, device)
    path = Path(source)
    if not path.is_file():
        raise FileNotFoundError(f"no session or reward model at {path}: check the path")
    if path.suffix == ".pt":
        if config is None:
            config, _ = _saved(_database_beside(path), overrides)
        elif overrides:
            config = Config.from_dict(config.to_dict(), **overrides)
        ckpt = path
    else:
        config, ref = _saved(path, overrides)
        if ref is None:
            raise NoRewardModelError(_no_model(path) + "; a model is saved after every fit")
        # Relative to the database's folder, as Checkpoints writes it.
        ckpt = Path(ref["path"])
        ckpt = ckpt if ckpt.is_absolute() else path.parent / ckpt
    return _from_state(torch.load(ckpt, weights_only=True), config, device)


def _from_state(state: dict[str, Any], config: Config, device: str | torch.device) -> RewardModel:
    env = make_env(config)
    try:
        return RewardModel.from_state(state, config, env.observation_space, env.action_space,
                                      device=device)
    finally:
        env.close()


def _database_beside(pt: Path) -> Path:
    """The database of ``<name>.ckpt/reward_latest.pt``: ``<name>.<suffix>`` beside the folder."""
    folder = pt.parent
    found = sorted(
        p for p in folder.parent.glob(f"{folder.stem}.*")
        if p.is_file() and p.with_suffix(".ckpt") == folder
        and not p.name.endswith(("-wal", "-shm", "-journal")))
    if len(found) != 1:
        where = "no database" if not found else f"{len(found)} databases ({found})"
        raise FileNotFoundError(
            f"{pt}: found {where} of the session beside {folder}; pass the session's "
            "database instead (load_reward('runs/x.sqlite')), or its settings "
            "(load_reward(path, config=Config(...)))")
    return found[0]


def _saved(
    db_path: str | Path, overrides: dict[str, Any],
) -> tuple[Config, dict[str, Any] | None]:
    """A session's settings and its latest reward checkpoint (None: none yet), read only."""
    with PreferenceDB(db_path, create=False) as db:
        saved = db.get_config()
        ref = db.latest_checkpoint("reward")
    if saved is None:
        raise ValueError(f"{db_path} is a preference database without a session config")
    return Config.from_dict(saved, **overrides), ref


def _no_model(db_path: str | Path) -> str:
    return (f"the session {db_path} has no reward model yet: label some pairs and let it "
            "fit (wb.start(); wb.wait(labels=...))")


def _from_workbench(wb: Workbench, device: str | torch.device) -> RewardModel:
    published = wb.reward_model
    if published is None:
        raise NoRewardModelError(_no_model(wb.db_path))
    return RewardModel.from_state(published.state_dict(), wb.config, wb.observation_space,
                                  wb.action_space, device=device)
