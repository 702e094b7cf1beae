"""The label schedule: one place, pure functions of the config and the timestep."""

from __future__ import annotations

import doctest

import prefrl_nb.session.schedule as schedule
from prefrl_nb import Config
from prefrl_nb.session.schedule import lockstep_queries, lockstep_round_size, queries_allowed


def test_the_docstring_examples_hold() -> None:
    result = doctest.testmod(schedule)
    assert result.attempted >= 5 and result.failed == 0


def test_the_schedule_rises_to_the_budget_by_labels_done_at() -> None:
    cfg = Config(total_timesteps=50_000, label_budget=100, labels_done_at=0.9)
    counts = [queries_allowed(cfg, t, rl_started=True) for t in range(0, 50_001, 500)]
    assert counts[0] == cfg.initial_labels == 25
    assert all(a <= b for a, b in zip(counts, counts[1:], strict=False))
    assert queries_allowed(cfg, 40_000, rl_started=True) < 100
    assert queries_allowed(cfg, 45_000, rl_started=True) == 100
    # Decreasing rate: the first tenth of the horizon asks more than the last tenth.
    first = queries_allowed(cfg, 4_500, rl_started=True) - 25
    last = 100 - queries_allowed(cfg, 40_500, rl_started=True)
    assert first > 3 * last


def test_lockstep_asks_the_same_schedule_in_whole_rounds() -> None:
    cfg = Config(total_timesteps=300_000, label_budget=700, lockstep_rounds=20)
    size = lockstep_round_size(cfg)
    assert size == 27  # ceil(525 / 20)
    seen = sorted({lockstep_queries(cfg, t) for t in range(0, 300_001, 2048)})
    assert seen[0] == 175 and seen[-1] == 700
    assert all((n - 175) % size == 0 for n in seen[:-1])
    assert len(seen) <= cfg.lockstep_rounds + 1
    for t in range(0, 300_001, 4096):
        assert lockstep_queries(cfg, t) <= queries_allowed(cfg, t, rl_started=True)
