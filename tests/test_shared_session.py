"""A session on a PostgreSQL server shared by several labellers: pairs handed out once (twice
for a second opinion), leases that run out, kernels that join, and a runner that counts
everyone's answers. Every test runs against a real throwaway server."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

import prefrl_nb
from prefrl_nb import Config, Workbench
from prefrl_nb.data import handout
from prefrl_nb.data.errors import AlreadyAnsweredError, DatabaseError, NotADatabaseError
from prefrl_nb.data.segments import Segment
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.session.runner_lock import SessionBusyError
from prefrl_nb.teachers import PerfectTeacher
from tests.postgres_for_tests import Server
from tests.segments_for_tests import tiny_segment

TINY = dict(
    env_id="CartPole-v1", total_timesteps=3_072, label_budget=20, segment_length=10,
    algorithm_kwargs={"n_steps": 256, "batch_size": 64, "n_epochs": 2}, n_members=1,
    reward_hidden_sizes=(8,), child_processes=False, lockstep=False, eval_episodes=1,
    seed=0,
)


def scored(value: float) -> Segment:
    """A tiny segment whose true return is ``2 * value`` (a teacher can judge it)."""
    return dataclasses.replace(tiny_segment(value), true_rewards=np.full(2, value))


def a_session(url: str, pairs: int, **config: object) -> list[int]:
    """A session with ``pairs`` pending queries and no runner; returns their ids."""
    with PreferenceDB(url) as db:
        db.set_config(Config(**{**TINY, **config}).to_dict())  # type: ignore[arg-type]
        segs = [(scored(float(i)), scored(float(i) + 0.5), None, i) for i in range(pairs)]
        return [q.id for q in db.add_pairs(segs)]


def test_a_lease_hands_a_pair_to_one_labeller_until_it_runs_out(postgres: Server) -> None:
    url = postgres.url()
    q1, q2, q3 = a_session(url, 3)
    with PreferenceDB(url) as db:
        first = handout.lease_next(db, "human:ana", 0.5)
        assert first is not None and first.id == q1
        second = handout.lease_next(db, "human:bo", 60)
        assert second is not None and second.id == q2  # q1 is ana's
        assert set(handout.leases(db)) == {q1, q2} and handout.free_ids(db) == {q3}
        assert not handout.claim(db, "human:bo", q1, 60)
        time.sleep(0.7)  # ana's lease runs out: a closed laptop
        assert handout.claim(db, "human:bo", q1, 60)
        assert handout.taken_elsewhere(db, "human:ana", [q1, q3]) == {q1}  # bo's now
        # Ana answers anyway, before bo: it counts, and bo's answer is refused.
        db.answer(q1, "left", "human:ana")
        with pytest.raises(AlreadyAnsweredError):
            db.answer(q1, "right", "human:bo")
        assert q1 not in handout.leases(db)  # an answer ends its lease
        handout.release(db, "human:bo", [q2])
        assert handout.free_ids(db) == {q2, q3}


def test_a_second_opinion_goes_to_two_different_labellers(postgres: Server) -> None:
    url = postgres.url()
    with PreferenceDB(url) as db:
        db.set_config(Config(**TINY).to_dict())  # type: ignore[arg-type]
        a, b = tiny_segment(0.0), tiny_segment(1.0)
        copy1, copy2 = db.add_pairs([(a, b, 0.5, 0)], second_opinions=[True])
        assert (copy1.left_id, copy1.right_id) == (copy2.left_id, copy2.right_id)
        got = handout.lease_next(db, "human:ana", 60)
        assert got is not None and got.id == copy1.id
        assert handout.lease_next(db, "human:ana", 60) is None  # its twin is not for ana
        db.answer(copy1.id, "left", "human:ana")
        assert handout.lease_next(db, "human:ana", 60) is None  # answered it once already
        twin = handout.lease_next(db, "human:bo", 60)
        assert twin is not None and twin.id == copy2.id


def answered_flags(url: str) -> dict[int, bool]:
    """Each query's ``answered`` flag, read as the session's owner; checked against its
    comparisons (the truth the flag stands for) on the way."""
    import psycopg

    with psycopg.connect(url.split("?")[0], autocommit=True) as con:
        rows = con.execute(
            f"SELECT q.id, q.answered, EXISTS (SELECT 1 FROM prefrl_{url.rsplit('=', 1)[1]}"
            ".comparisons c WHERE c.query_id = q.id) FROM "
            f"prefrl_{url.rsplit('=', 1)[1]}.queries q ORDER BY q.id").fetchall()
    assert [flag for _, flag, _ in rows] == [truth for _, _, truth in rows], rows
    return {int(qid): bool(flag) for qid, flag, _ in rows}


def test_the_answered_flag_follows_answers_undos_and_second_opinions(
    postgres: Server, tmp_path: Path,
) -> None:
    url = postgres.url()
    with PreferenceDB(url) as db:
        db.set_config(Config(**TINY).to_dict())  # type: ignore[arg-type]
        copy1, copy2, other = db.add_pairs(
            [(scored(0.0), scored(1.0), None, 0), (scored(2.0), scored(3.0), None, 0)],
            second_opinions=[True, False])
        assert answered_flags(url) == {copy1.id: False, copy2.id: False, other.id: False}
        first = db.answer(copy1.id, "left", "human:ana")
        assert answered_flags(url) == {copy1.id: True, copy2.id: False, other.id: False}
        with pytest.raises(AlreadyAnsweredError):  # a refused answer changes nothing
            db.answer(copy1.id, "right", "human:bo")
        twin = handout.lease_next(db, "human:bo", 60)
        assert twin is not None and twin.id == copy2.id  # the second opinion, for bo
        second = db.answer(copy2.id, "right", "human:bo")
        assert answered_flags(url)[copy2.id] and db.num_queries(pending_only=True) == 1
        assert db.undo(first.id or 0) == copy1  # pending again, to be handed out again
        assert answered_flags(url) == {copy1.id: False, copy2.id: True, other.id: False}
        assert [q.id for q in db.pending_queries()] == [copy1.id, other.id]
        assert handout.lease_next(db, "human:bo", 60) == other  # bo answered copy1's twin
        again = handout.lease_next(db, "human:cleo", 60)
        assert again is not None and again.id == copy1.id
        db.answer(copy1.id, "equal", "human:cleo")
        db.undo(second.id or 0)
        db.add_comparison(other.left_id, other.right_id, "left", "human:dan")  # no query
        assert answered_flags(url) == {copy1.id: True, copy2.id: False, other.id: False}
        assert handout.free_ids(db) == {copy2.id}  # other is bo's lease
        exported = db.export(tmp_path / "export")
    # An import answers the queries it brings with their comparisons, in the same way.
    into = postgres.url()
    with PreferenceDB(into) as db:
        db.import_from(exported)
        assert len(db.comparisons()) == 2
    assert sorted(answered_flags(into).values()) == [True]


def test_labellers_asking_at_once_each_get_pairs_of_their_own(postgres: Server) -> None:
    url = postgres.url()
    ids = a_session(url, 300)
    script = textwrap.dedent("""
        import sys
        from prefrl_nb.data import handout
        from prefrl_nb.data.store import PreferenceDB
        db, who = PreferenceDB(sys.argv[1]), sys.argv[2]
        while (q := handout.lease_next(db, who, 60)) is not None:
            db.answer(q.id, "left", who)  # a pair leased twice would be refused here
            print(q.id, flush=True)
    """)
    # Processes, not threads: they lease and answer truly at once, as labellers do.
    procs = [subprocess.Popen([sys.executable, "-c", script, url, f"human:p{i}"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for i in range(5)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0] * 5, [err for _, err in outs]
    every = [int(x) for out, _ in outs for x in out.split()]
    assert sorted(every) == ids  # each pair to exactly one labeller, answered once
    assert all(out.split() for out, _ in outs)  # and every labeller got some


def test_a_killed_labellers_pairs_go_to_another_once_their_lease_ends(
    postgres: Server,
) -> None:
    url = postgres.url()
    ids = a_session(url, 4, lease_seconds=1.5)
    script = textwrap.dedent(f"""
        import time, prefrl_nb
        lab = prefrl_nb.join({url!r}, labeller="human:ana")
        first = lab.next_query(timeout=20)
        lab.answer(first.id, "left")
        print(first.id, flush=True)
        time.sleep(600)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        answered = int(proc.stdout.readline())  # type: ignore[union-attr]
        deadline = time.monotonic() + 20
        with PreferenceDB(url) as db:
            while len(handout.leases(db)) < 2 and time.monotonic() < deadline:
                time.sleep(0.05)  # ana's kernel keeps two pairs ready
            held = set(handout.leases(db))
            assert len(held) == 2 and all(w == "human:ana" for w, _ in
                                          handout.leases(db).values())
    finally:
        os.kill(proc.pid, signal.SIGKILL)  # a closed laptop, mid-session
        proc.wait()
    started = time.monotonic()
    with prefrl_nb.join(url, labeller="human:bo") as bo:
        got: list[int] = []
        while len(got) < 3 and time.monotonic() - started < 20:
            q = bo.next_query(timeout=0.5)
            if q is not None:
                got.append(q.id)
                bo.answer(q.id, "right")
        waited = time.monotonic() - started
        assert sorted(got) == sorted(set(ids) - {answered})  # ana's two included
        assert waited > 1.0  # not before ana's leases ran out
        print(f"ana's pairs went to bo {waited:.1f} s after her kernel died (lease 1.5 s)")
    with PreferenceDB(url) as db:
        assert db.pending_queries() == [] and handout.leases(db) == {}
        assert sorted(c.labeller for c in db.comparisons()) == ["human:ana"] + ["human:bo"] * 3


def test_two_joined_labellers_and_the_runner_share_one_session(
    postgres: Server, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.chdir(tmp_path)  # the runner's checkpoints go to the working folder
    url = postgres.url()
    # A short lease: the two pairs the lecturer's panel keeps on screen, unanswered once
    # its teacher stops, go to the students before long.
    cfg = Config(**{**TINY, "overlap": 0.25, "prefetch": 4,  # type: ignore[arg-type]
                    "render_clips": False, "lease_seconds": 3.0})
    started = time.monotonic()
    with Workbench(cfg, url) as wb:
        wb.start()
        with Workbench.open(url) as second, pytest.raises(SessionBusyError,
                                                          match="already running"):
            second.start()  # a second runner, on a connection of its own
        ana = prefrl_nb.join(url, labeller="teacher:ana")
        bo = prefrl_nb.join(url, labeller="teacher:bo")
        ana.teach(PerfectTeacher(), interval=0.05)
        bo.teach(PerfectTeacher(), interval=0.05)
        # The lecturer labels too, in the runner's own panel (a teacher clicking for them).
        panel = wb.panel(labeller="human:lecturer", auto_teacher="")
        panel.set_teacher(PerfectTeacher(), n=2, pace=0.3)
        try:
            # RL starts after the first 5 labels: the runner's 2 alone would never do.
            assert wb.wait(finished=True, timeout=120, progress=False)
            assert wb.status().timesteps == cfg.total_timesteps
            status = ana.status()
            assert status.own_labels == ana.my_answers() > 0
            assert panel.error_texts == []
        finally:
            panel.close()
            ana.close()
            bo.close()
        wb.stop()
        comps = wb.db.comparisons()
        table = {r.labeller: r for r in wb.labellers()}
        reward = prefrl_nb.load_reward(url)  # from the server's index of the runner's files
        assert isinstance(reward, prefrl_nb.RewardModel)
        queries = {q: wb.db.get_query(q) for q in {c.query_id for c in comps}}
    took = time.monotonic() - started
    assert list(tmp_path.glob("*.ckpt/policy_latest.zip"))
    by_query = defaultdict(list)
    by_pair = defaultdict(list)
    for c in comps:
        by_query[c.query_id].append(c.labeller)
        by_pair[(c.left_id, c.right_id)].append(c.labeller)
    assert all(len(who) == 1 for who in by_query.values())  # no query answered twice
    assert all(len(who) <= 2 and len(set(who)) == len(who) for who in by_pair.values())
    twice = [p for p, who in by_pair.items() if len(who) == 2]
    assert twice  # second opinions, each from two labellers
    who = {c.labeller for c in comps}
    assert {"teacher:ana", "teacher:bo", "teacher:perfect"} <= who
    assert all(queries[c.query_id].timestep == c.timestep for c in comps)
    assert sum(r.answers for r in table.values()) == len(comps)
    assert sum(r.shared for r in table.values()) == 2 * len(twice)
    assert any(r.model_agreement is not None for r in table.values())
    print(f"{len(comps)} answers ({len(twice)} pairs twice) by {sorted(who)} in {took:.1f} s")


def test_clear_errors_for_a_url_that_leads_nowhere(postgres: Server) -> None:
    with pytest.raises(ValueError, match=r"names no session: add \?session=NAME"):
        PreferenceDB(postgres.base_url)
    with pytest.raises(ValueError, match="session name 'Bad-Name'"):
        PreferenceDB(postgres.base_url + "?session=Bad-Name")
    with pytest.raises(DatabaseError, match="no session 'nobody' .*check session="):
        prefrl_nb.join(postgres.url("nobody"), labeller="human:ana")
    with pytest.raises(DatabaseError, match="create the database first"):
        PreferenceDB(postgres.base_url.replace("/postgres", "/nodb") + "?session=s")
    with pytest.raises(DatabaseError, match="cannot reach the PostgreSQL server"):
        PreferenceDB("postgresql://prefrl@127.0.0.1:1/postgres?session=s")
    with pytest.raises(ValueError, match="join takes the URL of a session on a PostgreSQL"):
        prefrl_nb.join("runs/s.sqlite", labeller="human:ana")


def test_a_labeller_is_told_when_no_runner_or_no_server_is_there_and_goes_on_after(
    postgres: Server,
) -> None:
    from prefrl_nb.joining import RUNNER_AWAY, SERVER_AWAY
    from prefrl_nb.ui.status import waiting_text

    url = postgres.url()
    ids = a_session(url, 30)
    with prefrl_nb.join(url, labeller="teacher:ana") as ana:
        assert ana.status().phase == RUNNER_AWAY  # pairs asked already can be judged
        assert "runner is not running" in waiting_text(ana.status())
        ana.teach(PerfectTeacher(), interval=0.02)
        assert ana.wait(answers=5, timeout=20)
        postgres.stop()  # a server restart, mid-session
        try:
            deadline = time.monotonic() + 20
            while ana.status().phase != SERVER_AWAY and time.monotonic() < deadline:
                time.sleep(0.1)
            assert "cannot be reached" in waiting_text(ana.status())
        finally:
            postgres.start()
        assert ana.wait(answers=len(ids), timeout=60)  # it reconnected by itself
        assert ana.status().phase == RUNNER_AWAY and ana._error is None
    with PreferenceDB(url) as db:
        assert sorted(c.query_id or 0 for c in db.comparisons()) == ids  # each once


def test_a_schema_that_is_not_a_session_is_left_alone(postgres: Server) -> None:
    import psycopg

    with psycopg.connect(postgres.base_url, autocommit=True) as con:
        con.execute("CREATE SCHEMA prefrl_someone_elses")
        con.execute("CREATE TABLE prefrl_someone_elses.t (x int)")
    with pytest.raises(NotADatabaseError, match="is not a prefrl-nb session"):
        PreferenceDB(postgres.url("someone_elses"))


def test_a_joined_labellers_panel_answers_under_its_name_without_training_controls(
    postgres: Server,
) -> None:
    url = postgres.url()
    ids = a_session(url, 6, render_clips=False)
    with prefrl_nb.join(url, labeller="human:ana") as ana:
        panel = ana.panel(auto_teacher="perfect")  # the teacher clicks, as in a notebook
        try:
            assert panel.pause_button.layout.display == "none"
            assert panel.stop_button.layout.display == "none"
            assert ana.wait(answers=len(ids), timeout=30)
            panel.refresh()
            assert "6 / 20 (6 yours)" in panel.status_line.value
            assert panel.error_texts == []
        finally:
            panel.close()
    with PreferenceDB(url) as db:
        assert [c.labeller for c in db.comparisons()] == ["human:ana"] * 6


def test_a_joined_labeller_renders_the_clips_in_its_own_kernel(postgres: Server) -> None:
    from tests.clips_for_tests import record

    url = postgres.url()
    with PreferenceDB(url) as db:
        db.set_config(Config(**{**TINY, "clip_size": (48, 32)}).to_dict())  # type: ignore[arg-type]
        db.add_pairs([(record("CartPole-v1", 6, seed=1, mujoco=False),
                       record("CartPole-v1", 6, seed=2, mujoco=False), 0.5, 0)])
    with prefrl_nb.join(url, labeller="human:ana") as ana:
        assert ana.next_query(timeout=1, with_clips=True) is None  # no viewer: no clips
        ana.add_viewer()  # the panel does this
        q = ana.next_query(timeout=30, with_clips=True)
        assert q is not None and q.clips_unavailable is None
        assert q.left_clip is not None and q.right_clip is not None
        assert q.left_clip[4:8] == b"ftyp" and q.fps == 4.0  # MP4, at 6 steps / 1.5 s
        assert q.true_preference in ("left", "right", "equal")
        ana.remove_viewer()


def test_new_pairs_reach_a_waiting_labeller_at_once(postgres: Server) -> None:
    url = postgres.url()
    a_session(url, 0)
    with prefrl_nb.join(url, labeller="human:ana") as ana, PreferenceDB(url) as runner:
        assert ana.next_query(timeout=1.0) is None  # nothing yet: its thread waits
        took = []
        for i in range(3):
            time.sleep(0.3)
            (q,) = runner.add_pairs([(scored(float(i)), scored(i + 0.5), None, i)])
            started = time.monotonic()
            got = ana.next_query(timeout=10)
            took.append(time.monotonic() - started)
            assert got is not None and got.id == q.id
            ana.answer(got.id, "left")
        print("new pair → labeller:", ", ".join(f"{1000 * t:.0f} ms" for t in took))
        # Announced by NOTIFY: well inside the labeller's 2 s between looks at the pool.
        assert max(took) < 1.0


def test_a_killed_runner_frees_the_session_and_its_labellers_are_told(
    postgres: Server,
) -> None:
    from prefrl_nb.joining import RUNNER_AWAY
    from prefrl_nb.session.runner_lock import ServerRunnerLock, runner_running

    url = postgres.url()
    a_session(url, 2)
    script = textwrap.dedent(f"""
        import time
        from prefrl_nb.data.store import PreferenceDB
        from prefrl_nb.session.runner_lock import ServerRunnerLock
        lock = ServerRunnerLock(PreferenceDB({url!r}))
        lock.acquire()
        print("held", flush=True)
        time.sleep(600)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "held"
        with PreferenceDB(url) as db:
            assert runner_running(db)
            with pytest.raises(SessionBusyError, match=f"running in prefrl-nb runner {proc.pid}@"):
                ServerRunnerLock(db).acquire()  # named, with its process id
            with prefrl_nb.join(url, labeller="human:ana") as ana:
                assert ana.status().phase != RUNNER_AWAY
                os.kill(proc.pid, signal.SIGKILL)  # the runner's kernel dies
                proc.wait()
                deadline = time.monotonic() + 10
                while runner_running(db) and time.monotonic() < deadline:
                    time.sleep(0.05)
                assert not runner_running(db)  # the server dropped its lock
                time.sleep(2.5)  # the labeller's next look
                assert ana.status().phase == RUNNER_AWAY
            lock = ServerRunnerLock(db)
            lock.acquire()  # a new runner may start
            lock.release()
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
