"""bench.first_learning: labels a person answers before the agent passes half its final."""

from __future__ import annotations

import dataclasses
from typing import Any

from bench.first_learning import first_learning, table
from prefrl_nb import Config


def row(**kw: Any) -> dict[str, Any]:
    cfg = Config(env_id="CartPole-v1", total_timesteps=10_000, label_budget=100,
                 labels_done_at=1.0, lockstep=True, lockstep_rounds=5)
    base: dict[str, Any] = dict(
        env="CartPole-v1", steps=10_000, labels=100, seed=0, variant="prefrl",
        config=dataclasses.asdict(cfg), final_return=100.0,
        eval_curve=[[2_000, 10.0], [5_000, 60.0], [10_000, 100.0]])
    return {**base, **kw}


def test_the_labels_asked_by_the_first_evaluation_past_half_follow_the_schedule() -> None:
    got = first_learning(row())
    # 25 first; by step 5,000, 25 + ⌈75·√0.5⌉ = 79 allowed, asked in rounds of 15: 70.
    assert got == {"steps": 5_000, "labels": 70, "initial": 25, "person_minutes": 3.5,
                   "first_batch_minutes": 1.25}
    # Half reached at the first evaluation: 25 + ⌈75·√0.2⌉ = 59 allowed by step 2,000, 55 asked.
    assert first_learning(row(eval_curve=[[2_000, 50.0]]))["labels"] == 55  # type: ignore[index]


def test_rows_that_cannot_say_are_left_out() -> None:
    asynchronous = row()
    asynchronous["config"] = {**asynchronous["config"], "lockstep": False}
    for r in (asynchronous, row(error="RuntimeError: boom"), row(final_return=-5.0),
              row(eval_curve=[]), row(eval_curve=[[2_000, 10.0]]), row(config=None)):
        assert first_learning(r) is None, r
    lines = table([("some", [row(), row(seed=1, final_return=120.0), row(labels=0)])])
    body = [x for x in lines if x.startswith("| CartPole-v1")]
    assert len(body) == 1 and "| 2 |" in body[0] and "70 [70–70]" in body[0], body
