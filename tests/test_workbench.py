"""The workbench: RL on r̂, label schedule, worker threads, resume, bad input."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import DummyVecEnv

from prefrl_nb import Config, Workbench
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.envs.make import UnsupportedEnvError
from prefrl_nb.envs.session_env import SessionEnv
from prefrl_nb.rl.agent import build_agent
from prefrl_nb.rl.learned_reward import LearnedRewardVecEnv
from prefrl_nb.rl.rollouts import RolloutBuffer
from prefrl_nb.session.acting import RETURN_STATS_KEY
from prefrl_nb.teachers import PerfectTeacher
from tests.envs_for_tests import LineEnv, make_line_env

SMALL_PPO = {"n_steps": 256, "batch_size": 64, "n_epochs": 4}


def line_config(**kw: object) -> Config:
    base: dict[str, object] = dict(
        env_id="Line", env_factory=make_line_env, total_timesteps=6_000, label_budget=30,
        segment_length=10, algorithm_kwargs=SMALL_PPO, seed=0, eval_episodes=2,
    )
    base.update(kw)
    return Config(**base)  # type: ignore[arg-type]


def prefrl_threads() -> list[str]:
    """Threads, and child processes, of prefrl-nb still running."""
    from prefrl_nb.session.child import running

    threads = [t.name for t in threading.enumerate() if t.name.startswith("prefrl-")]
    return threads + [name for name, _ in running()]


def final_positions(model: PPO, episodes: int = 3) -> float:
    env = make_line_env()
    xs = []
    for ep in range(episodes):
        obs, _ = env.reset(seed=100 + ep)
        for _ in range(50):
            action, _ = model.predict(obs, deterministic=True)
            obs, *_ = env.step(action)
        xs.append(float(obs[0]))
    return float(np.mean(xs))


def test_the_policy_trains_on_learned_reward_not_the_env_reward() -> None:
    # The env pays +x; the "learned" reward pays -x. The agent must go left.
    venv = DummyVecEnv([lambda: SessionEnv(make_line_env())])
    buffer = RolloutBuffer(1, max_steps=1000, env_id="Line")
    wrapper = LearnedRewardVecEnv(venv, buffer)
    wrapper.set_predictor(lambda obs, act: -obs[:, 0])
    model = build_agent(line_config(), wrapper)

    class NewRolloutNewModel(BaseCallback):
        def _on_rollout_start(self) -> None:
            wrapper.begin_rollout()

        def _on_step(self) -> bool:
            return True

    model.learn(8_000, callback=NewRolloutNewModel())
    # What SB3 stored as rewards is r̂ of the stored observations, never the env reward.
    # (SB3 flattens the observations after a rollout; rewards keep their (steps, envs) shape.)
    stored_obs = model.rollout_buffer.observations.reshape(-1)
    stored_rewards = model.rollout_buffer.rewards[:, 0]
    not_bootstrapped = ~model.rollout_buffer.episode_starts[1:, 0].astype(bool)
    np.testing.assert_allclose(
        stored_rewards[:-1][not_bootstrapped], -stored_obs[:-1][not_bootstrapped], atol=1e-5

    )
    assert final_positions(model) < -3.0


def test_a_reward_fn_teacher_teaches_what_the_env_reward_does_not_ask_for(tmp_path: Path) -> None:
    # The env rewards going right; the teacher prefers segments that end further left.
    teacher = PerfectTeacher(reward_fn=lambda obs, act, nxt, info: -info["position"])
    # 12k steps: at 8k, PPO sometimes settled at x ≈ -2 on the first models (4 of 8 runs on
    # a loaded machine); at 12k it reached the far left in 8 of 8.
    cfg = line_config(total_timesteps=12_000, label_budget=40)
    with Workbench(cfg, tmp_path / "s.sqlite") as wb:
        wb.start()
        wb.teach(teacher)
        assert wb.wait(finished=True, timeout=300), wb.status()
        status = wb.status()
        assert status.labels == 40
        assert status.clips_unavailable is not None and "cannot render" in status.clips_unavailable
        comps = wb.db.comparisons()
        assert {c.labeller for c in comps} == {teacher.labeller}
        model = wb.agent()
    assert final_positions(model) < -3.0


def test_untrained_policies_with_short_episodes_never_crash_the_session(tmp_path: Path) -> None:
    for env_id, termination in (("CartPole-v1", "env"), ("CartPole-v1", "absorb"),
                                ("Hopper-v5", "env"), ("Hopper-v5", "absorb")):
        cfg = Config(env_id=env_id, termination=termination, total_timesteps=3_000,
                     label_budget=8, render_clips=False, algorithm_kwargs=SMALL_PPO)
        with Workbench(cfg, tmp_path / f"{env_id}-{termination}.sqlite") as wb:
            wb.start()
            wb.teach(PerfectTeacher())
            assert wb.wait(labels=4, timeout=180), wb.status()
            assert wb.status().error is None
            left, right, _ = wb.db.training_set()
            assert all(len(s) == wb.segment_length for s in left + right)


def test_start_stop_twenty_times_leaks_no_threads(tmp_path: Path) -> None:
    wb = Workbench(line_config(), tmp_path / "s.sqlite")
    for _ in range(20):
        wb.start()
        time.sleep(0.05)
        # The first stop comes while the process's first agent is built, and torch imports
        # torch._dynamo on its first optimizer: ~2-3 s on an idle machine, past 5 s at a
        # load of 10, and no thread can interrupt an import. Later stops take ~0.2 s. This
        # test is about leaked threads; how soon stop() returns is tests/test_stop.py's.
        wb.stop(timeout=30)
        assert prefrl_threads() == []
    wb.close()
    with PreferenceDB(tmp_path / "s.sqlite") as db:
        assert db.get_config() is not None


@pytest.mark.parametrize("worker", ["fit", "fit-process", "queries", "rl", "teacher"])
def test_an_error_in_any_worker_surfaces_and_stops_the_session(
    worker: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import prefrl_nb.reward.ensemble
    import prefrl_nb.reward.query_selection

    def boom(*args: object, **kwargs: object) -> None:
        raise RuntimeError(f"injected failure in {worker}")

    cfg = line_config()
    teacher = PerfectTeacher()
    expected = "injected failure"
    if worker == "fit":
        cfg = line_config(child_processes=False)
        monkeypatch.setattr(prefrl_nb.reward.ensemble.RewardEnsemble, "fit", boom)
    elif worker == "fit-process":
        # A real failure inside the child: a step size that overflows the weights.
        cfg = line_config(reward_lr=1e30)
        expected = "lower the learning rate"
    elif worker == "queries":
        monkeypatch.setattr(prefrl_nb.reward.query_selection, "select_pairs", boom)
    elif worker == "rl":
        cfg = line_config(env_factory=lambda: LineEnv(fail="step"))
    else:
        monkeypatch.setattr(teacher, "judge", boom)
    wb = Workbench(cfg, tmp_path / "s.sqlite")
    wb.start()
    wb.teach(teacher)
    deadline = time.monotonic() + 30
    while wb.status().error is None and time.monotonic() < deadline:
        time.sleep(0.05)
    status = wb.status()
    assert status.error is not None and expected in status.error, status.error
    assert "Traceback" in status.error or worker == "teacher"
    assert status.phase == "error"
    wb.stop(timeout=5)
    assert prefrl_threads() == []
    with pytest.raises(Exception, match=expected):
        wb.wait(labels=1000, timeout=1)
    labels = wb.num_labels()
    wb.db.close()
    with PreferenceDB(tmp_path / "s.sqlite") as db:  # still a sound database
        assert db.num_comparisons() == labels


KILLED_SESSION = textwrap.dedent("""
    import sys
    from prefrl_nb import Config, Workbench
    from prefrl_nb.teachers import PerfectTeacher
    cfg = Config(env_id="CartPole-v1", total_timesteps=1_000_000, label_budget=200,
                 render_clips=False, algorithm_kwargs={"n_steps": 256, "batch_size": 64})
    wb = Workbench(cfg, sys.argv[1]).start()
    teacher = PerfectTeacher()
    while True:
        q = wb.next_query(timeout=1)
        if q is not None:
            c = wb.answer(q.id, teacher.judge(q.left, q.right), labeller=teacher.labeller)
            print(c.id, wb.status().timesteps, flush=True)
""")


def test_a_killed_session_resumes_with_every_acknowledged_label(tmp_path: Path) -> None:
    db_path = tmp_path / "killed.sqlite"
    proc = subprocess.Popen(
        [sys.executable, "-c", KILLED_SESSION, str(db_path)], stdout=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])},
    )
    acked: list[int] = []
    assert proc.stdout is not None
    deadline = time.monotonic() + 90
    for line in proc.stdout:
        comparison_id, timesteps = map(int, line.split())
        acked.append(comparison_id)
        if (len(acked) >= 60 and timesteps > 0) or time.monotonic() > deadline:
            break
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert len(acked) >= 60
    wb = Workbench.open(db_path, total_timesteps=1_000)
    stored = {c.id for c in wb.db.comparisons()}
    assert set(acked) <= stored
    wb.start()
    wb.teach(PerfectTeacher())
    assert wb.wait(labels=len(stored) + 5, timeout=180), wb.status()
    wb.close()


def test_bad_input_gives_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(UnsupportedEnvError, match="NoSuch"):
        Workbench(Config(env_id="NoSuchEnv-v9"), tmp_path / "a.sqlite")
    with pytest.raises(ValueError, match="label_budget"):
        Config(label_budget=0)
    with pytest.raises(ValueError, match="episode limit of 500"):
        Workbench(Config(env_id="CartPole-v1", segment_length=600), tmp_path / "b.sqlite")
    Workbench(line_config(), tmp_path / "c.sqlite").close()
    with pytest.raises(ValueError, match="already holds a session"):
        Workbench(line_config(), tmp_path / "c.sqlite")
    with pytest.raises(FileNotFoundError):
        Workbench.open(tmp_path / "missing.sqlite")


def test_cartpole_learns_from_a_perfect_teacher(tmp_path: Path) -> None:
    cfg = Config(env_id="CartPole-v1", total_timesteps=30_000, label_budget=60, seed=0,
                 render_clips=False, lockstep=False)
    with Workbench(cfg, tmp_path / "cartpole.sqlite") as wb:
        wb.start()
        wb.teach(PerfectTeacher())
        # About 60 s alone on a fast 2-core machine, 125 s alone on a slow one and 150 s
        # there beside the other test worker: the wait leaves room for a slower one still.
        assert wb.wait(finished=True, timeout=450), wb.status()
        assert wb.num_labels() == 60
        final = wb.evaluate(episodes=5)
    # A random policy scores ~20; RL on the true reward reaches 500 by ~25k steps. Thread
    # timing makes runs differ despite the seed: eight runs gave 236–500 (median 411).
    assert final is not None and final >= 150, final


def test_open_continues_a_stopped_session_with_its_labels_and_models(tmp_path: Path) -> None:
    db_path = tmp_path / "s.sqlite"
    with Workbench(line_config(total_timesteps=3_000, label_budget=20), db_path) as wb:
        wb.start()
        wb.teach(PerfectTeacher())
        assert wb.wait(finished=True, timeout=180), wb.status()
        wb.stop()
        labels = wb.num_labels()
        fits = [(n, r.train_loss, r.timesteps) for n, r in wb.history().fits]
        # A fit records the agent's steps when it was made: at most where training stopped,
        # which is past 3,000 when the last rollout ends beyond it (12 × 256 = 3,072).
        steps = wb.status().timesteps
        assert 3_000 <= steps < 3_000 + 256
        assert fits and all(t is not None and 0 <= t <= steps for *_, t in fits), (fits, steps)
        assert wb.reward_model is not None
        before = wb.reward_model.predict(np.array([[1.0, 0.0], [-1.0, 0.0]], dtype=np.float32),
                                       np.array([0, 0]))
        # The agent's return statistics (its reward's scale) are saved with its policy.
        scale = wb.db.get_meta(RETURN_STATS_KEY)
        assert scale is not None and scale["count"] > 1_000 and scale["var"] > 0
    wb = Workbench.open(db_path, env_factory=make_line_env, total_timesteps=5_000,
                        label_budget=30)
    assert wb.num_labels() == labels
    # The fits so far are in its history and status, for plots of a reopened session.
    assert [(n, r.train_loss, r.timesteps) for n, r in wb.history().fits] == fits
    assert wb.status().fit is not None
    # The reward model is the saved one, before any new fit.
    assert wb.reward_model is not None
    probe = np.array([[1.0, 0.0], [-1.0, 0.0]], dtype=np.float32)
    np.testing.assert_allclose(wb.reward_model.predict(probe, np.array([0, 0])), before, rtol=1e-5)
    wb.start()
    wb.teach(PerfectTeacher())
    assert wb.wait(finished=True, timeout=180), wb.status()
    assert 5_000 <= wb.status().timesteps < 5_000 + 512  # went on from ~3,000, not from 0
    assert wb.num_labels() == 30
    # ... and the statistics went on from the saved ones, not from scratch.
    assert wb.db.get_meta(RETURN_STATS_KEY)["count"] > scale["count"] + 1_500
    wb.close()


def test_rl_waits_while_the_labeller_is_too_far_behind(tmp_path: Path) -> None:
    cfg = line_config(wait_for_initial_labels=False, max_labels_behind=1, label_budget=20,
                      total_timesteps=4_000)
    with Workbench(cfg, tmp_path / "s.sqlite") as wb:
        wb.start()
        deadline = time.monotonic() + 30
        while wb.status().queue_depth < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        stalled = wb.status().timesteps
        time.sleep(1.0)
        assert wb.status().timesteps == stalled < 4_000  # nobody answers: RL waits
        wb.teach(PerfectTeacher())
        assert wb.wait(finished=True, timeout=180), wb.status()


def test_the_cli_reports_bad_input_clearly(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from prefrl_nb.cli import main

    cases = {
        "NoSuchEnv-v0": ["--labels", "10"],
        "CartPole-v1": ["--labels", "0"],
        "Acrobot-v1": ["--segment-length", "900"],
    }
    expected = {"NoSuchEnv-v0": "Check the id", "CartPole-v1": "label_budget",
                "Acrobot-v1": "episode limit"}
    for env_id, extra in cases.items():
        code = main(["run", env_id, "--out", str(tmp_path / env_id), "--no-progress", *extra])
        err = capsys.readouterr().err
        assert code == 2 and expected[env_id] in err, err
    code = main(["run", "CartPole-v1", "--teacher", "oracle", "--out", str(tmp_path / "t"),
                 "--no-progress"])
    assert code == 2 and "perfect" in capsys.readouterr().err


def test_a_killed_fit_process_surfaces_and_a_new_start_goes_on(tmp_path: Path) -> None:
    from prefrl_nb.session.child import running

    db_path = tmp_path / "s.sqlite"
    wb = Workbench(line_config(total_timesteps=200_000), db_path)
    wb.start()
    wb.teach(PerfectTeacher())
    deadline = time.monotonic() + 30
    children: list[int] = []
    while not children and time.monotonic() < deadline:
        children = [pid for name, pid in running() if name == "prefrl-fit"]
        time.sleep(0.05)
    assert children, "the reward model is fitted in a child process"
    labels_before = wb.num_labels()
    os.kill(children[0], signal.SIGKILL)
    while wb.status().error is None and time.monotonic() < deadline:
        time.sleep(0.05)
    error = wb.status().error
    assert error is not None and "died" in error and "Workbench.open" in error, error
    wb.stop(timeout=5)
    assert prefrl_threads() == []
    wb.close()
    wb = Workbench.open(db_path, env_factory=make_line_env, total_timesteps=7_000)
    assert wb.num_labels() >= labels_before
    wb.start()
    wb.teach(PerfectTeacher())
    assert wb.wait(finished=True, timeout=180), wb.status()
    assert wb.history().fits, "fits go on in a new child"
    wb.close()


def test_fits_in_a_child_process_match_fits_in_a_thread(tmp_path: Path) -> None:
    from prefrl_nb.reward.ensemble import RewardEnsemble
    from prefrl_nb.session.fit_process import FitProcess, fit_from_db

    rng = np.random.default_rng(0)
    cfg = line_config(total_timesteps=2_000, label_budget=12)
    with Workbench(cfg, tmp_path / "a.sqlite") as wb:
        wb.start()
        wb.teach(PerfectTeacher())
        assert wb.wait(labels=12, timeout=180)
        wb.stop()
        kwargs = wb.reward_model_kwargs()
        here, there = RewardEnsemble(**kwargs), RewardEnsemble(**kwargs)
        norm = (np.concatenate([rng.normal(size=(64, 1)), np.zeros((64, 1))], axis=1)
                .astype(np.float32), rng.integers(0, 2, size=64))
        flag = kwargs["absorbing_flag"]
        local = fit_from_db(here, wb.db, flag, np.random.default_rng(5), norm)
        process = FitProcess(str(wb.db_path), kwargs, flag)
        try:
            result = process.fit(there.state_dict(), np.random.default_rng(5).bit_generator.state,
                                 norm, threading.Event())
        finally:
            process.close()
        assert local is not None and result is not None
        assert result.labels == local[1] == wb.db.num_comparisons(trainable_only=True)
        there.load_state_dict(result.state)
        probe = norm[0][:16]
        np.testing.assert_allclose(there.predict(probe, norm[1][:16]),
                                   here.predict(probe, norm[1][:16]), rtol=1e-5, atol=1e-6)
        assert result.report.val_accuracy == pytest.approx(local[0].val_accuracy, nan_ok=True)


UNGUARDED_SCRIPT = textwrap.dedent("""
    import sys
    from prefrl_nb import Config, Workbench
    from prefrl_nb.teachers import PerfectTeacher
    cfg = Config(env_id="CartPole-v1", total_timesteps=3_000, label_budget=12,
                 render_clips=True, algorithm_kwargs={"n_steps": 256, "batch_size": 64})
    with Workbench(cfg, sys.argv[1]) as wb:
        wb.start()
        wb.teach(PerfectTeacher())
        assert wb.wait(finished=True, timeout=300), wb.status()
        assert wb.history().fits, "the fit process fitted"
        assert wb.clips_unavailable is None
        print("fits", len(wb.history().fits))
""")


def test_a_script_without_a_main_guard_can_run_a_session(tmp_path: Path) -> None:
    # Child processes never import the parent's main script (multiprocessing's spawn
    # would run this one again in every child).
    script = tmp_path / "session.py"
    script.write_text(UNGUARDED_SCRIPT)
    result = subprocess.run(
        [sys.executable, str(script), str(tmp_path / "s.sqlite")], capture_output=True,
        text=True, timeout=180, cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.startswith("fits "), result.stdout


def test_the_rl_gate_counts_labels_without_asking_the_database_every_step(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    calls = {"rl": 0}
    original = PreferenceDB.num_comparisons

    def counting(self: PreferenceDB, **kwargs: bool) -> int:
        if threading.current_thread().name == "prefrl-rl":
            calls["rl"] += 1
        return original(self, **kwargs)

    monkeypatch.setattr(PreferenceDB, "num_comparisons", counting)
    cfg = line_config(max_labels_behind=50, total_timesteps=6_000, lockstep=False)
    with Workbench(cfg, tmp_path / "s.sqlite") as wb:
        wb.start()
        wb.teach(PerfectTeacher())
        assert wb.wait(finished=True, timeout=180), wb.status()
    # Asked while RL waits for the initial fit (every 50 ms), never once per step.
    assert calls["rl"] < 1_000, calls
