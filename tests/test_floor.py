"""The floor: beside a training agent, the session's other threads work between its rollouts."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import pytest

from prefrl_nb import Config, Workbench
from prefrl_nb.session import floor as floor_module
from prefrl_nb.session.asking import QueryMaker
from prefrl_nb.session.fitting import RewardFitter
from prefrl_nb.session.floor import Floor
from prefrl_nb.teachers import PerfectTeacher


def _in_thread(fn: Any) -> threading.Thread:
    thread = threading.Thread(target=fn, daemon=True)
    thread.start()
    return thread


def test_a_turn_waits_for_the_agents_next_boundary_which_waits_for_the_turn() -> None:
    floor = Floor()
    floor.claim()
    ran: list[tuple[str, bool]] = []

    def work() -> None:
        with floor.turn():
            time.sleep(0.05)
            ran.append(("turn", floor.open))

    thread = _in_thread(work)
    time.sleep(0.2)
    assert ran == [], "a turn ran while the agent held the floor"
    floor.between_rollouts()
    ran.append(("agent", floor.open))
    # The turn ran while the agent stood at the boundary, and the agent went on after it.
    assert ran == [("turn", True), ("agent", False)]
    thread.join(1.0)
    assert floor.boundaries == 1 and floor.turns_waited == 1


def test_a_boundary_with_no_thread_waiting_opens_nothing() -> None:
    floor = Floor()
    floor.claim()
    t0 = time.monotonic()
    floor.between_rollouts()
    assert time.monotonic() - t0 < 0.05
    assert floor.boundaries == 0


def test_turns_run_at_once_when_the_agent_does_not_train_or_waits() -> None:
    floor = Floor()
    with floor.turn():  # not claimed yet: the agent is not training
        pass
    floor.claim()
    with floor.released():  # the agent waits for the labeller
        assert not floor.held
        with floor.turn():
            pass
    assert floor.held
    floor.release()  # training ended
    with floor.turn():
        pass
    assert floor.turns_waited == 0


def test_a_waiting_turn_goes_when_the_agent_stops_training() -> None:
    floor = Floor()
    floor.claim()
    done = threading.Event()

    def work() -> None:
        with floor.turn():
            done.set()

    _in_thread(work)
    time.sleep(0.1)
    assert not done.is_set()
    floor.release()
    assert done.wait(1.0)


def test_the_bypass_lets_turns_through_while_the_agent_trains() -> None:
    viewer = [True]
    floor = Floor(bypass=lambda: viewer[0])
    floor.claim()
    with floor.turn():  # a person watches: the next pair comes first
        pass
    assert floor.turns_waited == 0


def test_no_wait_is_unbounded(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(floor_module, "TURN_WAIT_S", 0.2)
    monkeypatch.setattr(floor_module, "BOUNDARY_WAIT_S", 0.2)
    floor = Floor()
    floor.claim()
    t0 = time.monotonic()
    with floor.turn():  # the agent never comes to a boundary
        waited = time.monotonic() - t0
        assert 0.15 < waited < 1.0
        # ... and a boundary whose turn does not end lets the agent go on.
        floor._queued += 1  # as if another thread were waiting
        t1 = time.monotonic()
        floor.between_rollouts()
        assert time.monotonic() - t1 < 1.0
        floor._queued -= 1


def test_beside_a_training_agent_queries_and_fits_are_made_between_its_rollouts(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Where each pair is chosen and each fit published: while the agent trained, only
    # with the agent standing at a rollout boundary (the floor open).
    seen: list[tuple[str, bool, bool]] = []
    floors: list[Floor] = []
    choose, publish = QueryMaker._choose, RewardFitter._publish_fit

    def where(what: str) -> None:
        if floors:
            seen.append((what, floors[0].held, floors[0].open))

    def spy_choose(self: QueryMaker, *a: Any, **k: Any) -> Any:
        where("ask")
        return choose(self, *a, **k)

    def spy_publish(self: RewardFitter, *a: Any, **k: Any) -> None:
        where("fit")
        publish(self, *a, **k)

    monkeypatch.setattr(QueryMaker, "_choose", spy_choose)
    monkeypatch.setattr(RewardFitter, "_publish_fit", spy_publish)
    cfg = Config(env_id="CartPole-v1", total_timesteps=8_192, label_budget=60, seed=0,
                 render_clips=False, lockstep=False, initial_label_fraction=0.1,
                 labels_done_at=0.8, eval_episodes=1,
                 algorithm_kwargs={"n_steps": 512, "batch_size": 64, "n_epochs": 2})
    with Workbench(cfg, tmp_path / "s.sqlite") as wb:
        wb.start()
        assert wb._floor is not None
        floors.append(wb._floor)
        wb.teach(PerfectTeacher(), interval=0.02)
        assert wb.wait(finished=True, timeout=300), wb.status()
        labels = wb.num_labels()
    training = [(what, is_open) for what, held, is_open in seen if held]
    assert {what for what, _ in training} == {"ask", "fit"}, seen
    assert all(is_open for _, is_open in training), training
    assert floors[0].boundaries >= 4
    assert labels >= 40, "the labeller was kept waiting for pairs"
