"""Lockstep sessions: the same seed gives the same session, bit for bit."""

from __future__ import annotations

import hashlib
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from prefrl_nb import Config, Experimental, Workbench
from prefrl_nb.rl.agent import observation_normalizers
from prefrl_nb.teachers import PerfectTeacher, make_teacher

SMALL_PPO = {"n_steps": 256, "batch_size": 64, "n_epochs": 4}


def run_lockstep(path: Path, seed: int, teacher: Any, **kw: Any) -> dict[str, Any]:
    """A lockstep CartPole session; returns what must be equal between same-seed runs."""
    cfg = Config(env_id="CartPole-v1", total_timesteps=3_000, label_budget=16, seed=seed,
                 render_clips=False, algorithm_kwargs=SMALL_PPO, lockstep=True,
                 lockstep_rounds=3, eval_episodes=1, **kw)
    with Workbench(cfg, path) as wb:
        assert wb.lockstep
        wb.start()
        wb.teach(teacher)
        assert wb.wait(finished=True, timeout=300), wb.status()
        wb.stop()
        comparisons = []
        for c in wb.db.comparisons():
            left, right = wb.db.get_segments([c.left_id, c.right_id])
            comparisons.append((c.label, c.labeller, digest(left.obs, left.actions),
                                digest(right.obs, right.actions)))
        reward = wb.reward_model
        assert reward is not None
        reward_params = digest(*(v.numpy() for _, v in sorted(reward.state_dict().items())
                                 if hasattr(v, "numpy")))
        agent = wb.agent()
        policy = digest(*(p.detach().numpy() for p in agent.policy.parameters()))
        counts = [float(n.count) for n in observation_normalizers(agent)]
        return {"comparisons": comparisons, "reward": reward_params, "policy": policy,
                "normalizer_counts": counts,
                "fit_labels": [n for n, _ in wb.history().fits],
                "fit_epochs": [r.epochs for _, r in wb.history().fits],
                "fit_timesteps": [r.timesteps for _, r in wb.history().fits],
                "evals": wb.history().eval_returns,
                "labels": wb.num_labels()}


def digest(*arrays: Any) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def test_two_lockstep_runs_with_one_seed_are_identical_and_another_seed_differs(
    tmp_path: Path,
) -> None:
    a = run_lockstep(tmp_path / "a.sqlite", 3, make_teacher("stochastic", seed=0, beta=1.0))
    b = run_lockstep(tmp_path / "b.sqlite", 3, make_teacher("stochastic", seed=0, beta=1.0))
    c = run_lockstep(tmp_path / "c.sqlite", 4, make_teacher("stochastic", seed=0, beta=1.0))
    assert a["labels"] == 16 and len(a["comparisons"]) == 16
    assert a["comparisons"] == b["comparisons"]
    assert a["reward"] == b["reward"]
    assert a["policy"] == b["policy"]
    assert a["fit_labels"] == b["fit_labels"]
    assert a["evals"] == b["evals"] and len(a["evals"]) == 10
    assert a["comparisons"] != c["comparisons"]
    assert a["reward"] != c["reward"] and a["policy"] != c["policy"]


@pytest.mark.parametrize("normalize", [False, True], ids=["raw", "normalized-observations"])
def test_evaluations_in_the_fit_process_equal_those_in_the_agents_thread(
    tmp_path: Path, normalize: bool,
) -> None:
    # With child processes the agent's evaluations run in the fit process, between fits;
    # without, in the agent's thread. The same policies, so the same returns, in order;
    # with observation statistics in the policy, the copy sent away carries them.
    there = run_lockstep(tmp_path / "a.sqlite", 5, PerfectTeacher(),
                         normalize_observations=normalize)
    here = run_lockstep(tmp_path / "b.sqlite", 5, PerfectTeacher(), child_processes=False,
                        normalize_observations=normalize)
    assert there["policy"] == here["policy"]
    if normalize:
        # The untrained policy's 2,048 steps and first observation, then each rollout of
        # 256 once PPO has trained on it: 12 rollouts, the last not added after its update.
        assert there["normalizer_counts"] == [pytest.approx(2_049 + 11 * 256, abs=1e-3)]
    else:
        assert there["normalizer_counts"] == []
    assert [t for t, _ in there["evals"]] == list(range(300, 3_001, 300))
    assert there["evals"] == here["evals"]
    assert len({r for _, r in there["evals"]}) > 1, "the policy changed while it trained"


def test_lockstep_fits_once_per_round_on_every_label_asked(tmp_path: Path) -> None:
    cfg = Config(env_id="CartPole-v1", total_timesteps=4_000, label_budget=20, seed=0,
                 render_clips=False, algorithm_kwargs=SMALL_PPO, lockstep=True,
                 lockstep_rounds=3, eval_episodes=1)
    with Workbench(cfg, tmp_path / "s.sqlite") as wb:
        wb.start()
        wb.teach(PerfectTeacher())
        assert wb.wait(finished=True, timeout=300), wb.status()
        fits = [n for n, _ in wb.history().fits]
        labels = [n for _, n in wb.history().labels]
    # The initial 5, then rounds of ceil(15 / 3) = 5: each fit sees every label asked so
    # far, answered (a perfect teacher never says "can't tell").
    assert fits == [5, 10, 15, 20]
    assert labels[-1] == 20


def test_lockstep_is_the_default_while_a_teacher_answers_panels(monkeypatch: Any) -> None:
    monkeypatch.delenv("PREFRL_AUTO_TEACHER", raising=False)
    assert not Config().uses_lockstep
    monkeypatch.setenv("PREFRL_AUTO_TEACHER", "perfect")
    assert Config().uses_lockstep
    assert not Config(lockstep=False).uses_lockstep


def test_lockstep_fits_can_stop_early_and_stay_reproducible(tmp_path: Path) -> None:
    from prefrl_nb.session.fit_process import fit_epochs

    teacher = PerfectTeacher
    full = run_lockstep(tmp_path / "a.sqlite", 6, teacher())
    early = run_lockstep(tmp_path / "b.sqlite", 6, teacher(),
                         experimental=Experimental(lockstep_early_stopping=True))
    again = run_lockstep(tmp_path / "c.sqlite", 6, teacher(),
                         experimental=Experimental(lockstep_early_stopping=True))
    assert full["fit_labels"] == early["fit_labels"] == [4, 8, 12, 16]
    assert full["fit_epochs"] == [fit_epochs(n) for n in full["fit_labels"]]
    # The first fit (from scratch) in full; the later ones stop once the held-out loss
    # has not improved for fit_patience epochs.
    assert early["fit_epochs"][0] == full["fit_epochs"][0]
    pairs = list(zip(early["fit_epochs"][1:], full["fit_epochs"][1:], strict=True))
    assert all(e <= f for e, f in pairs) and any(e < f for e, f in pairs)
    assert early == again
    assert early["reward"] != full["reward"]


def test_lockstep_fits_beside_the_agent_are_taken_up_later_and_stay_reproducible(
    tmp_path: Path,
) -> None:
    waited = run_lockstep(tmp_path / "a.sqlite", 6, PerfectTeacher())
    lagged = run_lockstep(tmp_path / "b.sqlite", 6, PerfectTeacher(),
                          experimental=Experimental(lockstep_fit_lag=2))
    again = run_lockstep(tmp_path / "c.sqlite", 6, PerfectTeacher(),
                          experimental=Experimental(lockstep_fit_lag=2))
    assert lagged == again
    # Without child processes each fit is made at its round and taken up as late: the
    # same session.
    here = run_lockstep(tmp_path / "d.sqlite", 6, PerfectTeacher(),
                        experimental=Experimental(lockstep_fit_lag=2),
                        child_processes=False)
    assert here == lagged
    assert lagged["fit_labels"] == waited["fit_labels"] == [4, 8, 12, 16]
    # The first fit is waited for; each later one is taken up two rollouts (of 256 steps)
    # after its round, or at the next round if that comes first, or as training ends.
    rounds, later = waited["fit_timesteps"], lagged["fit_timesteps"]
    ends = [*rounds[2:], 3_072]
    assert later[0] == rounds[0]
    assert later[1:] == [min(t + 2 * 256, end) for t, end in zip(rounds[1:], ends, strict=True)]
    assert any(t + 2 * 256 <= end for t, end in zip(rounds[1:], ends, strict=True))
    assert lagged["policy"] != waited["policy"]


def test_a_fit_pending_when_a_lagged_session_stops_is_made_again_when_it_resumes(
    tmp_path: Path, monkeypatch: Any,
) -> None:
    from prefrl_nb.session.fitting import RewardFitter

    start_fit = RewardFitter.start_fit
    started = threading.Event()

    def stop_once_started(self: RewardFitter, stop: Any, **kw: Any) -> Any:
        pending = start_fit(self, stop, **kw)
        monkeypatch.setattr(RewardFitter, "start_fit", start_fit)
        stop.set()  # the person stops the session while the fit runs beside the agent
        started.set()
        return pending

    monkeypatch.setattr(RewardFitter, "start_fit", stop_once_started)
    path = tmp_path / "s.sqlite"
    cfg = Config(env_id="CartPole-v1", total_timesteps=3_000, label_budget=16, seed=0,
                 render_clips=False, algorithm_kwargs=SMALL_PPO, lockstep=True,
                 lockstep_rounds=3, eval_episodes=1,
                 experimental=Experimental(lockstep_fit_lag=2))
    with Workbench(cfg, path) as wb:
        wb.start()
        wb.teach(PerfectTeacher())
        assert started.wait(120), wb.status()
        wb.stop()
        assert wb.status().error is None
        # The second round's 8 labels are in the database; its fit was dropped unfinished.
        assert wb.num_labels() == 8
        assert [n for n, _ in wb.history().fits] == [4]
    wb = Workbench.open(path)
    with wb:
        stopped_at = wb.status().timesteps
        wb.start()
        wb.teach(PerfectTeacher())
        assert wb.wait(finished=True, timeout=300), wb.status()
        fits = wb.history().fits
        assert wb.status().error is None
    # Resumed, the agent first waits for a fit on every label (none was lost), then each
    # later round's fit runs beside it again.
    assert [n for n, _ in fits] == [4, 8, 12, 16]
    assert fits[1][1].timesteps == stopped_at
    taken_up = [r.timesteps for _, r in fits[1:]]
    assert taken_up == sorted(set(taken_up)), taken_up


def test_lockstep_fit_lag_must_be_a_whole_number_of_rollouts() -> None:
    for bad in (-1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="lockstep_fit_lag"):
            Experimental(lockstep_fit_lag=bad)  # type: ignore[arg-type]


def test_a_last_fit_that_fails_as_training_ends_is_the_sessions_error_and_the_policy_is_saved(
    tmp_path: Path, monkeypatch: Any,
) -> None:
    from prefrl_nb.session.fitting import RewardFitter
    from prefrl_nb.workbench import WorkbenchError

    def broken(self: RewardFitter, *args: Any) -> bool:
        raise RuntimeError("the fit process went away")

    # A lag longer than the run: every fit after the first is still pending at the end.
    monkeypatch.setattr(RewardFitter, "finish_fit", broken)
    cfg = Config(env_id="CartPole-v1", total_timesteps=1_500, label_budget=12, seed=0,
                 render_clips=False, algorithm_kwargs=SMALL_PPO, lockstep=True,
                 lockstep_rounds=1, eval_episodes=1,
                 experimental=Experimental(lockstep_fit_lag=100))
    with Workbench(cfg, tmp_path / "s.sqlite") as wb:
        wb.start()
        wb.teach(PerfectTeacher())
        with pytest.raises(WorkbenchError, match="the fit process went away"):
            wb.wait(finished=True, timeout=120)
        assert "fit worker" in (wb.status().error or "")
        assert wb.agent().num_timesteps >= 1_500  # saved after the failure
        wb.stop()


def test_an_agent_that_explores_first_is_asked_about_only_after_it_has(
    tmp_path: Path,
) -> None:
    # Exploring to 1,000 steps takes four rollouts of 256: the initial labels are asked,
    # and the first fit made, at the fifth (1,024 steps), not before the agent moves.
    a = run_lockstep(tmp_path / "a.sqlite", 3, PerfectTeacher(),
                     experimental=Experimental(explore_steps=1_000))
    plain = run_lockstep(tmp_path / "c.sqlite", 3, PerfectTeacher())
    assert a["fit_timesteps"][0] == 1_024 and plain["fit_timesteps"][0] == 0
    assert a["labels"] == 16 and a["fit_labels"] == plain["fit_labels"]
    assert a["comparisons"] != plain["comparisons"], "asked on the explorer's clips"
    assert a["policy"] != plain["policy"]


def concurrent_explorer(explore_steps: int) -> Config:
    """A small CartPole session, labels asked concurrently, exploring its first steps."""
    return Config(env_id="CartPole-v1", total_timesteps=4_000, label_budget=10, seed=0,
                  render_clips=False, algorithm_kwargs=SMALL_PPO, lockstep=False,
                  eval_episodes=1,
                  experimental=Experimental(explore_steps=explore_steps))


def test_while_the_agent_explores_nothing_is_asked_and_the_status_says_so(
    tmp_path: Path,
) -> None:
    cfg = concurrent_explorer(2_500)
    seen = []
    with Workbench(cfg, tmp_path / "s.sqlite") as wb:
        wb.start()
        wb.teach(PerfectTeacher())
        while wb.status().phase in ("collecting", "exploring"):
            status = wb.status()
            seen.append((status.phase, status.timesteps, wb.db.num_queries()))
            time.sleep(0.005)
        assert wb.wait(finished=True, timeout=300), wb.status()
        first_fit = wb.history().fits[0][1].timesteps
    exploring = [(t, asked) for phase, t, asked in seen if phase == "exploring"]
    assert exploring, "the status shows the agent exploring"
    assert all(asked == 0 for _, asked in exploring)
    assert first_fit >= 2_500


def test_explore_steps_must_leave_time_for_the_labels() -> None:
    for bad in (-1, True, 1.5):
        with pytest.raises(ValueError, match="explore_steps must be a whole number"):
            Experimental(explore_steps=bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="explore_steps must leave time to ask the labels"):
        Config(total_timesteps=50_000, experimental=Experimental(explore_steps=45_000))
    assert Config(total_timesteps=50_000, experimental=Experimental(explore_steps=44_999)
                  ).experimental.explore_steps == 44_999


def test_a_session_stopped_while_exploring_explores_on_when_it_resumes(
    tmp_path: Path,
) -> None:
    cfg = concurrent_explorer(3_000)
    path = tmp_path / "s.sqlite"
    with Workbench(cfg, path) as wb:
        wb.start()
        deadline = time.monotonic() + 60
        while wb.status().timesteps < 600 and time.monotonic() < deadline:
            time.sleep(0.02)
        wb.stop()
        stopped_at = wb.status().timesteps
        assert wb.db.num_queries() == 0
    assert 600 <= stopped_at < 3_000
    with Workbench.open(path) as wb:
        assert wb.status().timesteps == stopped_at
        wb.start()
        wb.teach(PerfectTeacher())
        assert wb.wait(finished=True, timeout=300), wb.status()
        first_fit = wb.history().fits[0][1].timesteps
        assert wb.num_labels() == 10
    assert first_fit >= 3_000, "the resumed agent explored to the end before any label"
