"""Child processes on real pipes: large requests and replies cross in few writes, and a
closed child is the next one's spare."""

from __future__ import annotations

import fcntl
import operator
import os
import signal
import threading
import time
from multiprocessing import Pipe
from pathlib import Path

import numpy as np
import pytest

from prefrl_nb.session.child import Child, ChildError, end_spares, recv, running, send


def test_a_child_echoes_a_payload_larger_than_its_pipes_and_its_pipes_are_widened() -> None:
    child = Child("prefrl-test", "echo", operator.itemgetter, (slice(None),))
    try:
        for fd in (child._out.fileno(), child._in.fileno()):
            assert fcntl.fcntl(fd, fcntl.F_GETPIPE_SZ) >= min(
                1 << 20, int(open("/proc/sys/fs/pipe-max-size").read()))
        payload = os.urandom(3_000_000)  # three times the widened pipe
        ok, out = child.call(payload)
        assert ok and out == payload
    finally:
        child.close()


def test_arrays_cross_out_of_band_and_arrive_writable_on_memory_of_their_own() -> None:
    reader, writer = Pipe(duplex=False)
    frames = np.arange(3_000_000, dtype=np.int64).reshape(1000, 3000) % 251  # 24 MB
    payload = {"frames": frames, "columns": np.asfortranarray(frames[:4]), "n": 3,
               "tail": frames[:, ::2], "none": None}  # a strided view goes in the pickle
    box: dict[str, object] = {}
    t = threading.Thread(target=lambda: box.update(got=recv(reader)))
    t.start()
    send(writer, payload)  # a pipe holds far less: written while the other end reads
    t.join(30)
    got = box["got"]
    assert isinstance(got, dict) and got["n"] == 3 and got["none"] is None
    for key in ("frames", "columns", "tail"):
        assert np.array_equal(got[key], payload[key]) and got[key].dtype == np.int64
        assert got[key].flags.writeable
    assert not np.shares_memory(got["frames"], frames)
    got["frames"][0, 0] = 7  # it is its own
    assert frames[0, 0] == 0


def test_a_child_answers_an_array_request_with_its_own_array() -> None:
    child = Child("prefrl-test", "echo", operator.itemgetter, (slice(None),))
    try:
        big = np.ones((3, 1_000_000), dtype=np.float32)
        ok, out = child.call(big)
        assert ok and np.array_equal(out, big) and out.flags.writeable
    finally:
        child.close()


class Journal:
    """A handler that answers with its own arguments and notes its close in a file."""

    def __init__(self, tag: str, closed: str) -> None:
        self.tag, self.closed = tag, closed

    def __call__(self, request: object) -> tuple[str, object, int]:
        return self.tag, request, os.getpid()

    def close(self) -> None:
        with open(self.closed, "a") as f:
            f.write(self.tag + "\n")


class Sleeper:
    """A handler that sleeps for the request's seconds, then answers them."""

    def __call__(self, seconds: float) -> float:
        time.sleep(seconds)
        return seconds


def test_a_call_that_starts_while_the_child_is_parked_is_refused_not_torn(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A session that stops while a fit starts: the agent's thread closes (parks) the fit
    process while the fit's own thread sends its request. The two once read the same pipe
    and one took half of the other's reply ("struct.error: total struct size too long",
    the session's error after a stop). Now the call waits for the close and is refused."""
    import prefrl_nb.session.child as child_module

    child = Child("prefrl-test-sleep", "sleeping", Sleeper, ())
    assert child.call(0.0) == (True, 0.0)
    outcome: list[BaseException | tuple[bool, object]] = []

    def call_now() -> None:
        try:
            outcome.append(child.call(0.2))
        except BaseException as err:  # noqa: BLE001 - what the other thread saw
            outcome.append(err)

    other = threading.Thread(target=call_now)
    plain_send = child_module.send

    def send_and_let_the_other_thread_in(conn: object, obj: object) -> None:
        plain_send(conn, obj)  # type: ignore[arg-type]
        if isinstance(obj, child_module._Park) and not other.is_alive():
            other.start()  # its request goes out while the park's reply is awaited
            time.sleep(0.3)

    monkeypatch.setattr(child_module, "send", send_and_let_the_other_thread_in)
    child.close()
    other.join(5.0)
    assert len(outcome) == 1 and isinstance(outcome[0], ChildError), outcome
    assert "was closed" in str(outcome[0])
    monkeypatch.setattr(child_module, "send", plain_send)
    # The parked child is whole: the next child of its kind gets it and is answered.
    again = Child("prefrl-test-sleep", "sleeping", Sleeper, ())
    try:
        assert again.call(0.0) == (True, 0.0)
    finally:
        again.close()
        end_spares()


def test_closing_a_child_while_another_thread_waits_on_it_ends_it_and_reads_nothing() -> None:
    child = Child("prefrl-test-sleep", "sleeping", Sleeper, ())
    assert child.call(0.0) == (True, 0.0)
    pid = child.pid
    outcome: list[BaseException | tuple[bool, object]] = []

    def wait() -> None:
        try:
            outcome.append(child.call(3.0))  # no stop: it waits for the reply
        except BaseException as err:  # noqa: BLE001 - what the waiting thread saw
            outcome.append(err)

    waiting = threading.Thread(target=wait)
    waiting.start()
    time.sleep(0.3)  # the request is in the child now
    t0 = time.monotonic()
    child.close()
    assert time.monotonic() - t0 < 2.5, "close waited for the work instead of ending it"
    waiting.join(5.0)
    assert not waiting.is_alive()
    assert len(outcome) == 1 and isinstance(outcome[0], ChildError), outcome
    assert _gone(pid), "a child ended mid-work is no spare"
    assert running() == []


def _gone(pid: int, within: float = 5.0) -> bool:
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return True
        if os.waitpid(pid, os.WNOHANG)[0] == pid:
            return True
        time.sleep(0.05)
    return False


def test_a_closed_child_is_the_next_childs_spare_with_new_work_and_nothing_else(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    closed = str(tmp_path / "closed")
    first = Child("prefrl-test", "journal", Journal, ("first", closed))
    assert first.call(1)[1][:2] == ("first", 1)
    pid = first.pid
    first.close()
    assert open(closed).read() == "first\n", "a spare's earlier work is closed when it parks"
    assert running() == [], "a spare is no running child"

    second = Child("prefrl-test", "journal", Journal, ("second", closed))
    try:
        tag, request, child_pid = second.call(2)[1]
        assert (tag, request, child_pid) == ("second", 2, pid), "the spare took the new work"
        other = Child("prefrl-test", "journal", Journal, ("other", closed))  # none spare now
        other_pid = other.call(3)[1][2]
        assert other_pid != pid
        other.close()  # the spare now, until...
    finally:
        second.close()  # ...this one parks in its place: one spare per kind
    assert _gone(other_pid)

    spare = Child("prefrl-test", "journal", Journal, ("third", closed))
    assert spare.call(0)[1][2] == pid
    spare.close()
    monkeypatch.setenv("PREFRL_TEST_VARIABLE", "changed")  # a new child would see it
    changed = Child("prefrl-test", "journal", Journal, ("changed", closed))
    try:
        assert changed.call(0)[1][2] != pid, "a spare started otherwise is not taken"
        assert _gone(pid)
    finally:
        changed.close()
    end_spares()
    assert open(closed).read().split() == ["first", "other", "second", "third", "changed"]


def test_a_spare_ends_when_unused_or_dead_and_a_new_child_starts_in_its_place(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    import prefrl_nb.session.child as child_module

    closed = str(tmp_path / "closed")
    monkeypatch.setattr(child_module, "SPARE_IDLE_S", 0.5)
    child = Child("prefrl-test", "journal", Journal, ("a", closed))
    pid = child.call(0)[1][2]
    child.close()
    assert _gone(pid), "a spare left unused ends"

    child = Child("prefrl-test", "journal", Journal, ("b", closed))
    pid = child.call(0)[1][2]
    child.close()
    os.kill(pid, signal.SIGKILL)
    assert _gone(pid)
    fresh = Child("prefrl-test", "journal", Journal, ("c", closed))
    try:
        assert fresh.call(0)[1][:2] == ("c", 0)
    finally:
        fresh.close()
        end_spares()


@pytest.mark.parametrize("setting", [None, "0", "3"])
def test_a_child_runs_at_the_priority_the_environment_sets_and_else_at_its_parents(
    setting: str | None, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    from prefrl_nb.session.child import CHILD_NICE_ENV

    if setting is None:
        monkeypatch.delenv(CHILD_NICE_ENV, raising=False)
    else:
        monkeypatch.setenv(CHILD_NICE_ENV, setting)
    child = Child("prefrl-test-nice", "a test", Journal, ("nice", str(tmp_path / "closed")))
    try:
        ok, (_, _, pid) = child.call("which pid?")
        assert ok and pid == child.pid
        parent = os.getpriority(os.PRIO_PROCESS, 0)
        lowered = 0 if setting is None else int(setting)
        assert os.getpriority(os.PRIO_PROCESS, pid) == min(19, parent + lowered)
    finally:
        child.close()
        end_spares()
