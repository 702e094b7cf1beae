"""The panel's live plots, drawn in the browser from the session's numbers.

The kernel sends data, not pictures: :func:`plot_data` turns a
:class:`~prefrl_nb.session.views.History` into a few short lists (milliseconds of work), and
:class:`LivePlots`, an anywidget, draws them with uPlot (``static/uPlot.iife.min.js``, MIT,
vendored) in the page. Drawing the same four plots with matplotlib in the kernel took
~0.4 s of CPU a redraw, in the process where the agent trains and holding the interpreter
lock against it; the panel had to redraw less often to keep that under a tenth of a core.
:func:`prefrl_nb.ui.plots.plot_figure` still draws them for a static report
(``wb.plot()``).

The four plots are those of :func:`~prefrl_nb.ui.plots.plot_figure`: (a) predicted against
true segment return, with their correlation; (b) true and predicted reward along a recent
episode; (c) the agent's true return over timesteps, its evaluations, the baseline's when
one was run, and a tick where the reward model was refitted; (d) the reward model's losses
and its L2 coefficient. Where the task has no true reward, they show what exists without it.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

import anywidget
import numpy as np
import traitlets

from prefrl_nb.reward.stats import correlation
from prefrl_nb.ui.clip_pair import widget_files

if TYPE_CHECKING:
    from prefrl_nb.session.views import History

MAX_POINTS = 1_500
"""Most points a series sends; a longer one is thinned evenly, its last point kept."""

_FILES = widget_files()


def _num(x: Any) -> float | None:
    """A float JSON can carry (4 significant digits are more than a plot shows); None for
    NaN and infinities, which JSON cannot."""
    v = float(x)
    return float(f"{v:.5g}") if math.isfinite(v) else None


def _nums(xs: Iterable[Any]) -> list[float | None]:
    return [_num(x) for x in xs]


def _thin(n: int, limit: int = MAX_POINTS) -> np.ndarray:
    """Indices of at most ``limit`` of ``n`` points, evenly spread, the first and last kept."""
    if n <= limit:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, limit).round().astype(int))


def _aligned(*series: Sequence[tuple[float, float]]) -> dict[str, list[Any]]:
    """Series on one shared x axis, as uPlot takes them: ``x`` (sorted, unique) and a list
    of y values per series, ``None`` where a series has no point at that x (the last point
    wins where a series has two at one x)."""
    xs = sorted({float(x) for s in series for x, _ in s})
    at = {x: i for i, x in enumerate(xs)}
    ys: list[list[float | None]] = []
    for s in series:
        column: list[float | None] = [None] * len(xs)
        for x, y in s:
            column[at[float(x)]] = _num(y)
        ys.append(column)
    return {"x": _nums(xs), "y": ys}


def plot_data(history: History) -> dict[str, Any]:
    """What the browser needs to draw the four live plots: short lists of numbers.

    Returns:
        A JSON-ready dict: ``truth`` (whether the task has a true reward), ``segments``
        (true and predicted return of recent segments, sorted by the true one, and their
        correlation ``r``; without a true reward a histogram of the predicted ones),
        ``episode`` (per step of a recent episode: predicted and true reward), ``returns``
        (training episodes, evaluations and the baseline on one timestep axis, and the
        timesteps of refits; without a true reward the labels over timesteps) and ``fits``
        (per fit: labels, train and validation loss, the members' mean L2 coefficient).
    """
    truth = bool(history.has_true_reward)
    out: dict[str, Any] = {"truth": truth}

    seg = np.asarray(history.segment_returns, dtype=float).reshape(-1, 2)  # predicted, true
    if not truth:
        if len(seg):
            counts, edges = np.histogram(seg[:, 0], bins=20)
            out["segments"] = {"n": len(seg), "edges": _nums(edges),
                               "counts": [int(c) for c in counts]}
        else:
            out["segments"] = {"n": 0}
    else:
        order = np.argsort(seg[:, 1], kind="stable")
        corr = correlation(seg[:, 1], seg[:, 0]) if len(seg) else None
        out["segments"] = {"n": len(seg), "true": _nums(seg[order, 1]),
                           "pred": _nums(seg[order, 0]),
                           "r": None if corr is None else _num(corr)}

    ep = np.asarray(history.episode_rewards, dtype=float).reshape(-1, 2)  # true, predicted
    out["episode"] = {"pred": _nums(ep[:, 1]), "true": _nums(ep[:, 0]) if truth else None}

    if truth:
        keep = _thin(len(history.returns))
        train = [history.returns[i] for i in keep]
        returns = _aligned(train, history.eval_returns, history.baseline_returns)
        refits = sorted({f.timesteps for _, f in history.fits if f.timesteps is not None})
        out["returns"] = {**returns, "names": ["training episodes", "evaluation",
                                                "baseline (RL on true reward)"],
                          "refits": [int(t) for t in refits]}
    else:
        keep = _thin(len(history.labels))
        out["returns"] = {**_aligned([history.labels[i] for i in keep]), "names": ["labels"],
                          "refits": []}

    fits = history.fits
    out["fits"] = {
        "labels": [int(n) for n, _ in fits],
        "train": _nums(f.train_loss for _, f in fits),
        "val": _nums(f.val_loss for _, f in fits),
        "l2": _nums(np.mean(f.l2) if len(f.l2) else np.nan for _, f in fits),
    }
    return out


class LivePlots(anywidget.AnyWidget):
    """The four live plots, drawn in the browser (``static/live_plots.js`` with uPlot) from
    :attr:`data`, which :func:`plot_data` makes. Setting :attr:`data` redraws them."""

    _esm = "\n".join([
        (_FILES / "uPlot.iife.min.js").read_text(encoding="utf-8"),
        (_FILES / "live_plots.js").read_text(encoding="utf-8"),
    ])
    _css = "\n".join([
        (_FILES / "uPlot.min.css").read_text(encoding="utf-8"),
        (_FILES / "live_plots.css").read_text(encoding="utf-8"),
    ])

    data = traitlets.Dict().tag(sync=True)
    """The output of :func:`plot_data`; empty: nothing drawn yet."""
