"""What the workbench shows of a session: a status snapshot and the series for plots."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from prefrl_nb.reward.training import FitReport


@dataclass(frozen=True)
class Status:
    """A snapshot of the session."""

    phase: str
    """``created``, ``collecting``, ``exploring``, ``waiting_for_labels``, ``training``,
    ``paused``, ``finished``, ``stopped`` or ``error``."""
    running: bool
    paused: bool
    timesteps: int
    total_timesteps: int
    fps: float
    """RL environment steps per second, recent."""
    labels: int
    """Comparisons answered (can't tell included)."""
    label_budget: int
    queue_depth: int
    """Pairs ready to be shown."""
    fit: FitReport | None
    true_pred_correlation: float | None
    """Correlation of predicted and true returns over recent segments."""
    human_agreement: float | None
    """How often a person's left/right answers agree with the true reward."""
    last_true_return: float | None
    """The true return of the agent's latest episode; None where the task has no true
    reward (``Config.true_reward=False``)."""
    error: str | None
    clips_unavailable: str | None
    lockstep: bool = False
    """Whether the processes take turns (reproducible) rather than run at once."""
    own_labels: int | None = None
    """A labeller who joined a shared session: their own answers (None for the runner)."""
    server_away: str | None = None
    """While a shared session's database server cannot be reached: since when, and what
    the runner does meanwhile; None while it can."""


@dataclass(frozen=True)
class History:
    """Series for the live plots."""

    returns: tuple[tuple[int, float], ...]
    """(timestep, true return) of the agent's training episodes."""
    eval_returns: tuple[tuple[int, float], ...]
    """(timestep, mean true return) of deterministic evaluations."""
    baseline_returns: tuple[tuple[int, float], ...]
    """(timestep, true return) of RL on the true reward, when one was run."""
    labels: tuple[tuple[int, int], ...]
    """(timestep, labels so far)."""
    fits: tuple[tuple[int, FitReport], ...]
    """(labels at fit time, report)."""
    segment_returns: np.ndarray
    """(N, 2): predicted and true return of recent segments."""
    episode_rewards: np.ndarray
    """(T, 2): true and predicted reward per step along a recent episode."""
    has_true_reward: bool
