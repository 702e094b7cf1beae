"""Fitting: r̂'s normalization statistics come from the steps ``Config.normalize_on`` names."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from prefrl_nb import Config, Experimental, Workbench
from prefrl_nb.reward.features import segment_features
from prefrl_nb.teachers import PerfectTeacher

SMALL_PPO = {"n_steps": 256, "batch_size": 64, "n_epochs": 2}


def labelled_stats(wb: Workbench) -> tuple[np.ndarray, np.ndarray]:
    """Each member's mean and std of its raw r̂ on every labelled step, two ``(M,)``."""
    left, right, _ = wb.db.training_set()
    segs = segment_features(list(left) + list(right), wb.reward_model.absorbing_flag)
    raw = wb.reward_model.raw_rewards(np.concatenate([s.obs for s in segs]),
                                      np.concatenate([s.actions for s in segs])).double()
    return raw.mean(1).numpy(), raw.std(1, correction=0).numpy()


@pytest.mark.parametrize("normalize_on", ["recent", "recent+labels", "labels"])
def test_normalization_on_labels_ignores_the_agents_recent_steps(
    tmp_path: Path, normalize_on: str,
) -> None:
    cfg = Config(env_id="CartPole-v1", total_timesteps=2_048, label_budget=12, seed=0,
                 render_clips=False, algorithm_kwargs=SMALL_PPO, lockstep=True,
                 lockstep_rounds=2, eval_episodes=1, child_processes=False,
                 experimental=Experimental(normalize_on=normalize_on))  # type: ignore[arg-type]
    with Workbench(cfg, tmp_path / "s.sqlite") as wb:
        wb.start()
        wb.teach(PerfectTeacher())
        assert wb.wait(finished=True, timeout=300), wb.status()
        wb.stop()
        model = wb.reward_model
        assert model is not None
        snap = model._snapshot
        mean, std = labelled_stats(wb)
        on_labels = (np.allclose(snap.mean.flatten().numpy(), mean, atol=1e-4)
                     and np.allclose(snap.std.flatten().numpy(), std, rtol=1e-3))
    # With "labels" the published statistics are those of the labelled steps, each
    # weighed alike (the window holds them and nothing else); recent steps differ.
    assert on_labels == (normalize_on == "labels")


def test_normalize_on_is_checked() -> None:
    with pytest.raises(ValueError, match="normalize_on"):
        Experimental(normalize_on="everything")  # type: ignore[arg-type]


def test_a_config_saved_with_the_old_normalize_on_labels_flag_still_opens() -> None:
    old = {k: v for k, v in Config().to_dict().items() if k != "experimental"}
    on = Config.from_dict({**old, "normalize_on_labels": True}).experimental.normalize_on
    off = Config.from_dict({**old, "normalize_on_labels": False}).experimental.normalize_on
    assert (on, off) == ("recent+labels", "recent")


def test_beside_the_agent_a_refit_waits_until_the_agent_took_the_last_one_up(
    tmp_path: Path,
) -> None:
    # Labels come far faster than rollouts end (CartPole, 2,048-step rollouts, an answer
    # every 20 ms): each rollout takes up one model, so there is one refit per rollout at
    # most (without the wait, 7 fits in 4 rollouts).
    cfg = Config(env_id="CartPole-v1", total_timesteps=8_192, label_budget=80, seed=0,
                 render_clips=False, lockstep=False, initial_label_fraction=0.05,
                 labels_done_at=0.5, eval_episodes=1)
    with Workbench(cfg, tmp_path / "s.sqlite") as wb:
        wb.start()
        wb.teach(PerfectTeacher(), interval=0.02)
        assert wb.wait(finished=True, timeout=300), wb.status()
        fits, rollouts = len(wb.history().fits), wb._actor.rollouts  # type: ignore[union-attr]
        assert rollouts == 4
        # The initial fit, then at most one per rollout.
        assert 2 <= fits <= 1 + rollouts, (fits, rollouts)
        assert wb.num_labels() > 3 * fits, "labels came faster than fits"
