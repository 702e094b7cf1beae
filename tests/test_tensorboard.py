"""TensorBoard runs of a session (``Config.tensorboard_log``), read back from the event files."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from prefrl_nb import Config, Workbench
from prefrl_nb.session.tensorboard import run_folder
from prefrl_nb.teachers import PerfectTeacher
from tests.envs_for_tests import make_line_env

SMALL_PPO = {"n_steps": 256, "batch_size": 64, "n_epochs": 2}


def line_config(**kw: object) -> Config:
    base: dict[str, object] = dict(
        env_id="Line", env_factory=make_line_env, total_timesteps=3_000, label_budget=16,
        segment_length=10, algorithm_kwargs=SMALL_PPO, seed=0, eval_episodes=1,
        eval_every=1_000, n_members=2, reward_hidden_sizes=(16,), lockstep_rounds=3,
        child_processes=False,
    )
    base.update(kw)
    return Config(**base)  # type: ignore[arg-type]


def scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    """Every scalar of the run in ``folder``, (step, value) in the order written."""
    acc = EventAccumulator(str(folder), size_guidance={"scalars": 0})  # 0: keep all
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def run(wb: Workbench) -> Workbench:
    wb.start()
    wb.teach(PerfectTeacher())
    assert wb.wait(finished=True, timeout=240)
    wb.stop()
    return wb


def test_a_lockstep_session_writes_its_scalars_and_sb3s(tmp_path: Path) -> None:
    db = tmp_path / "line.sqlite"
    cfg = line_config(lockstep=True, tensorboard_log=str(tmp_path / "tb"))
    with run(Workbench(cfg, db)) as wb:
        history, status = wb.history(), wb.status()
        assert wb.tensorboard_folder == tmp_path / "tb" / "line"
    folder = run_folder(tmp_path / "tb", db)
    s = scalars(folder)
    # SB3's own training scalars, at the agent's timesteps, and r̂ of its rollouts.
    for tag in ("train/value_loss", "train/entropy_loss", "time/fps", "reward/mean"):
        assert tag in s, sorted(s)
        assert all(0 < t <= status.timesteps for t, _ in s[tag])
    # The session's: every answer, every fit, every evaluation, at the step it happened.
    assert s["session/labels"] == [(t, float(n)) for t, n in history.labels]
    assert s["session/labels"][-1][1] == status.labels == 16
    assert [t for t, _ in s["eval/true_return"]] == [t for t, _ in history.eval_returns]
    np.testing.assert_allclose([v for _, v in s["eval/true_return"]],
                               [v for _, v in history.eval_returns], rtol=1e-6)
    fits = [r for _, r in history.fits]
    assert len(s["fit/train_loss"]) == len(fits) >= 3
    assert [t for t, _ in s["fit/train_loss"]] == [r.timesteps for r in fits]
    np.testing.assert_allclose([v for _, v in s["fit/val_accuracy"]],
                               [r.val_accuracy for r in fits], rtol=1e-6)
    assert [v for _, v in s["fit/labels"]] == [float(n) for n, _ in history.fits]
    assert len(s["episode/true_return"]) == len(history.returns)
    for tag in ("session/queue_depth", "session/queries_asked", "session/steps_per_second"):
        steps = [t for t, _ in s[tag]]
        assert steps == sorted(set(steps)) and steps[-1] == status.timesteps, tag
    assert s["session/queries_asked"][-1][1] >= 16


def test_a_log_changes_nothing_a_lockstep_session_computes(tmp_path: Path) -> None:
    def outcome(tb: str | None, name: str) -> tuple[object, ...]:
        with run(Workbench(line_config(lockstep=True, tensorboard_log=tb),
                           tmp_path / f"{name}.sqlite")) as wb:
            h = wb.history()
            model = wb.agent()
            weights = np.concatenate([p.detach().numpy().ravel()
                                      for p in model.policy.parameters()])
            return h.eval_returns, h.labels, tuple(weights.tolist())

    assert outcome(str(tmp_path / "tb"), "logged") == outcome(None, "plain")


def test_a_resumed_concurrent_session_continues_its_run(tmp_path: Path) -> None:
    db = tmp_path / "resumed.sqlite"
    tb = str(tmp_path / "tb")
    with run(Workbench(line_config(lockstep=False, tensorboard_log=tb), db)) as wb:
        first = wb.status().timesteps
        first_labels = wb.history().labels
    with run(Workbench.open(db, total_timesteps=5_000, label_budget=24,
                            env_factory=make_line_env)) as wb:
        assert wb.config.tensorboard_log == tb  # saved with the session
        history, status = wb.history(), wb.status()
    folder = run_folder(tb, db)
    assert len(list(folder.glob("events.out.tfevents.*"))) == 4  # SB3's and ours, twice
    s = scalars(folder)
    labels = s["session/labels"]
    # Nothing written twice: the first run's answers, then the second's, in order.
    assert labels == [(t, float(n)) for t, n in history.labels]
    assert labels[: len(first_labels)] == [(t, float(n)) for t, n in first_labels]
    assert labels[-1][1] == status.labels == 24
    steps = [t for t, _ in s["train/value_loss"]]
    assert steps == sorted(steps) and steps[0] <= first < steps[-1] <= status.timesteps


def test_a_log_without_tensorboard_says_what_to_install(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setitem(sys.modules, "tensorboard", None)  # import tensorboard fails
    with pytest.raises(ImportError, match=r"pip install 'prefrl-nb\[tensorboard\]'"):
        Workbench(line_config(tensorboard_log=str(tmp_path / "tb")), tmp_path / "x.sqlite")
    assert not (tmp_path / "x.sqlite").exists()  # nothing made before the error
