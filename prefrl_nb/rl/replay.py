"""The off-policy agent's replay buffer: transitions kept, rewards scored when sampled.

An off-policy agent (SAC, TD3) trains on transitions collected long ago. Stored rewards
would be r̂ of the model published when each step was taken; :class:`ScoredReplayBuffer`
stores none and scores every sampled batch with the model published now, so the agent
never trains on a reward older than the published model (PEBBLE relabels the whole buffer
at each fit to the same end; ``bench/bench_sac_session.py`` measured both, docs/method.md,
"Off-policy agents").
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from prefrl_nb.envs.info import INFO_FAILED

TransitionScorer = Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""``score(obs (B, *obs_shape), env actions (B, *act_shape), next_obs (B, *obs_shape),
failed (B,) bool) -> rewards (B,)``: the agent's rewards of a sampled batch, scored now."""


class ScoredReplayBuffer(ReplayBuffer):
    """SB3's replay buffer, given to the agent as ``replay_buffer_class``, whose samples'
    rewards are scored by :attr:`scorer` when drawn.

    Besides SB3's arrays (observations, actions, next observations, dones, time limits) it
    keeps whether each step was a failure (``info[INFO_FAILED]``: the env terminated, not
    a time limit), which the absorbing state needs: on a failing step SB3 keeps the final
    observation as the next one and ``done=1``, so its target is the scored reward alone,
    r̂ + γ·r̂_abs/(1−γ) (:meth:`prefrl_nb.rl.LearnedRewardVecEnv.score_transitions`).

    The rewards SB3 stores (the env's zeros) are never read. The scorer reads actions as
    the env took them: SB3 stores a squashed policy's actions scaled to [-1, 1], and the
    reward model learned on the env's.

    Pickled (``save_replay_buffer``) it keeps only the steps filled so far, and no scorer.

    Args:
        recent_fraction: The share of each sampled batch drawn from the newest
            ``recent_steps`` steps, the rest uniformly from the whole buffer as SB3 draws
            it: QPA's hybrid experience replay, which trains the critic more on what the
            current policy does (0, the default: SB3's uniform draws, the same ones).
            Given as ``algorithm_kwargs={"replay_buffer_kwargs": {"recent_fraction": 0.5,
            "recent_steps": 10_000}}``.
        recent_steps: How many of the newest steps count as recent.
    """

    failed: np.ndarray
    """Whether each stored step was a failure, shape (buffer_size, n_envs), bool."""
    scorer: TransitionScorer | None = None
    recent_fraction: float = 0.0
    recent_steps: int = 10_000

    def __init__(self, buffer_size: int, observation_space: spaces.Space,
                 action_space: spaces.Space, *args: Any, recent_fraction: float = 0.0,
                 recent_steps: int = 10_000, **kwargs: Any) -> None:
        super().__init__(buffer_size, observation_space, action_space, *args, **kwargs)
        if self.optimize_memory_usage:
            raise ValueError("ScoredReplayBuffer keeps each step's next observation: "
                             "leave optimize_memory_usage=False")
        if isinstance(recent_fraction, bool) or not 0.0 <= recent_fraction <= 1.0:
            raise ValueError("replay_buffer_kwargs recent_fraction must be the share of a "
                             f"batch drawn from the newest steps, in [0, 1], got "
                             f"{recent_fraction!r}")
        if isinstance(recent_steps, bool) or not isinstance(recent_steps, int | np.integer) \
                or recent_steps < 1:
            raise ValueError("replay_buffer_kwargs recent_steps must be a whole number of "
                             f"steps, at least 1, got {recent_steps!r}")
        self.recent_fraction, self.recent_steps = float(recent_fraction), int(recent_steps)
        self.failed = np.zeros((self.buffer_size, self.n_envs), dtype=bool)

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """SB3's uniform draw, or with :attr:`recent_fraction` that share of the batch from
        the newest :attr:`recent_steps` steps (from SB3's global generator either way, so
        that a seeded run repeats)."""
        recent = int(round(batch_size * self.recent_fraction))
        if recent == 0:
            return super().sample(batch_size, env=env)
        filled = self.buffer_size if self.full else self.pos
        uniform = np.random.randint(0, filled, size=batch_size - recent)  # noqa: NPY002
        back = np.random.randint(0, min(self.recent_steps, filled), size=recent)  # noqa: NPY002
        newest = (self.pos - 1 - back) % self.buffer_size
        return self._get_samples(np.concatenate([uniform, newest]), env=env)

    def add(self, obs: np.ndarray, next_obs: np.ndarray, action: np.ndarray,
            reward: np.ndarray, done: np.ndarray, infos: list[dict[str, Any]]) -> None:
        self.failed[self.pos] = [bool(info.get(INFO_FAILED, False)) for info in infos]
        super().add(obs, next_obs, action, reward, done, infos)

    def env_actions(self, actions: np.ndarray) -> np.ndarray:
        """Stored actions as the env took them: a Box's from [-1, 1] to its bounds, as
        SB3's ``policy.unscale_action`` (the same float32 values the env got)."""
        space = self.action_space
        if not isinstance(space, spaces.Box):
            return actions
        low, high = space.low, space.high
        return low + (0.5 * (actions + 1.0) * (high - low))

    def _get_samples(self, batch_inds: np.ndarray,
                     env: VecNormalize | None = None) -> ReplayBufferSamples:
        if self.scorer is None:
            raise RuntimeError("ScoredReplayBuffer has no scorer: attach the reward wrapper "
                               "(prefrl_nb.rl.agent.build_agent does)")
        # As SB3's ReplayBuffer._get_samples: the same draws of its global generator.
        env_indices = np.random.randint(  # noqa: NPY002
            0, high=self.n_envs, size=(len(batch_inds),))
        obs = self.observations[batch_inds, env_indices, :]
        next_obs = self.next_observations[batch_inds, env_indices, :]
        actions = self.actions[batch_inds, env_indices, :]
        failed = self.failed[batch_inds, env_indices]
        rewards = np.asarray(
            self.scorer(obs, self.env_actions(actions), next_obs, failed), dtype=np.float32)
        if rewards.shape != (len(batch_inds),):
            raise ValueError(f"the scorer returned shape {rewards.shape}, "
                             f"expected ({len(batch_inds)},)")
        data: tuple[Any, ...] = (
            self._normalize_obs(obs, env),
            actions,
            self._normalize_obs(next_obs, env),
            # A time limit is not an end: SB3 bootstraps through it.
            (self.dones[batch_inds, env_indices]
             * (1 - self.timeouts[batch_inds, env_indices])).reshape(-1, 1),
            self._normalize_reward(rewards.reshape(-1, 1), env),
        )
        return ReplayBufferSamples(*(self.to_torch(x) for x in data))

    # The filled steps only: a 1M-step buffer a tenth full pickles a tenth of its size.
    _STEP_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones",
                    "timeouts", "failed")

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.pop("scorer", None)
        if not self.full:
            for name in self._STEP_ARRAYS:
                state[name] = state[name][:self.pos].copy()
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        for name in self._STEP_ARRAYS:
            kept = getattr(self, name)
            if len(kept) < self.buffer_size:
                whole = np.zeros((self.buffer_size, *kept.shape[1:]), dtype=kept.dtype)
                whole[:len(kept)] = kept
                setattr(self, name, whole)
