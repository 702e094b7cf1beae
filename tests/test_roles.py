"""A labeller's role on a shared session: it reads the session and answers under its own
name; every other write is refused, clearly. Against a real throwaway server."""

from __future__ import annotations

import psycopg
import pytest

import prefrl_nb
from prefrl_nb import Config
from prefrl_nb.data import handout
from prefrl_nb.data.errors import DatabaseError, PermissionDeniedError
from prefrl_nb.data.roles import add_labeller
from prefrl_nb.data.store import PreferenceDB
from tests.postgres_for_tests import Server
from tests.segments_for_tests import tiny_segment
from tests.test_shared_session import TINY, answered_flags


def test_a_labellers_role_answers_as_itself_and_nothing_else(postgres: Server) -> None:
    url = postgres.url()
    with PreferenceDB(url) as owner:
        owner.set_config(Config(**TINY).to_dict())  # type: ignore[arg-type]
        q1, q2, q3 = owner.add_pairs([(tiny_segment(float(i)), tiny_segment(i + 0.5), None, i)
                                      for i in range(3)])
        ana_id, ana_url = add_labeller(owner, "ana", password="pw-ana")
        bo_id, bo_url = add_labeller(owner, "bo")
        bo_answer = owner.answer(q3.id, "left", bo_id)  # the runner may write as anyone
    assert ana_id == "human:ana" and "pw-ana" in ana_url and "prefrl_" in ana_url

    with pytest.raises(PermissionDeniedError, match="answers as human:ana only"):
        prefrl_nb.join(ana_url, labeller="human:bo")  # said at once, not at each answer
    with prefrl_nb.join(ana_url, labeller="human:ana") as ana:  # reads, leases, answers
        q = ana.next_query(timeout=10)
        assert q is not None
        mine = ana.answer(q.id, "left")
        assert ana.undo() is not None  # one's own answer may be taken back
        ana.answer(q.id, "right")
        assert mine.labeller == "human:ana" and ana.my_answers() == 1

    with PreferenceDB(ana_url) as db:
        refused = [
            lambda: db.answer(q2.id, "left", "human:bo"),  # as someone else
            lambda: db.add_comparison(q2.left_id, q2.right_id, "left", "human:bo"),
            lambda: db.undo(bo_answer.id or 0),  # another's answer
            lambda: db.set_config({"env_id": "Pendulum-v1"}),
            lambda: db.set_meta("timesteps", 0),
            lambda: db.add_checkpoint("reward", "/tmp/evil.pt", 1),
            lambda: db.add_segment(tiny_segment(9.0)),
            lambda: db.add_query(q2.left_id, q2.right_id, None, 0),
            lambda: handout.claim(db, "human:bo", q2.id, 60),  # a lease in another's name
        ]
        for action in refused:
            with pytest.raises(PermissionDeniedError, match="labeller"):
                action()
        assert len(db.comparisons()) == 2 and db.get_config() is not None
    with psycopg.connect(ana_url.split("?")[0], autocommit=True) as con:
        schema = f"prefrl_{url.rsplit('=', 1)[1]}"
        for statement in (f"UPDATE {schema}.comparisons SET label = 'right'",
                          f"DELETE FROM {schema}.queries",
                          f"UPDATE {schema}.queries SET timestep = 0",
                          f"UPDATE {schema}.queries SET created_at = 0",  # may lock, not change
                          # Its answers mark their queries answered through a trigger of the
                          # owner's; the flag itself, or the trigger's function, are not its.
                          f"UPDATE {schema}.queries SET answered = true",
                          f"SELECT {schema}.mark_answered()",
                          f"DROP TABLE {schema}.meta",
                          f"TRUNCATE {schema}.comparisons"):
            with pytest.raises(psycopg.errors.InsufficientPrivilege):
                con.execute(statement)
    with PreferenceDB(url) as owner:
        assert [(c.labeller, c.label) for c in owner.comparisons()] == [
            ("human:bo", "left"), ("human:ana", "right")]
    # The answer, undo and answer again made under ana's role kept the flag right.
    assert answered_flags(url) == {q.id: True, q2.id: False, q3.id: True}


def test_a_wrong_password_is_one_clear_error(postgres: Server) -> None:
    url = postgres.url()
    with PreferenceDB(url) as owner:
        owner.set_config(Config(**TINY).to_dict())  # type: ignore[arg-type]
        _, ana_url = add_labeller(owner, "ana", password="right-one")
    with pytest.raises(DatabaseError, match="refused the password") as err:
        prefrl_nb.join(ana_url.replace("right-one", "wrong-one"), labeller="human:ana")
    assert "wrong-one" not in str(err.value)  # the URL is shown without its password


def test_labellers_add_prints_the_url_to_hand_out(
    postgres: Server, capsys: pytest.CaptureFixture[str],
) -> None:
    from prefrl_nb.cli import main

    url = postgres.url()
    with PreferenceDB(url) as owner:
        owner.set_config(Config(**TINY).to_dict())  # type: ignore[arg-type]
    assert main(["labellers", "add", url, "cleo"]) == 0
    printed = capsys.readouterr().out.strip().splitlines()[-1]
    with prefrl_nb.join(printed, labeller="human:cleo") as cleo:
        assert cleo.status().labels == 0
    assert main(["labellers", "add", url, "Not A Name"]) == 2
    assert "labeller name 'Not A Name'" in capsys.readouterr().err
