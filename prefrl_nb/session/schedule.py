"""The label schedule: how many queries a session may have asked by a given point.

A first batch (``initial_label_fraction`` of the budget) is asked on clips of the
untrained policy before RL starts; the rest at a decreasing rate, the number asked
growing like √t until ``labels_done_at`` of the run (with ``Config.explore_steps``, t
counts from the end of the agent's exploration). Lockstep sessions ask the same
schedule in ``lockstep_rounds`` equal rounds, so that each round's fit is worth its cost.
Pure functions of the config and the point in training; and when RL waits for the
labeller (:func:`labeller_behind`).
"""

from __future__ import annotations

import math

from prefrl_nb.config import Config


def queries_allowed(
    config: Config, timesteps: int, *, rl_started: bool, collected: bool = True,
) -> int:
    """Queries that may have been asked by now.

    Args:
        config: The session's settings.
        timesteps: RL steps taken so far.
        rl_started: Whether the agent has started training (before that, only the
            initial batch is asked).
        collected: Whether the untrained policy's steps exist to cut segments from.

    >>> cfg = Config(total_timesteps=10_000, label_budget=100, labels_done_at=1.0)
    >>> queries_allowed(cfg, 0, rl_started=False, collected=False)
    0
    >>> queries_allowed(cfg, 0, rl_started=False), queries_allowed(cfg, 2_500, rl_started=True)
    (25, 63)
    >>> queries_allowed(cfg, 10_000, rl_started=True)
    100
    >>> from prefrl_nb.config import Experimental
    >>> explore = Config(total_timesteps=10_000, label_budget=100, labels_done_at=1.0,
    ...                  experimental=Experimental(explore_steps=2_000))
    >>> [queries_allowed(explore, t, rl_started=True) for t in (2_000, 4_000, 10_000)]
    [25, 63, 100]
    """
    initial = config.initial_labels
    if not rl_started:
        return initial if collected else 0
    explored = config.experimental.explore_steps
    horizon = config.labels_done_at * config.total_timesteps - explored
    frac = min(1.0, math.sqrt(max(timesteps - explored, 0) / horizon))
    return min(config.label_budget, initial + math.ceil((config.label_budget - initial) * frac))


def lockstep_round_size(config: Config) -> int:
    """Queries per lockstep round after the initial batch."""
    rest = config.label_budget - config.initial_labels
    return max(1, math.ceil(rest / config.lockstep_rounds))


def lockstep_queries(config: Config, timesteps: int) -> int:
    """Queries a lockstep session has asked once training reached ``timesteps``: the
    :func:`queries_allowed` schedule rounded down to whole rounds (the budget at the end).

    >>> cfg = Config(total_timesteps=10_000, label_budget=100, labels_done_at=1.0,
    ...              lockstep_rounds=5)
    >>> [lockstep_queries(cfg, t) for t in (0, 100, 2_500, 9_000, 10_000)]
    [25, 25, 55, 85, 100]
    """
    initial = config.initial_labels
    allowed = queries_allowed(config, timesteps, rl_started=True)
    if allowed >= config.label_budget:
        return config.label_budget
    size = lockstep_round_size(config)
    return initial + size * ((allowed - initial) // size)


def labeller_behind(config: Config, asked: int, labels: int) -> bool:
    """Whether the labeller is too far behind for RL to go on: more than
    ``Config.max_labels_behind`` asked queries wait for an answer, and more are to come
    (never in lockstep, where the turns keep labels and steps in step).

    >>> cfg = Config(label_budget=100, max_labels_behind=5, lockstep=False)
    >>> [labeller_behind(cfg, asked, 10) for asked in (15, 16, 100)]
    [False, True, False]
    """
    behind = config.max_labels_behind
    if behind is None or config.uses_lockstep:
        return False
    return asked - labels > behind and asked < config.label_budget
