"""The clip-pair widget: its front-end files, its traits and the pairs it is given."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import numpy as np

from prefrl_nb.data.segments import Segment
from prefrl_nb.session.pairs import ReadyQuery
from prefrl_nb.ui.clip_pair import KEYMAP, WAITING, ClipPair, pair_payload, widget_files


def test_front_end_files_are_package_data_of_the_ui() -> None:
    here = widget_files()
    assert (here / "clip_pair.js").is_file() and (here / "clip_pair.css").is_file()
    assert "prefrl-cant-tell" in ClipPair._esm and ".prefrl-undo" in ClipPair._css
    # Inside the package (anywidget's static/ convention), so a wheel carries them as they are.
    package = Path(importlib.import_module("prefrl_nb.ui").__file__ or "").parent
    assert Path(str(here)) == package / "static"


def test_a_pair_payload_says_why_the_pair_was_asked() -> None:
    def seg(k: int) -> Segment:
        return Segment(obs=np.zeros((k, 1)), actions=np.zeros((k, 1)), next_obs=np.zeros((k, 1)))

    query = ReadyQuery(id=7, left=seg(4), right=seg(6), left_clip=b"L", right_clip=b"R", fps=30,
                       disagreement=0.01234, clips_unavailable=None, true_preference=None)
    payload = pair_payload(query, "7.2")
    assert payload == {
        "token": "7.2", "query_id": 7, "left_clip": b"L", "right_clip": b"R", "fps": 30.0,
        "n_frames": 6, "clips_unavailable": None,
        "asked": "Pair 7: asked because the reward models disagree about it (ensemble "
                 "disagreement 0.0123).",
    }
    at_random = ReadyQuery(id=8, left=seg(4), right=seg(4), left_clip=None, right_clip=None,
                           fps=30, disagreement=None, clips_unavailable="no clips here",
                           true_preference=None)
    assert pair_payload(at_random, "8.1")["asked"] == (
        "Pair 8: chosen at random (no reward model yet).")


def test_a_fresh_widget_waits_with_the_shared_keymap() -> None:
    widget = ClipPair()
    try:
        assert widget.pairs == [] and widget.waiting_text == WAITING and not widget.can_undo
        assert widget.keymap == KEYMAP
        assert {"left", "right", "equal", "cant_tell", "undo"} <= set(KEYMAP.values())
    finally:
        widget.close()


def test_the_old_panel_path_still_gives_its_names() -> None:
    """``prefrl_nb.panel`` (before the UI became a folder) still gives the panel's names, and
    importing it leaves the UI a package whose widget files are found."""
    code = ("from prefrl_nb.panel import (KEYMAP, TEACHER_PRESETS, WAITING, ClipPair, Panel, "
            "teacher_from_spec, widget_files)\n"
            "import prefrl_nb.plots\n"
            "print(Panel.__module__, ClipPair.__module__, teacher_from_spec.__module__)\n"
            "print((widget_files() / 'clip_pair.js').is_file())\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == [
        "prefrl_nb.ui.panel", "prefrl_nb.ui.clip_pair", "prefrl_nb.teachers.spec", "True"]
