"""Workbench.wait's progress bars: the agent's steps and the labels against their targets."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from prefrl_nb import Workbench
from prefrl_nb.session.blocking import WaitProgress
from prefrl_nb.teachers import PerfectTeacher
from tests.test_tensorboard import line_config


def test_a_wait_shows_steps_and_labels_against_the_budgets(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    with Workbench(line_config(lockstep=True), tmp_path / "s.sqlite") as wb:
        wb.start()
        wb.teach(PerfectTeacher())
        assert wb.wait(labels=8, timeout=120)
        first = capsys.readouterr().err
        assert wb.wait(finished=True, timeout=240)
        last = capsys.readouterr().err
        assert not wb.wait(labels=100, timeout=5, progress=False)  # finished: never 100
        assert capsys.readouterr().err == ""
    # The labels bar counts to the target of that wait, then to the budget.
    assert re.search(r"labels: 100%.*\b8/8\b", first), first
    assert re.search(r"steps:.*/3000\b", first)
    assert re.search(r"steps: 100%.*3000/3000.*finished", last), last
    assert re.search(r"labels: 100%.*16/16", last), last


def test_bars_are_redrawn_only_when_counts_move_and_not_too_often(
    capsys: pytest.CaptureFixture[str],
) -> None:
    bars = WaitProgress(steps=100, labels=10, every=3600)
    capsys.readouterr()
    bars.update(10, 1, "training")  # the first draw
    assert "10/100" in capsys.readouterr().err
    bars.update(20, 2, "training")  # within the hour: not drawn
    assert capsys.readouterr().err == ""
    bars.update(20, 2, "training", force=True)
    assert "20/100" in capsys.readouterr().err
    bars.update(20, 2, "training", force=True)  # nothing moved: not drawn again
    assert capsys.readouterr().err == ""
    bars.close()
    assert "labels:  20%" in capsys.readouterr().err  # the bars' last state stays
    off = WaitProgress(steps=100, labels=10, enabled=False)
    off.update(50, 5, "training", force=True)
    off.close()
    assert capsys.readouterr().err == ""
