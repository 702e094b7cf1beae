"""Three people label one shared session, each in a JupyterLab page with a kernel of its own.

The session runs on the test's PostgreSQL server, its runner in the test process. Each
person gets a role of their own (``add_labeller``, as ``prefrl-nb labellers add`` does) and
a notebook of two lines, ``prefrl_nb.join(url, labeller=...)`` and ``.panel()``, opened in
a Chromium page of one JupyterLab server and run with Run All; then they take turns
answering with the panel's keys (one of them takes an answer back with ``u``). The
database must hold exactly their answers, each under the name of the person who gave it,
and no pair may have gone to two of them. Without Debian's Chromium the test is skipped,
except under ``PREFRL_REQUIRE_BROWSER=1`` (CI), where it fails; without PostgreSQL it is
skipped as the other server tests are.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import pytest

from prefrl_nb import Config, Workbench
from prefrl_nb.data.roles import add_labeller
from prefrl_nb.ui.clip_pair import KEYMAP
from tests.lab_browser import LabSession, PanelPage, write_notebook
from tests.postgres_for_tests import Server
from tests.test_browser import ARTIFACTS, require_chromium

# What each person presses, in turn; "u" takes back that person's last answer, and the
# next key answers the same pair again.
KEYS = {
    "ana": ["ArrowLeft", "ArrowRight", "ArrowDown", "ArrowLeft"],
    "bo": ["ArrowRight", "ArrowUp", "ArrowLeft", "ArrowRight"],
    "chen": ["ArrowDown", "u", "ArrowLeft", "ArrowRight", "ArrowLeft"],
}


def student_cells(url: str, name: str) -> list[str]:
    return [
        "import prefrl_nb\n"
        f"me = prefrl_nb.join({url!r}, labeller='human:{name}')",
        "panel = me.panel()\npanel",
    ]


def test_three_jupyterlab_pages_label_one_session_with_the_keyboard(
    postgres: Server, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    require_chromium()
    monkeypatch.chdir(tmp_path)  # the runner's checkpoints go to the working folder
    # RL waits for the first 20 answers (half the budget), more than the three give here:
    # the runner only collects and asks, so the pool never runs dry.
    cfg = Config(env_id="CartPole-v1", total_timesteps=50_000, label_budget=40,
                 initial_label_fraction=0.5, prefetch=6, lockstep=False,
                 child_processes=False, clip_size=(120, 120), seed=0)
    workdir = tmp_path / "lab"
    workdir.mkdir()
    with Workbench(cfg, postgres.url()) as wb:
        wb.start()
        urls = {name: add_labeller(wb.db, name)[1] for name in KEYS}
        names = list(KEYS)
        first = tmp_path / f"{names[0]}.ipynb"
        write_notebook(first, student_cells(urls[names[0]], names[0]))
        lab = LabSession(workdir, first)  # serves a copy of it, and the other two:
        notebooks = [lab.notebook] + [
            lab.add_notebook(f"{name}.ipynb", student_cells(urls[name], name))
            for name in names[1:]]
        lab.start()
        pages: dict[str, Any] = {}
        try:
            for name, notebook in zip(names, notebooks, strict=True):
                pages[name] = lab.open_notebook("lab", notebook, viewport=(900, 900))
            people = {name: PanelPage(page) for name, page in pages.items()}
            kernels = {(lab.kernel_of(nb.name) or {}).get("id") for nb in notebooks}
            assert len(kernels) == 3  # a kernel each
            tokens: dict[str, str] = {}
            for name, person in people.items():
                pages[name].bring_to_front()
                tokens[name] = person.wait_ready(timeout=180)["token"]
                person.wait_video_playing()  # clips rendered in that person's kernel

            expected: dict[str, list[tuple[int, str]]] = {name: [] for name in names}
            shown: dict[str, set[int]] = {name: set() for name in names}
            again = dict.fromkeys(names, False)
            for turn in range(max(map(len, KEYS.values()))):
                for name in names:
                    if turn >= len(KEYS[name]):
                        continue
                    page, person, key = pages[name], people[name], KEYS[name][turn]
                    page.bring_to_front()
                    person.focus()
                    if turn and not again[name]:  # the pair after the last answer
                        tokens[name] = person.wait_ready(other_than=tokens[name])["token"]
                    again[name] = False
                    st = person.state()
                    assert st is not None
                    query_id = int(st["queryId"])
                    shown[name].add(query_id)
                    page.wait_for_timeout(300)  # a person looks before answering
                    if key == "u":
                        page.wait_for_function(
                            "() => !document.querySelector('.prefrl-pair button.prefrl-undo')"
                            ".disabled", timeout=10_000)
                        page.keyboard.press(key)
                        undone, _ = expected[name].pop()
                        tokens[name] = person.wait_ready(other_than=tokens[name])["token"]
                        st = person.state()
                        assert st is not None and int(st["queryId"]) == undone  # shown again
                        again[name] = True  # the next key answers it
                        continue
                    page.keyboard.press(key)
                    expected[name].append((query_id, KEYMAP[key]))
            for name, person in people.items():
                person.wait_ready(other_than=tokens[name])  # the last answer went through

            want = sorted((q, label, f"human:{name}")
                          for name, answers in expected.items() for q, label in answers)
            deadline = time.monotonic() + 20
            while True:
                got = sorted((c.query_id, c.label, c.labeller) for c in wb.db.comparisons())
                if len(got) >= len(want) or time.monotonic() > deadline:
                    break
                time.sleep(0.2)
            assert got == want  # exactly their answers, under their names
            assert len({q for q, _, _ in got}) == len(got)  # no pair answered twice
            # No pair was on two people's screens (leases hand each pair to one of them).
            assert all(shown[a].isdisjoint(shown[b]) for a in names for b in names if a < b)

            ARTIFACTS.mkdir(exist_ok=True)
            for name, page in pages.items():
                page.bring_to_front()
                n = len(expected[name])
                page.wait_for_function(
                    "(text) => document.querySelector('.prefrl-status')?.innerText"
                    ".includes(text)", arg=f"({n} yours)", timeout=15_000)
                page.screenshot(path=str(ARTIFACTS / f"class_{name}.png"))
            errors = [m for m in lab.console if "pageerror" in m]
            assert not errors, lab.console
        except Exception:
            ARTIFACTS.mkdir(exist_ok=True)
            for name, page in pages.items():
                page.screenshot(path=str(ARTIFACTS / f"class_{name}_failure.png"))
                text = page.evaluate("() => [...document.querySelectorAll('.prefrl-panel')]"
                                     ".map(p => p.innerText).join('\\n')")
                (ARTIFACTS / f"class_{name}_failure.txt").write_text(
                    text + "\n\n" + "\n".join(lab.console))
            raise
        finally:
            lab.stop()
            wb.stop()
