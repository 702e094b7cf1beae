"""The labelling panel: judge pairs of clips inline while the workbench trains.

``wb.panel()`` returns a :class:`Panel`, a Jupyter widget that is a thin view over a
:class:`~prefrl_nb.workbench.Workbench`: it takes ready pairs with ``wb.next_query``,
records answers with ``wb.answer`` / ``wb.undo``, reads ``wb.status()`` and
``wb.history()`` for its status line and plots, and calls ``wb.pause`` / ``resume`` /
``stop``. It holds no training logic.

The clip player is :class:`prefrl_nb.ui.clip_pair.ClipPair`, an anywidget that runs in the
browser (``ui/static/clip_pair.js``). It keeps the next pair loaded, so after an answer the
next pair is on screen at once while Python records the answer; the answer reaches Python
as a custom message with the query id and the response time measured in the browser (from
the moment both clips could play).

The live plots are :class:`prefrl_nb.ui.live_plots.LivePlots`, drawn in the browser from the
numbers of ``wb.history()``: the kernel, where the agent trains, sends a few lists and draws
nothing.

A small daemon thread per panel takes pairs from the workbench's prefetch queue, refreshes
the status line about twice a second and the plots' data every ``plot_every`` seconds (only
when it changed). It ends when the workbench stops or the panel is closed; an exception in it, in
a message handler, or in any of the workbench's workers is shown in the panel's error area
with its traceback.

Unattended runs: when the environment variable ``PREFRL_AUTO_TEACHER`` is set (``perfect``,
or a kind with parameters such as ``mistake:eps=0.1``, in the grammar of
:func:`prefrl_nb.teachers.spec.teacher_from_spec` that the command line's ``--teacher``
shares), the panel itself lets that synthetic teacher answer every pair through the same
handler a click reaches, so a notebook that shows a panel runs to the end under nbmake.
"""

from __future__ import annotations

import os
import threading
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import ipywidgets

from prefrl_nb.config import AUTO_TEACHER_ENV
from prefrl_nb.data.errors import AlreadyAnsweredError
from prefrl_nb.data.segments import LABELS, label_to_mu
from prefrl_nb.teachers.simulated import SimulatedTeacher
from prefrl_nb.teachers.spec import teacher_from_spec
from prefrl_nb.ui.clip_pair import WAITING, ClipPair, pair_payload
from prefrl_nb.ui.live_plots import LivePlots, plot_data
from prefrl_nb.ui.plots import history_key
from prefrl_nb.ui.status import ErrorArea, status_html, waiting_text

if TYPE_CHECKING:
    from prefrl_nb.joining import Labeller
    from prefrl_nb.session.pairs import ReadyQuery
    from prefrl_nb.session.views import Status
    from prefrl_nb.workbench import Workbench

TEACHER_PRESETS: dict[str, str] = {
    "perfect": "perfect",
    "mistake (ε = 0.1)": "mistake:eps=0.1",
    "stochastic (β = 1)": "stochastic:beta=1",
    "myopic (γ = 0.9)": "myopic:gamma=0.9",
    "equal if |ΔR| < 1": "equal:threshold=1",
}
"""Teachers offered by the panel's "let a teacher answer" control: label → spec."""

_HOLD = 2
"""Pairs the panel keeps: the one on screen and the next, already loaded in the browser."""

STATUS_EVERY_S = 0.5
"""Seconds between two updates of the status line (and looks at whether the plots are due)."""

_DONE_PHASES = ("finished", "stopped", "error")
@dataclass(frozen=True)
class _Held:
    """A pair the panel holds (on screen or next), with the token the browser knows it by."""

    query: ReadyQuery
    token: str


@dataclass(frozen=True)
class _Answer:
    """The panel's last answer, which Undo takes back."""

    comparison_id: int
    query_id: int


class Panel(ipywidgets.VBox):
    """The labelling panel of a workbench: clips, judgements, status, plots and controls.

    Usually made by ``wb.panel()``. Answers go to the workbench as ``labeller``; the
    keyboard works while the panel has focus (← left, → right, ↓ equal, ↑ can't tell,
    ``u`` undo, space pause/play, ``,``/``.`` frame step).

    If the environment variable ``PREFRL_AUTO_TEACHER`` is set (e.g. ``perfect``), the
    panel lets that teacher answer every pair through :meth:`handle_message`, the handler
    a click reaches: a notebook then runs unattended.

    Args:
        wb: The workbench to label for.
        labeller: Labeller id of the person, ``human:<name>``; default ``human:<login>``.
        plot_every: Seconds between refreshes of the plots' data (sent only when it changed;
            the browser draws it).
        auto_teacher: Teacher spec (see :func:`teacher_from_spec`) answering every pair;
            default: the ``PREFRL_AUTO_TEACHER`` variable; ``""`` for none.
        clip_scale: Clips are shown at this multiple of their size.
    """

    def __init__(
        self,
        wb: Workbench | Labeller,
        *,
        labeller: str | None = None,
        plot_every: float = 2.5,
        auto_teacher: str | None = None,
        clip_scale: float = 1.5,
    ) -> None:
        self.wb = wb
        self.labeller = labeller or _default_labeller()
        if not self.labeller.startswith("human:"):
            raise ValueError(
                f"the panel records a person's answers: labeller must be 'human:<name>', got "
                f"{self.labeller!r} (a synthetic teacher has its own labeller id)"
            )
        if plot_every <= 0:
            raise ValueError(f"plot_every must be > 0 seconds, got {plot_every}")
        self.plot_every = float(plot_every)
        self._lock = threading.RLock()
        self._held: list[_Held] = []
        self._answered_ids: set[int] = set()
        self._last: _Answer | None = None
        self._tokens = 0
        self._teacher: SimulatedTeacher | None = None
        self._teacher_left: int | None = None  # answers still to give; None: all
        self._teacher_pace = 0.0
        self._teacher_next = 0.0
        self._status: Status | None = None
        self._plot_key: tuple[Any, ...] | None = None
        self._closed = threading.Event()

        w, h = wb.clip_size
        self.clips = ClipPair(screen_size=[round(w * clip_scale), round(h * clip_scale)])
        self.clips.on_msg(self._on_browser_msg)
        self.status_line = ipywidgets.HTML(layout=ipywidgets.Layout(margin="2px 6px"))
        self.status_line.add_class("prefrl-status")
        self.plots = LivePlots(layout=ipywidgets.Layout(margin="6px 0 0 0"))
        self.plots.add_class("prefrl-plots")
        self.errors = ErrorArea()

        self.pause_button = ipywidgets.Button(description="Pause training", icon="pause")
        self.resume_button = ipywidgets.Button(description="Resume", icon="play")
        self.stop_button = ipywidgets.Button(description="Stop", icon="stop",
                                             button_style="danger")
        self.stop_button.add_class("prefrl-stop")
        self.teacher_choice = ipywidgets.Dropdown(
            options=list(TEACHER_PRESETS.items()), value="perfect", description="Teacher",
            layout=ipywidgets.Layout(width="230px"),
        )
        self.teacher_count = ipywidgets.BoundedIntText(
            value=10, min=1, max=100_000, description="answers",
            layout=ipywidgets.Layout(width="150px"),
        )
        self.teacher_button = ipywidgets.Button(description="Let it answer", icon="magic")
        self.teacher_stop_button = ipywidgets.Button(description="Stop teacher")
        for button, action in (
            (self.pause_button, wb.pause),
            (self.resume_button, wb.resume),
            (self.stop_button, self._stop_workbench),
            (self.teacher_button, self._start_demo_teacher),
            (self.teacher_stop_button, lambda: self.set_teacher(None)),
        ):
            button.on_click(self._guarded(action))
        controls = ipywidgets.HBox([
            self.pause_button, self.resume_button, self.stop_button,
            ipywidgets.HTML("&nbsp;&nbsp;"), self.teacher_choice, self.teacher_count,
            self.teacher_button, self.teacher_stop_button,
        ], layout=ipywidgets.Layout(flex_flow="row wrap", align_items="center"))

        if not getattr(wb, "runs_training", True):  # a labeller who joined: no RL here
            for button in (self.pause_button, self.resume_button, self.stop_button):
                button.layout.display = "none"
        super().__init__(
            [self.clips, self.status_line, controls, self.errors, self.plots],
            layout=ipywidgets.Layout(padding="4px"),
        )
        self.add_class("prefrl-panel")

        spec = os.environ.get(AUTO_TEACHER_ENV, "") if auto_teacher is None else auto_teacher
        if spec.strip():
            try:
                teacher = teacher_from_spec(spec)
            except ValueError as err:
                if auto_teacher is not None:
                    raise
                raise ValueError(f"the environment variable {AUTO_TEACHER_ENV} names no "
                                 f"teacher: {err}") from None
            self.set_teacher(teacher)

        # Clips are rendered for eyes only: from now on the next pairs get them.
        wb.add_viewer()
        self._viewing = True
        self._fill()
        self.refresh()  # the first plots are drawn by the thread: showing the panel can't wait
        self._thread = threading.Thread(target=self._run, name="prefrl-panel", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------- answering

    def handle_message(self, content: Mapping[str, Any], *, labeller: str | None = None) -> None:
        """Act on a message from the browser (or from a teacher driving the panel).

        Messages: ``{"type": "answer", "query_id", "label", "response_time"}`` from a
        button, ``{"type": "key", "query_id", "key", "response_time"}`` from the keyboard
        (mapped through :data:`KEYMAP`), ``{"type": "undo"}``. An answer to a pair the
        panel does not hold, or holds no more (already answered: a double click, a
        repeated key), is ignored. Errors are shown in the panel, not raised.

        Args:
            content: The message.
            labeller: Who answers; default the panel's person (:attr:`labeller`).
        """
        label: str
        try:
            kind = content.get("type")
            if kind == "undo":
                self.undo()
                return
            if kind == "key":
                action = self.clips.keymap.get(str(content.get("key")))
                if action == "undo":
                    self.undo()
                    return
                if action not in LABELS:
                    return  # playback keys act in the browser only
                label = action
            elif kind == "answer":
                label = str(content.get("label"))
                label_to_mu(label)  # a clear error for a label that is none of the four
            else:
                raise ValueError(f"the panel got a message it does not know: {dict(content)!r}")
            rt = content.get("response_time")
            self._answer(
                int(content["query_id"]), label,
                None if rt is None else float(rt), labeller or self.labeller,
            )
        except Exception:  # noqa: BLE001 - shown to the person, never swallowed
            self.errors.report("answering", traceback.format_exc())

    def _on_browser_msg(self, _widget: Any, content: Any, _buffers: Sequence[Any]) -> None:
        if isinstance(content, Mapping):
            self.handle_message(content)

    def _answer(
        self, query_id: int, label: str, response_time: float | None, labeller: str
    ) -> None:
        with self._lock:
            held = next((h for h in self._held if h.query.id == query_id), None)
            if held is None or query_id in self._answered_ids:
                return  # a second answer for the same pair
            self._answered_ids.add(query_id)
            self._held.remove(held)
            try:
                comparison = self.wb.answer(
                    query_id, label, labeller=labeller, response_time=response_time
                )
            except AlreadyAnsweredError:
                comparison = None  # answered elsewhere meanwhile: nothing to record
            except Exception:
                # Not recorded: show the pair again (under a new token, which the browser
                # has not marked answered) so the answer can be given once more.
                self._answered_ids.discard(query_id)
                self._held.insert(0, self._hold(held.query))
                self._push()
                raise
            if comparison is not None and comparison.id is not None:
                self._last = _Answer(comparison.id, query_id)
            self._push()
        self._fill()

    def undo(self) -> None:
        """Take back the panel's last answer and show its pair again first."""
        with self._lock:
            last, self._last = self._last, None
            if last is None:
                self._push()
                return
            query = self.wb.undo(last.comparison_id)
            self._answered_ids.discard(last.query_id)
            if query is not None:
                self._held.insert(0, self._hold(query))
            else:
                self.clips.send({"type": "notice", "text": "Answer removed; its pair will be "
                                 "asked again once its clips are ready."})
            self._push()

    def set_teacher(
        self, teacher: SimulatedTeacher | None, n: int | None = None, pace: float = 0.0
    ) -> None:
        """Let a synthetic teacher answer the pairs the panel shows, through its own path.

        Args:
            teacher: The teacher, or ``None`` to stop the one answering now.
            n: Answer only the next ``n`` pairs; ``None``: all of them.
            pace: Seconds between answers, so a demonstration can be watched.
        """
        if n is not None and n < 1:
            raise ValueError(f"a teacher must answer at least 1 pair, got n={n}")
        with self._lock:
            self._teacher, self._teacher_left = teacher, n
            self._teacher_pace = float(pace)
            self._teacher_next = time.monotonic()

    def _start_demo_teacher(self) -> None:
        spec = str(self.teacher_choice.value)
        self.set_teacher(teacher_from_spec(spec), n=int(self.teacher_count.value), pace=0.5)
        self.refresh()

    def _teach_step(self) -> None:
        with self._lock:
            teacher = self._teacher
            if teacher is None or not self._held or time.monotonic() < self._teacher_next:
                return
            query = self._held[0].query
        try:
            label = teacher.judge(query.left, query.right)
        except Exception:  # noqa: BLE001 - e.g. a task without true reward
            self.set_teacher(None)
            self.errors.report(f"the teacher {teacher.labeller}", traceback.format_exc())
            return
        self.handle_message(
            {"type": "answer", "query_id": query.id, "label": label, "response_time": None},
            labeller=teacher.labeller,
        )
        with self._lock:
            if self._teacher is teacher:
                self._teacher_next = time.monotonic() + self._teacher_pace
                if self._teacher_left is not None:
                    self._teacher_left -= 1
                    if self._teacher_left <= 0:
                        self._teacher = None

    # ---------------------------------------------------------------- pairs shown

    def _hold(self, query: ReadyQuery) -> _Held:
        self._tokens += 1
        return _Held(query, f"{query.id}.{self._tokens}")

    def _fill(self, timeout: float = 0.0) -> None:
        """Take ready pairs from the workbench until the panel holds two."""
        while not self._closed.is_set():
            with self._lock:
                if len(self._held) >= _HOLD:
                    return
            # Outside the lock: waiting here must not hold up an answer.
            query = self.wb.next_query(timeout=timeout, with_clips=True,
                                       labeller=self.labeller)
            if query is None:
                return
            timeout = 0.0
            with self._lock:
                if query.id in self._answered_ids or any(
                    h.query.id == query.id for h in self._held
                ):
                    continue
                self._held.append(self._hold(query))
                self._push()

    def _push(self) -> None:
        """Send the held pairs to the browser (caller holds the lock)."""
        self.clips.pairs = [pair_payload(h.query, h.token) for h in self._held]
        self.clips.can_undo = self._last is not None

    # ------------------------------------------------------------- status and plots

    def refresh(self, plots: bool = False) -> None:
        """Update the status line, the waiting text and errors now; the plots too if asked."""
        status = self.wb.status()
        self._status = status
        if status.error:
            self.errors.report("a workbench worker", status.error)
        with self._lock:
            teacher = self._teacher
            left = self._teacher_left
            held = len(self._held)
        line = status_html(status, held=held, teacher=teacher, teacher_left=left)
        if line != self.status_line.value:
            self.status_line.value = line
        waiting = waiting_text(status)
        if waiting != self.clips.waiting_text:
            self.clips.waiting_text = waiting
            self.clips.labelling = waiting == WAITING
        running = status.running and status.phase not in _DONE_PHASES
        self.pause_button.disabled = not running or status.paused
        self.resume_button.disabled = not running or not status.paused
        self.stop_button.disabled = not status.running
        if plots:
            self._refresh_plots()

    def _refresh_plots(self) -> None:
        history = self.wb.history()
        key = history_key(history)
        if key == self._plot_key:
            return  # same data: nothing sent, nothing redrawn
        self.plots.data = plot_data(history)
        self._plot_key = key

    @property
    def error_texts(self) -> list[str]:
        """The tracebacks shown in the error area, oldest first."""
        return self.errors.texts

    def _stop_workbench(self) -> None:
        # wb.stop() joins the worker threads (seconds): not in the kernel's message loop.
        def stop() -> None:
            try:
                self.wb.stop()
            except Exception:  # noqa: BLE001
                self.errors.report("stopping the workbench", traceback.format_exc())

        self.stop_button.disabled = True
        threading.Thread(target=stop, name="prefrl-panel-stop", daemon=True).start()

    def _guarded(self, action: Callable[[], Any]) -> Callable[[Any], None]:
        def on_click(_button: Any) -> None:
            try:
                action()
            except Exception:  # noqa: BLE001
                self.errors.report("a control", traceback.format_exc())

        return on_click

    # -------------------------------------------------------------------- lifetime

    def _run(self) -> None:
        next_status = next_plot = 0.0
        while not self._closed.is_set():
            try:
                self._teach_step()
                now = time.monotonic()
                if now >= next_status:
                    plots = now >= next_plot
                    self.refresh(plots=plots)
                    next_status = now + STATUS_EVERY_S
                    if plots:
                        next_plot = time.monotonic() + self.plot_every
                    status = self._status
                    if status is not None and not status.running and status.phase != "created":
                        self.refresh(plots=True)  # the final picture, then this thread ends
                        return
                # Asleep until something is due: the next status, the teacher's next answer,
                # or (holding fewer than two pairs) a pair coming ready. Each wake-up takes
                # the interpreter lock from the agent; an answer from the browser refills
                # the panel itself, in the kernel's thread.
                with self._lock:
                    need = len(self._held) < _HOLD
                    due = next_status
                    if self._teacher is not None and self._held:
                        due = min(due, self._teacher_next)
                wait = max(0.0, due - time.monotonic())
                if need:
                    self._fill(timeout=wait)
                elif wait > 0:
                    self._closed.wait(wait)
            except Exception:  # noqa: BLE001 - the person must see it
                self.errors.report("the panel's refresh thread", traceback.format_exc())
                if not self._workbench_alive():
                    return  # nothing more will change; the error stays on show
                self._closed.wait(1.0)

    def _workbench_alive(self) -> bool:
        try:
            status = self.wb.status()
        except Exception:  # noqa: BLE001 - e.g. its database was closed
            return False
        return status.running or status.phase == "created"

    @property
    def refreshing(self) -> bool:
        """Whether the panel's refresh thread is still running."""
        return self._thread.is_alive()

    def close(self) -> None:
        """Stop the refresh thread and close the widget (the workbench keeps running)."""
        # Also reached from __del__ of a panel whose __init__ failed half-way.
        closed: threading.Event | None = getattr(self, "_closed", None)
        if closed is not None:
            closed.set()
        thread: threading.Thread | None = getattr(self, "_thread", None)
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
        lock = getattr(self, "_lock", None)
        if lock is not None:
            with lock:
                # Pairs taken from the workbench but never answered go back to its queue.
                for held in self._held:
                    self.wb.requeue(held.query.id)
                self._held.clear()
                if getattr(self, "_viewing", False):
                    self._viewing = False
                    self.wb.remove_viewer()
        for child in getattr(self, "children", ()):
            child.close()
        super().close()

    def _repr_mimebundle_(self, **kwargs: Any) -> Any:
        bundle = super()._repr_mimebundle_(**kwargs)
        data = bundle[0] if isinstance(bundle, tuple) else bundle
        if isinstance(data, dict):
            # Front ends that cannot show the widget show this text instead.
            data["text/plain"] = (
                "prefrl-nb labelling panel. If you can read this, the notebook's front end "
                "did not load the widget: open the notebook in JupyterLab >= 4 or Notebook "
                ">= 7 (with ipywidgets 8 and anywidget installed in the same environment), "
                "trust it, and run the cell again."
            )
        return bundle


# ------------------------------------------------------------------------- helpers


def _default_labeller() -> str:
    try:
        import getpass

        name = getpass.getuser()
    except Exception:  # noqa: BLE001 - no login name in some containers
        name = ""
    name = "".join(c for c in name if c.isalnum() or c in "-_.") or "user"
    return f"human:{name}"
