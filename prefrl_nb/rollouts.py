"""Recent steps of the agent's rollouts, and cutting candidate segments out of them."""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Mapping
from typing import Any

import numpy as np

from prefrl_nb.envs import (
    FINAL,
    INFO_ABSORBING,
    INFO_FAILED,
    INFO_PRE_QPOS,
    INFO_PRE_QVEL,
    INFO_PRE_STATE,
    INFO_TRUE_REWARD,
    numeric_info,
)
from prefrl_nb.segments import Segment, Step


class RolloutBuffer:
    """Keeps the last ``max_steps`` steps, grouped by episode, for every env of a VecEnv.

    Written by the RL thread (:meth:`add`), read by the query thread (:meth:`sample`).
    With ``hold_steps``, an episode that ends in failure gets that many steps of its
    frozen final state appended (true reward 0, flagged absorbing), so that segments show
    the failure and what follows it (see :mod:`prefrl_nb.envs`).
    """

    def __init__(
        self, n_envs: int, *, max_steps: int, env_id: str, has_true_reward: bool = True,
        hold_steps: int | None = None,
    ) -> None:
        self.max_steps = max_steps
        self.hold_steps = hold_steps
        self.env_id = env_id
        self.has_true_reward = has_true_reward
        self._current: list[list[Step]] = [[] for _ in range(n_envs)]
        self._done: deque[tuple[int, int, list[Step]]] = deque()  # (episode, timestep, steps)
        self._done_steps = 0
        self._episodes = 0
        self._lock = threading.Lock()
        self._last_next: np.ndarray | None = None  # the previous add()'s next_obs batch
        self.total_steps = 0

    def add(
        self, obs: np.ndarray, actions: np.ndarray, next_obs: np.ndarray,
        dones: np.ndarray, infos: list[dict[str, Any]],
    ) -> None:
        """Record one VecEnv step; ``next_obs`` are the observations *before* auto-reset."""
        # A step's observation is the previous step's next one: keep one copy (image
        # observations are most of a step's memory). The agent's env passes the very
        # array it was given as next_obs before; anything else is compared.
        continued = obs is self._last_next
        self._last_next = next_obs
        with self._lock:
            for i, info in enumerate(infos):
                nxt = next_obs[i]
                if dones[i] and "terminal_observation" in info:
                    nxt = info["terminal_observation"]
                current = self._current[i]
                if current and (continued or _same(current[-1].next_obs, obs[i])):
                    o = current[-1].next_obs
                else:
                    o = np.array(obs[i])
                step = Step(
                    obs=o,
                    action=np.array(actions[i]),
                    next_obs=np.array(nxt),
                    true_reward=float(info[INFO_TRUE_REWARD]) if self.has_true_reward else None,
                    info=numeric_info(info),
                    qpos=info.get(INFO_PRE_QPOS),
                    qvel=info.get(INFO_PRE_QVEL),
                    state=info.get(INFO_PRE_STATE),
                    failed=bool(info.get(INFO_FAILED, False)),
                )
                self._current[i].append(step)
                self.total_steps += 1
                if dones[i] and step.failed and self.hold_steps:
                    self._current[i].extend([_held(step, info)] * self.hold_steps)
                if dones[i]:
                    self._finish(i)
                elif len(self._current[i]) >= self.max_steps:
                    # An endless episode: keep its recent part only.
                    self._finish(i)

    def cut(self) -> None:
        """End every episode in progress (the envs are being reset): its steps are kept
        as a finished piece, and the next step starts a new episode."""
        with self._lock:
            for i in range(len(self._current)):
                self._finish(i)

    def _finish(self, i: int) -> None:
        steps = self._current[i]
        self._current[i] = []
        if not steps:
            return
        self._done.append((self._episodes, self.total_steps, steps))
        self._episodes += 1
        self._done_steps += len(steps)
        while self._done_steps > self.max_steps and len(self._done) > 1:
            _, _, old = self._done.popleft()
            self._done_steps -= len(old)

    def __len__(self) -> int:
        with self._lock:
            return self._done_steps + sum(len(c) for c in self._current)

    @property
    def episodes(self) -> int:
        """Episodes completed so far."""
        return self._episodes

    def recent_episode(self) -> list[Step] | None:
        """The most recent complete episode's steps."""
        with self._lock:
            return list(self._done[-1][2]) if self._done else None

    def recent_steps(self, n: int) -> list[Step]:
        """Up to ``n`` of the most recent recorded steps (for reward normalization)."""
        with self._lock:
            out: list[Step] = []
            for cur in self._current:
                out.extend(cur[-n:])
            for _, _, steps in reversed(self._done):
                if len(out) >= n:
                    break
                out.extend(steps[-(n - len(out)):])
            return out[:n]

    def sample(self, n: int, length: int, rng: np.random.Generator) -> list[Segment]:
        """Cut ``n`` random segments of ``length`` steps out of recent episodes.

        A start is drawn uniformly over every window inside an episode, so a window never
        crosses an episode end. An episode shorter than ``length`` (only possible with the
        env's own termination) is padded honestly: its final state repeats, flagged as
        failed, with true reward 0.
        """
        with self._lock:
            episodes = [(ep, t, steps) for ep, t, steps in self._done]
            episodes += [(-1, self.total_steps, c) for c in self._current if len(c) >= length]
        if not episodes:
            return []
        # Weigh episodes by their number of windows so every window is equally likely.
        windows = np.array([max(1, len(s) - length + 1) for _, _, s in episodes], dtype=float)
        choice = rng.choice(len(episodes), size=n, p=windows / windows.sum())
        out = []
        for idx in choice:
            ep, t, steps = episodes[idx]
            start = int(rng.integers(0, windows[idx]))
            piece = steps[start:start + length]
            if len(piece) < length:
                piece = piece + [_pad_step(piece[-1])] * (length - len(piece))
            out.append(
                Segment.from_steps(piece, env_id=self.env_id, timestep=t, episode=ep, start=start)
            )
        return out


def _same(a: np.ndarray, b: Any) -> bool:
    b = np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b)


def _held(failing: Step, info: Mapping[str, Any]) -> Step:
    """A step of the frozen state after ``failing``: the final observation and physics."""
    return Step(
        obs=failing.next_obs, action=np.zeros_like(failing.action), next_obs=failing.next_obs,
        true_reward=None if failing.true_reward is None else 0.0,
        info={**failing.info, INFO_ABSORBING: 1.0},
        qpos=info.get(INFO_PRE_QPOS + FINAL), qvel=info.get(INFO_PRE_QVEL + FINAL),
        state=info.get(INFO_PRE_STATE + FINAL), failed=True,
    )


def _pad_step(last: Step) -> Step:
    return Step(
        obs=last.next_obs, action=np.zeros_like(last.action), next_obs=last.next_obs,
        true_reward=None if last.true_reward is None else 0.0,
        info={**last.info, INFO_ABSORBING: 1.0},
        qpos=last.qpos, qvel=last.qvel, state=last.state, failed=True,
    )
