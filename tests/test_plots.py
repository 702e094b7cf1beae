"""The figures of a session's plots (matplotlib, no browser)."""

from __future__ import annotations

import numpy as np

from prefrl_nb.session.views import History
from prefrl_nb.ui.plots import history_key, plot_figure


def test_plots_say_so_where_no_true_reward_exists() -> None:
    empty = np.zeros((0, 2))
    history = History(
        returns=(), eval_returns=(), baseline_returns=(), labels=((0, 1), (100, 4)), fits=(),
        segment_returns=np.array([[1.0, np.nan], [2.0, np.nan], [0.5, np.nan]]),
        episode_rewards=np.array([[np.nan, 0.1], [np.nan, 0.3]]), has_true_reward=False,
    )
    titles = [ax.get_title() for ax in plot_figure(history).axes]
    assert sum("no true reward" in t for t in titles) == 3
    with_truth = History(
        returns=((10, 1.0), (20, 3.0)), eval_returns=(), baseline_returns=((10, 2.0),),
        labels=(), fits=(), segment_returns=np.array([[0.0, 0.0], [1.0, 2.0], [2.0, 3.0]]),
        episode_rewards=empty, has_true_reward=True,
    )
    titles = [ax.get_title() for ax in plot_figure(with_truth).axes]
    assert "r = 0.98" in titles[0] and not any("no true reward" in t for t in titles)


def test_the_return_plot_marks_where_the_reward_model_was_refitted() -> None:
    from prefrl_nb.reward.training import FitReport

    def fit(timesteps: int | None) -> FitReport:
        return FitReport(train_loss=0.6, val_loss=0.7, val_accuracy=0.6, l2=(0.01,), epochs=5,
                         seconds=0.1, n_train=8, n_val=2, return_correlation=None,
                         timesteps=timesteps)

    history = History(
        returns=((100, 1.0), (900, 3.0)), eval_returns=(), baseline_returns=(), labels=(),
        fits=((4, fit(0)), (8, fit(512)), (12, fit(None))), segment_returns=np.zeros((0, 2)),
        episode_rewards=np.zeros((0, 2)), has_true_reward=True,
    )
    returns_ax = plot_figure(history).axes[2]
    rug = [line for line in returns_ax.get_lines() if line.get_label() == "reward model refitted"]
    # A fit from before fits knew their timestep (an older checkpoint) has no mark.
    assert len(rug) == 1 and list(rug[0].get_xdata()) == [0, 512]


def test_the_history_key_changes_with_what_is_drawn_only() -> None:
    def history(**kw: object) -> History:
        base: dict[str, object] = dict(
            returns=((10, 1.0),), eval_returns=(), baseline_returns=(), labels=((0, 2),),
            fits=(), segment_returns=np.array([[1.0, 2.0]]), episode_rewards=np.zeros((0, 2)),
            has_true_reward=True)
        return History(**{**base, **kw})  # type: ignore[arg-type]

    key = history_key(history())
    assert history_key(history()) == key  # equal data, equal key: no redraw
    for change in (dict(returns=((10, 1.0), (20, 2.0))), dict(labels=((0, 3),)),
                   dict(segment_returns=np.array([[1.0, 2.5]])), dict(has_true_reward=False),
                   dict(episode_rewards=np.ones((3, 2)))):
        assert history_key(history(**change)) != key, change
