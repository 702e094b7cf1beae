"""Measuring a policy on the true reward.

:func:`evaluate_model` is the one measure of a policy (SB3's ``evaluate_policy`` on the
standard task); :class:`PolicyEvaluator` does the same in the fit process from
:func:`policy_bytes`. The true-reward comparison is :mod:`prefrl_nb.rl.baseline`.
"""

from __future__ import annotations

import copy
import io
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from prefrl_nb.config import Config
from prefrl_nb.envs.make import make_env
from prefrl_nb.rl.agent import load_agent


class EvalSchedule:
    """When a run evaluates its policy: every ``every`` steps of its budget, at the first
    step at or past each whole multiple of ``every`` up to ``total_timesteps``.

    An agent may step past its budget (PPO ends on a whole rollout) and past several
    points at once (many envs, or a budget smaller than a rollout, where ``every`` is one
    step): each point is evaluated once, none past the budget, and points already passed
    are not caught up on (``Config(total_timesteps=10)`` once queued an evaluation for
    each of PPO's 2,048 steps, and the session never finished).

    A resumed run's schedule starts after ``evaluated``, its last evaluation, where that
    is earlier than ``timesteps``: a point passed before the stop whose evaluation was
    dropped (a stop does not wait for queued evaluations) is evaluated at the resumed
    run's first step, once, however many points were passed.
    """

    def __init__(self, config: Config, timesteps: int = 0,
                 evaluated: int | None = None) -> None:
        self.every = config.eval_every or max(1, config.total_timesteps // 10)
        self.until = config.total_timesteps
        self.next = self._after(timesteps if evaluated is None else min(timesteps, evaluated))

    def _after(self, timesteps: int) -> int:
        return (timesteps // self.every + 1) * self.every

    def due(self, timesteps: int) -> bool:
        """Whether to evaluate now, at ``timesteps`` (then the next point is later)."""
        if timesteps < self.next or self.next > self.until:
            return False
        self.next = self._after(timesteps)
        return True


def evaluate_model(
    model: Any, config: Config, *, episodes: int = 5, seed: int | None = None,
    normalization: VecNormalize | None = None,
) -> float:
    """Mean true return of ``model``'s deterministic policy on the env with its own
    termination (the standard task, as RL on the true reward is scored).

    Args:
        model: The agent.
        config: Names the env (its ``env_kwargs`` too) and the seed.
        episodes: Episodes to average.
        seed: Seeds the evaluation env's first reset (default ``config.seed + 20_000``).
        normalization: The ``VecNormalize`` the agent was trained behind, if any: its
            observation statistics are used frozen (the agent never saw raw observations),
            and the return is the env's own, unnormalized.
    """
    return _evaluate(model, config, episodes, config.seed + 20_000 if seed is None else seed,
                     normalization)


def _evaluate(
    model: Any, config: Config, episodes: int, seed: int, normalization: VecNormalize | None,
) -> float:
    env = Monitor(make_env(config))
    env.reset(seed=seed)
    target: Any = env
    if normalization is not None:
        # The same start states as without normalization: the env was reset with the seed
        # above, and evaluate_policy's own reset continues from there in both cases.
        frozen = VecNormalize(DummyVecEnv([lambda: env]), training=False, norm_reward=False)
        frozen.obs_rms = copy.deepcopy(normalization.obs_rms)
        frozen.clip_obs, frozen.epsilon = normalization.clip_obs, normalization.epsilon
        target = frozen
    mean, _ = evaluate_policy(model, target, n_eval_episodes=episodes, deterministic=True)
    env.close()
    return float(np.asarray(mean))


def policy_bytes(model: Any) -> bytes:
    """``model``'s policy as SB3 saves one (its class's arguments and weights): what
    :class:`PolicyEvaluator` evaluates in another process. A millisecond for an MLP."""
    policy = model.policy
    out = io.BytesIO()
    # What BasePolicy.save writes, and the class, so that the receiver need not know it.
    torch.save({"cls": type(policy), "data": policy._get_constructor_parameters(),
                "state_dict": policy.state_dict()}, out)
    return out.getvalue()


class PolicyEvaluator:
    """Evaluates policies sent as :func:`policy_bytes`, as :func:`evaluate_model` would
    the model they came from (the same actions, so the same returns, to the bit on CPU).

    The policy object is built once and then only given new weights.
    """

    def __init__(self) -> None:
        self._policy: Any = None

    def __call__(self, data: bytes, config: Config, episodes: int, seed: int) -> float:
        saved = torch.load(io.BytesIO(data), map_location="cpu", weights_only=False)
        if self._policy is None or type(self._policy) is not saved["cls"]:
            self._policy = saved["cls"](**saved["data"])
        self._policy.load_state_dict(saved["state_dict"])
        return _evaluate(self._policy, config, episodes, seed, None)


def evaluate_saved_policy(
    config: Config, path: Path, *, episodes: int = 5, task: Config | None = None,
) -> float:
    """Mean true return of the policy saved at ``path`` (an SB3 zip of a session).

    Args:
        config: The session's settings (the env the policy acts in).
        path: The saved policy.
        episodes: Episodes to average.
        task: Config of the env that scores the policy, when it differs from the one the
            session trained on (e.g. the standard task after training without early
            termination); None: the session's own.
    """
    venv = DummyVecEnv([lambda: make_env(config)])
    model = load_agent(config, path, venv)
    try:
        return evaluate_model(model, task or config, episodes=episodes)
    finally:
        venv.close()
