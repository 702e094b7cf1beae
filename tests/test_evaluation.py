"""Measuring a policy: on the standard task, behind frozen VecNormalize statistics, and in
the fit process from bytes."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from stable_baselines3 import PPO
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from prefrl_nb.config import Config
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.envs.make import make_env
from prefrl_nb.rl.evaluation import EvalSchedule, PolicyEvaluator, evaluate_model, policy_bytes
from prefrl_nb.session.acting import Evaluations
from prefrl_nb.session.fit_process import FitProcess

SMALL_PPO = {"n_steps": 256, "batch_size": 64, "n_epochs": 4}


def test_a_normalized_agent_is_scored_on_frozen_statistics_and_raw_returns() -> None:
    cfg = Config(env_id="InvertedPendulum-v5", seed=3)
    train = VecNormalize(DummyVecEnv([lambda: Monitor(make_env(cfg))]))
    model = PPO("MlpPolicy", train, n_steps=64, batch_size=64, seed=3, device="cpu")
    model.learn(128)
    stats = (train.obs_rms.mean.copy(), train.obs_rms.var.copy(), train.obs_rms.count)
    score = evaluate_model(model, cfg, episodes=3, normalization=train)
    assert (train.obs_rms.mean == stats[0]).all() and train.obs_rms.count == stats[2]

    # The same episodes by hand: reset with the evaluation seed, then episode after
    # episode, the agent reading observations normalized by the training statistics.
    env = make_env(cfg)
    env.reset(seed=cfg.seed + 20_000)
    returns = []
    for _ in range(3):
        obs, _ = env.reset()
        total, done = 0.0, False
        while not done:
            seen = np.clip((obs - stats[0]) / np.sqrt(stats[1] + train.epsilon),
                           -train.clip_obs, train.clip_obs)
            action, _ = model.predict(seen, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    assert score == pytest.approx(np.mean(returns))


def trained_cartpole(seed: int = 2) -> tuple[Config, Any]:
    cfg = Config(env_id="CartPole-v1", seed=seed, eval_episodes=2)
    model = PPO("MlpPolicy", DummyVecEnv([lambda: make_env(cfg)]), seed=seed, device="cpu",
                **SMALL_PPO)
    model.learn(512)
    return cfg, model


def test_a_policy_sent_as_bytes_scores_as_the_model_it_came_from(tmp_path: Path) -> None:
    cfg, model = trained_cartpole()
    expected = evaluate_model(model, cfg, episodes=3, seed=7)
    evaluator = PolicyEvaluator()
    assert evaluator(policy_bytes(model), cfg, 3, 7) == expected
    # The second policy reuses the first's object: only the weights change.
    model.learn(512)
    assert evaluator(policy_bytes(model), cfg, 3, 7) == evaluate_model(model, cfg, episodes=3,
                                                                       seed=7)
    # And in the fit process, between fits, to the bit.
    db = PreferenceDB(tmp_path / "s.sqlite")
    space = model.observation_space
    process = FitProcess(str(db.path), {"observation_space": space,
                                        "action_space": model.action_space}, False)
    try:
        there = process.evaluate(policy_bytes(model), cfg.to_dict(), 3, 7, threading.Event())
    finally:
        process.close()
        db.close()
    assert there == evaluate_model(model, cfg, episodes=3, seed=7)


def test_evaluations_run_off_the_agents_thread_and_are_reported_in_order() -> None:
    cfg, model = trained_cartpole()
    reported: list[tuple[int, float]] = []
    threads: list[str] = []
    release = threading.Event()

    def remote(policy: bytes, episodes: int, seed: int, stop: threading.Event) -> float | None:
        threads.append(threading.current_thread().name)
        release.wait(10)
        return None if len(threads) == 2 else float(len(threads))  # 2nd: no process now

    errors: list[str] = []
    evals = Evaluations(cfg, lambda t, r: reported.append((t, r)), remote,
                        lambda name, text: errors.append(name))
    evals.submit(100, model)
    evals.submit(200, model)
    evals.submit(300, model)
    assert reported == [], "submit returns before the evaluation is made"
    release.set()
    evals.finish(threading.Event())
    assert threads == ["prefrl-eval"] * 3
    # The second was made in the eval thread itself, from the same bytes.
    here = evaluate_model(model, cfg, episodes=cfg.eval_episodes, seed=cfg.seed + 10_000)
    assert reported == [(100, 1.0), (200, here), (300, 3.0)] and not errors


def test_a_failing_evaluation_is_the_sessions_error_and_stops_the_agent() -> None:
    cfg, model = trained_cartpole()
    errors: list[tuple[str, str]] = []

    def remote(policy: bytes, episodes: int, seed: int, stop: threading.Event) -> float | None:
        raise RuntimeError("the simulator broke")

    evals = Evaluations(cfg, lambda t, r: None, remote,
                        lambda name, text: errors.append((name, text)))
    evals.submit(100, model)
    evals.finish(threading.Event())
    assert errors and errors[0][0] == "eval" and "the simulator broke" in errors[0][1]
    with pytest.raises(RuntimeError, match="evaluation of the policy failed"):
        evals.submit(200, model)


def test_the_evaluation_schedule_takes_each_point_once_and_none_past_the_budget() -> None:
    cfg = Config(env_id="CartPole-v1", total_timesteps=1_000)  # every 100 steps
    schedule = EvalSchedule(cfg)
    steps = [t for t in range(1, 1_300) if schedule.due(t)]  # PPO steps past its budget
    assert steps == list(range(100, 1_001, 100))
    # Eight envs step eight at a time: the first step at or past each point.
    schedule = EvalSchedule(cfg)
    assert [t for t in range(8, 1_300, 8) if schedule.due(t)] == [
        104, 200, 304, 400, 504, 600, 704, 800, 904, 1_000]
    # A jump past several points evaluates once, and resuming starts after the timestep.
    schedule = EvalSchedule(cfg, timesteps=250)
    assert [t for t in (260, 650, 700, 1_000) if schedule.due(t)] == [650, 700, 1_000]
    # Resumed at 1,268 after an evaluation at 900 whose next, at 1,200, was dropped by
    # the stop: the first step evaluates, once; then the schedule goes on from there.
    cfg = Config(env_id="CartPole-v1", total_timesteps=3_000, eval_every=300)
    schedule = EvalSchedule(cfg, timesteps=1_268, evaluated=900)
    assert [t for t in range(1_269, 3_100) if schedule.due(t)] == [
        1_269, 1_500, 1_800, 2_100, 2_400, 2_700, 3_000]
    # Nothing was dropped (the last evaluation at 1,200): as if started at 1,268.
    schedule = EvalSchedule(cfg, timesteps=1_268, evaluated=1_200)
    assert [t for t in range(1_269, 2_000) if schedule.due(t)] == [1_500, 1_800]


def test_a_session_whose_budget_is_shorter_than_a_rollout_finishes(tmp_path: Path) -> None:
    from prefrl_nb import Workbench
    from prefrl_nb.teachers import PerfectTeacher

    # PPO takes a whole rollout of 2,048 steps for a budget of 10; evaluations were once
    # due at each of them (one every step) and the session never finished.
    cfg = Config(env_id="CartPole-v1", total_timesteps=10, label_budget=8, n_members=1,
                 reward_hidden_sizes=(8,), render_clips=False, eval_episodes=1)
    with Workbench(cfg, tmp_path / "s.sqlite") as wb:
        wb.start()
        wb.teach(PerfectTeacher())
        assert wb.wait(finished=True, timeout=120, progress=False), wb.status()
        evaluated = [t for t, _ in wb.history().eval_returns]
    assert wb.status().timesteps >= 2_048
    assert 1 <= len(evaluated) <= 10 and max(evaluated) <= 10, evaluated
