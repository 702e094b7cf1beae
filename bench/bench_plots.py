"""CPU time of one redraw of the panel's live plots, and the refresh cadence it leads to.

Run from the repository root::

    .venv/bin/python -m bench.bench_plots

The panel's refresh thread redraws the four live plots (:func:`prefrl_nb.ui.plots.render_plots`)
when the data changed, in the kernel's process, where the drawing holds the interpreter lock
against the agent's loop. The history drawn here is the size of a session after 60k steps and
50 labels (60 returns, 10 evaluations, 16 fits, 500 scored segments, a 1,000-step episode). The
redraw's CPU time is the median over ``--repeats``; the cadence is
:func:`prefrl_nb.ui.panel.plot_delay` for it at the panel's default ``plot_every``. The last line
printed is one JSON object; each run is appended to ``docs/results/plots.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from bench.results import record
from prefrl_nb.reward.training import FitReport
from prefrl_nb.session.views import History
from prefrl_nb.ui.panel import plot_delay
from prefrl_nb.ui.plots import plot_figure, render_plots

PLOT_EVERY = 2.5  # the panel's default


def session_history(seed: int = 0) -> History:
    rng = np.random.default_rng(seed)
    fits = tuple((n, FitReport(0.5, 0.6, 0.8, (1e-3,) * 3, 10, 0.5, n, n // 3, 0.9))
                 for n in range(5, 51, 3))
    return History(
        returns=tuple((i * 1_000, float(i)) for i in range(60)),
        eval_returns=tuple((i * 6_000, float(i)) for i in range(10)), baseline_returns=(),
        labels=tuple((i * 1_000, i) for i in range(50)), fits=fits,
        segment_returns=rng.normal(size=(500, 2)), episode_rewards=rng.normal(size=(1_000, 2)),
        has_true_reward=True,
    )


def cpu_seconds(fn: object, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        started = time.thread_time()
        fn()  # type: ignore[operator]
        out.append(time.thread_time() - started)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args()
    history = session_history()
    render_plots(history)  # fonts and caches loaded once, as in a running panel
    redraw = statistics.median(cpu_seconds(lambda: render_plots(history), args.repeats))
    build = statistics.median(cpu_seconds(lambda: plot_figure(history), args.repeats))
    delay = plot_delay(PLOT_EVERY, redraw)
    print(f"one redraw: {redraw * 1e3:.0f} ms of CPU ({build * 1e3:.0f} ms of it building the "
          f"figure, the rest drawing and PNG encoding)")
    print(f"at plot_every={PLOT_EVERY} s a redraw would take {redraw / PLOT_EVERY:.0%} of a "
          f"core; the panel redraws every {delay:.1f} s ({redraw / delay:.0%})")
    summary = {"redraw_cpu_s": round(redraw, 4), "figure_cpu_s": round(build, 4),
               "plot_every_s": PLOT_EVERY, "share_at_plot_every": round(redraw / PLOT_EVERY, 3),
               "panel_delay_s": round(delay, 2), "share": round(redraw / delay, 3),
               "repeats": args.repeats}
    record("plots", summary)  # every run kept in docs/results/plots.jsonl
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
