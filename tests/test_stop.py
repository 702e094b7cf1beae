"""Stop means stop: ``Workbench.stop`` ends a reward fit in progress, in a child process or
in a thread, and returns within a couple of seconds; nothing acknowledged is lost."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest

from prefrl_nb import Workbench
from prefrl_nb.session.child import Child
from prefrl_nb.teachers import PerfectTeacher
from tests.test_workbench import line_config, prefrl_threads

# A reward fit made slow on purpose: three 512-wide layers per member on 50-step segments,
# every one of the initial fit's 100 epochs run (a few tenths of a second each on one core),
# so that the fit is certainly in progress when stop() comes.
SLOW_FIT = dict(reward_hidden_sizes=(512, 512, 512), segment_length=50, label_budget=40,
                fit_patience=None, total_timesteps=20_000, lockstep=False)


@pytest.mark.parametrize("child_processes", [True, False], ids=["child", "thread"])
def test_stop_ends_a_fit_in_progress_within_seconds(
    tmp_path: Path, child_processes: bool,
) -> None:
    db = tmp_path / "slow.sqlite"
    wb = Workbench(line_config(child_processes=child_processes, **SLOW_FIT), db)
    wb.start()
    wb.teach(PerfectTeacher())
    initial = round(wb.config.label_budget * wb.config.initial_label_fraction)
    assert wb.wait(labels=initial, timeout=120, progress=False)
    time.sleep(3.0)  # the initial fit has begun (it takes well over a minute)
    assert wb.status().fit is None and wb.status().phase == "waiting_for_labels"
    answered = wb.num_labels()
    started = time.monotonic()
    wb.stop(timeout=10.0)
    seconds = time.monotonic() - started
    print(f"stop() took {seconds:.2f} s")
    # Well under a second alone (0.13 to 0.18 s measured); a loaded machine (the other
    # test worker running a notebook) may double it.
    assert seconds < 5.0, f"stop() took {seconds:.1f} s"
    assert prefrl_threads() == []  # no thread, no child process left
    assert wb.status().phase == "stopped" and wb.status().fit is None  # discarded, not saved
    wb.close()
    # Every acknowledged answer is in the database, and the session opens again.
    with Workbench.open(db, env_factory=line_config().env_factory) as again:
        assert again.num_labels() == answered >= initial
        assert again.reward_model is None


def test_a_request_given_up_on_does_not_answer_the_next_one() -> None:
    """A caller that stops waiting leaves the child busy; the next request waits for that
    work to end and gets its own reply, not the old one."""
    child = Child("prefrl-test", "sleeping", _Sleeper, ())
    try:
        stop = threading.Event()
        threading.Timer(0.3, stop.set).start()
        assert child.call(1.5, stop) == (False, None)  # given up on: the child sleeps on
        stopped = threading.Event()
        stopped.set()
        assert child.call(0.0, stopped) == (False, None)  # still busy, and stopped: at once
        assert child.call(0.01) == (True, 0.01)  # its own reply, after the old one
    finally:
        child.close()


class _Sleeper:
    def __call__(self, seconds: float) -> float:
        time.sleep(seconds)
        return seconds
