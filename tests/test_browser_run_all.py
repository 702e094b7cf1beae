"""Run All on the real quickstart: the panel stays live while a later cell waits.

A person opens ``notebooks/01_quickstart.ipynb`` in JupyterLab 4 or Notebook 7 and presses
**Run → Run All Cells**. The cell after the panel blocks in ``wb.wait(finished=True)``
(its prompt shows ``[*]``); the person answers pairs with the keyboard meanwhile, judging by
what the clips show (the test reads each pair's true returns from the session database,
as a person reads the clips). The database must hold exactly those answers, and the
notebook's last cells must run once the person pressed the panel's Stop. Without Debian's
Chromium the test is skipped, except under ``PREFRL_REQUIRE_BROWSER=1`` (CI), where it fails.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

from prefrl_nb.data.store import PreferenceDB
from tests.lab_browser import LabSession, PanelPage
from tests.test_browser import ARTIFACTS, require_chromium

QUICKSTART = Path(__file__).resolve().parent.parent / "notebooks" / "01_quickstart.ipynb"
ANSWERS = 12  # the quickstart's initial batch (a quarter of 50): then RL trains on them
KEYS = {"left": "ArrowLeft", "right": "ArrowRight", "equal": "ArrowDown"}

# The prompt ("[*]:" while running, "[3]:" once run) and output text of the first cell
# whose source contains the needle.
CELL_JS = """
(needle) => {
  const cells = [...document.querySelectorAll('.jp-Cell')];
  const cell = cells.find(c => (c.querySelector('.jp-InputArea')?.innerText || '')
                               .includes(needle));
  if (!cell) return null;
  return {
    prompt: cell.querySelector('.jp-InputPrompt')?.textContent || '',
    output: cell.querySelector('.jp-OutputArea')?.innerText || '',
    images: cell.querySelectorAll('.jp-OutputArea img, .jp-OutputArea video').length,
  };
}
"""


def cell(page: Any, needle: str, timeout: float = 10.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while (state := page.evaluate(CELL_JS, needle)) is None and time.monotonic() < deadline:
        time.sleep(0.1)  # the notebook is still rendering its cells
    assert state is not None, f"no cell containing {needle!r}"
    return state


def render_every_cell(workdir: Path) -> None:
    """Keep every cell in the page (JupyterLab may render only those in view)."""
    settings = (workdir / ".jupyter-config" / "lab" / "user-settings" / "@jupyterlab"
                / "notebook-extension" / "tracker.jupyterlab-settings")
    settings.parent.mkdir(parents=True, exist_ok=True)
    settings.write_text('{"windowingMode": "none"}')


def true_label(db_path: Path, query_id: int) -> str:
    with PreferenceDB(db_path) as db:
        query = db.get_query(query_id)
        left, right = db.get_segments([query.left_id, query.right_id])
    diff = (left.true_return or 0.0) - (right.true_return or 0.0)
    return "left" if diff > 0 else "right" if diff < 0 else "equal"


@pytest.mark.parametrize("ui", ["lab", "notebook"])
def test_run_all_on_the_quickstart_keeps_the_panel_live(ui: str, tmp_path: Path) -> None:
    require_chromium()
    lab = LabSession(tmp_path, QUICKSTART)
    render_every_cell(tmp_path)
    lab.start()
    page = None
    try:
        page = lab.open_notebook(ui)
        person = PanelPage(page)
        token = person.wait_ready(timeout=180)["token"]
        sessions = sorted((tmp_path / "runs").glob("quickstart-*.sqlite"))
        assert len(sessions) == 1, sessions
        db_path = sessions[0]
        person.focus()
        answered: list[tuple[int, str]] = []
        for _ in range(ANSWERS):
            st = person.wait_ready(other_than=token if answered else "", timeout=120)
            token = st["token"]
            # The panel's cell has run; the next one is blocking in wb.wait() and the
            # last one is still queued. (The kernel's reported state flips to idle after
            # each widget message it handles during the wait, so the prompts tell.)
            assert cell(page, "panel = wb.panel()")["prompt"].strip() not in ("[ ]:", "[*]:")
            waiting = cell(page, "wb.wait(finished=True")
            assert waiting["prompt"].strip() == "[*]:" and "labels given" not in waiting["output"]
            assert cell(page, "UNTRAINED_RETURN = 10")["prompt"].strip() == "[*]:"
            query_id = int(st["queryId"])
            label = true_label(db_path, query_id)
            page.wait_for_timeout(300)  # a person looks before answering
            page.keyboard.press(KEYS[label])
            answered.append((query_id, label))

        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            with PreferenceDB(db_path) as db:
                stored = [(c.query_id, c.label) for c in db.comparisons()]
            if len(stored) >= len(answered):
                break
            time.sleep(0.2)
        assert stored == answered

        # The person stops training from the panel, which ends the wait: the later cells
        # then run, in order. (Training to the end with no more answers is what the
        # unattended run of the quickstart does; here it would only cost a minute.)
        page.click(".prefrl-panel button.prefrl-stop")
        page.wait_for_function(
            "(needle) => [...document.querySelectorAll('.jp-Cell')].some(c =>"
            " (c.querySelector('.jp-InputArea')?.innerText || '').includes(needle) &&"
            " (c.querySelector('.jp-OutputArea')?.innerText || '').includes('/ 1000'))",
            arg="UNTRAINED_RETURN = 10", timeout=600_000,
        )
        waited = cell(page, "wb.wait(finished=True")
        assert f"labels given: {ANSWERS}" in waited["output"], waited
        verdict = cell(page, "UNTRAINED_RETURN = 10")["output"]
        assert "Training stopped" in verdict, verdict
        assert cell(page, "wb.plot()")["images"] >= 1  # the static figure
        video = db_path.with_suffix(".mp4")
        assert video.exists() and video.stat().st_size > 1_000  # the agent, however trained
        with PreferenceDB(db_path) as db:
            assert [(c.query_id, c.label) for c in db.comparisons()] == answered
            assert {c.labeller.split(":")[0] for c in db.comparisons()} == {"human"}
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / f"run_all_{ui}.png"), full_page=True)
        errors = [m for m in lab.console if m.startswith("pageerror")
                  # Notebook 7's own document model reports this on Run All; not the panel's.
                  and not (ui == "notebook" and "reading 'schema'" in m)]
        assert not errors, lab.console
    except Exception:
        if page is not None:
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / f"run_all_{ui}_failure.png"), full_page=True)
        raise
    finally:
        lab.stop()
