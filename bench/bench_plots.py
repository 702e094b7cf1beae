"""CPU time of the panel's live plots in the kernel: their data now, a matplotlib redraw before.

Run from the repository root::

    .venv/bin/python -m bench.bench_plots

The panel's refresh thread sends the four live plots' data
(:func:`prefrl_nb.ui.live_plots.plot_data`) when it changed, from the kernel's process, where
the work holds the interpreter lock against the agent's loop; the browser draws them. Before,
it redrew them there with matplotlib (:func:`prefrl_nb.ui.plots.render_plots`, still what
``wb.plot()`` draws), which cost so much that it redrew at most every
max(plot_every, cost / 0.1) seconds. The history here is the size of a session after 60k steps
and 50 labels (60 returns, 10 evaluations, 16 fits, 500 scored segments, a 1,000-step
episode). CPU times are medians over ``--repeats``. The last line printed is one JSON object;
each run is appended to ``docs/results/plots.jsonl``.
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
from prefrl_nb.ui.live_plots import plot_data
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
    data = statistics.median(cpu_seconds(lambda: json.dumps(plot_data(history)), args.repeats))
    size = len(json.dumps(plot_data(history)))
    old_delay = max(PLOT_EVERY, redraw / 0.1)  # what the panel waited after a redraw before
    print(f"the panel's plot data: {data * 1e3:.1f} ms of CPU, {size / 1024:.0f} KiB of JSON, "
          f"sent every {PLOT_EVERY} s while it changes: {data / PLOT_EVERY:.2%} of a core")
    print(f"a matplotlib redraw (wb.plot(); the panel before): {redraw * 1e3:.0f} ms of CPU "
          f"({build * 1e3:.0f} ms of it building the figure), {redraw / PLOT_EVERY:.0%} of a "
          f"core at plot_every={PLOT_EVERY} s, so the panel redrew every {old_delay:.1f} s")
    summary = {"data_cpu_s": round(data, 5), "data_json_bytes": size,
               "redraw_cpu_s": round(redraw, 4), "figure_cpu_s": round(build, 4),
               "plot_every_s": PLOT_EVERY, "share_at_plot_every": round(redraw / PLOT_EVERY, 3),
               "panel_delay_s": PLOT_EVERY, "share": round(data / PLOT_EVERY, 5),
               "matplotlib_delay_s": round(old_delay, 2), "repeats": args.repeats}
    record("plots", summary)  # every run kept in docs/results/plots.jsonl
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
