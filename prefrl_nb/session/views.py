"""What the workbench shows of a session: a status snapshot, the series for plots, and the
published model's view of the segments a person compares."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from prefrl_nb.reward.features import step_features

if TYPE_CHECKING:
    from prefrl_nb.data.segments import Comparison
    from prefrl_nb.data.store import PreferenceDB
    from prefrl_nb.reward.ensemble import RewardEnsemble
    from prefrl_nb.reward.training import FitReport
    from prefrl_nb.session.acting import Actor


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
    explore_steps: int = 0
    """Steps the agent trains on novelty before the first labels are asked
    (``Config.experimental.explore_steps``, a task's default on some); 0: none."""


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


def episode_rewards(
    actor: Actor | None, ensemble: RewardEnsemble | None, flag: bool,
) -> np.ndarray:
    """(T, 2): true and predicted reward per step along the agent's most recent episode
    (:attr:`History.episode_rewards`); (0, 2) before there is one, or a model."""
    steps = actor.buffer.recent_episode() if actor is not None else None
    if steps is None or ensemble is None:
        return np.zeros((0, 2))
    true = np.zeros(len(steps)) if steps.true_rewards is None else steps.true_rewards
    pred = ensemble.predict(*step_features(steps, flag))
    return np.stack([true, pred], axis=1)


def predicted_returns(
    db: PreferenceDB, comparisons: Sequence[Comparison], ensemble: RewardEnsemble,
    flag: bool,
) -> dict[int, float]:
    """The ensemble's predicted return of every segment of ``comparisons``, by segment id
    (what :func:`prefrl_nb.analysis.crowd.labeller_stats` compares the answers with)."""
    from prefrl_nb.reward.encoding import stack_segments
    from prefrl_nb.reward.features import segment_features

    ids = sorted({c.left_id for c in comparisons} | {c.right_id for c in comparisons})
    by_length: dict[int, list[tuple[int, Any]]] = {}
    for sid, seg in zip(ids, db.get_segments(ids), strict=True):
        by_length.setdefault(len(seg), []).append((sid, seg))
    predicted: dict[int, float] = {}
    for group in by_length.values():  # one batch per segment length
        obs, act = stack_segments(segment_features([g for _, g in group], flag))
        _, returns = ensemble.segment_scores(obs, act)
        predicted.update(zip([sid for sid, _ in group], returns.tolist(), strict=True))
    return predicted
