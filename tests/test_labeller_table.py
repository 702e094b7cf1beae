"""The lecturer's labeller table: it shows the answers there are and follows new ones."""

from __future__ import annotations

import time
from pathlib import Path

from prefrl_nb import Workbench
from prefrl_nb.ui.labellers import LabellerTable
from tests.segments_for_tests import tiny_segment
from tests.test_workbench import line_config


def test_the_table_follows_the_answers_and_stops_when_closed(tmp_path: Path) -> None:
    with Workbench(line_config(child_processes=False), tmp_path / "s.sqlite") as wb:
        view = LabellerTable(wb, every=0.05)
        try:
            assert "No answers yet" in view.table.value
            a, b = wb.db.add_segments([tiny_segment(0.0), tiny_segment(1.0)])
            wb.db.add_comparison(a, b, "left", "human:ana")
            wb.db.add_comparison(a, b, "left", "human:bo")
            deadline = time.monotonic() + 10
            while "human:bo" not in view.table.value and time.monotonic() < deadline:
                time.sleep(0.02)
            assert "human:ana" in view.table.value and "100 %" in view.table.value
            assert view.error.value == ""
        finally:
            view.close()
        assert not view._thread.is_alive()


def test_the_table_stays_as_it_was_once_the_session_is_closed(tmp_path: Path) -> None:
    wb = Workbench(line_config(child_processes=False), tmp_path / "s.sqlite")
    a, b = wb.db.add_segments([tiny_segment(0.0), tiny_segment(1.0)])
    wb.db.add_comparison(a, b, "left", "human:ana")
    view = LabellerTable(wb, every=0.05)
    try:
        assert "human:ana" in view.table.value
        wb.close()  # the notebook's last cell closes the session before the table
        deadline = time.monotonic() + 10
        while view.refreshing and time.monotonic() < deadline:
            time.sleep(0.02)
        assert not view.refreshing
        assert "human:ana" in view.table.value and view.error.value == ""  # no error shown
    finally:
        view.close()


def test_the_table_says_why_a_labeller_is_flagged(tmp_path: Path) -> None:
    with Workbench(line_config(child_processes=False), tmp_path / "s.sqlite") as wb:
        for i in range(5):  # five pairs, each answered by three careful labellers and one not
            a, b = wb.db.add_segments([tiny_segment(float(i)), tiny_segment(i + 0.5)])
            for who in ("human:ana", "human:bo", "human:cleo"):
                wb.db.add_comparison(a, b, "left", who)
            wb.db.add_comparison(a, b, "right", "human:flip")
        view = LabellerTable(wb, every=60)
        try:
            flagged = [r for r in wb.labellers() if r.flagged]
            assert [r.labeller for r in flagged] == ["human:flip"]
            assert ("⚠ far below the rest: agreement with the others 0 %, the rest 67 %"
                    in view.table.value)
        finally:
            view.close()
