"""Pixel sessions: Atari with the paper's preprocessing, clips of frames, the CNN reward
model, image envs of one's own, and where the nets run."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

from prefrl_nb import Config, Workbench
from prefrl_nb.data.segments import Segment
from prefrl_nb.envs.info import INFO_PRE_STATE
from prefrl_nb.envs.make import UnsupportedEnvError, make_env
from prefrl_nb.envs.session_env import make_session_env, step_nbytes
from prefrl_nb.media.mp4 import decode_mp4
from prefrl_nb.media.render import ClipRenderer
from prefrl_nb.reward.ensemble import RewardEnsemble
from prefrl_nb.rl.agent import BUFFER_BYTES, IMAGE_BUFFER_BYTES, make_rollout_buffer
from prefrl_nb.teachers import PerfectTeacher, SimulatedTeacher
from tests.envs_for_tests import make_square_env, square_column

PONG = "ALE/Pong-v5"


def answer_with_clips(wb: Workbench, teacher: SimulatedTeacher, n: int) -> list[np.ndarray]:
    """Answer ``n`` pairs as the panel does: take each once its clips exist; return the
    decoded left clips."""
    clips = []
    for _ in range(n):
        q = wb.next_query(timeout=120, with_clips=True)
        assert q is not None, wb.status()
        assert q.left_clip is not None and q.right_clip is not None, q.clips_unavailable
        clips.append(decode_mp4(q.left_clip))
        assert decode_mp4(q.right_clip).shape == clips[-1].shape
        wb.answer(q.id, teacher.judge(q.left, q.right), labeller=teacher.labeller)
    return clips


def test_atari_envs_get_the_papers_preprocessing_and_keep_the_score() -> None:
    env = make_session_env(Config(env_id=PONG))
    obs, _ = env.reset(seed=0)
    assert env.observation_space.shape == (4, 84, 84) and obs.dtype == np.uint8
    scores = []
    for _ in range(200):  # standing still (NOOP): the opponent scores within ~60 steps
        obs, reward, terminated, _, info = env.step(0)
        scores.append(info["true_reward"])
        assert float(reward) == info["true_reward"]
        assert not terminated
    assert INFO_PRE_STATE in info and info[INFO_PRE_STATE].dtype == np.uint8
    assert min(scores) == -1.0  # the unclipped game score: the opponent scored
    # A recorded step is bounded: stacked frames and emulator state, ~42 KB.
    assert 30_000 < step_nbytes(env) < 60_000
    buffer = make_rollout_buffer(Config(env_id=PONG), 25, step_nbytes(env), image=True)
    assert buffer.max_steps * step_nbytes(env) <= IMAGE_BUFFER_BYTES < BUFFER_BYTES
    assert buffer.max_steps >= 1_000


def test_atari_clips_replay_the_game_frame_for_frame() -> None:
    # Sticky actions on (ALE's default): the replay repeats them from the saved generator.
    env = make_session_env(Config(env_id=PONG, env_kwargs={"repeat_action_probability": 0.25}))
    raw = env.unwrapped
    env.reset(seed=1)
    for _ in range(60):  # into the rally
        env.step(env.action_space.sample())
    obs, actions, states, screens = [], [], [], []
    for _ in range(6):
        a = env.action_space.sample()
        o, *_, info = env.step(a)
        obs.append(o)
        actions.append(a)
        states.append(info[INFO_PRE_STATE])
        screens.append(raw.ale.getScreenRGB().copy())
    obs_arr = np.stack(obs)
    seg = Segment(obs=obs_arr, actions=np.array(actions), next_obs=obs_arr,
                  state=np.stack(states), env_id=PONG)
    with ClipRenderer(PONG, width=160, height=160,
                      env_kwargs={"repeat_action_probability": 0.25}) as renderer:
        frames = renderer.render(seg)
    assert frames.shape == (6, 420, 320, 3)  # colour, twice the screen's size
    np.testing.assert_array_equal(frames[:, ::2, ::2], np.stack(screens))


def test_an_atari_session_runs_end_to_end_and_resumes(tmp_path: Path) -> None:
    cfg = Config(env_id=PONG, algorithm="a2c", total_timesteps=60, label_budget=4,
                 initial_label_fraction=1.0, segment_length=5, buffer_steps=200,
                 n_members=2, reward_hidden_sizes=(8,), lockstep=True, render_clips=True,
                 eval_every=10**9, seed=0)
    teacher = PerfectTeacher()
    path = tmp_path / "pong.sqlite"
    with Workbench(cfg, path) as wb:
        assert wb.clip_size == (320, 420)
        wb.start()
        clips = answer_with_clips(wb, teacher, 4)
        assert wb.wait(finished=True, timeout=300), wb.status()
        status = wb.status()
        assert status.labels == 4 and status.fit is not None and status.error is None
        assert status.timesteps >= 60
        agent = wb.agent()
        assert type(agent).__name__ == "A2C"
        assert type(agent.policy).__name__ == "ActorCriticCnnPolicy"
    for frames in clips:
        assert frames.shape == (5, 420, 320, 3)
        assert frames.std() > 5  # not black
        assert np.abs(frames[..., 0].astype(int) - frames[..., 2]).mean() > 5  # colour

    with Workbench.open(path, total_timesteps=120) as wb:
        assert wb.num_labels() == 4 and wb.reward_model is not None
        wb.start()
        assert wb.wait(finished=True, timeout=300), wb.status()
        assert wb.status().timesteps >= 120 and wb.status().error is None


def _blob_segments(rng: np.random.Generator, n: int, k: int = 4) -> tuple[list[Segment],
                                                                          np.ndarray]:
    """Segments of 16×16 grey frames with a bright blob at the top or the bottom, and the
    number of frames with the blob on top. Actions are noise: only the pixels tell."""
    segs, tops = [], []
    for _ in range(n):
        top = rng.random(k) < rng.random()
        frames = rng.integers(0, 40, (k, 16, 16, 1), dtype=np.uint8)
        for t in range(k):
            row = int(rng.integers(1, 5)) if top[t] else int(rng.integers(10, 14))
            col = int(rng.integers(1, 13))
            frames[t, row:row + 3, col:col + 3] = 250
        segs.append(Segment(obs=frames, actions=rng.integers(0, 3, k), next_obs=frames))
        tops.append(int(top.sum()))
    return segs, np.array(tops)


@pytest.mark.parametrize("cnn", ["paper", "small"])
def test_the_cnn_reward_model_learns_a_preference_only_the_pixels_show(cnn: str) -> None:
    rng = np.random.default_rng(0)
    space = gym.spaces.Box(0, 255, (16, 16, 1), np.uint8)
    ens = RewardEnsemble(space, gym.spaces.Discrete(3), n_members=2, hidden_sizes=(16,),
                         lr=3e-3, seed=0, cnn=cnn)
    segs, tops = _blob_segments(rng, 160)
    keep = tops[0::2] != tops[1::2]
    left, right = np.array(segs[0::2])[keep], np.array(segs[1::2])[keep]
    mu = (tops[0::2] > tops[1::2])[keep].astype(float)
    ens.fit(list(left), list(right), mu, epochs=30, rng=rng)

    test, test_tops = _blob_segments(np.random.default_rng(1), 100)
    obs = np.stack([s.obs for s in test])
    act = np.stack([s.actions for s in test])
    predicted = ens.member_predict(obs, act).sum(-1)  # (M, S)
    for member in predicted:  # every member learned it, not only the mean
        assert np.corrcoef(member, test_tops)[0, 1] > 0.8

    with pytest.raises(ValueError, match=r"observation space has shape \(16, 16, 1\)"):
        ens.predict(obs[:, :, :8], act)  # frames of the wrong size, named at the boundary


def test_an_image_env_of_ones_own_learns_from_a_reward_fn_teacher(tmp_path: Path) -> None:
    def stay_left(obs: Any, action: Any, next_obs: Any, info: Any) -> float:
        return -square_column(next_obs)  # the behaviour lives in the pixels only

    teacher = SimulatedTeacher(reward_fn=stay_left, name="stay-left")
    cfg = Config(env_id="Square", env_factory=make_square_env, true_reward=False,
                 total_timesteps=256, label_budget=4, initial_label_fraction=1.0,
                 segment_length=6, clip_size=(64, 64), n_members=2,
                 reward_hidden_sizes=(8,), lockstep=True, render_clips=True,
                 algorithm_kwargs={"n_steps": 64, "batch_size": 32, "n_epochs": 1},
                 eval_every=10**9, seed=0)
    with Workbench(cfg, tmp_path / "square.sqlite") as wb:
        wb.start()
        clips = answer_with_clips(wb, teacher, 4)
        assert wb.wait(finished=True, timeout=300), wb.status()
        assert wb.status().fit is not None and wb.status().error is None
        assert type(wb.agent().policy).__name__ == "ActorCriticCnnPolicy"
        # Episodes ended (30 steps each), but this task's own reward is not the task.
        assert wb.history().returns and wb.status().last_true_return is None
        answers = wb.db.comparisons()
        assert [c.labeller for c in answers] == ["teacher:stay-left"] * 4
        for c in answers:
            left, right = wb.db.get_segments([c.left_id, c.right_id])
            assert c.label == teacher.judge(left, right)
    for frames in clips:
        # The observations themselves, scaled up: a red square on a dark picture.
        assert frames.shape == (6, 64, 64, 3)
        red = (frames[..., 0] > 150) & (frames[..., 1] < 100)
        assert 0.01 < red.mean() < 0.1


def test_the_small_cnn_reads_frames_averaged_over_two_by_two_pixels() -> None:
    space = gym.spaces.Box(0, 255, (4, 84, 84), np.uint8)
    small = RewardEnsemble(space, gym.spaces.Discrete(6), cnn="small")
    frames = np.zeros((2, 4, 84, 84), dtype=np.uint8)
    frames[0, 0, :2, :2] = [[10, 20], [30, 41]]  # mean 25.25
    frames[1, 3, 82:, 82:] = 255
    obs, _, _ = small.encode(frames, np.array([0, 5]))
    assert obs.shape == (2, 4, 42, 42) and obs.dtype == torch.uint8
    assert obs[0, 0, 0, 0] == 25 and obs[1, 3, 41, 41] == 255
    assert int(obs.sum()) == 25 + 255
    paper = RewardEnsemble(space, gym.spaces.Discrete(6))
    assert paper.encode(frames, np.array([0, 5]))[0].shape == (2, 4, 84, 84)
    # A saved model loads only into an ensemble with its own CNN.
    with pytest.raises(ValueError, match="cnn"):
        paper.load_state_dict(small.state_dict())
    with pytest.raises(ValueError, match="unknown cnn"):
        RewardEnsemble(space, gym.spaces.Discrete(6), cnn="huge")


def test_fits_from_the_frame_cache_train_the_model_fits_from_segments_do(
    tmp_path: Path,
) -> None:
    from prefrl_nb.data.segments import Comparison
    from prefrl_nb.data.store import PreferenceDB
    from prefrl_nb.session.fit_process import FrameCache, fit_from_db

    rng = np.random.default_rng(0)
    blobs, tops = _blob_segments(rng, 40)
    segs = [dataclasses.replace(seg, true_rewards=np.full(len(seg), float(top)))
            for seg, top in zip(blobs, tops, strict=True)]  # a true return to correlate with
    space = gym.spaces.Box(0, 255, (16, 16, 1), np.uint8)
    kwargs: dict[str, Any] = {"observation_space": space,
                              "action_space": gym.spaces.Discrete(3), "n_members": 2,
                              "hidden_sizes": (8,), "cnn": "small", "seed": 0}
    cache = FrameCache()
    with PreferenceDB(tmp_path / "blobs.sqlite") as db:
        ids = db.add_segments(segs)
        db.add_comparisons([
            Comparison(ids[i], ids[i + 1], "left" if tops[i] > tops[i + 1] else "right",
                       "teacher:perfect", 0.0) for i in range(0, 40, 2)])
        for epochs in (3, 2):  # a fit, then a warm refit
            reports = []
            for use in (None, cache):
                ens = RewardEnsemble(**kwargs)
                out = fit_from_db(ens, db, False, np.random.default_rng(1), None,
                                  epochs=epochs, cache=use)
                assert out is not None and out[1] == 20
                reports.append((out[0], ens.state_dict()))
            (plain, state), (cached, cached_state) = reports
            assert len(cache) == 40
            for name, value in state["params"].items():
                torch.testing.assert_close(cached_state["params"][name], value, rtol=0, atol=0)
            assert cached.val_loss == plain.val_loss and cached.epochs == plain.epochs
            # 40 segments, fewer than the 128 the cache path correlates on: the same figure.
            assert cached.return_correlation == pytest.approx(plain.return_correlation)
        undone = db.comparisons()[-1]
        db.undo(undone.id)
        out = fit_from_db(RewardEnsemble(**kwargs), db, False, np.random.default_rng(1), None,
                          epochs=1, cache=cache)
        assert out is not None and out[1] == 19 and len(cache) == 38


def test_atari_sessions_saved_before_the_cnn_was_a_choice_keep_the_papers() -> None:
    from prefrl_nb.config import migrated as config_migrated

    old = Config(env_id=PONG, reward_cnn="small").to_dict()
    del old["reward_cnn"]
    assert config_migrated(old)["reward_cnn"] == "paper"  # whatever the default becomes
    assert Config.from_dict(old).reward_cnn == "paper"
    assert Config.from_dict(Config(env_id=PONG, reward_cnn="small").to_dict()).reward_cnn == "small"
    vector = Config(env_id="Hopper-v5").to_dict()
    del vector["reward_cnn"]
    assert "reward_cnn" not in config_migrated(vector)  # means nothing there
    with pytest.raises(ValueError, match="reward_cnn"):
        Config(reward_cnn="huge")  # type: ignore[arg-type]


class _Grid(gym.Env):  # type: ignore[type-arg]
    def __init__(self, space: gym.Space) -> None:
        self.observation_space = space
        self.action_space = gym.spaces.Discrete(2)


@pytest.mark.parametrize("space, named", [
    (gym.spaces.Box(0.0, 1.0, (3, 4, 5), np.float32), r"\(3, 4, 5\)"),
    (gym.spaces.Box(0, 255, (2, 8, 8, 3), np.uint8), r"\(2, 8, 8, 3\)"),
    (gym.spaces.MultiDiscrete([3, 3]), "MultiDiscrete"),
])
def test_observations_neither_vector_nor_image_are_refused_naming_the_space(
    space: gym.Space, named: str,
) -> None:
    with pytest.raises(UnsupportedEnvError, match=named):
        make_env(Config(env_id="Grid", env_factory=lambda: _Grid(space)))


def test_the_device_is_validated_and_auto_finds_the_cpu_here() -> None:
    with pytest.raises(ValueError, match="device must be"):
        Config(device="gpu")
    auto = Config(device="auto").torch_device
    assert auto == ("cuda" if torch.cuda.is_available() else "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="not available"):
            _ = Config(device="cuda:0").torch_device
