"""The lecturer's view of a shared session: the labeller table, kept up to date.

``LabellerTable(wb)`` is a Jupyter widget showing :meth:`Workbench.labellers
<prefrl_nb.workbench.Workbench.labellers>` (answers, rate, agreement, flags and why) as a table,
redrawn every ``every`` seconds by a daemon thread of its own while the table changed, until
:meth:`LabellerTable.stop` or the workbench's database is closed (the table then stays as it
last was). An error in that thread is shown under the table, not swallowed.
"""

from __future__ import annotations

import html
import threading
import traceback
from typing import TYPE_CHECKING

import ipywidgets

from prefrl_nb.analysis.crowd import stats_html

if TYPE_CHECKING:
    from prefrl_nb.workbench import Workbench


class LabellerTable(ipywidgets.VBox):
    """The labeller table of ``wb``, refreshed every ``every`` seconds until closed.

    Args:
        wb: The runner's workbench.
        every: Seconds between two looks at the answers.
    """

    def __init__(self, wb: Workbench, *, every: float = 5.0) -> None:
        if every <= 0:
            raise ValueError(f"every must be > 0 seconds, got {every}")
        self.wb = wb
        self.every = float(every)
        self.table = ipywidgets.HTML()
        self.table.add_class("prefrl-labellers")
        # JupyterLab's and Notebook 7's look for tables, as display(HTML(...)) gets it.
        self.table.add_class("jp-RenderedHTMLCommon")
        self.error = ipywidgets.HTML()
        super().__init__([self.table, self.error])
        self._closed = threading.Event()
        self.refresh()
        self._thread = threading.Thread(target=self._run, name="prefrl-labellers", daemon=True)
        self._thread.start()

    def refresh(self) -> None:
        """Redraw the table now (only if it changed)."""
        rows = self.wb.labellers()
        text = stats_html(rows) if rows else "<i>No answers yet.</i>"
        if text != self.table.value:
            self.table.value = text

    @property
    def refreshing(self) -> bool:
        """Whether the table still follows the answers."""
        return self._thread.is_alive()

    def _run(self) -> None:
        while not self._closed.wait(self.every):
            if self.wb.db.closed:
                return  # the session was closed: the table stays as it last was
            try:
                self.refresh()
                self.error.value = ""
            except Exception:  # noqa: BLE001 - shown under the table
                if self.wb.db.closed:
                    return  # closed while reading: not an error to show
                self.error.value = (
                    "<details open><summary>Error refreshing the labeller table</summary>"
                    f"<pre>{html.escape(traceback.format_exc())}</pre></details>")

    def stop(self) -> None:
        """Stop refreshing; the widget stays on show as it last was."""
        closed = getattr(self, "_closed", None)
        if closed is not None:
            closed.set()
        thread = getattr(self, "_thread", None)
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=self.every + 5.0)

    def close(self) -> None:
        """Stop refreshing and close the widget."""
        self.stop()
        super().close()
