"""Figures of a session's report (matplotlib, object API: safe outside the main thread)."""

from __future__ import annotations

from typing import Any

import numpy as np
from matplotlib.figure import Figure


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
