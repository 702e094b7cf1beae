"""The runner rides out a restart of its PostgreSQL server: a real throwaway cluster, stopped
and started again under a running session with a joined labeller, and a real SB3 agent on
CartPole. Nothing acknowledged is lost, the status says what happened, and a server away
for too long stops the runner cleanly, with a message that says how to go on."""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import pytest
from stable_baselines3 import PPO

import prefrl_nb
from prefrl_nb import Config, Workbench
from prefrl_nb.data.errors import AlreadyAnsweredError, ServerAwayError
from prefrl_nb.data.segments import Comparison
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.joining import SERVER_AWAY, Labeller
from prefrl_nb.session.labellers import TeacherThread
from prefrl_nb.session.outage import ServerWatch
from prefrl_nb.session.runner_lock import ServerRunnerLock, SessionBusyError, runner_running
from prefrl_nb.teachers import PerfectTeacher
from prefrl_nb.workbench import WorkbenchError
from tests.postgres_for_tests import Server

SESSION = dict(
    env_id="CartPole-v1", total_timesteps=12_288, label_budget=24, segment_length=10,
    algorithm_kwargs={"n_steps": 256, "batch_size": 64, "n_epochs": 2}, n_members=1,
    reward_hidden_sizes=(8,), lockstep=False, eval_episodes=1, render_clips=False,
    checkpoint_every=1.0, seed=0,
)
OUTAGE_S = 7.0
"""How long the server stays stopped in the restart test."""


def until(condition: Callable[[], bool], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.1)
    return True


class Acknowledged:
    """A synthetic teacher answering through a joined labeller, keeping every answer the
    labeller acknowledged (``answer`` returned); answers the server did not take are given
    again once it is back."""

    def __init__(self, labeller: Labeller) -> None:
        self.labeller = labeller
        self.answers: list[tuple[float, Comparison]] = []  # (monotonic time, comparison)
        self.errors: list[str] = []
        self._done = threading.Event()
        self._thread = TeacherThread(
            PerfectTeacher(), take=labeller.next_query, answer=self._answer, n=None,
            interval=0.02, running=lambda: not self._done.is_set(),
            on_error=self.errors.append)

    def _answer(self, query_id: int, label: str, **_: object) -> Comparison | None:
        while not self._done.is_set():
            try:
                comparison = self.labeller.answer(query_id, label)
            except AlreadyAnsweredError:
                return None  # committed as the connection dropped: never acknowledged
            except ServerAwayError:
                time.sleep(0.5)
                continue
            self.answers.append((time.monotonic(), comparison))
            return comparison
        return None

    def stop(self) -> None:
        self._done.set()
        self._thread.stop()


def pending(wb: Workbench) -> str:
    """What a session waits for, for a failed assertion's message."""
    from prefrl_nb.data import handout

    return (f"{wb.status()}; unanswered queries {[q.id for q in wb.db.pending_queries()]}, "
            f"leases {handout.leases(wb.db)}")


def check_every_acknowledged_answer_is_stored_once(url: str, acked: Acknowledged) -> int:
    with PreferenceDB(url) as db:
        stored = {c.id: c for c in db.comparisons()}
    assert all(n == 1 for n in Counter(c.query_id for c in stored.values()).values())
    for _, c in acked.answers:
        assert c.id in stored, f"acknowledged answer {c} is not in the database"
        s = stored[c.id]
        assert (s.query_id, s.label, s.labeller) == (c.query_id, c.label, c.labeller)
    return len(stored)


def test_a_restart_of_the_server_mid_session_is_ridden_out(
    postgres: Server, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    caplog: pytest.LogCaptureFixture,
) -> None:
    monkeypatch.chdir(tmp_path)  # the runner's checkpoints go to the working folder
    caplog.set_level(logging.INFO, logger="prefrl_nb.session.outage")
    url = postgres.url()
    # Fits in the fit process, which reads the labels from the server itself.
    cfg = Config(**{**SESSION, "child_processes": True})  # type: ignore[arg-type]
    started = time.monotonic()
    with Workbench(cfg, url) as wb:
        wb.start()
        ana = prefrl_nb.join(url, labeller="teacher:ana")
        acked = Acknowledged(ana)
        wb.teach(PerfectTeacher(), interval=0.2)  # the runner's kernel labels too
        try:
            # Mid-session: the agent trains on r̂, and most labels are still to come.
            assert until(lambda: wb.status().phase == "training" and wb.status().labels >= 8,
                         120), wb.status()
            before = wb.status()
            assert before.labels < cfg.label_budget and before.server_away is None
            labeller_saw: list[str] = []
            # A labeller's status may wait for the server itself: looked at in a thread.
            looking = threading.Thread(target=lambda: until(
                lambda: labeller_saw.append(ana.status().phase) or SERVER_AWAY in labeller_saw,
                OUTAGE_S), daemon=True)
            postgres.stop()
            stopped = time.monotonic()
            looking.start()
            runner_said = None
            try:
                while time.monotonic() - stopped < OUTAGE_S:
                    runner_said = wb.status().server_away or runner_said
                    time.sleep(0.1)
                during = wb.status()
            finally:
                postgres.start()
                restarted = time.monotonic()
            looking.join(10)
            assert runner_said is not None and "cannot be reached since" in runner_said
            assert "goes on by itself when it is back" in runner_said
            assert SERVER_AWAY in labeller_saw, labeller_saw  # ana's panel said so too
            assert during.error is None and during.running, during.error
            assert during.timesteps > before.timesteps  # the agent trained on meanwhile
            assert until(lambda: wb.status().server_away is None, 30)  # back: cleared
            back = time.monotonic()
            assert wb.wait(finished=True, timeout=180, progress=False), wb.status()
            assert until(lambda: wb.status().labels == cfg.label_budget, 60), pending(wb)
            final = wb.status()
            assert final.error is None and final.timesteps == cfg.total_timesteps
        finally:
            wb.teach(None)
            acked.stop()
            ana.close()
        assert acked.errors == []
    took = time.monotonic() - started
    stored = check_every_acknowledged_answer_is_stored_once(url, acked)
    assert stored == cfg.label_budget
    with PreferenceDB(url) as db:
        assert {c.labeller for c in db.comparisons()} == {"teacher:ana", "teacher:perfect"}
    assert any(t < stopped for t, _ in acked.answers)  # acknowledged before the outage
    assert any(t > restarted for t, _ in acked.answers)  # and after: ana reconnected
    lost = [r for r in caplog.records if "cannot be reached" in r.getMessage()]
    assert len(lost) == 1 and lost[0].levelno == logging.WARNING  # once, not per retry
    assert any("is back after" in r.getMessage() for r in caplog.records)
    print(f"server stopped {restarted - stopped:.1f} s, runner back {back - restarted:.1f} s "
          f"after its start; {stored} answers, session {took:.1f} s")


def test_a_server_away_too_long_stops_the_runner_and_the_session_goes_on_after(
    postgres: Server, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)
    url = postgres.url()
    cfg = Config(**{**SESSION, "child_processes": False,  # type: ignore[arg-type]
                    "server_away_seconds": 2.0, "total_timesteps": 8192})
    wb = Workbench(cfg, url).start()
    ana = prefrl_nb.join(url, labeller="teacher:ana")
    acked = Acknowledged(ana)
    try:
        assert until(lambda: wb.status().phase == "training" and wb.status().labels >= 8
                     and wb.db.latest_checkpoint("policy") is not None, 120), wb.status()
        # RL held meanwhile: on a quiet machine CartPole's steps would all be taken within
        # the 2 s, and the reopened session would have nothing left to do.
        wb.pause()
        before = wb.status()
        postgres.stop()
        stopped = time.monotonic()
        try:
            with pytest.raises(WorkbenchError) as err:
                wb.wait(finished=True, timeout=60, progress=False)
            took = time.monotonic() - stopped
            message = str(err.value)
            assert "could not be reached for" in message
            assert "Config.server_away_seconds = 2" in message
            assert f"Workbench.open(url).start() (url: {url})" in message
            assert took >= 2.0
            t0 = time.monotonic()
            wb.stop()  # while it is still away: nothing waits for it
            assert time.monotonic() - t0 < 10
            assert not wb.status().running and wb.status().phase == "error"
        finally:
            postgres.start()
        # The policy as the runner stopped is in its file; the index names the file.
        policy = wb.checkpoints.policy_path()
        assert policy is not None
        saved_steps = PPO.load(policy, device="cpu").num_timesteps
        assert saved_steps >= before.timesteps
        wb.db.close()
        again = Workbench.open(url)
        indexed = again.status().timesteps  # as the last checkpoint recorded them
        again.start()
        try:
            # It goes on from the policy saved as it stopped.
            assert until(lambda: again.status().timesteps != indexed, 60)
            assert again.status().timesteps >= saved_steps
            assert again.wait(finished=True, timeout=180, progress=False), again.status()
            assert until(lambda: again.status().labels == cfg.label_budget, 60), (
                f"{pending(again)}; ana's errors {acked.errors}")
            assert again.status().error is None
        finally:
            again.close()
    finally:
        acked.stop()
        ana.close()
    assert acked.errors == []
    assert check_every_acknowledged_answer_is_stored_once(url, acked) == cfg.label_budget
    assert any(t < stopped for t, _ in acked.answers)
    print(f"the runner stopped {took:.1f} s after the server did (limit 2 s)")


def test_the_runner_lock_is_taken_again_after_a_restart_unless_another_runner_took_it(
    postgres: Server,
) -> None:
    url = postgres.url()
    with PreferenceDB(url) as db, PreferenceDB(url) as elsewhere:
        mine = ServerRunnerLock(db)
        mine.acquire()
        assert mine.keep() is False  # held all along
        postgres.stop()
        try:
            with pytest.raises(ServerAwayError):
                mine.keep()
            assert not mine.held  # the server dropped it with its connection
        finally:
            postgres.start()
        assert mine.keep() is True and mine.held and runner_running(db)
        postgres.stop()
        postgres.start()
        theirs = ServerRunnerLock(elsewhere)
        theirs.acquire()  # another runner starts while this one's lock is gone
        try:
            with pytest.raises(SessionBusyError, match="another runner took the session: "
                               "prefrl-nb runner .* stopped without saving"):
                mine.keep()
        finally:
            theirs.release()


def test_the_fit_process_says_the_server_is_away_and_fits_once_it_is_back(
    postgres: Server,
) -> None:
    import gymnasium as gym
    import numpy as np

    from prefrl_nb.reward.ensemble import RewardEnsemble
    from prefrl_nb.session.fit_process import FitProcess
    from tests.segments_for_tests import tiny_segment

    url = postgres.url()
    with PreferenceDB(url) as db:
        pairs = [(tiny_segment(float(i)), tiny_segment(i + 0.5), None, i) for i in range(6)]
        for q in db.add_pairs(pairs):
            db.answer(q.id, "right", "teacher:ana")
    box = gym.spaces.Box(-np.inf, np.inf, (2,), np.float32)
    kwargs = {"observation_space": box, "action_space": gym.spaces.Box(-1, 1, (1,), np.float32),
              "n_members": 1, "hidden_sizes": (8,)}
    state = RewardEnsemble(**kwargs).state_dict()  # type: ignore[arg-type]
    rng = np.random.default_rng(0).bit_generator.state
    process = FitProcess(url, kwargs, False)
    try:
        stop = threading.Event()
        assert process.fit(state, rng, None, stop) is not None  # it reads the server itself
        postgres.stop()
        try:
            with pytest.raises(ServerAwayError, match="PostgreSQL server"):
                process.fit(state, rng, None, stop)
        finally:
            postgres.start()
        result = process.fit(state, rng, None, stop)  # a fresh pool there: at once
        assert result is not None and result.labels == 6
    finally:
        process.close()


def test_the_watch_says_once_when_the_server_went_away_and_when_it_is_back(
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO, logger="prefrl_nb.session.outage")
    watch = ServerWatch("postgresql://h/db?session=s", limit_s=60)
    assert watch.notice() is None and watch.call(lambda: 1, None) == 1
    calls: list[int] = []

    def flaky() -> int:
        calls.append(1)
        if len(calls) < 3:
            raise ServerAwayError("the server did not answer")
        return len(calls)

    # Without the watch's own thread, a caller tries again itself, every RETRY_S.
    assert watch.call(flaky, threading.Event()) == 3
    assert watch.notice() is None  # it answered: back
    messages = [r.getMessage() for r in caplog.records]
    assert len([m for m in messages if "cannot be reached" in m]) == 1
    assert len([m for m in messages if "is back after" in m]) == 1
    watch.lost(ServerAwayError("down"))
    notice = watch.notice()
    assert notice is not None and notice.startswith("the database server cannot be reached "
                                                    "since 0 s; the session goes on by itself")
    assert "stops after 60 s away" in notice
    stop = threading.Event()
    stop.set()
    assert watch.call(lambda: 1, stop) is None  # stopping while it is away: nothing waits
    assert watch.call(lambda: 1, None) is None
