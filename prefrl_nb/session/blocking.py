"""Waiting in a notebook cell without freezing the labelling panel.

While a cell runs, ipykernel handles no widget messages, so a panel shown above a
blocking ``wb.wait()`` would receive no answers. Inside a kernel, :func:`ui_polling`
uses jupyter-ui-poll to process pending UI events (comm messages) from inside the wait;
requests to run other cells (Run All) are kept and run after this cell, in order.
Outside a kernel (scripts, tests) it does nothing. :func:`wait_for` is the wait itself,
with its progress bars (:class:`WaitProgress`).
"""

from __future__ import annotations

import contextlib
import math
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING, Any

from prefrl_nb.session.workers import WorkbenchError

if TYPE_CHECKING:
    from prefrl_nb.session.state import SessionState


def in_kernel() -> bool:
    """Whether this runs inside an IPython kernel (a notebook)."""
    # A kernel has imported IPython long before; a script that has not is no kernel, and
    # importing IPython to find that out takes half a second beside a training agent.
    ipython = sys.modules.get("IPython")
    if ipython is None:
        return False
    shell = ipython.get_ipython()
    return shell is not None and getattr(shell, "kernel", None) is not None


@contextlib.contextmanager
def ui_polling() -> Iterator[Callable[[], None]]:
    """Yields ``poll()``: call it often while blocking; it handles waiting UI events."""
    if not in_kernel():
        yield lambda: None
        return
    from IPython import get_ipython

    kernel = get_ipython().kernel
    if not hasattr(kernel, "do_one_iteration"):
        # ipykernel 7.4 dropped the call jupyter-ui-poll drives: polling would do nothing.
        warnings.warn(
            "this kernel's ipykernel cannot process widget messages during a wait, so the "
            "labelling panel does not respond while this cell runs; install ipykernel<7 "
            "(pip install 'ipykernel<7') and restart the kernel", stacklevel=3)
        yield lambda: None
        return
    from jupyter_ui_poll import ui_events

    with ui_events() as poll:
        yield lambda: poll(20)


class WaitProgress:
    """The bars a wait shows: the agent's steps and the labels, against their targets
    (``tqdm.auto``: widgets in a notebook, text on a terminal's stderr).

    Redrawn at most every ``every`` seconds and only when a count moved: in a notebook each
    redraw is a widget message the kernel sends beside the training agent.

    Args:
        steps: The steps the wait is for (or the session's total).
        labels: The labels the wait is for (or the label budget).
        enabled: False: no bars (every method does nothing).
    """

    def __init__(self, *, steps: int, labels: int, enabled: bool = True,
                 every: float = 0.5) -> None:
        self._bars: tuple[Any, Any] | None = None
        self._every = every
        self._shown: tuple[int, int, str] | None = None
        self._at = -math.inf
        if enabled:
            from tqdm.auto import tqdm

            self._bars = (
                tqdm(total=steps, desc="steps", unit="step", dynamic_ncols=True, position=0),
                tqdm(total=labels, desc="labels", unit="label", dynamic_ncols=True,
                     position=1),
            )

    def update(self, timesteps: int, labels: int, phase: str, *, force: bool = False) -> None:
        """Show these counts (now if ``force``, else if ``every`` seconds have passed)."""
        if self._bars is None or (timesteps, labels, phase) == self._shown:
            return
        now = time.monotonic()
        if not force and now - self._at < self._every:
            return
        self._at, self._shown = now, (timesteps, labels, phase)
        steps_bar, labels_bar = self._bars
        steps_bar.n = min(timesteps, steps_bar.total)
        steps_bar.set_postfix_str(phase, refresh=False)
        labels_bar.n = min(labels, labels_bar.total)
        for bar in self._bars:
            bar.refresh()

    def close(self) -> None:
        if self._bars is not None:
            for bar in self._bars:
                bar.close()
            self._bars = None


def wait_for(
    state: SessionState, *, labels: int | None, timesteps: int | None, timeout: float | None,
    finished: bool, progress: bool, total_timesteps: int, label_budget: int,
) -> bool:
    """What :meth:`Workbench.wait <prefrl_nb.workbench.Workbench.wait>` does: poll the
    session's progress until the condition is met, with the panel kept live.

    Args:
        total_timesteps: The bar of steps when ``timesteps`` is None.
        label_budget: The bar of labels when ``labels`` is None.

    Returns:
        True when the condition was met, False on timeout or when the session ended
        before it could be.

    Raises:
        prefrl_nb.session.workers.WorkbenchError: a worker failed.
    """
    deadline = None if timeout is None else time.monotonic() + timeout
    # In a kernel the panel's clicks are handled at each poll, so often; elsewhere
    # rarely: every wake-up takes the interpreter lock from the agent for a moment.
    interval = 0.05 if in_kernel() else 0.25
    bars = WaitProgress(steps=timesteps or total_timesteps,
                        labels=labels or label_budget, enabled=progress)
    p = state.progress()
    try:
        with ui_polling() as poll:
            while True:
                p = state.progress()
                if p.error is not None:
                    raise WorkbenchError(f"the session stopped with an error:\n{p.error}")
                bars.update(p.timesteps, p.labels, p.phase)
                done = (
                    (labels is None or p.labels >= labels)
                    and (timesteps is None or p.timesteps >= timesteps)
                    and (not finished or p.phase == "finished")
                )
                if done:
                    return True
                if p.phase in ("finished", "stopped"):
                    return False
                if deadline is not None and time.monotonic() > deadline:
                    return False
                poll()
                time.sleep(interval)
    finally:
        bars.update(p.timesteps, p.labels, p.phase, force=True)
        bars.close()
