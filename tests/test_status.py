"""What the panel says of a session: the waiting text, the status line and the error area."""

from __future__ import annotations

import dataclasses
import threading
from types import SimpleNamespace
from typing import Any

from prefrl_nb.session.views import Status
from prefrl_nb.teachers.simulated import MistakeTeacher
from prefrl_nb.ui.clip_pair import WAITING
from prefrl_nb.ui.status import ErrorArea, status_html, waiting_text

STATUS = Status(
    phase="waiting_for_labels", running=True, paused=False, timesteps=1234, total_timesteps=50_000,
    fps=812.4, labels=3, label_budget=10, queue_depth=2, fit=None, true_pred_correlation=None,
    human_agreement=None, last_true_return=None, error=None, clips_unavailable=None,
)


def status(**changes: Any) -> Status:
    return dataclasses.replace(STATUS, **changes)


def test_the_waiting_text_says_why_no_pair_is_open() -> None:
    assert waiting_text(STATUS) == WAITING
    assert "wb.start()" in waiting_text(status(phase="created"))
    assert "error" in waiting_text(status(phase="error"))
    assert waiting_text(status(phase="stopped")) == "Training stopped: no more pairs to judge."
    assert "explores" in waiting_text(status(phase="exploring"))
    # How far it has to go, where the session says (a task's default may set it).
    assert "until step 30,000 (now 1,234)" in waiting_text(
        status(phase="exploring", explore_steps=30_000))
    assert waiting_text(status(clips_unavailable="Line cannot render images")) == (
        "Line cannot render images (the teacher controls are below)")
    assert "Label budget reached (10 / 10)" in waiting_text(status(labels=10))


def test_a_server_away_is_said_first_and_clears_when_it_is_back() -> None:
    notice = ("the database server cannot be reached since 12 s; the session goes on by "
              "itself when it is back (the runner stops after 300 s away: "
              "Config.server_away_seconds)")
    away = status(server_away=notice)
    assert waiting_text(away) == "T" + notice[1:] + "."
    assert status_html(away, held=0, teacher=None, teacher_left=None).startswith(
        f"<b>database server away</b>: {notice} · <b>labels</b> 3 / 10")
    assert "error" in waiting_text(status(server_away=notice, phase="error"))
    assert "database server" not in status_html(STATUS, held=0, teacher=None,
                                                teacher_left=None)


def test_the_status_line_by_hand() -> None:
    line = status_html(STATUS, held=1, teacher=None, teacher_left=None)
    assert line == (
        "<b>labels</b> 3 / 10 · <b>ready</b> 2 queued + 1 here · "
        "<b>RL</b> 1,234 / 50,000 steps (812 steps/s) · <b>reward model</b> not fitted yet · "
        "<b>phase</b> waiting_for_labels")
    fit = SimpleNamespace(val_accuracy=0.8125, timesteps=4096)
    line = status_html(status(fit=fit, human_agreement=0.5, last_true_return=123.456, paused=True),
                       held=0, teacher=MistakeTeacher(eps=0.1), teacher_left=4)
    assert "<b>reward model</b> val. accuracy 81 %, refitted at step 4,096" in line
    assert "<b>your answers agree with the true reward</b> 50 %" in line
    assert "<b>last true return</b> 123.5" in line
    assert "<b>phase</b> waiting_for_labels (paused)" in line
    assert line.endswith("<b>teacher</b> teacher:mistake(eps=0.1) answers 4 more")
    nan_fit = SimpleNamespace(val_accuracy=float("nan"), timesteps=None)
    assert "val. accuracy –" in status_html(status(fit=nan_fit), held=0, teacher=None,
                                            teacher_left=None)


def test_the_error_area_shows_each_traceback_once_and_escaped() -> None:
    area = ErrorArea()
    try:
        assert area.value == "" and area.texts == [] and "prefrl-errors" in area._dom_classes
        area.report("answering", "Traceback: <ValueError>")
        area.report("a control", "Traceback: <ValueError>")  # the same error again
        area.report("a workbench worker", "Traceback: OSError")
        assert area.texts == ["Traceback: <ValueError>", "Traceback: OSError"]
        assert area.value.count("<details open>") == 2
        assert "Error in answering" in area.value and "&lt;ValueError&gt;" in area.value
        # Reports from many threads at once: none is lost.
        threads = [threading.Thread(target=area.report, args=("t", f"error {i}"))
                   for i in range(20)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert len(area.texts) == 22 and area.value.count("<details open>") == 22
    finally:
        area.close()
