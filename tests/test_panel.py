"""The labelling panel, driven through its handlers and synced traits (no browser)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from prefrl_nb import Config, Workbench
from prefrl_nb.config import AUTO_TEACHER_ENV
from prefrl_nb.session.views import History
from prefrl_nb.teachers import PerfectTeacher
from prefrl_nb.teachers.spec import teacher_from_spec
from prefrl_nb.ui.clip_pair import KEYMAP
from prefrl_nb.ui.panel import TEACHER_PRESETS, Panel
from tests.envs_for_tests import LineEnv, make_line_env

SMALL_PPO = {"n_steps": 256, "batch_size": 64, "n_epochs": 2}


def pendulum_config(**kw: Any) -> Config:
    """A MuJoCo task with real clips; every label asked before RL starts."""
    base: dict[str, Any] = dict(
        env_id="InvertedPendulum-v5", total_timesteps=4_000, label_budget=10,
        initial_label_fraction=1.0, clip_size=(48, 48), segment_length=20,
        algorithm_kwargs=SMALL_PPO, seed=0,
    )
    base.update(kw)
    return Config(**base)


def line_config(**kw: Any) -> Config:
    """A tiny task that cannot render: fast, and shows what happens without clips."""
    base: dict[str, Any] = dict(
        env_id="Line", env_factory=make_line_env, total_timesteps=4_000, label_budget=10,
        initial_label_fraction=1.0, segment_length=10, algorithm_kwargs=SMALL_PPO, seed=0,
    )
    base.update(kw)
    return Config(**base)


def wait_for(cond: Callable[[], Any], timeout: float = 30.0, what: str = "condition") -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture
def session(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Callable[..., Panel]]:
    """Makes started workbenches with panels; stops and closes them all afterwards."""
    monkeypatch.delenv(AUTO_TEACHER_ENV, raising=False)
    made: list[tuple[Workbench, Panel]] = []

    def make(config: Config, start: bool = True, **panel_kw: Any) -> Panel:
        wb = Workbench(config, tmp_path / f"s{len(made)}.sqlite")
        if start:
            wb.start()
        panel = Panel(wb, labeller="human:tester", **panel_kw)
        made.append((wb, panel))
        return panel

    yield make
    for wb, panel in made:
        panel.close()
        wb.stop()
        wb.db.close()
    assert not [t.name for t in threading.enumerate() if t.name == "prefrl-panel"]


def first_pair(panel: Panel, other_than: int | None = None) -> dict[str, Any]:
    """The pair the browser would show, once the panel holds one."""
    return wait_for(
        lambda: next((p for p in panel.clips.pairs if p["query_id"] != other_than), None),
        what="a pair in the panel",
    )


def answer_by_click(panel: Panel, label: str, response_time: float = 1.5) -> int:
    qid = first_pair(panel)["query_id"]
    panel.handle_message(
        {"type": "answer", "query_id": qid, "label": label, "response_time": response_time}
    )
    return int(qid)


def stored(panel: Panel) -> list[tuple[int | None, str, float | None, str]]:
    return [(c.query_id, c.label, c.mu, c.labeller) for c in panel.wb.db.comparisons()]


def test_every_answer_kind_lands_in_the_database_with_its_mu(session: Callable[..., Panel]) -> None:
    panel = session(pendulum_config())
    pair = first_pair(panel)
    # What the browser plays: two MP4 clips of the same pair, sent as binary buffers.
    assert pair["left_clip"][4:8] == b"ftyp" and pair["right_clip"][4:8] == b"ftyp"
    assert pair["n_frames"] == 20 and pair["fps"] > 0 and pair["clips_unavailable"] is None
    asked = []
    for label, rt in (("left", 1.25), ("right", 2.5), ("equal", 3.0), ("cant_tell", 4.0)):
        asked.append(answer_by_click(panel, label, rt))
    comps = panel.wb.db.comparisons()
    assert [(c.query_id, c.label, c.mu) for c in comps] == [
        (asked[0], "left", 1.0), (asked[1], "right", 0.0),
        (asked[2], "equal", 0.5), (asked[3], "cant_tell", None),
    ]
    assert [c.response_time for c in comps] == [1.25, 2.5, 3.0, 4.0]
    assert {c.labeller for c in comps} == {"human:tester"}
    # The answered pairs are gone from what the browser is told to show.
    assert not {p["query_id"] for p in panel.clips.pairs} & set(asked)
    assert panel.error_texts == []


def test_keyboard_messages_map_to_the_right_answers(session: Callable[..., Panel]) -> None:
    panel = session(line_config())
    assert panel.clips.keymap == KEYMAP  # the browser reads the same map
    expected = []
    for key, label in (("ArrowLeft", "left"), ("ArrowRight", "right"),
                       ("ArrowDown", "equal"), ("ArrowUp", "cant_tell")):
        qid = first_pair(panel)["query_id"]
        panel.handle_message({"type": "key", "key": key, "query_id": qid, "response_time": 0.8})
        expected.append((qid, label))
    # Playback keys act in the browser only: they record nothing.
    qid = first_pair(panel)["query_id"]
    for key in (" ", ",", ".", "x"):
        panel.handle_message({"type": "key", "key": key, "query_id": qid, "response_time": 1.0})
    assert [(q, lab) for q, lab, _, _ in stored(panel)] == expected
    # "u" is undo: it takes back the last answer.
    panel.handle_message({"type": "key", "key": "u", "query_id": expected[-1][0]})
    assert [(q, lab) for q, lab, _, _ in stored(panel)] == expected[:-1]
    assert panel.error_texts == []


def test_a_double_submission_records_one_answer(session: Callable[..., Panel]) -> None:
    panel = session(line_config())
    qid = first_pair(panel)["query_id"]
    msg = {"type": "answer", "query_id": qid, "label": "left", "response_time": 1.0}
    panel.handle_message(msg)
    panel.handle_message(msg)  # a double click
    panel.handle_message({**msg, "type": "key", "key": "ArrowRight"})  # a key bounce
    assert [(q, lab) for q, lab, _, _ in stored(panel)] == [(qid, "left")]
    # A pair answered elsewhere (a teacher through wb.answer) is dropped without an error.
    other = first_pair(panel, other_than=qid)["query_id"]
    panel.wb.answer(other, "right", labeller="teacher:perfect")
    panel.handle_message({**msg, "query_id": other})
    assert [(q, lab) for q, lab, _, _ in stored(panel)] == [(qid, "left"), (other, "right")]
    assert other not in [p["query_id"] for p in panel.clips.pairs]
    assert panel.error_texts == []


def test_undo_removes_exactly_one_answer_and_shows_its_pair_again(
    session: Callable[..., Panel],
) -> None:
    panel = session(line_config())
    ids = [answer_by_click(panel, label) for label in ("left", "right", "equal")]
    assert panel.clips.can_undo
    panel.handle_message({"type": "undo", "query_id": ids[-1]})
    assert [(q, lab) for q, lab, _, _ in stored(panel)] == [(ids[0], "left"), (ids[1], "right")]
    # The re-opened pair comes first, under a new token the browser has not answered.
    assert panel.clips.pairs[0]["query_id"] == ids[-1]
    assert not panel.clips.can_undo
    panel.handle_message({"type": "undo"})  # one step only: nothing more is removed
    assert len(stored(panel)) == 2
    assert answer_by_click(panel, "cant_tell") == ids[-1]
    assert [(q, lab) for q, lab, _, _ in stored(panel)][-1] == (ids[-1], "cant_tell")


def test_an_injected_worker_error_is_displayed_with_its_traceback(
    session: Callable[..., Panel],
) -> None:
    panel = session(line_config(env_factory=lambda: LineEnv(fail="step")))
    text = wait_for(lambda: panel.errors.value, what="the error area to fill")
    assert "injected failure in the env" in text and "Traceback" in text
    assert "Error in a workbench worker" in text
    assert any("injected failure" in t for t in panel.error_texts)
    assert "error" in panel.clips.waiting_text
    # The workbench is done, so the panel's thread ends by itself.
    wait_for(lambda: not panel.refreshing, what="the panel thread to end")


def test_an_error_in_the_panel_itself_is_displayed(
    session: Callable[..., Panel], monkeypatch: pytest.MonkeyPatch
) -> None:
    panel = session(line_config())

    def broken_history() -> History:
        raise ValueError("history exploded")

    monkeypatch.setattr(panel.wb, "history", broken_history)
    text = wait_for(lambda: panel.errors.value, timeout=10, what="the error area to fill")
    assert "history exploded" in text and "refresh thread" in text
    # A malformed message is shown too, not raised into the kernel's message loop.
    panel.handle_message({"type": "answer", "query_id": 1, "label": "better"})
    assert any("unknown answer 'better'" in t for t in panel.error_texts)
    assert panel.refreshing  # and the panel keeps going


def test_an_answer_that_cannot_be_stored_is_shown_and_its_pair_kept(
    session: Callable[..., Panel], monkeypatch: pytest.MonkeyPatch
) -> None:
    panel = session(line_config())
    pair = first_pair(panel)
    real_answer = panel.wb.answer

    def locked(*args: Any, **kwargs: Any) -> Any:
        raise OSError("disk full")

    monkeypatch.setattr(panel.wb, "answer", locked)
    msg = {"type": "answer", "query_id": pair["query_id"], "label": "left", "response_time": 1.0}
    panel.handle_message(msg)
    assert any("disk full" in t for t in panel.error_texts)
    again = panel.clips.pairs[0]
    assert again["query_id"] == pair["query_id"] and again["token"] != pair["token"]
    monkeypatch.setattr(panel.wb, "answer", real_answer)
    panel.handle_message(msg)
    assert [(q, lab) for q, lab, _, _ in stored(panel)] == [(pair["query_id"], "left")]


def test_the_auto_teacher_answers_through_the_panels_own_handler(
    session: Callable[..., Panel], monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv(AUTO_TEACHER_ENV, "perfect")
    seen: list[dict[str, Any]] = []
    original = Panel.handle_message

    def spy(self: Panel, content: Any, *, labeller: str | None = None) -> None:
        seen.append({**content, "labeller": labeller})
        original(self, content, labeller=labeller)

    monkeypatch.setattr(Panel, "handle_message", spy)
    panel = session(line_config())  # no auto_teacher argument: the variable decides
    wait_for(lambda: panel.wb.num_labels() >= 4, what="the teacher's answers")
    comps = panel.wb.db.comparisons()
    assert {c.labeller for c in comps} == {"teacher:perfect"}
    assert len(seen) >= 4 and all(m["labeller"] == "teacher:perfect" for m in seen)
    teacher = PerfectTeacher()
    for c in comps:
        left, right = panel.wb.db.get_segments([c.left_id, c.right_id])
        assert c.label == teacher.judge(left, right)


def test_a_teacher_from_the_controls_answers_exactly_n_pairs(
    session: Callable[..., Panel],
) -> None:
    panel = session(line_config(label_budget=12))
    first_pair(panel)
    panel.teacher_count.value = 3
    panel.teacher_choice.value = "perfect"
    panel.teacher_button.click()
    wait_for(lambda: panel.wb.num_labels() >= 3, what="three teacher answers")
    time.sleep(1.2)  # at its demonstration pace it would have answered more by now
    assert [lab for _, _, _, lab in stored(panel)] == ["teacher:perfect"] * 3
    assert "teacher" not in panel.status_line.value  # it has detached


def test_controls_pause_resume_and_stop_the_workbench(session: Callable[..., Panel]) -> None:
    panel = session(line_config(initial_label_fraction=0.2))
    panel.pause_button.click()
    assert panel.wb.status().paused
    panel.resume_button.click()
    assert not panel.wb.status().paused
    panel.stop_button.click()
    wait_for(lambda: panel.wb.status().phase == "stopped", what="the workbench to stop")
    wait_for(lambda: not panel.refreshing, what="the panel thread to end")
    assert "stopped" in panel.clips.waiting_text
    assert panel.stop_button.disabled and panel.pause_button.disabled


def test_status_line_waiting_text_and_plots_follow_the_workbench(
    session: Callable[..., Panel],
) -> None:
    panel = session(line_config(label_budget=3), start=False)
    assert "wb.start()" in panel.clips.waiting_text
    panel.wb.start()
    # Line cannot render: the panel says so where the clips would be.
    wait_for(lambda: "cannot render" in panel.clips.waiting_text, what="the no-clips note")
    assert first_pair(panel)["left_clip"] is None
    for label in ("left", "right", "left"):
        answer_by_click(panel, label)
    fit = wait_for(lambda: panel.wb.status().fit, what="a fit on the answers")
    panel.refresh(plots=True)
    assert "labels</b> 3 / 3" in panel.status_line.value
    assert "steps/s" in panel.status_line.value and "reward model" in panel.status_line.value
    assert f"refitted at step {fit.timesteps:,}" in panel.status_line.value
    data = panel.plots.data
    assert data["truth"] and data["fits"]["labels"] == [n for n, _ in panel.wb.history().fits]
    panel.wb.stop()
    panel.refresh(plots=True)
    before = panel.plots.data
    panel.refresh(plots=True)
    assert panel.plots.data is before  # unchanged data: nothing sent again


def test_the_plots_data_keeps_up_and_costs_the_kernel_next_to_nothing(
    session: Callable[..., Panel], monkeypatch: pytest.MonkeyPatch,
) -> None:
    import prefrl_nb.ui.panel as panel_module

    made: list[float] = []
    cpu: list[float] = []
    plot_data = panel_module.plot_data

    def timed(history: History) -> dict[str, Any]:
        started = time.thread_time()
        data = plot_data(history)
        cpu.append(time.thread_time() - started)
        made.append(time.monotonic())
        return data

    monkeypatch.setattr(panel_module, "plot_data", timed)
    panel = session(line_config(total_timesteps=200_000, label_budget=40,
                                initial_label_fraction=0.25), plot_every=0.25)
    panel.set_teacher(PerfectTeacher())  # the data keep changing: labels, fits, returns
    wait_for(lambda: len(made) >= 4, timeout=30, what="four refreshes of the plots")
    # Sent every plot_every while the data change (matplotlib in the kernel, ~0.4 s of CPU a
    # redraw, had to be held to one every 4 s); the browser draws.
    assert np.diff(made).min() >= 0.2 and np.diff(made[:4]).max() < 3.0, np.diff(made)
    assert max(cpu) < 0.05, cpu


def test_the_text_fallback_says_when_the_front_end_did_not_load(
    session: Callable[..., Panel],
) -> None:
    panel = session(line_config(), start=False)
    data = panel._repr_mimebundle_()
    data = data[0] if isinstance(data, tuple) else data
    assert "application/vnd.jupyter.widget-view+json" in data
    assert "did not load the widget" in data["text/plain"]


def test_a_panel_needs_a_human_labeller(tmp_path: Path) -> None:
    wb = Workbench(line_config(), tmp_path / "s.sqlite")
    with pytest.raises(ValueError, match="human:<name>"):
        Panel(wb, labeller="teacher:perfect")
    wb.db.close()


def test_a_bad_auto_teacher_spec_names_the_variable(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    wb = Workbench(line_config(), tmp_path / "s.sqlite")
    try:
        monkeypatch.setenv(AUTO_TEACHER_ENV, "mistak:eps=0.1")
        with pytest.raises(ValueError, match=r"environment variable PREFRL_AUTO_TEACHER names no "
                                             r"teacher: .*did you mean 'mistake'"):
            Panel(wb, labeller="human:tester")
        # A spec given as an argument is reported as it is.
        with pytest.raises(ValueError, match=r"^teacher spec 'perfect:eps=1'"):
            Panel(wb, labeller="human:tester", auto_teacher="perfect:eps=1")
    finally:
        wb.db.close()


def test_every_teacher_the_controls_offer_is_a_spec() -> None:
    assert TEACHER_PRESETS["perfect"] == "perfect"
    for label, spec in TEACHER_PRESETS.items():
        assert teacher_from_spec(spec).labeller.startswith("teacher:"), label


def test_closing_the_panel_gives_its_unanswered_pairs_back(
    session: Callable[..., Panel],
) -> None:
    panel = session(line_config())
    held = int(first_pair(panel)["query_id"])
    panel.close()
    again = [panel.wb.next_query(timeout=5) for _ in range(2)]
    assert held in {q.id for q in again if q is not None}


def test_the_panels_thread_sleeps_until_something_is_due(
    session: Callable[..., Panel], monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Each wake-up of the panel's thread takes the interpreter lock from the agent: holding
    # its two pairs, with nobody answering, it wakes for the status line (twice a second),
    # not in a poll.
    wakes: list[float] = []
    step = Panel._teach_step

    def counted(self: Panel) -> None:
        wakes.append(time.monotonic())
        step(self)

    monkeypatch.setattr(Panel, "_teach_step", counted)
    panel = session(line_config())
    wait_for(lambda: len(panel.clips.pairs) == 2, what="the panel holding two pairs")
    time.sleep(0.5)
    start = len(wakes)
    time.sleep(3.0)
    woke = len(wakes) - start
    assert 3 <= woke <= 10, f"{woke} wake-ups in 3 s"
    # A teacher at a pace still answers on time.
    panel.set_teacher(PerfectTeacher(), n=2, pace=1.0)
    t0 = time.monotonic()
    wait_for(lambda: len(stored(panel)) == 2, timeout=10, what="the teacher's two answers")
    assert 0.9 <= time.monotonic() - t0 <= 2.5
