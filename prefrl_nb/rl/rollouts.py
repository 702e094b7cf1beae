"""Recent steps of the agent's rollouts, and cutting candidate segments out of them."""

from __future__ import annotations

import operator
import threading
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from prefrl_nb.data.segments import Segment
from prefrl_nb.envs.info import (
    FINAL,
    INFO_ABSORBING,
    INFO_FAILED,
    INFO_PRE_QPOS,
    INFO_PRE_QVEL,
    INFO_PRE_STATE,
    INFO_TRUE_REWARD,
    info_plan,
)

_FIRST_ROWS = 256
"""Rows a piece is first made for; it doubles when full."""

_STATES = ((INFO_PRE_QPOS, "qpos"), (INFO_PRE_QVEL, "qvel"), (INFO_PRE_STATE, "state"))
"""(``info`` key, :class:`Segment` field) of the simulator state recorded before a step."""


class _Piece:
    """Consecutive steps of one episode of one env, column by column.

    Row t is step t: its action, true reward, failure flag, numeric ``info`` entries and
    simulator state before it. Observations are kept once: ``frames[t]`` is step t's
    observation and ``frames[t + 1]`` the one after it (the final observation after the
    last step). The agent's thread appends rows; a finished piece never changes.
    """

    __slots__ = ("n", "frames", "actions", "rewards", "failed", "keys", "scalars", "_get",
                 "infos", "missing", "states", "timestep", "episode")

    def __init__(self, obs: np.ndarray, action: np.ndarray, info: Mapping[str, Any],
                 has_reward: bool, rows: int) -> None:
        self.n = 0
        self.frames = np.empty((rows + 1, *obs.shape), dtype=obs.dtype)
        self.frames[0] = obs
        self.actions = np.empty((rows, *action.shape), dtype=action.dtype)
        self.rewards: np.ndarray | None = np.empty(rows) if has_reward else None
        self.failed = np.empty(rows, dtype=bool)
        # Numeric info entries of the first step (what a reward_fn may read): the scalars
        # in one block with a column each, written in one go, and each small array in a
        # column of its own. A later step without one of them marks its row missing, and a
        # segment over that row drops the entry.
        plan = info_plan(info)
        self.keys = tuple(key for key, scalar in plan if scalar)
        self.scalars = np.empty((rows, len(self.keys)))
        self._get = operator.itemgetter(*self.keys) if len(self.keys) > 1 else None
        self.infos: dict[str, np.ndarray] = {
            key: np.empty((rows, *np.shape(info[key]))) for key, scalar in plan if not scalar}
        self.missing: dict[str, list[int]] = {}
        self.states: dict[str, np.ndarray] = {}
        for key, name in _STATES:
            value = info.get(key)
            if value is not None:
                value = np.asarray(value)
                self.states[name] = np.empty((rows, *value.shape), dtype=value.dtype)
        self.timestep = 0
        """The agent's timestep when the piece was finished (0 while it grows)."""
        self.episode = -1
        """Index of the finished piece among the buffer's episodes (-1 while it grows)."""

    def fits(self, info: Mapping[str, Any]) -> bool:
        """Whether a step with this ``info`` records the same simulator state as this piece."""
        return all((info.get(key) is not None) == (name in self.states) for key, name in _STATES)

    def _grow(self, rows: int) -> None:
        cap = len(self.failed)
        if self.n + rows <= cap:
            return
        new = max(2 * cap, self.n + rows)

        def grown(a: np.ndarray, extra: int) -> np.ndarray:
            out = np.empty((new + extra, *a.shape[1:]), dtype=a.dtype)
            out[:self.n + extra] = a[:self.n + extra]
            return out

        self._replace_columns(grown)

    def _replace_columns(self, f: Callable[[np.ndarray, int], np.ndarray]) -> None:
        """Every column replaced by ``f(column, extra rows)``; frames have one extra row."""
        self.frames = f(self.frames, 1)
        self.actions = f(self.actions, 0)
        self.rewards = None if self.rewards is None else f(self.rewards, 0)
        self.failed = f(self.failed, 0)
        self.scalars = f(self.scalars, 0)
        self.infos = {k: f(v, 0) for k, v in self.infos.items()}
        self.states = {k: f(v, 0) for k, v in self.states.items()}

    def append(self, action: np.ndarray, next_obs: np.ndarray, reward: float,
               failed: bool, info: Mapping[str, Any]) -> None:
        self._grow(1)
        t = self.n
        self.frames[t + 1] = next_obs
        self.actions[t] = action
        if self.rewards is not None:
            self.rewards[t] = reward
        self.failed[t] = failed
        try:
            self.scalars[t] = (self._get(info) if self._get is not None
                               else [info[k] for k in self.keys])
        except (KeyError, TypeError, ValueError):  # an entry is gone or changed kind
            self._scalars_one_by_one(t, info)
        for key, column in self.infos.items():
            value = info.get(key)
            try:
                if value is None or isinstance(value, str):
                    raise TypeError(key)
                column[t] = value
            except (TypeError, ValueError):
                self.missing.setdefault(key, []).append(t)
        for key, name in _STATES:
            state = self.states.get(name)
            if state is not None:
                state[t] = info[key]
        self.n = t + 1

    def _scalars_one_by_one(self, t: int, info: Mapping[str, Any]) -> None:
        for j, key in enumerate(self.keys):
            value = info.get(key)
            if isinstance(value, bool | int | float | np.number):
                self.scalars[t, j] = value
            else:
                self.scalars[t, j] = 0.0
                self.missing.setdefault(key, []).append(t)

    def hold(self, rows: int, info: Mapping[str, Any]) -> None:
        """``rows`` steps of the frozen state after the failing last step: its final
        observation and physics, no action, true reward 0, flagged absorbing."""
        self._grow(rows)
        t, end = self.n, self.n + rows
        self.frames[t + 1:end + 1] = self.frames[t]
        self.actions[t:end] = 0
        if self.rewards is not None:
            self.rewards[t:end] = 0.0
        self.failed[t:end] = True
        self.scalars[t:end] = self.scalars[t - 1]
        if INFO_ABSORBING in self.keys:
            self.scalars[t:end, self.keys.index(INFO_ABSORBING)] = 1.0
        for column in self.infos.values():
            column[t:end] = column[t - 1]
        for rows_missing in self.missing.values():
            if rows_missing[-1] == t - 1:
                rows_missing.extend(range(t, end))
        for key, name in _STATES:
            state = self.states.get(name)
            if state is not None:
                final = info.get(key + FINAL)
                state[t:end] = state[t - 1] if final is None else final
        self.n = end

    def finished(self) -> _Piece:
        """This piece with its columns trimmed to its rows (copied where that frees much)."""
        n = self.n

        def trim(a: np.ndarray, extra: int) -> np.ndarray:
            part = a[:n + extra]
            return part.copy() if len(a) > 1.25 * (n + extra) + 16 else part

        self._replace_columns(trim)
        return self

    def segment(self, start: int, length: int, env_id: str, *, timestep: int,
                episode: int) -> Segment:
        """Steps ``start`` to ``start + length`` as a segment (copies; its observations and
        next observations share one, ``k + 1`` frames where an Atari segment's two copies
        took ``2k``). Past the last row it is padded honestly: the final state repeats,
        flagged as failed, true reward 0."""
        end = min(start + length, self.n)
        pad = start + length - end

        def rows(a: np.ndarray, last: Any = None) -> np.ndarray:
            part = a[start:end]
            if not pad:
                return part.copy()
            fill = a[end - 1] if last is None else last
            return np.concatenate([part, np.broadcast_to(fill, (pad, *a.shape[1:]))])

        frames = self.frames
        final = frames[end]
        if pad:
            obs = rows(frames, final)
            next_obs = np.concatenate([frames[start + 1:end + 1],
                                       np.broadcast_to(final, (pad, *frames.shape[1:]))])
        else:  # each observation copied once: a step's next one is the following step's
            block = frames[start:end + 1].copy()
            obs, next_obs = block[:-1], block[1:]
        last = self.scalars[end - 1]
        if pad and INFO_ABSORBING in self.keys:
            last = last.copy()
            last[self.keys.index(INFO_ABSORBING)] = 1.0
        block = rows(self.scalars, last)
        infos = {key: block[:, j] for j, key in enumerate(self.keys)}
        infos.update((key, rows(column)) for key, column in self.infos.items())
        for key, at in self.missing.items():
            if any(start <= t < end for t in at):
                del infos[key]
        infos = {key: infos[key] for key in sorted(infos)}  # as Segment.from_steps orders them
        return Segment(
            obs=obs, actions=rows(self.actions, np.zeros((), self.actions.dtype)),
            next_obs=next_obs,
            true_rewards=None if self.rewards is None else rows(self.rewards, np.zeros(())),
            infos=infos, failed=rows(self.failed, np.ones((), bool)),
            qpos=_rows_or_none(self.states.get("qpos"), rows),
            qvel=_rows_or_none(self.states.get("qvel"), rows),
            state=_rows_or_none(self.states.get("state"), rows),
            env_id=env_id, timestep=timestep, episode=episode, start=start,
        )


def _rows_or_none(column: np.ndarray | None, rows: Any) -> np.ndarray | None:
    return None if column is None else rows(column)


class RolloutBuffer:
    """Keeps the last ``max_steps`` steps, grouped by episode, for every env of a VecEnv.

    Written by the RL thread (:meth:`add`), read by the query thread (:meth:`sample`).
    Steps are kept column by column, one set of arrays per piece of an episode: recording
    a step writes one row, and cutting a segment copies slices (no object per step). With
    ``hold_steps``, an episode that ends in failure gets that many steps of its frozen final
    state appended (true reward 0, flagged absorbing), so that segments show the failure
    and what follows it (see :mod:`prefrl_nb.envs.session_env`).
    """

    def __init__(
        self, n_envs: int, *, max_steps: int, env_id: str, has_true_reward: bool = True,
        hold_steps: int | None = None,
    ) -> None:
        self.max_steps = max_steps
        self.hold_steps = hold_steps
        self.env_id = env_id
        self.has_true_reward = has_true_reward
        self._current: list[_Piece | None] = [None] * n_envs
        self._done: deque[_Piece] = deque()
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
        # A step's observation is the previous step's next one, kept once (image
        # observations are most of a step's memory). The agent's env passes the very array
        # it was given as next_obs before; anything else is compared, and a step that does
        # not continue its env's piece starts a new one.
        continued = obs is self._last_next
        self._last_next = next_obs
        with self._lock:
            for i, info in enumerate(infos):
                nxt = next_obs[i]
                if dones[i] and "terminal_observation" in info:
                    nxt = info["terminal_observation"]
                piece = self._current[i]
                if piece is not None and not (
                        (continued or _same(piece.frames[piece.n], obs[i])) and piece.fits(info)):
                    self._finish(i)
                    piece = None
                if piece is None:
                    rows = min(_FIRST_ROWS, self.max_steps + (self.hold_steps or 0))
                    piece = _Piece(np.asarray(obs[i]), np.asarray(actions[i]), info,
                                   self.has_true_reward, rows)
                    self._current[i] = piece
                failed = bool(info.get(INFO_FAILED, False))
                piece.append(actions[i], nxt,
                             float(info[INFO_TRUE_REWARD]) if self.has_true_reward else 0.0,
                             failed, info)
                self.total_steps += 1
                if dones[i] and failed and self.hold_steps:
                    piece.hold(self.hold_steps, info)
                if dones[i] or piece.n >= self.max_steps:  # ended, or endless: a piece
                    self._finish(i)

    def cut(self) -> None:
        """End every episode in progress (the envs are being reset): its steps are kept
        as a finished piece, and the next step starts a new episode."""
        with self._lock:
            for i in range(len(self._current)):
                self._finish(i)

    def _finish(self, i: int) -> None:
        piece = self._current[i]
        self._current[i] = None
        if piece is None or not piece.n:
            return
        piece.episode, piece.timestep = self._episodes, self.total_steps
        self._done.append(piece.finished())
        self._episodes += 1
        self._done_steps += piece.n
        while self._done_steps > self.max_steps and len(self._done) > 1:
            self._done_steps -= self._done.popleft().n

    def __len__(self) -> int:
        with self._lock:
            return self._done_steps + sum(p.n for p in self._current if p is not None)

    @property
    def episodes(self) -> int:
        """Episodes completed so far."""
        return self._episodes

    def recent_episode(self) -> Segment | None:
        """The most recent complete episode's steps, as one segment."""
        with self._lock:
            if not self._done:
                return None
            piece = self._done[-1]
            return piece.segment(0, piece.n, self.env_id, timestep=piece.timestep,
                                 episode=piece.episode)

    def recent_steps(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Up to ``n`` of the most recent recorded steps (for reward normalization): their
        observations, actions and absorbing flags, ``(N, ...)``, the episodes in progress
        first, then finished ones, newest first; None before any step.

        One copy per field: numpy lets go of the interpreter lock for every large copy,
        and each time the agent's thread may take it and this one must wait to get it back
        (the fit thread reads this window at every fit and normalization refresh)."""
        with self._lock:
            obs, actions, absorbing = [], [], []
            have = 0
            pieces = [p for p in self._current if p is not None and p.n]
            pieces += reversed(self._done)
            for piece in pieces:
                if have >= n:
                    break
                take = min(piece.n, n - have)
                rows = slice(piece.n - take, piece.n)
                obs.append(piece.frames[rows])
                actions.append(piece.actions[rows])
                absorbing.append(piece.scalars[rows, piece.keys.index(INFO_ABSORBING)] > 0.5
                                 if INFO_ABSORBING in piece.keys else np.zeros(take, bool))
                have += take
            if not obs:
                return None
            return np.concatenate(obs), np.concatenate(actions), np.concatenate(absorbing)

    def sample(self, n: int, length: int, rng: np.random.Generator) -> list[Segment]:
        """Cut ``n`` random segments of ``length`` steps out of recent episodes.

        A start is drawn uniformly over every window inside an episode, so a window never
        crosses an episode end. An episode shorter than ``length`` (only possible with the
        env's own termination) is padded honestly: its final state repeats, flagged as
        failed, with true reward 0.
        """
        with self._lock:
            pieces = list(self._done)
            current = [p for p in self._current if p is not None and p.n >= length]
            if not pieces and not current:
                return []
            origins = [(p.timestep, p.episode) for p in pieces]
            origins += [(self.total_steps, -1)] * len(current)  # episodes in progress
            pieces += current
            # Weigh episodes by their number of windows so every window is equally likely.
            windows = np.array([max(1, p.n - length + 1) for p in pieces], dtype=float)
            choice = rng.choice(len(pieces), size=n, p=windows / windows.sum())
            out = []
            for idx in choice:
                timestep, episode = origins[idx]
                out.append(pieces[idx].segment(int(rng.integers(0, windows[idx])), length,
                                               self.env_id, timestep=timestep, episode=episode))
        return out


def _same(a: np.ndarray, b: Any) -> bool:
    b = np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b)
