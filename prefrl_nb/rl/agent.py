"""The agent: stable-baselines3 on the learned reward, plugged in at SB3's own seams."""

from __future__ import annotations

import functools
import inspect
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import A2C, PPO, SAC, TD3
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.logger import KVWriter, Logger
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor
from stable_baselines3.common.vec_env import DummyVecEnv
from stable_baselines3.common.vec_env.util import dict_to_obs
from torch import nn

from prefrl_nb.config import OFF_POLICY, Config
from prefrl_nb.envs.make import is_image_space
from prefrl_nb.envs.session_env import hold_steps, make_session_env
from prefrl_nb.rl.hyperparameters import agent_kwargs
from prefrl_nb.rl.learned_reward import LearnedRewardBuffer, LearnedRewardVecEnv
from prefrl_nb.rl.replay import ScoredReplayBuffer
from prefrl_nb.rl.rollouts import RolloutBuffer


def algorithm_class(name: str) -> type[BaseAlgorithm]:
    """The SB3 class of ``ppo``, ``a2c``, ``trpo`` (the paper's choice on MuJoCo), or of
    the off-policy ``sac`` and ``td3``."""
    if name == "ppo":
        return PPO
    if name == "a2c":
        return A2C
    if name == "sac":
        return SAC
    if name == "td3":
        return TD3
    if name == "trpo":
        from sb3_contrib import TRPO

        return TRPO
    raise ValueError(f"unknown algorithm {name!r}: use 'ppo', 'a2c', 'trpo', 'sac' or 'td3'")


N_ENVS = 1
"""Envs the agent steps (one: SubprocVecEnv is slower on two cores)."""


BUFFER_BYTES = 256 * 2**20
"""Most memory the recent steps may take: bounds ``Config.buffer_steps`` for big steps (a
vector step of a few hundred bytes never reaches it)."""
IMAGE_BUFFER_BYTES = 64 * 2**20
"""The same for image observations: an Atari step is ~42 KB (28 KB of stacked frames and
14 KB of emulator state), so ~1,500 steps, 60 segments of 25 steps where a query's
candidates are 20; 256 MiB of them were a fifth of a Pong session's memory."""


def make_rollout_buffer(
    config: Config, segment_length: int, step_nbytes: int = 0, *, image: bool = False,
) -> RolloutBuffer:
    """The recent steps the agent's env records, for cutting candidate segments.

    Args:
        step_nbytes: Memory of one recorded step (:func:`prefrl_nb.envs.step_nbytes`);
            the buffer keeps at most :data:`BUFFER_BYTES` of them
            (:data:`IMAGE_BUFFER_BYTES` for ``image`` observations), and at least 4
            segments.
    """
    max_steps = config.buffer_steps
    if step_nbytes > 0:
        budget = IMAGE_BUFFER_BYTES if image else BUFFER_BYTES
        max_steps = min(max_steps, max(4 * segment_length, budget // step_nbytes))
    return RolloutBuffer(
        N_ENVS, max_steps=max_steps, env_id=config.env_id,
        has_true_reward=config.true_reward, hold_steps=hold_steps(config, segment_length),
    )


class _FreshInfos(list[dict[str, Any]]):
    """A VecEnv's list of the last step's infos, copied shallowly: the session env makes
    new info dicts, with new arrays, every step (:class:`prefrl_nb.envs.StepInfo`)."""

    def __deepcopy__(self, memo: dict[int, Any]) -> list[dict[str, Any]]:
        return list(self)


class SessionVecEnv(DummyVecEnv):
    """SB3's ``DummyVecEnv`` for the session env, without its deep copies.

    ``DummyVecEnv`` deep-copies its dict of observation buffers and its list of infos at
    every step (for envs that reuse theirs); on Hopper that cost ~10 µs a step, a tenth of
    the simulator's own step. A copy of each observation buffer gives the same arrays, and
    the session env's infos are new at every step.
    """

    def __init__(self, env_fns: list[Callable[[], gym.Env]]) -> None:
        super().__init__(env_fns)
        self.buf_infos = _FreshInfos(self.buf_infos)
        self._one_array = self.keys == [None]  # not a Dict or Tuple space

    def _obs_from_buf(self) -> Any:
        if self._one_array:  # what dict_to_obs would return
            return np.copy(self.buf_obs[None])  # type: ignore[index]
        return dict_to_obs(self.observation_space,
                           OrderedDict((k, np.copy(v)) for k, v in self.buf_obs.items()))


def build_vec_env(
    config: Config, buffer: RolloutBuffer, on_episode: Callable[[float], None] | None = None,
    *, failure_flag: bool = False,
) -> tuple[SessionVecEnv, LearnedRewardVecEnv]:
    """The agent's VecEnv: one session env, scored by r̂, every step recorded in ``buffer``."""
    venv = SessionVecEnv([lambda: make_session_env(config)] * N_ENVS)
    venv.seed(config.seed)
    wrapper = LearnedRewardVecEnv(
        venv, buffer, on_episode, failure_flag=failure_flag,
        absorbing=config.termination == "absorb",
        # Off-policy agents replay r̂ as normalized (Config.scale_agent_reward).
        scale_returns=config.scale_agent_reward if config.algorithm not in OFF_POLICY else False,
        absorbing_floor=config.agent_absorbing_floor,
        absorbing_value=config.experimental.agent_absorbing_value,
        absorbing_ceiling=config.experimental.agent_absorbing_ceiling,
    )
    return venv, wrapper


def build_agent(config: Config, env: Any, *, tensorboard: Path | None = None) -> BaseAlgorithm:
    """A fresh agent with the algorithm's usual hyperparameters (SB3's defaults).

    On a :class:`LearnedRewardVecEnv`, an on-policy agent's rollout buffer adds the
    rollout's r̂ in one batch; an off-policy agent's replay buffer
    (:class:`~prefrl_nb.rl.replay.ScoredReplayBuffer`) scores each sampled batch with the
    model of the current rollout.

    Args:
        tensorboard: A folder for SB3's own training scalars (TensorBoard event files);
            None: none are written.
    """
    cls = algorithm_class(config.algorithm)
    kwargs: dict[str, Any] = {"seed": config.seed, "verbose": 0, "device": config.torch_device}
    if isinstance(env, LearnedRewardVecEnv):
        if config.algorithm in OFF_POLICY:
            kwargs["replay_buffer_class"] = ScoredReplayBuffer
        else:
            kwargs["rollout_buffer_class"] = LearnedRewardBuffer
    kwargs.update(agent_kwargs(config.algorithm_kwargs))
    if config.normalize_observations:
        kwargs["policy_kwargs"] = _normalizing(env.observation_space,
                                               kwargs.get("policy_kwargs"))
    return _attach(cls(policy_name(env.observation_space), env, **kwargs), env, tensorboard)


def rollout_steps(config: Config) -> int | None:
    """Steps in one rollout of the config's on-policy agent (a session's agent steps one
    env), which SB3 trains whole; None for an agent that learns step by step (off-policy)."""
    if config.algorithm in OFF_POLICY:
        return None
    n_steps = agent_kwargs(config.algorithm_kwargs).get("n_steps")
    if n_steps is None:
        parameter = inspect.signature(algorithm_class(config.algorithm)).parameters.get("n_steps")
        n_steps = None if parameter is None else parameter.default
    return n_steps if isinstance(n_steps, int) else None


def short_budget_warning(config: Config) -> str | None:
    """What to tell a person whose budget is below one rollout of the on-policy agent:
    the agent takes a whole rollout whatever the budget. None where the budget holds one."""
    n_steps = rollout_steps(config)
    if n_steps is None or n_steps <= config.total_timesteps:
        return None
    return (f"Config(total_timesteps={config.total_timesteps:,}) is less than one rollout of "
            f"{config.algorithm.upper()} ({n_steps:,} steps), and a rollout is trained whole: "
            f"the agent will take {n_steps:,} steps. For a shorter run give it a shorter "
            f"rollout, e.g. algorithm_kwargs={{'n_steps': {max(2, config.total_timesteps)}}}"
            + (" (and a batch_size that divides it)" if config.algorithm == "ppo" else "")
            + ".")


class ObservationNormalizer(BaseFeaturesExtractor):
    """The policy's features: observations flattened, standardized by running statistics
    and clipped (``Config.normalize_observations``), what ``VecNormalize(norm_obs=True)``
    does outside the agent.

    The statistics are buffers of the policy, so they are saved, loaded and copied with
    it, and a policy evaluated anywhere reads raw observations. They change only through
    :meth:`update`, which the session calls between rollouts, never while PPO trains on a
    rollout: its probabilities were computed with the statistics they are trained with.
    """

    mean: torch.Tensor
    var: torch.Tensor
    count: torch.Tensor
    shift: torch.Tensor
    scale: torch.Tensor

    def __init__(self, observation_space: gym.Space, clip: float = 10.0,
                 epsilon: float = 1e-8) -> None:
        from stable_baselines3.common.preprocessing import get_flattened_obs_dim

        n = get_flattened_obs_dim(observation_space)
        super().__init__(observation_space, n)
        self.clip, self.epsilon = float(clip), float(epsilon)
        self.flatten = nn.Flatten()
        # Welford's running moments in float64 (as SB3's RunningMeanStd, count starting at
        # epsilon), and the float32 shift and scale the forward pass uses.
        self.register_buffer("mean", torch.zeros(n, dtype=torch.float64))
        self.register_buffer("var", torch.ones(n, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))
        self.register_buffer("shift", torch.zeros(n))
        self.register_buffer("scale", torch.ones(n))

    def forward(self, observations: torch.Tensor) -> torch.Tensor:
        x = (self.flatten(observations) - self.shift) * self.scale
        return torch.clamp(x, -self.clip, self.clip)

    @torch.no_grad()
    def update(self, observations: np.ndarray) -> None:
        """Add a batch of raw observations (any leading shape) to the statistics."""
        batch = torch.as_tensor(np.asarray(observations, dtype=np.float64)).reshape(
            -1, self.features_dim)
        if len(batch) == 0:
            return
        b_mean, b_var, b_count = batch.mean(0), batch.var(0, unbiased=False), len(batch)
        delta, total = b_mean - self.mean, self.count + b_count
        m2 = self.var * self.count + b_var * b_count + delta**2 * self.count * b_count / total
        self.mean += delta * b_count / total
        self.var.copy_(m2 / total)
        self.count.copy_(total)
        self.shift.copy_(self.mean)
        self.scale.copy_(1.0 / torch.sqrt(self.var + self.epsilon))


def observation_normalizers(model: BaseAlgorithm) -> list[ObservationNormalizer]:
    """The :class:`ObservationNormalizer` modules of ``model``'s policy (none without
    ``Config.normalize_observations``; one when actor and critic share features)."""
    # modules() yields a shared extractor once.
    return [m for m in model.policy.modules() if isinstance(m, ObservationNormalizer)]


def update_observation_stats(model: BaseAlgorithm, observations: np.ndarray) -> None:
    """Add ``observations`` to the statistics of ``model``'s normalizers (if any)."""
    for normalizer in observation_normalizers(model):
        normalizer.update(observations)


def _normalizing(space: gym.Space, policy_kwargs: dict[str, Any] | None) -> dict[str, Any]:
    """``policy_kwargs`` with :class:`ObservationNormalizer` as the features extractor.

    Raises:
        ValueError: image observations (their CNN scales pixels itself), or
            ``policy_kwargs`` that name a features extractor of their own.
    """
    if not isinstance(space, gym.spaces.Box) or is_image_space(space):
        raise ValueError(
            f"normalize_observations standardizes vector observations; this env's are "
            f"{space}: set normalize_observations=False"
        )
    out = dict(policy_kwargs or {})
    if out.get("features_extractor_class") not in (None, ObservationNormalizer):
        raise ValueError(
            "normalize_observations puts its own features extractor in the policy; "
            "algorithm_kwargs['policy_kwargs'] names another "
            f"({out['features_extractor_class']!r}): leave one of them out"
        )
    out["features_extractor_class"] = ObservationNormalizer
    return out


def check_agent_settings(config: Config, observation_space: gym.Space,
                         action_space: gym.Space | None = None) -> None:
    """Raise now, naming the setting, what :func:`build_agent` would raise later in the
    agent's thread: ``algorithm_kwargs`` the algorithm does not take or cannot read,
    ``normalize_observations`` on observations it cannot standardize, and an off-policy
    agent on actions that are not a Box.

    Raises:
        ValueError: which setting is wrong and what to do.
    """
    import inspect

    kwargs = agent_kwargs(config.algorithm_kwargs)
    cls = algorithm_class(config.algorithm)
    known = set(inspect.signature(cls.__init__).parameters) - {"self", "policy", "env"}
    unknown = sorted(set(kwargs) - known)
    if unknown:
        raise ValueError(
            f"algorithm_kwargs {unknown}: {cls.__name__} takes no such arguments; it takes "
            f"{', '.join(sorted(known))}"
        )
    if config.normalize_observations:
        _normalizing(observation_space, kwargs.get("policy_kwargs"))
    if (config.algorithm in OFF_POLICY and action_space is not None
            and not isinstance(action_space, gym.spaces.Box)):
        raise ValueError(
            f"algorithm {config.algorithm!r} acts in continuous (Box) action spaces; this "
            f"env's actions are {action_space}: use algorithm='ppo'")
    if kwargs.get("optimize_memory_usage") and config.algorithm in OFF_POLICY:
        raise ValueError("algorithm_kwargs optimize_memory_usage: a session's replay buffer "
                         "keeps each step's next observation (a failure's final one): "
                         "leave it out")


def policy_name(observation_space: gym.Space) -> str:
    """SB3's ``CnnPolicy`` for images its Nature CNN can read, else ``MlpPolicy``.

    The Nature CNN (8×8/4, 4×4/2, 3×3/1) needs frames of at least 36×36; smaller images
    are read by the MLP, which SB3 also scales to [0, 1].
    """
    if not is_image_space(observation_space):
        return "MlpPolicy"
    shape = observation_space.shape
    assert shape is not None
    if len(shape) == 2:
        return "MlpPolicy"  # SB3's CNN wants a channel axis
    h, w = (shape[1], shape[2]) if shape[0] < shape[2] else (shape[0], shape[1])
    return "CnnPolicy" if min(h, w) >= 36 else "MlpPolicy"


def load_agent(config: Config, path: Path, env: Any, *,
               tensorboard: Path | None = None, replay: Path | None = None) -> BaseAlgorithm:
    """An agent saved by a session, attached to ``env`` (``tensorboard``: as
    :func:`build_agent`'s).

    Args:
        replay: An off-policy agent's replay buffer saved beside it
            (``save_replay_buffer``), to train on; None: an empty one.
    """
    cls = algorithm_class(config.algorithm)
    model = cls.load(path, env=env, device=config.torch_device)
    if replay is not None:
        model.load_replay_buffer(replay)  # type: ignore[attr-defined]
    return _attach(model, env, tensorboard)


_training_log: list[KVWriter] = []


def set_training_log(writer: KVWriter | None) -> None:
    """Send the SB3 logs of every agent made from now on in this process to ``writer``
    (None: to nowhere, the default). For diagnostics: ``bench/bench_agent_stats.py``
    reads PPO's own training statistics (value loss, explained variance, clip fraction)
    and the rewards of each rollout (``reward/*``, recorded by the session's callback)."""
    _training_log[:] = [] if writer is None else [writer]


def silent_logger(model: BaseAlgorithm, tensorboard: Path | None = None) -> BaseAlgorithm:
    """Give ``model`` a logger with no outputs but TensorBoard's in ``tensorboard`` (if
    given) and :func:`set_training_log`'s, and return it.

    SB3's default logger makes a new, empty folder ``/tmp/SB3-<date>`` at every
    ``learn()`` (hundreds over a day of benchmarks); nothing here reads it: values are
    returned by our own functions, not fished out of a logger.
    """
    outputs = list(_training_log)
    if tensorboard is not None:
        from stable_baselines3.common.logger import TensorBoardOutputFormat

        outputs.append(TensorBoardOutputFormat(str(tensorboard)))
    model.set_logger(Logger(folder=None, output_formats=outputs))
    return model


def _attach(model: BaseAlgorithm, env: Any, tensorboard: Path | None = None) -> BaseAlgorithm:
    # Loaded only to act (evaluation), an agent needs no scorer; training it without one
    # raises a clear error in LearnedRewardBuffer.
    buffer = getattr(model, "rollout_buffer", None)
    if isinstance(buffer, LearnedRewardBuffer) and isinstance(env, LearnedRewardVecEnv):
        buffer.scorer = env.score_rollout
    replay = getattr(model, "replay_buffer", None)
    if isinstance(replay, ScoredReplayBuffer) and isinstance(env, LearnedRewardVecEnv):
        gamma = float(model.gamma)  # type: ignore[attr-defined]
        replay.scorer = functools.partial(_score_transitions, env, gamma)
    return silent_logger(model, tensorboard)


def _score_transitions(env: LearnedRewardVecEnv, gamma: float, obs: np.ndarray,
                       actions: np.ndarray, next_obs: np.ndarray,
                       failed: np.ndarray) -> np.ndarray:
    return env.score_transitions(obs, actions, next_obs, failed, gamma)
