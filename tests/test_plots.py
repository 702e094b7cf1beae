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


def _fit(n_l2: int = 1, timesteps: int | None = 0, train: float = 0.6) -> object:
    from prefrl_nb.reward.training import FitReport

    return FitReport(train_loss=train, val_loss=float("nan"), val_accuracy=0.6,
                     l2=(0.01,) * n_l2, epochs=5, seconds=0.1, n_train=8, n_val=0,
                     return_correlation=None, timesteps=timesteps)


def test_the_live_plots_get_short_json_lists_on_one_axis_per_plot() -> None:
    import json

    from prefrl_nb.ui.live_plots import MAX_POINTS, plot_data

    returns = tuple((10 * i, float(i)) for i in range(1, 5_001))
    history = History(
        returns=returns, eval_returns=((25, 7.0), (50_000, 9.0)),
        baseline_returns=((20, 2.0), (30, 1.0)), labels=((0, 4),),
        fits=((4, _fit(timesteps=0)), (8, _fit(timesteps=512)), (12, _fit(timesteps=None))),
        segment_returns=np.array([[0.0, 3.0], [1.0, 1.0], [2.0, 2.0]]),
        episode_rewards=np.array([[1.0, 0.5], [0.0, np.inf]]), has_true_reward=True)
    data = plot_data(history)
    json.dumps(data, allow_nan=False)  # what the comm sends: no NaN, no numpy types
    seg = data["segments"]
    assert seg["true"] == [1.0, 2.0, 3.0] and seg["pred"] == [1.0, 2.0, 0.0]  # by true return
    assert seg["r"] == -0.5 and seg["n"] == 3
    assert data["episode"] == {"pred": [0.5, None], "true": [1.0, 0.0]}
    r = data["returns"]
    x = r["x"]
    assert x == sorted(set(x)) and len(r["y"]) == 3 and all(len(y) == len(x) for y in r["y"])
    train, evals, baseline = r["y"]
    # 5,000 episodes thinned to MAX_POINTS, the first and last kept, the others' x exact.
    kept = [(t, v) for t, v in zip(x, train, strict=True) if v is not None]
    assert len(kept) == MAX_POINTS and kept[0] == (10.0, 1.0) and kept[-1] == (50_000.0, 5_000.0)
    assert [(t, v) for t, v in zip(x, evals, strict=True) if v is not None] == [
        (25.0, 7.0), (50_000.0, 9.0)]
    assert [(t, v) for t, v in zip(x, baseline, strict=True) if v is not None] == [
        (20.0, 2.0), (30.0, 1.0)]
    assert r["refits"] == [0, 512]  # a fit without a timestep (an older checkpoint) has none
    assert data["fits"] == {"labels": [4, 8, 12], "train": [0.6] * 3, "val": [None] * 3,
                            "l2": [0.01] * 3}


def test_without_a_true_reward_the_live_plots_show_what_exists() -> None:
    from prefrl_nb.ui.live_plots import plot_data

    history = History(
        returns=(), eval_returns=(), baseline_returns=(), labels=((0, 1), (100, 4)), fits=(),
        segment_returns=np.array([[1.0, np.nan], [2.0, np.nan], [0.5, np.nan]]),
        episode_rewards=np.array([[np.nan, 0.1], [np.nan, 0.3]]), has_true_reward=False)
    data = plot_data(history)
    assert not data["truth"]
    seg = data["segments"]
    assert sum(seg["counts"]) == 3 and len(seg["edges"]) == len(seg["counts"]) + 1
    assert data["episode"] == {"pred": [0.1, 0.3], "true": None}
    assert data["returns"]["x"] == [0.0, 100.0] and data["returns"]["y"] == [[1.0, 4.0]]
    assert data["fits"]["labels"] == []


def test_a_fitted_session_not_running_says_where_its_model_s_views_are() -> None:
    from prefrl_nb.reward.training import FitReport

    report = FitReport(train_loss=0.6, val_loss=0.7, val_accuracy=0.6, l2=(0.3,), epochs=5,
                       seconds=0.1, n_train=8, n_val=2, return_correlation=None, timesteps=0)

    def notes(fits: tuple[tuple[int, FitReport], ...]) -> list[str]:
        history = History(
            returns=((100, 1.0),), eval_returns=(), baseline_returns=(), labels=(),
            fits=fits, segment_returns=np.zeros((0, 2)), episode_rewards=np.zeros((0, 2)),
            has_true_reward=True)
        return [t.get_text() for ax in plot_figure(history).axes[:2] for t in ax.texts]

    # Opened again and not started: a model exists, but it has scored nothing in this run.
    assert all("shows while the session runs" in n for n in notes(((8, report),)))
    assert all("yet" in n for n in notes(()))  # before any fit


def test_the_l2_axis_is_logarithmic_only_over_a_decade_or_more() -> None:
    from prefrl_nb.reward.training import FitReport

    def twin_scale(l2s: list[float]) -> str:
        fits = tuple((4 * (i + 1), FitReport(
            train_loss=0.5, val_loss=0.6, val_accuracy=0.7, l2=(x,), epochs=5, seconds=0.1,
            n_train=8, n_val=2, return_correlation=None, timesteps=0))
            for i, x in enumerate(l2s))
        history = History(
            returns=(), eval_returns=(), baseline_returns=(), labels=(), fits=fits,
            segment_returns=np.zeros((0, 2)), episode_rewards=np.zeros((0, 2)),
            has_true_reward=True)
        return str(plot_figure(history).axes[-1].get_yscale())

    assert twin_scale([0.41, 0.34, 0.34]) == "linear"  # its minor ticks' labels ran off
    assert twin_scale([1e-4, 1e-2, 1e-3]) == "log"
