"""The data model: steps, segments of steps, and comparisons between two segments.

A *segment* σ = ((o_0, a_0), …, (o_{k-1}, a_{k-1})) is a short piece of the agent's
trajectory that a labeller sees as a clip. A *comparison* is one answer about a pair of
segments: left better, right better, equal, or can't tell.

Segments never hold rendered frames. For MuJoCo environments they keep the physics
state (``qpos``/``qvel``) of every step so that only the segments chosen for a query are
re-rendered, later and in the thread that owns the renderer.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

Label = Literal["left", "right", "equal", "cant_tell"]
"""What a labeller can answer about a pair (left, right)."""

LABELS: tuple[Label, ...] = ("left", "right", "equal", "cant_tell")

_MU: dict[str, float | None] = {"left": 1.0, "right": 0.0, "equal": 0.5, "cant_tell": None}


def label_to_mu(label: str) -> float | None:
    """μ = P[left ≻ right] for an answer: 1, 0, 0.5, or ``None`` for "can't tell".

    Raises:
        ValueError: if ``label`` is not one of :data:`LABELS`.
    """
    try:
        return _MU[label]
    except KeyError:
        raise ValueError(
            f"unknown answer {label!r}: use one of {', '.join(repr(x) for x in LABELS)}"
        ) from None


def check_labeller(labeller: str) -> str:
    """Check a labeller id of the form ``kind:name`` (``human:ana``, ``teacher:perfect``)."""
    kind, sep, name = labeller.partition(":")
    if not sep or not kind or not name:
        raise ValueError(
            f"labeller id {labeller!r} must look like 'kind:name', "
            "for example 'human:ana' or 'teacher:perfect'"
        )
    return labeller


@dataclass(frozen=True)
class Step:
    """One environment step, as recorded from the agent's rollout."""

    obs: np.ndarray
    """Observation before the action, shape ``obs_shape``."""
    action: np.ndarray
    """Action taken, shape ``act_shape`` (``()`` for a discrete action)."""
    next_obs: np.ndarray
    """Observation after the action, shape ``obs_shape``."""
    true_reward: float | None = None
    """The environment's reward for this step, or ``None`` where the task has none."""
    info: Mapping[str, float | np.ndarray] = field(default_factory=dict)
    """Numeric entries of the step's ``info`` dict (e.g. ``x_velocity``)."""
    qpos: np.ndarray | None = None
    """MuJoCo ``qpos`` at ``obs``, shape ``(nq,)``, or ``None`` for non-MuJoCo envs."""
    qvel: np.ndarray | None = None
    """MuJoCo ``qvel`` at ``obs``, shape ``(nv,)``, or ``None``."""
    state: np.ndarray | None = None
    """Restorable simulator state at ``obs`` for non-MuJoCo envs (classic control's
    ``env.unwrapped.state``), or ``None``."""
    failed: bool = False
    """True from the step on which the episode would have terminated (the pole fell)."""


@dataclass(frozen=True, eq=False)
class Segment:
    """k consecutive steps of one episode, everything needed to judge and re-render them.

    All per-step arrays share their first dimension k (the segment length).
    """

    obs: np.ndarray
    """Observations, shape ``(k,) + obs_shape``."""
    actions: np.ndarray
    """Actions, shape ``(k,) + act_shape``."""
    next_obs: np.ndarray
    """Observations after each action, shape ``(k,) + obs_shape``."""
    true_rewards: np.ndarray | None = None
    """The environment's reward per step, shape ``(k,)``, or ``None`` where none exists."""
    infos: Mapping[str, np.ndarray] = field(default_factory=dict)
    """Numeric ``info`` entries per step, each of shape ``(k,) + entry_shape``."""
    qpos: np.ndarray | None = None
    """MuJoCo ``qpos`` per step, shape ``(k, nq)``, or ``None``."""
    qvel: np.ndarray | None = None
    """MuJoCo ``qvel`` per step, shape ``(k, nv)``, or ``None``."""
    state: np.ndarray | None = None
    """Restorable simulator state per step for non-MuJoCo envs, shape ``(k, d)``, or ``None``."""
    failed: np.ndarray | None = None
    """Per-step flag, shape ``(k,)``: the episode had failed (would have terminated) here."""
    env_id: str = ""
    """Gymnasium id of the environment the segment came from."""
    timestep: int = 0
    """Policy timestep (total env steps so far) when the segment was recorded."""
    episode: int = -1
    """Index of the episode it was cut from, or -1 when unknown."""
    start: int = 0
    """Index within that episode of the segment's first step."""

    def __post_init__(self) -> None:
        k = len(self.obs)
        if k == 0:
            raise ValueError("a segment needs at least one step; got 0")
        for name in ("actions", "next_obs", "true_rewards", "qpos", "qvel", "state", "failed"):
            value = getattr(self, name)
            if value is not None and len(value) != k:
                raise ValueError(
                    f"segment field {name!r} has {len(value)} steps but obs has {k}; "
                    "every per-step array must have the same length"
                )
        if self.next_obs.shape != self.obs.shape:
            raise ValueError(
                f"segment next_obs has shape {self.next_obs.shape} but obs has {self.obs.shape}"
            )
        for key, value in self.infos.items():
            if len(value) != k:
                raise ValueError(f"segment info {key!r} has {len(value)} steps, expected {k}")
        for name in ("obs", "actions", "next_obs", "true_rewards"):
            value = getattr(self, name)
            if value is not None and value.dtype.kind == "f" and not np.all(np.isfinite(value)):
                raise ValueError(
                    f"segment field {name!r} contains NaN or inf; "
                    "check the environment's observations and rewards"
                )

    def __len__(self) -> int:
        return len(self.obs)

    @property
    def obs_shape(self) -> tuple[int, ...]:
        return tuple(self.obs.shape[1:])

    @property
    def act_shape(self) -> tuple[int, ...]:
        return tuple(self.actions.shape[1:])

    @property
    def true_return(self) -> float | None:
        """Sum of the true rewards, or ``None`` where the task has none."""
        return None if self.true_rewards is None else float(np.sum(self.true_rewards))

    def info_at(self, t: int) -> dict[str, float | np.ndarray]:
        """The ``info`` entries of step ``t`` as a dict (scalars as floats)."""
        out: dict[str, float | np.ndarray] = {}
        for key, value in self.infos.items():
            item = value[t]
            out[key] = float(item) if np.ndim(item) == 0 else item
        return out

    @classmethod
    def from_steps(
        cls, steps: Sequence[Step], *, env_id: str = "", timestep: int = 0,
        episode: int = -1, start: int = 0,
    ) -> Segment:
        """Stack a list of :class:`Step` records into a segment."""
        if not steps:
            raise ValueError("a segment needs at least one step; got 0")
        has_reward = [s.true_reward is not None for s in steps]
        if any(has_reward) and not all(has_reward):
            raise ValueError("either every step has a true reward or none does")
        # The keys every step has; np.array stacks same-shaped arrays as np.stack does, at
        # a third of the cost (the query process cuts ~20 candidates per pair it asks).
        keys = set(steps[0].info).intersection(*(s.info.keys() for s in steps[1:]))
        infos = {key: np.array([s.info[key] for s in steps]) for key in sorted(keys)}
        return cls(
            obs=_stacked([s.obs for s in steps]),
            actions=_stacked([s.action for s in steps]),
            next_obs=_stacked([s.next_obs for s in steps]),
            true_rewards=(
                np.asarray([s.true_reward for s in steps], dtype=np.float64)
                if all(has_reward) else None
            ),
            infos=infos,
            qpos=None if steps[0].qpos is None else _stacked([s.qpos for s in steps]),
            qvel=None if steps[0].qvel is None else _stacked([s.qvel for s in steps]),
            state=None if steps[0].state is None else _stacked([s.state for s in steps]),
            failed=np.asarray([s.failed for s in steps], dtype=bool),
            env_id=env_id,
            timestep=timestep,
            episode=episode,
            start=start,
        )


@dataclass(frozen=True)
class Comparison:
    """One answer about a pair of stored segments."""

    left_id: int
    """Database id of the left segment."""
    right_id: int
    """Database id of the right segment."""
    label: Label
    """The answer: ``left``, ``right``, ``equal`` or ``cant_tell``."""
    labeller: str
    """Who answered, ``kind:name``: ``human:ana``, ``teacher:perfect``."""
    created_at: float
    """Unix time the answer was recorded."""
    response_time: float | None = None
    """Seconds from showing the pair to the answer, when known."""
    disagreement: float | None = None
    """Ensemble disagreement (variance of P̂ across members) that made the pair a query."""
    timestep: int = 0
    """Policy timestep the segments came from (the later of the two)."""
    query_id: int | None = None
    """The query this answers, or ``None`` for an imported or direct comparison."""
    id: int | None = None
    """Database id, ``None`` before it is stored."""

    def __post_init__(self) -> None:
        label_to_mu(self.label)
        check_labeller(self.labeller)
        if self.response_time is not None and not math.isfinite(self.response_time):
            raise ValueError(f"response time must be finite, got {self.response_time}")

    @property
    def mu(self) -> float | None:
        """μ = P[left ≻ right]: 1, 0, 0.5, or ``None`` for "can't tell" (not trained on)."""
        return label_to_mu(self.label)


@dataclass(frozen=True)
class Query:
    """A pair of stored segments chosen to be judged."""

    id: int
    """Database id of the query."""
    left_id: int
    right_id: int
    disagreement: float | None
    """Ensemble disagreement score the pair was selected by (``None``: chosen at random
    before any model existed)."""
    timestep: int
    """Policy timestep the segments came from."""
    created_at: float
    """Unix time the query was made."""


def _stacked(arrays: list[Any]) -> np.ndarray:
    """``np.stack(arrays)``, by ``np.array``, which is faster on a list of small arrays."""
    try:
        return np.array(arrays)
    except ValueError:  # not all of one shape: np.stack's error names the shapes
        return np.stack([np.asarray(a) for a in arrays])
