"""Off-policy sessions: SAC on a replay buffer whose rewards are scored when sampled."""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import DummyVecEnv

from prefrl_nb import Config, Workbench
from prefrl_nb.cli import parse_args, run_session
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.envs.session_env import SessionEnv
from prefrl_nb.rl.agent import build_agent
from prefrl_nb.rl.learned_reward import LearnedRewardVecEnv
from prefrl_nb.rl.replay import ScoredReplayBuffer
from prefrl_nb.rl.rollouts import RolloutBuffer
from prefrl_nb.teachers import PerfectTeacher
from tests.test_turns import digest

TINY_SAC = {"policy_kwargs": {"net_arch": [16]}, "learning_starts": 100, "buffer_size": 5000,
            "batch_size": 32}


def sac_config(**kw: Any) -> Config:
    base: dict[str, Any] = dict(
        env_id="Pendulum-v1", algorithm="sac", total_timesteps=800, label_budget=6, seed=0,
        render_clips=False, lockstep_rounds=1, eval_episodes=1, eval_every=400,
        n_members=2, reward_hidden_sizes=(16,), algorithm_kwargs={**TINY_SAC, "train_freq": 4},
        child_processes=False)
    base.update(kw)
    return Config(**base)


def wrapped(env: gym.Env, **kw: Any) -> LearnedRewardVecEnv:
    venv = DummyVecEnv([lambda: SessionEnv(env)])
    venv.seed(0)
    return LearnedRewardVecEnv(venv, RolloutBuffer(1, max_steps=5000, env_id="Pendulum-v1"),
                               **kw)


def sample(model: Any, n: int, seed: int = 0) -> tuple[Any, dict[str, np.ndarray]]:
    """A batch of ``n`` replayed transitions, drawn as SAC draws them, and its arrays."""
    np.random.seed(seed)  # noqa: NPY002 - SB3 samples from numpy's global generator
    batch = model.replay_buffer.sample(n)
    return batch, {k: getattr(batch, k).numpy() for k in
                   ("observations", "actions", "next_observations", "dones", "rewards")}


@pytest.mark.parametrize("algorithm", ["sac", "td3"])
def test_replayed_rewards_are_the_current_models_and_change_when_a_new_one_is_published(
    algorithm: str,
) -> None:
    torch.set_num_threads(1)
    wrapper = wrapped(gym.make("Pendulum-v1"))
    model: Any = build_agent(Config(env_id="Pendulum-v1", algorithm=algorithm,
                                    algorithm_kwargs={**TINY_SAC, "learning_starts": 300}),
                             wrapper)
    assert isinstance(model.replay_buffer, ScoredReplayBuffer)
    model.learn(300)  # random actions only: nothing trained, 300 steps stored
    space = wrapper.action_space
    assert isinstance(space, gym.spaces.Box)
    low, high = space.low, space.high
    assert high[0] == 2.0  # Pendulum's torque: stored scaled to [-1, 1], scored as taken

    def first(obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        return (obs[:, 0] + 3.0 * act[:, 0]).astype(np.float32)

    def second(obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        return (-obs[:, 1] * act[:, 0]).astype(np.float32)

    wrapper.begin_rollout()  # no model published yet: reward 0
    _, b = sample(model, 64)
    assert not b["rewards"].any()
    for predictor in (first, second):
        wrapper.set_predictor(predictor)
        wrapper.begin_rollout()  # the session swaps the model in at a rollout's start
        _, b = sample(model, 64)
        taken = low + 0.5 * (b["actions"] + 1.0) * (high - low)
        np.testing.assert_array_equal(b["rewards"][:, 0],
                                      predictor(b["observations"], taken))
        assert np.abs(taken).max() > 1.0, "the env's torque, not the stored [-1, 1]"
    _, again = sample(model, 64)
    np.testing.assert_array_equal(again["rewards"], b["rewards"])
    assert not np.array_equal(again["rewards"][:, 0],
                              first(again["observations"], taken))  # the newest model


def test_after_the_reward_model_flips_the_agent_follows_the_new_one_where_stored_rewards_would_not(
) -> None:
    """A constructed case where stale rewards mislead: r̂ pays for positive torque for
    1,000 steps, then a new model pays for negative torque for 1,500. Scored when sampled,
    every replayed step is worth the new model's reward and the agent turns its torque
    negative; with rewards stored as each step was taken (SB3's buffer behind a reward that
    flips at the same step) the older steps still pay for positive torque, and it does not.
    Measured on seeds 0-2: -0.70, -1.12, -0.83 against +0.74, +0.65, +0.71 (mean
    deterministic torque over 150 steps; a discount of 0.5 makes each step's reward count)."""
    from stable_baselines3 import SAC

    torch.set_num_threads(1)
    settings = {**TINY_SAC, "batch_size": 64, "gamma": 0.5}
    before, after = 1_000, 1_500

    def mean_torque(model: Any) -> float:
        env = gym.make("Pendulum-v1")
        torques = []
        for episode in range(3):
            obs, _ = env.reset(seed=100 + episode)
            for _ in range(50):
                action = model.predict(obs, deterministic=True)[0]
                torques.append(float(action[0]))
                obs, *_ = env.step(action)
        return float(np.mean(torques))

    wrapper = wrapped(gym.make("Pendulum-v1"))
    model: Any = build_agent(Config(env_id="Pendulum-v1", algorithm="sac",
                                    algorithm_kwargs=settings), wrapper)
    wrapper.set_predictor(lambda obs, act: act[:, 0].astype(np.float32))
    wrapper.begin_rollout()
    model.learn(before)
    wrapper.set_predictor(lambda obs, act: (-act[:, 0]).astype(np.float32))  # published
    wrapper.begin_rollout()
    model.learn(after, reset_num_timesteps=False)
    assert mean_torque(model) < -0.3

    class StoredReward(gym.Wrapper):  # the reward each step was worth when it was taken
        steps = 0

        def step(self, action: Any) -> Any:
            obs, _, terminated, truncated, info = self.env.step(action)
            StoredReward.steps += 1
            sign = 1.0 if StoredReward.steps <= before else -1.0
            return obs, sign * float(action[0]), terminated, truncated, info

    venv = DummyVecEnv([lambda: StoredReward(gym.make("Pendulum-v1"))])
    venv.seed(0)
    stale = SAC("MlpPolicy", venv, seed=0, verbose=0, **settings)
    stale.learn(before + after)
    assert mean_torque(stale) > 0.3


def test_a_failure_is_worth_the_absorbing_state_in_the_target_and_a_time_limit_is_not() -> None:
    # InvertedPendulum fails within a few dozen random steps; a time limit of 6 steps
    # ends the episodes that have not failed by then.
    torch.set_num_threads(1)
    env = gym.wrappers.TimeLimit(gym.make("InvertedPendulum-v5").unwrapped,
                                 max_episode_steps=6)
    wrapper = wrapped(env, absorbing=True, failure_flag=True, absorbing_floor=5.0)
    model: Any = build_agent(Config(env_id="InvertedPendulum-v5", algorithm="sac",
                                    algorithm_kwargs={**TINY_SAC, "learning_starts": 600}),
                             wrapper)
    model.learn(600)
    buf = model.replay_buffer
    failed, timeouts = buf.failed[:buf.pos, 0], buf.timeouts[:buf.pos, 0].astype(bool)
    assert failed.sum() >= 10 and timeouts.sum() >= 10, "both kinds of episode end"
    assert not (failed & timeouts).any()
    # Live steps 2; the absorbing state (flag 1, zero action) −3, or below the floor −5.
    for absorbing, taken in ((-3.0, -3.0), (-50.0, -5.0)):
        wrapper.set_predictor(lambda obs, act, a=absorbing: np.where(  # type: ignore[misc]
            obs[:, -1] > 0.5, a, 2.0).astype(np.float32))
        wrapper.begin_rollout()
        np.random.seed(1)  # noqa: NPY002 - the indices SB3 draws next
        inds = np.random.randint(0, buf.pos, size=256)  # noqa: NPY002
        np.random.seed(1)  # noqa: NPY002
        b = buf.sample(256)
        rewards, dones = b.rewards.numpy()[:, 0], b.dones.numpy()[:, 0]
        gamma = model.gamma
        # SAC's target is r + γ(1 − done)·Q': on a failure done=1 and r carries the
        # absorbing state forever, r̂ + γ·r̂_abs/(1−γ); at a time limit SAC bootstraps.
        np.testing.assert_allclose(rewards[failed[inds]],
                                   2.0 + gamma * taken / (1 - gamma), rtol=1e-5)
        np.testing.assert_array_equal(dones[failed[inds]], 1.0)
        np.testing.assert_array_equal(rewards[~failed[inds]], 2.0)
        np.testing.assert_array_equal(dones[timeouts[inds]], 0.0)
        assert failed[inds].any() and timeouts[inds].any()
    assert wrapper.lowest_absorbing == -50.0


def run_lockstep(path: Path, seed: int = 0, **kw: Any) -> dict[str, Any]:
    with Workbench(sac_config(lockstep=True, seed=seed, **kw), path) as wb:
        wb.start()
        wb.teach(PerfectTeacher())
        assert wb.wait(finished=True, timeout=120), wb.status()
        wb.stop()
        agent = wb.agent()
        reward = wb.reward_model
        assert reward is not None
        return {
            "policy": digest(*(p.detach().numpy() for p in agent.policy.parameters())),
            "reward": digest(*(v.numpy() for _, v in sorted(reward.state_dict().items())
                               if hasattr(v, "numpy"))),
            "comparisons": [(c.label, c.left_id, c.right_id) for c in wb.db.comparisons()],
            "evals": wb.history().eval_returns, "timesteps": agent.num_timesteps,
            "fit_timesteps": [r.timesteps for _, r in wb.history().fits],
        }


def test_a_lockstep_sac_session_repeats_to_the_last_digit_and_resumes_with_its_replay(
    tmp_path: Path,
) -> None:
    a = run_lockstep(tmp_path / "a.sqlite")
    b = run_lockstep(tmp_path / "b.sqlite")
    assert a == b
    assert a["timesteps"] == 800 and len(a["comparisons"]) == 6 and len(a["evals"]) == 2
    replay = tmp_path / "a.ckpt" / "replay_latest.pkl"
    assert replay.exists()
    # The evaluation at 800 as if the stop had dropped it (a stop does not wait for
    # queued evaluations): the resumed run evaluates at its first step instead.
    with PreferenceDB(tmp_path / "a.sqlite") as db:
        saved_evals = db.get_meta("eval_returns")
        assert [t for t, _ in saved_evals] == [400, 800]
        db.set_meta("eval_returns", saved_evals[:1])
    # Resumed with more steps: the agent goes on from its policy and its replay buffer.
    with Workbench.open(tmp_path / "a.sqlite", total_timesteps=1_000) as wb:
        wb.start()
        wb.teach(PerfectTeacher())
        assert wb.wait(finished=True, timeout=120), wb.status()
        wb.stop()
        agent = wb.agent()
        assert agent.num_timesteps == 1_000
        assert [t for t, _ in wb.history().eval_returns] == [400, 801]
    from stable_baselines3.common.save_util import load_from_pkl

    saved = load_from_pkl(replay)
    # 1,000 steps in one buffer: the first run's 800 were loaded, not collected anew.
    assert saved.pos == 1_000 and not saved.full and saved.scorer is None
    assert saved.observations.shape[0] == 5_000


def test_while_exploring_a_replayed_batch_is_worth_the_novelty_of_the_states_it_reached(
) -> None:
    from prefrl_nb.rl.learned_reward import novelty

    torch.set_num_threads(1)
    wrapper = wrapped(gym.make("Pendulum-v1"))
    model: Any = build_agent(Config(env_id="Pendulum-v1", algorithm="sac",
                                    algorithm_kwargs={**TINY_SAC, "learning_starts": 300}),
                             wrapper)
    model.learn(300)
    wrapper.set_predictor(lambda obs, act: np.ones(len(obs), dtype=np.float32))
    wrapper.set_exploring(True)
    wrapper.begin_rollout()
    _, b = sample(model, 128)
    np.testing.assert_allclose(b["rewards"][:, 0], novelty(b["next_observations"]), rtol=1e-6)
    assert abs(b["rewards"].mean() - 1.0) < 1e-5 and b["rewards"].std() > 0.05
    wrapper.set_exploring(False)
    wrapper.begin_rollout()  # r̂ takes over, for every step replayed from now on
    _, b = sample(model, 128)
    assert (b["rewards"] == 1.0).all()


def test_a_sac_session_that_explores_first_is_asked_about_only_after_it_has(
    tmp_path: Path,
) -> None:
    from prefrl_nb.config import Experimental

    a = run_lockstep(tmp_path / "a.sqlite", experimental=Experimental(explore_steps=300))
    plain = run_lockstep(tmp_path / "b.sqlite")
    # The first labels and fit wait until the agent has explored 300 steps on novelty.
    assert a["fit_timesteps"][0] == 300 and plain["fit_timesteps"][0] == 0
    assert a["timesteps"] == 800 and len(a["comparisons"]) == 6
    assert a["comparisons"] != plain["comparisons"], "asked on the explorer's clips"
    assert a["policy"] != plain["policy"]


def test_a_concurrent_sac_session_takes_a_persons_answers_and_finishes(tmp_path: Path) -> None:
    # Half the labels first: RL waits for them and a fit on them (one label alone fits
    # nothing, and 600 SAC steps can end before a later fit does), the rest asked meanwhile.
    cfg = sac_config(lockstep=False, total_timesteps=600, label_budget=4,
                     initial_label_fraction=0.5, child_processes=True)
    with Workbench(cfg, tmp_path / "s.sqlite") as wb:
        wb.start()
        answered = 0
        teacher = PerfectTeacher()
        stop = threading.Event()
        while answered < 4 and not stop.wait(0.05):
            query = wb.next_query(timeout=1.0)
            if query is None:
                continue
            wb.answer(query.id, teacher.judge(query.left, query.right))  # as the panel does
            answered += 1
        assert wb.wait(finished=True, timeout=120), wb.status()
        assert wb.status().error is None
        assert wb.num_labels() == 4 and wb.history().fits
        video = wb.video(tmp_path / "agent.mp4", size=(64, 64))
    assert video.stat().st_size > 0


def test_the_command_line_runs_a_sac_session_and_its_true_reward_baseline(
    tmp_path: Path,
) -> None:
    args = parse_args(["run", "Pendulum-v1", "--algorithm", "sac", "--baseline",
                       "--out", str(tmp_path / "unused")])
    assert args.algorithm == "sac" and args.baseline
    # What main() runs with those arguments, at a test's size.
    config = sac_config(total_timesteps=300, label_budget=4, lockstep=True, eval_every=150)
    metrics = run_session(config,
                          PerfectTeacher(), tmp_path / "out", baseline=True, progress=False,
                          eval_episodes=1)
    assert metrics["algorithm"] == "sac" and metrics["timesteps"] == 300
    assert [t for t, _ in metrics["baseline"]["eval_returns"]] == [150, 300]
    assert metrics["return_ratio"] is None or np.isfinite(metrics["return_ratio"])


@pytest.mark.parametrize(("change", "says"), [
    ({"scale_agent_reward": True}, "scale_agent_reward=True divides"),
    ({"normalize_observations": True}, "normalize_observations is for on-policy"),
])
def test_what_an_off_policy_agent_does_not_do_is_said_before_it_starts(
    change: dict[str, Any], says: str,
) -> None:
    with pytest.raises(ValueError, match=says):
        Config(algorithm="sac", **change)


def test_an_off_policy_agent_on_discrete_actions_is_refused_before_it_starts(
    tmp_path: Path,
) -> None:
    with pytest.raises(ValueError, match="continuous"):
        Workbench(Config(env_id="CartPole-v1", algorithm="sac"), tmp_path / "s.sqlite")


SPIN_BAR = 1.5
"""rad/s. ``python -m bench.sac_learns --seeds 0 1 2 3 4`` (docs/results/sac_learns.jsonl,
2026-12-24, a loaded two-core machine): the session's mean angular velocity 3.21 ± 0.67
over seeds 0-4, lowest 2.56 (seed 2; seed 0, run here, 2.57); uniformly random torques on
the same starts 0.17 ± 0.25, highest 0.53. The bar sits about 1 rad/s from each side."""


def test_a_sac_session_learns_to_spin_the_pendulum_from_a_reward_fn_teacher(
    tmp_path: Path,
) -> None:
    from bench.sac_learns import random_spin, session_spin, spin

    # SAC on Pendulum, lockstep, 3,000 steps, 40 labels of a PerfectTeacher judging by
    # the angular velocity (not the env's reward, which asks to balance upright).
    result = session_spin(0, tmp_path)
    assert result["labels"] == 40
    with PreferenceDB(tmp_path / "spin-0.sqlite") as db:
        answers = db.comparisons()  # every one of them through db.answer, as a person's
        assert {c.labeller for c in answers} == {"teacher:spin"} and len(answers) == 40
        left, right = db.get_segments([answers[-1].left_id, answers[-1].right_id])
        assert answers[-1].label == PerfectTeacher(reward_fn=spin).judge(left, right)
    assert result["spin"] > SPIN_BAR
    assert random_spin(0) < SPIN_BAR


def test_with_a_recent_fraction_that_share_of_a_batch_comes_from_the_newest_steps() -> None:
    def filled(**kw: Any) -> ScoredReplayBuffer:
        space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
        buffer = ScoredReplayBuffer(1000, space, space, **kw)
        buffer.scorer = lambda obs, act, nxt, failed: obs[:, 0]  # the step's number, below
        for t in range(1500):  # wraps: the newest steps sit just before pos, 500
            step = np.array([[float(t)]], np.float32)
            buffer.add(step, step, step, np.zeros(1), np.zeros(1), [{}])
        return buffer

    np.random.seed(0)  # noqa: NPY002 (SB3 draws from the global generator)
    rewards = filled(recent_fraction=0.5, recent_steps=100).sample(256).rewards.numpy()[:, 0]
    newest = rewards >= 1400
    # Half drawn from the newest 100 steps, and uniform draws fall there about a tenth of
    # the time: 128 + ~13 of 256.
    assert 128 <= newest.sum() <= 128 + 40
    assert rewards[128:].min() >= 1400 and rewards.min() >= 500  # only steps still held
    # Without it, SB3's own uniform draws: the same indices as a plain ReplayBuffer's.
    np.random.seed(1)  # noqa: NPY002
    ours = filled().sample(64).observations.numpy()
    np.random.seed(1)  # noqa: NPY002
    space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    plain = ReplayBuffer(1000, space, space)
    for t in range(1500):
        step = np.array([[float(t)]], np.float32)
        plain.add(step, step, step, np.zeros(1), np.zeros(1), [{}])
    np.testing.assert_array_equal(ours, plain.sample(64).observations.numpy())
    for bad in ({"recent_fraction": 1.5}, {"recent_fraction": True}, {"recent_steps": 0}):
        with pytest.raises(ValueError, match="replay_buffer_kwargs recent_"):
            filled(**bad)
