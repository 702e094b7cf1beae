"""What the panel tells the person besides the clips: the status line, the text shown while
no pair is open, and the error area."""

from __future__ import annotations

import html
import math
import threading
from typing import TYPE_CHECKING

import ipywidgets

from prefrl_nb.ui.clip_pair import WAITING

if TYPE_CHECKING:
    from prefrl_nb.session.views import Status
    from prefrl_nb.teachers.simulated import SimulatedTeacher


def waiting_text(status: Status) -> str:
    """Shown where the clips would be while no pair is open: why, and what to do."""
    if status.phase == "error":
        return "The workbench stopped with an error: see below."
    if status.phase in ("finished", "stopped"):
        return f"Training {status.phase}: no more pairs to judge."
    if status.phase == "created":
        return "The workbench has not started yet: run wb.start()."
    if status.server_away:
        return status.server_away[0].upper() + status.server_away[1:] + "."
    if status.phase == "server_away":
        return ("The session's database server cannot be reached: this panel reconnects by "
                "itself once it is back; every answer it acknowledged is kept.")
    if status.phase == "runner_away":
        return ("The session's runner is not running: pairs asked already can still be "
                "judged here; new ones come once it starts again.")
    if status.phase == "exploring":
        until = (f" until step {status.explore_steps:,} (now {status.timesteps:,})"
                 if status.explore_steps else "")
        return (f"The agent explores on its own first{until}, trained on novelty "
                "(Config.experimental.explore_steps): the first pairs come then, from its "
                "clips.")
    if status.clips_unavailable:
        return f"{status.clips_unavailable} (the teacher controls are below)"
    if status.labels >= status.label_budget:
        return (f"Label budget reached ({status.labels} / {status.label_budget}): "
                "training goes on with what you taught it.")
    return WAITING


def _fmt_pct(x: float | None) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{100 * x:.0f} %"


def status_html(
    status: Status, *, held: int, teacher: SimulatedTeacher | None, teacher_left: int | None
) -> str:
    """The panel's status line, HTML: labels, pairs ready, RL progress, the reward model's
    last fit, agreement with the true reward, the phase and the teacher answering, if any.

    Args:
        status: The workbench's snapshot.
        held: Pairs the panel holds (on screen and next).
        teacher: The synthetic teacher answering through the panel, if any.
        teacher_left: Answers it still gives; None: every pair.
    """
    parts = [] if status.server_away is None else [
        f"<b>database server away</b>: {html.escape(status.server_away)}"]
    parts += [
        f"<b>labels</b> {status.labels} / {status.label_budget}"
        + ("" if status.own_labels is None else f" ({status.own_labels} yours)"),
        f"<b>ready</b> {status.queue_depth} queued + {held} here",
        f"<b>RL</b> {status.timesteps:,} / {status.total_timesteps:,} steps "
        f"({status.fps:,.0f} steps/s)",
    ]
    fit = status.fit
    if fit is None:
        parts.append("<b>reward model</b> not fitted yet")
    else:
        at = "" if fit.timesteps is None else f", refitted at step {fit.timesteps:,}"
        parts.append(f"<b>reward model</b> val. accuracy {_fmt_pct(fit.val_accuracy)}{at}")
    if status.human_agreement is not None:
        parts.append(f"<b>your answers agree with the true reward</b> "
                     f"{_fmt_pct(status.human_agreement)}")
    if status.last_true_return is not None:
        parts.append(f"<b>last true return</b> {status.last_true_return:.4g}")
    phase = status.phase + (" (paused)" if status.paused and status.phase != "paused" else "")
    parts.append(f"<b>phase</b> {html.escape(phase)}")
    if teacher is not None:
        left = "every pair" if teacher_left is None else f"{teacher_left} more"
        parts.append(f"<b>teacher</b> {html.escape(teacher.labeller)} answers {left}")
    return " · ".join(parts)


class ErrorArea(ipywidgets.HTML):
    """The panel's error area: each distinct traceback once, open, with where it happened.

    Errors in the panel's thread, in its message handlers and in the workbench's workers
    come here, so they are shown to the person rather than swallowed.
    """

    def __init__(self) -> None:
        super().__init__()
        self.add_class("prefrl-errors")
        self._shown_lock = threading.Lock()
        self._shown: dict[str, str] = {}  # traceback text -> where it happened

    def report(self, where: str, text: str) -> None:
        """Show an error with its traceback ``text``, unless it is shown already.

        Args:
            where: What failed, e.g. ``"answering"`` or ``"a workbench worker"``.
            text: The traceback.
        """
        with self._shown_lock:
            if text in self._shown:
                return
            self._shown[text] = where
            # Set under the lock: two reports at once must not leave the older list shown.
            self.value = "".join(
                f"<details open><summary>Error in {html.escape(w)}</summary>"
                f"<pre>{html.escape(t)}</pre></details>"
                for t, w in self._shown.items()
            )

    @property
    def texts(self) -> list[str]:
        """The tracebacks shown, oldest first."""
        with self._shown_lock:
            return list(self._shown)
