"""Waiting in a notebook cell without freezing the labelling panel.

While a cell runs, ipykernel handles no widget messages, so a panel shown above a
blocking ``wb.wait()`` would receive no answers. Inside a kernel, :func:`ui_polling`
uses jupyter-ui-poll to process pending UI events (comm messages) from inside the wait;
requests to run other cells (Run All) are kept and run after this cell, in order.
Outside a kernel (scripts, tests) it does nothing.
"""

from __future__ import annotations

import contextlib
import sys
import warnings
from collections.abc import Callable, Iterator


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
