"""The agent's reward: r̂ of the current ensemble in place of the env's reward."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Literal

import numpy as np
from stable_baselines3.common.buffers import RolloutBuffer as SB3RolloutBuffer
from stable_baselines3.common.running_mean_std import RunningMeanStd
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvStepReturn

from prefrl_nb.envs.info import INFO_EPISODE_RETURN, INFO_FAILED
from prefrl_nb.reward.features import agent_absorbing_reward, with_flag
from prefrl_nb.rl.rollouts import RolloutBuffer

Predictor = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``predict(obs (N, *obs_shape), actions (N, *act_shape)) -> r̂ (N,)``."""

EXPLORE_NEIGHBOURS = 5
"""k of the k-th nearest neighbour whose distance is an exploring step's reward (PEBBLE's)."""

NOVELTY_REFERENCE = 4096
"""At most this many of a rollout's observations are the neighbours searched (every
n-th, in order): the distances then cost at most N × 4,096 per rollout."""


def novelty(obs: np.ndarray, k: int = EXPLORE_NEIGHBOURS) -> np.ndarray:
    """Each observation's distance to its ``k``-th nearest neighbour among ``obs``, over the
    mean of those distances: the reward of an exploring step (``Config.explore_steps``).

    The observations are standardized per dimension first, so that no coordinate's units
    decide; identical observations are not each other's neighbours. The result is
    positive with mean 1, a particle estimate of the state entropy's integrand (as APT and
    PEBBLE use) on the scale of an alive bonus.

    >>> line = np.arange(10.0)[:, None]
    >>> novelty(line, k=1).round(2).tolist() == [1.0] * 10
    True
    >>> r = novelty(np.array([[0.0], [0.1], [0.2], [5.0]]), k=1)
    >>> bool(r[3] > 10 * r[0])
    True
    """
    x = np.asarray(obs, dtype=np.float64).reshape(len(obs), -1)
    if len(x) <= k:
        return np.ones(len(x), dtype=np.float32)
    x = (x - x.mean(0)) / (x.std(0) + 1e-8)
    stride = -(-len(x) // NOVELTY_REFERENCE)
    ref = x[::stride]
    ref_sq = (ref * ref).sum(1)
    kth = np.empty(len(x))
    k_ref = min(k, len(ref) - 1)
    for start in range(0, len(x), 512):
        block = x[start:start + 512]
        d2 = (block * block).sum(1)[:, None] + ref_sq[None, :] - 2.0 * block @ ref.T
        d2[d2 <= 1e-12] = np.inf  # itself, or a copy of it
        kth[start:start + 512] = np.partition(d2, k_ref - 1, axis=1)[:, k_ref - 1]
    dist = np.sqrt(np.where(np.isfinite(kth), kth, 0.0))
    mean = dist.mean()
    if mean <= 0:
        return np.ones(len(x), dtype=np.float32)
    return (dist / mean).astype(np.float32)


class StepInputsWrapper(VecEnvWrapper):
    """A VecEnv wrapper that knows the inputs of each step's reward: the observations the
    agent acted on and its actions (``step_wait`` calls :meth:`step_inputs`)."""

    def __init__(self, venv: VecEnv) -> None:
        super().__init__(venv)
        self._obs: np.ndarray | None = None
        self._actions: np.ndarray | None = None

    def reset(self) -> Any:
        obs = self.venv.reset()
        self._obs = np.asarray(obs)
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)
        self.venv.step_async(actions)

    def step_inputs(self, obs: Any) -> tuple[np.ndarray, np.ndarray]:
        """o_t ``(n_envs, *obs_shape)`` and a_t ``(n_envs, *act_shape)`` of the step just
        taken; ``obs``, what it returned, is the next step's o_t."""
        if self._obs is None or self._actions is None:
            raise RuntimeError(f"{type(self).__name__}: a step before reset and step_async")
        inputs = self._obs, self._actions
        self._obs = np.asarray(obs)
        return inputs


class LearnedRewardVecEnv(StepInputsWrapper):
    """Replaces the reward with r̂(o, a) and records every step for segment sampling.

    The env's own reward never reaches the agent: it is kept in ``info["true_reward"]``
    (for plots and evaluation) by :class:`prefrl_nb.envs.SessionEnv`. Steps return reward 0
    and each rollout is scored afterwards in one batched call, :meth:`score_rollout`, from
    :class:`LearnedRewardBuffer` before advantages are computed: one forward pass per
    rollout, where one per step would cost about as much as stepping Hopper itself. One
    rollout is always scored by one reward model, the one set with :meth:`set_predictor`
    when :meth:`begin_rollout` is called. Before any model exists the reward is 0.

    With ``absorbing``, a step on which the env failed is followed by the absorbing
    state's value if it lasted forever, γ·r̂_abs/(1−γ), with r̂_abs the reward of the
    frozen final observation (flagged absorbing, zero action): ending the episode then
    carries no reward of its own (see :mod:`prefrl_nb.envs.session_env`). With ``failure_flag`` the
    predictor reads each observation with the absorbing-state flag appended (see
    :mod:`prefrl_nb.reward.features`): 0 on the agent's steps, 1 for the tail.

    With ``scale_returns``, the rollout's rewards (the absorbing state's value included)
    are divided by the running standard deviation of the agent's discounted return, as
    SB3's ``VecNormalize(norm_reward=True)`` does for an env's reward: r̂'s own scale
    (unit std per step, and a failing step's γ·r̂_abs/(1−γ) of up to a few hundred) then
    never reaches PPO's critic and its clipped gradient (``Config.scale_agent_reward``).
    With ``scale_returns="auto"`` the statistics are kept from the start but the rewards
    are divided only from the first scored rollout in which a failure brought the
    absorbing state's value (``scaling`` turns True then and stays so): on a task that
    never fails, the rewards stay as they are.

    With ``absorbing_floor`` B, the agent's r̂_abs is taken as at least −B (r̂ is
    normalized, so B standard deviations below the mean of its normalization steps) before
    γ·r̂_abs/(1−γ) is added (``Config.agent_absorbing_floor``). With ``absorbing_value``
    it is that value instead, whatever was scored (``Config.agent_absorbing_value``, an
    ablation). With ``absorbing_ceiling`` C, r̂_abs is taken as at most −C
    (``Config.agent_absorbing_ceiling``), after the floor.

    While exploring (:meth:`set_exploring`, ``Config.explore_steps``) a rollout is scored
    by :func:`novelty` instead of r̂: no absorbing state's value follows a failure, and
    the return statistics are left for r̂'s rollouts.
    """

    def __init__(
        self, venv: VecEnv, buffer: RolloutBuffer,
        on_episode: Callable[[float], None] | None = None, *, failure_flag: bool = False,
        absorbing: bool = False, scale_returns: bool | Literal["auto"] = False,
        absorbing_floor: float | None = None, absorbing_value: float | None = None,
        absorbing_ceiling: float | None = None,
    ) -> None:
        if scale_returns not in (True, False, "auto"):
            raise ValueError(f"scale_returns must be True, False or 'auto', got {scale_returns!r}")
        if absorbing_floor is not None and not absorbing_floor > 0:
            raise ValueError(f"absorbing_floor must be a positive number or None, "
                             f"got {absorbing_floor!r}")
        if absorbing_value is not None and not np.isfinite(absorbing_value):
            raise ValueError(f"absorbing_value must be a finite number or None, "
                             f"got {absorbing_value!r}")
        if absorbing_ceiling is not None and not (
                0 < absorbing_ceiling < np.inf
                and absorbing_ceiling <= (absorbing_floor or np.inf)):
            raise ValueError(f"absorbing_ceiling must be a positive number no larger than "
                             f"absorbing_floor ({absorbing_floor!r}) or None, "
                             f"got {absorbing_ceiling!r}")
        self.absorbing_floor = absorbing_floor
        self.absorbing_value = absorbing_value
        self.absorbing_ceiling = absorbing_ceiling
        self.lowest_absorbing: float | None = None
        """The lowest r̂_abs scored so far, before the floor (None: no failure yet). With
        it a run tells whether a floor of B ever bound: only if this is below −B."""
        super().__init__(venv)
        self.buffer = buffer
        self.on_episode = on_episode
        self.failure_flag = failure_flag
        self.absorbing = absorbing
        self.scale_returns = scale_returns
        self.return_stats = RunningMeanStd(shape=())
        """Running mean and variance of the discounted return (``scale_returns``)."""
        self.scaling = scale_returns is True
        """Whether scored rollouts are divided by the return's running std now."""
        self._returns = np.zeros(self.num_envs)
        self._predictor: Predictor | None = None
        self._rollout_predictor: Predictor | None = None
        self._exploring = False
        self._rollout_exploring = False
        self._inputs: list[tuple[np.ndarray, np.ndarray]] = []
        self._dones: list[np.ndarray] = []
        # (step index in the rollout, env index, final observation, zero action)
        self._tails: list[tuple[int, int, np.ndarray, np.ndarray]] = []

    def set_predictor(self, predictor: Predictor | None) -> None:
        """Score rollouts with ``predictor`` from the next :meth:`begin_rollout` on."""
        self._predictor = predictor

    def set_exploring(self, exploring: bool) -> None:
        """Score rollouts by :func:`novelty` (True) or r̂ (False) from the next
        :meth:`begin_rollout` on.

        Raises:
            ValueError: exploring on observations that are not vectors (images).
        """
        shape = self.observation_space.shape
        if exploring and (shape is None or len(shape) != 1):
            raise ValueError(
                f"explore_steps needs vector observations; this env's are {shape}: "
                "set Config(experimental=Experimental(explore_steps=0))")
        self._exploring = exploring

    def begin_rollout(self) -> None:
        """Take the newest predictor for the rollout that starts now."""
        self._rollout_predictor = self._predictor
        self._rollout_exploring = self._exploring
        self._inputs.clear()
        self._dones.clear()
        self._tails.clear()

    def score_rollout(self, n_steps: int, gamma: float) -> np.ndarray:
        """The agent's rewards for the last ``n_steps`` recorded steps, (n_steps, n_envs)."""
        if len(self._inputs) < n_steps:
            raise RuntimeError(
                f"asked to score {n_steps} steps but only {len(self._inputs)} were recorded"
            )
        first = len(self._inputs) - n_steps
        inputs = self._inputs[first:]
        tails = [t for t in self._tails if t[0] >= first]
        dones = self._dones[first:]
        self._inputs.clear()
        self._dones.clear()
        self._tails.clear()
        if self._rollout_exploring:  # a failure's tail is worth 0: nothing added
            steps = np.concatenate([o for o, _ in inputs])
            return novelty(steps).reshape(n_steps, self.num_envs)
        predictor = self._rollout_predictor
        if predictor is None:
            return np.zeros((n_steps, self.num_envs), dtype=np.float32)
        obs = np.concatenate([o for o, _ in inputs])
        act = np.concatenate([a for _, a in inputs])
        if self.failure_flag:  # the agent only acts in live states: flag 0
            obs = with_flag(obs, np.zeros(len(obs), dtype=bool))
        if tails:
            obs = np.concatenate([obs, np.stack([o for _, _, o, _ in tails])])
            act = np.concatenate([act, np.stack([a for _, _, _, a in tails])])
        scored, values = self._scored_steps(predictor, obs, act, n_steps * self.num_envs)
        rewards = scored.reshape(n_steps, self.num_envs)
        for (t, i, _, _), value in zip(tails, values, strict=True):
            rewards[t - first, i] += gamma * value / (1.0 - gamma)
        if self.scale_returns == "auto" and tails:
            self.scaling = True
        if self.scale_returns:
            rewards = self._scaled(rewards, dones, gamma)
        return rewards

    def score_transitions(self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray,
                          failed: np.ndarray, gamma: float) -> np.ndarray:
        """The rewards of an off-policy agent's sampled transitions, scored now by the
        predictor taken at the last :meth:`begin_rollout` (see
        :class:`prefrl_nb.rl.replay.ScoredReplayBuffer`), shape (B,).

        As :meth:`score_rollout` scores a rollout: r̂(o, a), and with ``absorbing`` a
        failing step followed by γ·r̂_abs/(1−γ), r̂_abs of its final observation
        (``next_obs``, flagged absorbing) with a zero action, floored and capped as the
        agent takes it. Never divided by the return's std (``scale_returns`` is for
        on-policy agents; docs/method.md, "Off-policy agents"). 0 before any model.

        While exploring (:meth:`set_exploring`, ``Config.explore_steps``), each transition
        is worth the :func:`novelty` of the state it reached among the batch's (a batch is
        a uniform draw of the buffer: the particle estimate of state entropy that APT
        computes within a batch, and PEBBLE's unsupervised phase); a failure adds nothing.

        Args:
            obs: o_t, shape (B, *obs_shape).
            actions: a_t as the env took them, shape (B, *act_shape).
            next_obs: o_{t+1}, the final observation on a failure, shape (B, *obs_shape).
            failed: Whether step t was a failure (the env terminated), shape (B,).
            gamma: The agent's discount.
        """
        if self._rollout_exploring:
            return novelty(next_obs)
        n = len(obs)
        predictor = self._rollout_predictor
        if predictor is None:
            return np.zeros(n, dtype=np.float32)
        tails = np.flatnonzero(failed) if self.absorbing else np.zeros(0, dtype=np.int64)
        if self.failure_flag:  # the agent only acts in live states: flag 0
            obs = with_flag(obs, np.zeros(n, dtype=bool))
        if len(tails):
            final = next_obs[tails]
            if self.failure_flag:
                final = with_flag(final, np.ones(len(tails), dtype=bool))
            obs = np.concatenate([obs, final])
            actions = np.concatenate([actions, np.zeros_like(actions[tails])])
        rewards, values = self._scored_steps(predictor, obs, actions, n)
        rewards[tails] += gamma * values / (1.0 - gamma)
        return rewards

    def _scored_steps(self, predictor: Predictor, obs: np.ndarray, act: np.ndarray,
                      n: int) -> tuple[np.ndarray, np.ndarray]:
        """r̂ of the first ``n`` of ``obs``/``act`` (the agent's steps), (n,), and r̂_abs
        of the rest (absorbing states) as the agent takes it, (K,)."""
        scored = np.asarray(predictor(obs, act), dtype=np.float32)
        if scored.shape != (len(obs),):
            raise ValueError(
                f"reward predictor returned shape {scored.shape}, expected ({len(obs)},)"
            )
        values = scored[n:]
        if len(values):
            low = float(values.min())
            self.lowest_absorbing = low if self.lowest_absorbing is None else min(
                low, self.lowest_absorbing)
        values = agent_absorbing_reward(values, floor=self.absorbing_floor,
                                        ceiling=self.absorbing_ceiling,
                                        value=self.absorbing_value)
        return scored[:n], values

    def scale_state(self) -> dict[str, float | None]:
        """The running return statistics (``scale_returns``) and :attr:`lowest_absorbing`,
        to save with the policy."""
        st = self.return_stats
        return {"mean": float(st.mean), "var": float(st.var), "count": float(st.count),
                "scaling": float(self.scaling), "lowest_absorbing": self.lowest_absorbing}

    def load_scale_state(self, saved: dict[str, Any]) -> None:
        """Continue from statistics saved by :meth:`scale_state` (a resumed session)."""
        st = self.return_stats
        st.mean, st.var, st.count = (np.float64(saved[k]) for k in ("mean", "var", "count"))
        low = saved.get("lowest_absorbing")
        self.lowest_absorbing = None if low is None else float(low)
        # Statistics saved before "auto" existed were saved only while scaling.
        self.scaling = self.scale_returns is True or (
            self.scale_returns == "auto" and bool(saved.get("scaling", True)))

    def _scaled(self, rewards: np.ndarray, dones: list[np.ndarray], gamma: float) -> np.ndarray:
        """``rewards`` divided by the running std of the discounted return, which they
        update first (the return restarts after every episode end, as in VecNormalize);
        as they are, with the statistics updated, while ``scaling`` is False."""
        returns = np.empty(rewards.shape)
        for t, (r, done) in enumerate(zip(rewards, dones, strict=True)):
            self._returns = self._returns * gamma + r
            returns[t] = self._returns
            self._returns[done] = 0.0
        self.return_stats.update(returns.reshape(-1))
        if not self.scaling:
            return rewards
        return (rewards / np.sqrt(self.return_stats.var + 1e-8)).astype(np.float32)

    def reset(self) -> Any:
        # The episodes in progress end here: no segment may run across a reset.
        self.buffer.cut()
        self._returns[:] = 0.0
        return super().reset()

    def step_wait(self) -> VecEnvStepReturn:
        obs, _true_reward, dones, infos = self.venv.step_wait()
        prev_obs, actions = self.step_inputs(obs)
        # The agent only acts in live states (flagged when scored); the absorbing state
        # comes in the tail of a failed episode.
        if self.absorbing and dones.any():
            for i, (done, info) in enumerate(zip(dones, infos, strict=True)):
                if not (done and info.get(INFO_FAILED, False)):
                    continue
                final = np.asarray(info["terminal_observation"])[None]
                if self.failure_flag:
                    final = with_flag(final, np.ones(1, dtype=bool))
                self._tails.append((len(self._inputs), i, final[0],
                                    np.zeros_like(actions[i])))
        self._inputs.append((prev_obs, actions))
        self._dones.append(np.asarray(dones, dtype=bool))
        self.buffer.add(prev_obs, actions, np.asarray(obs), dones, infos)
        if self.on_episode is not None:
            for info in infos:
                if INFO_EPISODE_RETURN in info:
                    self.on_episode(float(info[INFO_EPISODE_RETURN]))
        return obs, np.zeros(len(dones), dtype=np.float32), dones, infos


class LearnedRewardBuffer(SB3RolloutBuffer):
    """SB3's rollout buffer, with the rollout's r̂ added in one batch before advantages.

    The env returned reward 0 for every step; SB3 has already added its time-limit
    bootstrap to those zeros, so r̂ is added on top.
    """

    scorer: Callable[[int, float], np.ndarray] | None = None

    def compute_returns_and_advantage(self, last_values: Any, dones: np.ndarray) -> None:
        if self.scorer is None:
            raise RuntimeError("LearnedRewardBuffer has no scorer: attach the reward wrapper")
        self.rewards += self.scorer(self.buffer_size, self.gamma)
        super().compute_returns_and_advantage(last_values, dones)
