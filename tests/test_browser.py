"""The labelling panel in a real browser: JupyterLab (and Notebook 7) in Chromium.

A person's session, end to end: a notebook builds a small MuJoCo workbench and shows
``wb.panel()``; the test watches the clips play, answers with the keyboard and with
clicks (a held key and a double click among them, and one Undo), and then reads the
session database. Without Debian's Chromium the test is skipped, except under
``PREFRL_REQUIRE_BROWSER=1`` (CI), where it fails.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.ui.clip_pair import KEYMAP
from tests.lab_browser import MISSING_CHROMIUM, LabSession, PanelPage, chromium_path

ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"

NOTEBOOK_CELL = """\
import torch
torch.set_num_threads(1)
from prefrl_nb import Config, Workbench
wb = Workbench(
    Config(env_id="InvertedPendulum-v5", total_timesteps=40_000, label_budget=24,
           initial_label_fraction=0.5, labels_done_at=0.25, clip_size=(96, 96), seed=0),
    db_path="session.sqlite",
)
wb.start()
panel = wb.panel()
panel"""


PANEL_HAS_FOCUS = ("() => Boolean(document.querySelector('.prefrl-panel')"
                   "?.contains(document.activeElement))")


def require_chromium() -> None:
    if chromium_path() is not None:
        return
    if os.environ.get("PREFRL_REQUIRE_BROWSER") == "1":
        pytest.fail(f"{MISSING_CHROMIUM} (PREFRL_REQUIRE_BROWSER=1 asks for this test)")
    pytest.skip(MISSING_CHROMIUM)


@pytest.fixture
def lab(tmp_path: Path) -> Iterator[LabSession]:
    require_chromium()
    session = LabSession(tmp_path, [NOTEBOOK_CELL, "1 + 1"])
    session.start()
    try:
        yield session
    finally:
        session.stop()


def stored_answers(db_path: Path) -> list[Any]:
    with PreferenceDB(db_path) as db:
        return db.comparisons()


def wait_stored(db_path: Path, n: int, timeout: float = 20.0) -> list[Any]:
    deadline = time.monotonic() + timeout
    while True:
        comps = stored_answers(db_path)
        if len(comps) >= n or time.monotonic() > deadline:
            return comps
        time.sleep(0.2)


def test_a_person_labels_in_jupyterlab(lab: LabSession) -> None:
    page = lab.open_notebook("lab")
    person = PanelPage(page)
    try:
        first = person.wait_ready(timeout=120)
        playing = person.wait_video_playing()
        assert playing["frame"]["w"] == 96 and playing["frame"]["h"] == 96
        page.wait_for_function(
            "() => Number(document.querySelector('.prefrl-live-plots')?.dataset.drawn) > 0",
            timeout=30_000,
        )
        plots_before = person.plots_drawn()
        person.focus()

        answers: list[tuple[int, str]] = []  # what the database must hold, in order
        token = ""
        keys = ["ArrowLeft", "ArrowRight", "ArrowDown", "ArrowUp", "ArrowLeft",
                "ArrowRight", "ArrowLeft", "ArrowDown", "ArrowRight", "ArrowUp"]
        for i, key in enumerate(keys):
            st = person.wait_ready(other_than=token)
            token = st["token"]
            page.wait_for_timeout(350)  # a person looks before answering
            if i == 5:
                # The page moves focus on its own, as Run All does at each cell it reaches:
                # the panel takes it back, and the next key answers.
                page.evaluate("() => document.querySelectorAll('.jp-Cell')[1].focus()")
                page.wait_for_function(PANEL_HAS_FOCUS, timeout=5_000)
            if i == 2:
                # A held key repeats: it must answer this pair once, not the next ones too.
                for _ in range(4):
                    page.keyboard.down(key)
                    page.wait_for_timeout(40)
                page.keyboard.up(key)
            else:
                page.keyboard.press(key)
            answers.append((int(st["queryId"]), KEYMAP[key]))

        clicks = [("prefrl-left", "left", "click"), ("prefrl-right", "right", "click"),
                  ("prefrl-equal", "equal", "dblclick"), ("prefrl-cant-tell", "cant_tell", "click"),
                  ("prefrl-left", "left", "click")]
        for css, label, how in clicks:
            st = person.wait_ready(other_than=token)
            token = st["token"]
            page.wait_for_timeout(350)
            getattr(page, how)(f".prefrl-pair button.{css}")
            answers.append((int(st["queryId"]), label))

        # Undo takes back the last answer and puts its pair on screen again.
        undone = answers.pop()
        token = person.wait_ready(other_than=token)["token"]  # the pair after it
        page.wait_for_function(
            "() => !document.querySelector('.prefrl-pair button.prefrl-undo').disabled",
            timeout=10_000,
        )
        page.click(".prefrl-pair button.prefrl-undo")
        st = person.wait_ready(other_than=token)
        assert int(st["queryId"]) == undone[0]
        token = st["token"]
        page.wait_for_timeout(350)
        page.click(".prefrl-pair button.prefrl-right")
        answers.append((undone[0], "right"))
        person.wait_ready(other_than=token)

        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "panel_jupyterlab.png"), full_page=True)

        comps = wait_stored(lab.workdir / "session.sqlite", len(answers))
        assert [(c.query_id, c.label) for c in comps] == answers
        assert {c.labeller.split(":")[0] for c in comps} == {"human"}
        # Response times come from the browser: at least the pause before each answer.
        assert all(c.response_time is not None and 0.3 <= c.response_time < 60 for c in comps)
        assert first["queryId"] == str(answers[0][0])

        # The plots are redrawn in the page while training runs, from the kernel's numbers:
        # by now the reward model is fitted and scores segments and episodes, so every plot
        # is a chart with something drawn on it.
        page.wait_for_function(
            """(before) => {
              const root = document.querySelector('.prefrl-live-plots');
              return Number(root.dataset.drawn) > before
                && root.querySelectorAll('.uplot').length === 4;
            }""",
            arg=plots_before["drawn"], timeout=40_000,
        )
        plots = person.plots_drawn()
        assert plots["charts"] == 4 and plots["inked"] >= 4, plots
        assert plots["titles"][0].startswith("predicted vs true segment return (r = "), plots
        assert "agent's true episode return" in plots["titles"][2], plots
        page.locator(".prefrl-live-plots").screenshot(path=str(ARTIFACTS / "live_plots.png"))
        page.wait_for_function(
            "(n) => document.querySelector('.prefrl-status').innerText.includes(n)",
            arg=f"labels {len(answers)} / 24", timeout=10_000,
        )
        assert "steps/s" in page.inner_text(".prefrl-status")
        # Arrow keys went to the panel, not to JupyterLab's cell navigation.
        assert "import torch" in page.inner_text(".jp-Cell.jp-mod-selected .jp-InputArea")
        # A person who clicks elsewhere keeps the focus they chose.
        page.click(".jp-Cell:nth-child(2) .jp-InputPrompt")
        page.wait_for_timeout(300)
        assert not page.evaluate(PANEL_HAS_FOCUS)
        assert not [m for m in lab.console if m.startswith("pageerror")], lab.console
    except Exception:
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "panel_jupyterlab_failure.png"), full_page=True)
        raise


def frame_number(state: dict[str, Any]) -> tuple[int, int]:
    _, k, _, n = state["frame"].split()  # "frame 12 / 38"
    return int(k), int(n)


def test_the_panel_plays_and_answers_in_notebook_7(lab: LabSession) -> None:
    page = lab.open_notebook("notebook")
    person = PanelPage(page)
    try:
        st = person.wait_ready(timeout=120)
        playing = person.wait_video_playing()["after"]
        # The two clips play in step (one frame at 25 frames/s is 0.04 s).
        assert abs(playing["times"][0] - playing["times"][1]) < 0.06
        person.focus()
        page.keyboard.press(" ")  # pause
        page.wait_for_timeout(200)
        paused = person.state()
        assert paused is not None and paused["paused"] == [True, True]
        page.keyboard.press(".")  # one frame forward, both clips
        page.wait_for_timeout(300)
        stepped = person.state()
        assert stepped is not None
        k, n = frame_number(paused)
        assert frame_number(stepped) == (k % n + 1, n)
        assert stepped["times"][0] == stepped["times"][1]
        page.select_option(".prefrl-speed", "0.5")
        page.keyboard.press(" ")  # play again, at half speed
        page.wait_for_timeout(200)
        slow = person.state()
        assert slow is not None and slow["paused"] == [False, False]
        assert slow["rates"] == [0.5, 0.5]
        page.keyboard.press("ArrowRight")
        person.wait_ready(other_than=st["token"])
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "panel_notebook7.png"), full_page=True)
        comps = wait_stored(lab.workdir / "session.sqlite", 1)
        assert [(c.query_id, c.label) for c in comps] == [(int(st["queryId"]), "right")]
    except Exception:
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "panel_notebook7_failure.png"), full_page=True)
        raise
