"""Asking: pairs are chosen and queued at once; clips are rendered only for eyes."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefrl_nb import Config, Workbench
from prefrl_nb.media.mp4 import decode_mp4
from prefrl_nb.session.child import running

SMALL_PPO = {"n_steps": 256, "batch_size": 64, "n_epochs": 2}


def test_clips_are_rendered_only_while_a_viewer_is_open(tmp_path: Path) -> None:
    cfg = Config(env_id="InvertedPendulum-v5", total_timesteps=200_000, label_budget=20,
                 lockstep=False, clip_size=(64, 64), algorithm_kwargs=SMALL_PPO)
    wb = Workbench(cfg, tmp_path / "s.sqlite").start()
    try:
        # Nobody looks: a pair comes without clips, and no clip process was started.
        first = wb.next_query(timeout=60)
        assert first is not None
        assert first.left_clip is None and first.clips_unavailable is None
        assert not first.viewable
        assert "prefrl-clips" not in [name for name, _ in running()]
        assert wb.next_query(timeout=0.5, with_clips=True) is None  # none rendered
        assert wb.requeue(first.id)

        # A viewer opens: the pairs it shows next get clips, in the order they were asked.
        wb.add_viewer()
        shown = wb.next_query(timeout=60, with_clips=True)
        assert shown is not None and shown.id == first.id
        assert shown.left_clip is not None and shown.right_clip is not None
        frames = decode_mp4(shown.left_clip)
        assert frames.shape[1:] == (64, 64, 3) and frames.std() > 2
        following = wb.next_query(timeout=60, with_clips=True)
        assert following is not None and following.viewable and following.id > shown.id
        wb.remove_viewer()
    finally:
        wb.close()


def test_clips_turned_off_say_so_instead_of_keeping_a_viewer_waiting(tmp_path: Path) -> None:
    cfg = Config(env_id="CartPole-v1", total_timesteps=200_000, label_budget=8,
                 lockstep=False, render_clips=False, algorithm_kwargs=SMALL_PPO)
    with Workbench(cfg, tmp_path / "s.sqlite") as wb:
        wb.start()
        wb.add_viewer()
        q = wb.next_query(timeout=60, with_clips=True)
        assert q is not None and q.left_clip is None
        assert q.clips_unavailable is not None and "render_clips=False" in q.clips_unavailable


def test_without_a_true_reward_the_live_plot_shows_what_the_reward_model_predicts(
    tmp_path: Path,
) -> None:
    import numpy as np

    from prefrl_nb.teachers import SimulatedTeacher
    from prefrl_nb.ui.plots import plot_figure

    def upright(obs: Any, action: Any, next_obs: Any, info: Any) -> float:
        return -abs(float(next_obs[2]))  # the pole's angle: a task the env does not pay for

    cfg = Config(env_id="CartPole-v1", true_reward=False, total_timesteps=1_536,
                 label_budget=8, lockstep=True, lockstep_rounds=2, render_clips=False,
                 algorithm_kwargs=SMALL_PPO, eval_episodes=1, seed=0)
    with Workbench(cfg, tmp_path / "s.sqlite") as wb:
        wb.start()
        wb.teach(SimulatedTeacher(reward_fn=upright, name="upright"))
        assert wb.wait(finished=True, timeout=300), wb.status()
        history = wb.history()
        assert wb.status().true_pred_correlation is None
    seg = history.segment_returns
    # The candidates of the rounds after the first fit: r̂'s returns, and no true ones.
    assert len(seg) > 0 and np.isfinite(seg[:, 0]).all() and np.isnan(seg[:, 1]).all()
    histogram = plot_figure(history).axes[0]
    assert "no true reward" in histogram.get_title() and len(histogram.patches) == 20
