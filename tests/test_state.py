"""The session's state owner: an error is never hidden, series are read whole."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from prefrl_nb.session.state import SessionState


def test_an_error_stays_visible_whatever_other_threads_set_afterwards() -> None:
    state = SessionState()
    go = threading.Event()

    def keep_setting_phases() -> None:
        go.wait()
        for i in range(20_000):
            state.set_phase("training" if i % 2 else "collecting")

    threads = [threading.Thread(target=keep_setting_phases) for _ in range(3)]
    for t in threads:
        t.start()
    go.set()
    assert state.fail("fit", "Traceback: boom")
    for t in threads:
        t.join()
    assert state.phase == "error"
    assert state.progress().error is not None and "boom" in state.progress().error


def test_the_first_error_is_kept() -> None:
    state = SessionState()
    assert state.fail("rl", "first")
    assert not state.fail("teacher", "second")
    assert state.error == "error in the rl worker:\nfirst"


def test_unknown_phases_are_refused() -> None:
    state = SessionState()
    with pytest.raises(ValueError, match="unknown phase"):
        state.set_phase("errored")
    with pytest.raises(ValueError, match="fail"):
        state.set_phase("error")


def test_series_are_copied_whole_while_workers_append() -> None:
    state = SessionState()
    stop = threading.Event()

    def append() -> None:
        t = 0
        while not stop.is_set():
            t += 1
            state.report_timesteps(t)
            state.add_return(float(t))
            state.add_segment_returns(np.array([1.0]), np.array([2.0]))
            state.labels_changed(t)

    writer = threading.Thread(target=append)
    writer.start()
    try:
        for _ in range(2_000):
            series = state.series()  # a deque mutated while copied would raise here
            assert series.segment_returns.shape[1] == 2
            if series.returns:
                assert series.returns[-1][0] >= series.returns[0][0]
    finally:
        stop.set()
        writer.join()


def test_counters_and_saved_series() -> None:
    state = SessionState(labels=3, queries_made=4, timesteps=10,
                         returns=[(5, 1.0)], label_history=[(0, 3)])
    state.query_asked()
    state.labels_changed(4)
    state.human_answered(True)
    state.human_answered(False)
    p = state.progress()
    assert (p.labels, p.queries_made, p.timesteps) == (4, 5, 10)
    assert p.human_agreement == pytest.approx(0.5)
    assert p.last_true_return == 1.0
    saved = state.saved()
    assert saved["label_history"] == [(0, 3), (10, 4)]
    assert saved["timesteps"] == 10


def test_the_segment_correlation_follows_the_segments_added() -> None:
    state = SessionState()
    assert state.segment_correlation() is None  # no segments yet
    rng = np.random.default_rng(0)
    true = rng.normal(size=50)
    state.add_segment_returns(true + 0.1 * rng.normal(size=50), true)
    first = state.segment_correlation()
    assert first is not None and first > 0.95
    assert state.segment_correlation() == first  # nothing added: the same value
    # Many segments whose prediction is the opposite of the truth outweigh the first.
    more = rng.normal(size=250)
    state.add_segment_returns(-more, more)
    later = state.segment_correlation()
    assert later is not None and later < 0.0
    pairs = state.series().segment_returns
    assert later == pytest.approx(np.corrcoef(pairs[:, 0], pairs[:, 1])[0, 1])


def test_outside_a_kernel_ipython_is_not_imported_to_find_that_out() -> None:
    import subprocess
    import sys

    code = ("import sys; from prefrl_nb.session.blocking import in_kernel; "
            "assert not in_kernel(); assert 'IPython' not in sys.modules, 'imported'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
