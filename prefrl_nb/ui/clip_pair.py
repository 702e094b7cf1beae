"""The clip-pair widget: two clips played side by side, and the judgement buttons.

An anywidget: the browser side is ``static/clip_pair.js`` and ``static/clip_pair.css``
(package data, anywidget's convention). It emits what the person does and owns no data:
:class:`prefrl_nb.ui.panel.Panel` sets the synced traits (the open pairs, each made by
:func:`pair_payload`) and receives the browser's messages.
"""

from __future__ import annotations

import importlib.resources
from typing import TYPE_CHECKING, Any

import anywidget
import traitlets

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable

    from prefrl_nb.session.pairs import ReadyQuery


KEYMAP: dict[str, str] = {
    "ArrowLeft": "left",
    "ArrowRight": "right",
    "ArrowDown": "equal",
    "ArrowUp": "cant_tell",
    "u": "undo",
    " ": "play_pause",
    ",": "step_back",
    ".": "step_forward",
}
"""Keys (``KeyboardEvent.key``, letters lower-case) → actions, shared with the browser."""


WAITING = "preparing clips…"
"""What the player says while no pair is ready."""


def widget_files() -> Traversable:
    """The folder holding ``clip_pair.js`` and ``clip_pair.css``: this package's ``static/``
    (anywidget's convention), in a checkout and in a wheel alike."""
    return importlib.resources.files("prefrl_nb.ui") / "static"


_FILES = widget_files()


class ClipPair(anywidget.AnyWidget):
    """The clip-pair player and judgement buttons (browser side: ``clip_pair.js``).

    It owns no data: the panel sets :attr:`pairs` and receives the browser's messages
    (``{"type": "answer" | "key" | "undo", "query_id", "token", "response_time", ...}``).
    """

    _esm = (_FILES / "clip_pair.js").read_text(encoding="utf-8")
    _css = (_FILES / "clip_pair.css").read_text(encoding="utf-8")

    pairs = traitlets.List(traitlets.Dict()).tag(sync=True)
    """Open pairs, the one to show first: ``token``, ``query_id``, ``left_clip``,
    ``right_clip`` (MP4 bytes, sent as binary buffers), ``fps``, ``n_frames``,
    ``clips_unavailable``, ``asked`` (why it was asked)."""
    waiting_text = traitlets.Unicode(WAITING).tag(sync=True)
    """Shown in place of the clips while no pair is open."""
    can_undo = traitlets.Bool(False).tag(sync=True)
    """Whether the Undo button is active."""
    labelling = traitlets.Bool(True).tag(sync=True)
    """Whether the session still wants answers. While it does, the panel takes the
    keyboard's focus back when the page moves it without the person's doing (JupyterLab's
    Run All focuses each cell it reaches), so the next key still answers."""
    keymap = traitlets.Dict(KEYMAP).tag(sync=True)
    """Key → action; the browser and :meth:`Panel.handle_message` both read it."""
    min_dwell_ms = traitlets.Int(250).tag(sync=True)
    """Answers sooner than this after a pair appeared are ignored (double clicks)."""
    screen_size = traitlets.List(traitlets.Int(), [256, 256]).tag(sync=True)
    """Displayed size of each clip, (width, height) in CSS pixels."""


def pair_payload(query: ReadyQuery, token: str) -> dict[str, Any]:
    """One entry of :attr:`ClipPair.pairs`: the query, its clips and why it was asked.

    Args:
        query: A pair ready to be shown.
        token: Names this showing of the pair (a pair shown again after an undo gets a new
            one, which the browser has not marked answered).
    """
    q = query
    if q.disagreement is None:
        asked = f"Pair {q.id}: chosen at random (no reward model yet)."
    else:
        asked = (
            f"Pair {q.id}: asked because the reward models disagree about it "
            f"(ensemble disagreement {q.disagreement:.3g})."
        )
    return {
        "token": token,
        "query_id": q.id,
        "left_clip": q.left_clip,
        "right_clip": q.right_clip,
        "fps": float(q.fps),
        "n_frames": max(len(q.left), len(q.right)),
        "clips_unavailable": q.clips_unavailable,
        "asked": asked,
    }
