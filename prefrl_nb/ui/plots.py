"""Figures of a session's report (matplotlib, object API: safe outside the main thread)."""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from matplotlib.figure import Figure
from matplotlib.markers import TICKDOWN

from prefrl_nb.reward.stats import correlation

if TYPE_CHECKING:
    from prefrl_nb.session.views import History


NOT_RUNNING_SEGMENTS = "the reward model's view of fresh segments\nshows while the session runs"
"""The note where a fitted session (one opened again, not started) has scored no candidates."""
NOT_RUNNING_EPISODE = "the agent's next episode, scored by r̂,\nshows while the session runs"
"""The same for the episode plot."""


def _smooth(y: np.ndarray, n: int = 10) -> np.ndarray:
    if len(y) < n:
        return y
    kernel = np.ones(n) / n
    return np.convolve(y, kernel, mode="valid")


def report_figure(metrics: dict[str, Any]) -> Figure:
    """Four panels: true return, labels, reward-fit losses, reward-fit accuracy."""
    fig = Figure(figsize=(11, 7), layout="constrained")
    axes = fig.subplots(2, 2)
    ax = axes[0, 0]
    baseline = metrics.get("baseline", {}).get("returns", [])
    for name, returns in (("learned reward", metrics["returns"]),
                          ("true reward (baseline)", baseline)):
        if returns:
            t, r = np.array(returns, dtype=float).T
            ax.plot(t, r, alpha=0.25)
            ax.plot(t[len(t) - len(_smooth(r)):], _smooth(r), label=name,
                    color=ax.lines[-1].get_color())
    if metrics.get("eval_returns"):
        t, r = np.array(metrics["eval_returns"], dtype=float).T
        ax.plot(t, r, "o", label="evaluation (deterministic)")
    ax.set(title=f"{metrics['env_id']}: true episode return", xlabel="timestep", ylabel="return")
    ax.legend(loc="best", fontsize=8)
    ax = axes[0, 1]
    if metrics["labels_over_time"]:
        t, n = np.array(metrics["labels_over_time"], dtype=float).T
        ax.step(t, n, where="post")
    ax.set(title="labels over training", xlabel="timestep", ylabel="labels")
    fits = metrics["fits"]
    ax = axes[1, 0]
    if fits:
        n = [f["labels"] for f in fits]
        ax.plot(n, [f["train_loss"] for f in fits], label="train")
        ax.plot(n, [f["val_loss"] for f in fits], label="validation")
        ax.legend(fontsize=8)
    ax.set(title="reward model loss (Bradley–Terry)", xlabel="labels", ylabel="loss")
    ax = axes[1, 1]
    if fits:
        n = [f["labels"] for f in fits]
        ax.plot(n, [f["val_accuracy"] for f in fits], label="val accuracy")
        corr = [np.nan if f["return_correlation"] is None else f["return_correlation"]
                for f in fits]
        ax.plot(n, corr, label="corr(predicted, true return)")
        ax.set_ylim(-1.05, 1.05)
        ax.legend(fontsize=8)
    ax.set(title="reward model quality", xlabel="labels")
    return fig


# --------------------------------------------------------------------------- live plots

def _note(ax: Any, text: str) -> None:
    """Say in an empty plot why it is empty."""
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes,
            fontsize=9, color="0.35")
    ax.set_xticks([])
    ax.set_yticks([])


def _xy(series: Sequence[tuple[float, float]]) -> tuple[np.ndarray, np.ndarray]:
    arr = np.asarray(series, dtype=float).reshape(-1, 2)
    return arr[:, 0], arr[:, 1]


def render_plots(history: History, *, dpi: int = 72) -> bytes:
    """The four live plots of :func:`plot_figure` as one PNG.

    Returns:
        The PNG file's bytes.
    """
    buf = io.BytesIO()
    plot_figure(history, dpi=dpi).savefig(buf, format="png")
    return buf.getvalue()


def plot_figure(history: History, *, dpi: int = 72) -> Figure:
    """Draw the four live plots (Agg canvas, no pyplot state: safe in a thread).

    (a) predicted against true segment return with their correlation; (b) true and
    predicted reward along a recent episode; (c) the agent's true return over timesteps,
    the baseline's when one was run, and ticks where the reward model was refitted; (d) the
    reward model's train and validation loss and its L2 coefficient. Where the task has no
    true reward, the plots say so and show what exists without it.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    fig = Figure(figsize=(10, 6.2), dpi=dpi)
    FigureCanvasAgg(fig)
    # Fixed margins: a layout engine would cost more than all the drawing.
    fig.subplots_adjust(left=0.07, right=0.93, bottom=0.08, top=0.95, wspace=0.32, hspace=0.38)
    (ax_seg, ax_ep), (ax_ret, ax_fit) = fig.subplots(2, 2)
    truth = history.has_true_reward

    # (a) predicted vs true segment return
    seg = np.asarray(history.segment_returns, dtype=float).reshape(-1, 2)
    if not truth:
        if len(seg):
            ax_seg.hist(seg[:, 0], bins=20, color="C0")
            ax_seg.set(xlabel="predicted segment return", ylabel="segments")
        ax_seg.set_title("no true reward: predicted segment returns only", fontsize=10)
    elif len(seg) == 0:
        _note(ax_seg, NOT_RUNNING_SEGMENTS if history.fits
              else "no reward model yet: nothing to compare")
        ax_seg.set_title("predicted vs true segment return", fontsize=10)
    else:
        ax_seg.scatter(seg[:, 1], seg[:, 0], s=8, alpha=0.5, color="C0")
        corr = correlation(seg[:, 1], seg[:, 0])
        r = "–" if corr is None else f"{corr:.2f}"
        ax_seg.set_title(f"predicted vs true segment return (r = {r}, {len(seg)} segments)",
                         fontsize=10)
        ax_seg.set(xlabel="true return", ylabel="predicted return")

    # (b) reward along a recent episode
    ep = np.asarray(history.episode_rewards, dtype=float).reshape(-1, 2)
    ax_ep.set_title("reward along a recent episode", fontsize=10)
    if len(ep) == 0:
        _note(ax_ep, NOT_RUNNING_EPISODE if history.fits
              else "no episode scored by a reward model yet")
    else:
        t = np.arange(len(ep))
        ax_ep.plot(t, ep[:, 1], color="C1", label="predicted r̂")
        ax_ep.set(xlabel="step", ylabel="predicted r̂")
        if truth:
            twin = ax_ep.twinx()
            twin.plot(t, ep[:, 0], color="C2", alpha=0.8, label="true r")
            twin.set_ylabel("true r")
            ax_ep.legend(handles=[*ax_ep.get_lines(), *twin.get_lines()], fontsize=8,
                         loc="upper right")
        else:
            ax_ep.set_title("reward along a recent episode (no true reward: r̂ only)",
                            fontsize=10)

    # (c) true return over timesteps
    ax_ret.set_title("agent's true episode return", fontsize=10)
    ax_ret.set_xlabel("timestep")
    if not truth:
        ax_ret.set_title("no true reward: labels given over timesteps", fontsize=10)
        if history.labels:
            x, y = _xy(history.labels)
            ax_ret.step(x, y, where="post", color="C4")
            ax_ret.set_ylabel("labels")
    elif not (history.returns or history.eval_returns or history.baseline_returns):
        _note(ax_ret, "no finished episode yet")
        ax_ret.set_xlabel("")
    else:
        if history.returns:
            x, y = _xy(history.returns)
            ax_ret.plot(x, y, ".", ms=3, alpha=0.35, color="C0", label="training episodes")
        if history.eval_returns:
            x, y = _xy(history.eval_returns)
            ax_ret.plot(x, y, "o-", ms=4, color="C0", label="evaluation (deterministic policy)")
        if history.baseline_returns:
            x, y = _xy(history.baseline_returns)
            ax_ret.plot(x, y, "--", color="C3", label="baseline (RL on true reward)")
        refits = [f.timesteps for _, f in history.fits if f.timesteps is not None]
        if refits:  # ticks hanging from the top: where the agent's reward changed
            ax_ret.plot(refits, np.ones(len(refits)), ls="", marker=TICKDOWN, ms=9, mew=1.3,
                        color="C2", zorder=3, transform=ax_ret.get_xaxis_transform(),
                        label="reward model refitted")
            ax_ret.margins(y=0.14)  # room under the ticks for a return at the top
        ax_ret.set_ylabel("true return")
        ax_ret.legend(fontsize=8, loc="lower right")

    # (d) reward-model losses and L2
    ax_fit.set_title("reward model: loss and L2 coefficient", fontsize=10)
    if not history.fits:
        _note(ax_fit, "not fitted yet:\nneeds two answers other than “can't tell”")
    else:
        n = np.asarray([f[0] for f in history.fits], dtype=float)
        train = np.asarray([f[1].train_loss for f in history.fits], dtype=float)
        val = np.asarray([f[1].val_loss for f in history.fits], dtype=float)
        l2 = np.asarray([np.mean(f[1].l2) if len(f[1].l2) else np.nan for f in history.fits])
        ax_fit.plot(n, train, "o-", ms=3, color="C0", label="train loss")
        ax_fit.plot(n, val, "o-", ms=3, color="C1", label="validation loss")
        ax_fit.set(xlabel="labels", ylabel="Bradley–Terry loss")
        twin = ax_fit.twinx()
        twin.plot(n, l2, "s--", ms=3, color="0.45", label="L2 λ (mean of members)")
        # A log axis only over a decade or more: within one, its minor ticks' labels are
        # long enough to run off the figure.
        if np.all(np.isfinite(l2)) and np.all(l2 > 0) and l2.max() >= 10 * l2.min():
            twin.set_yscale("log")
        twin.set_ylabel("L2 λ")
        ax_fit.legend(handles=[*ax_fit.get_lines(), *twin.get_lines()], fontsize=8,
                      loc="upper right")

    return fig


def history_key(history: History) -> tuple[Any, ...]:
    """Changes whenever anything :func:`render_plots` draws changes; cheap next to drawing
    (the panel redraws only when it does)."""

    def last(series: Sequence[Any]) -> Any:
        return series[-1] if series else None

    return (
        len(history.returns), last(history.returns), len(history.eval_returns),
        len(history.baseline_returns), len(history.fits), last(history.labels),
        history.segment_returns.shape, float(np.nansum(history.segment_returns)),
        history.episode_rewards.shape, float(np.nansum(history.episode_rewards)),
        history.has_true_reward,
    )
