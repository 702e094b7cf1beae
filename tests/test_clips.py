"""Tests for clip rendering and MP4 encoding, with real MuJoCo and classic-control envs."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gc
import threading
from collections.abc import Callable
from typing import Any, TypeVar

import gymnasium
import numpy as np
import pytest

from prefrl_nb.data.segments import Segment
from prefrl_nb.media.clips import (
    FAILED_COLOR,
    ClipRenderer,
    ClipsUnavailable,
    RendererThreadError,
    decode_mp4,
    encode_mp4,
    fit_frame,
    mark_failed,
    pad_frames,
    render_pair,
)

T = TypeVar("T")


def in_thread(fn: Callable[[], T]) -> T:
    """Run ``fn`` in a fresh background thread (as the clip worker does); re-raise errors."""
    box: dict[str, Any] = {}

    def target() -> None:
        try:
            box["value"] = fn()
        except BaseException as e:  # handed back to the test thread
            box["error"] = e

    thread = threading.Thread(target=target, name="clip-worker")
    thread.start()
    thread.join()
    if "error" in box:
        raise box["error"]
    return box["value"]


def record(env_id: str, k: int, seed: int = 0, *, mujoco: bool = True) -> Segment:
    """k steps of a random policy, with the state needed to re-render each step."""
    env = gymnasium.make(env_id)
    obs, _ = env.reset(seed=seed)
    env.action_space.seed(seed)
    u: Any = env.unwrapped
    obs_l, act_l, next_l, rew_l, qpos_l, qvel_l, state_l = [], [], [], [], [], [], []
    for _ in range(k):
        if mujoco:
            qpos_l.append(u.data.qpos.copy())
            qvel_l.append(u.data.qvel.copy())
        else:
            state_l.append(np.array(u.state, dtype=np.float64))
        action = env.action_space.sample()
        next_obs, reward, _, _, _ = u.step(action)  # unwrapped: keep going past a fall
        obs_l.append(obs)
        act_l.append(action)
        next_l.append(next_obs)
        rew_l.append(float(reward))
        obs = next_obs
    env.close()
    return Segment(
        obs=np.asarray(obs_l),
        actions=np.asarray(act_l),
        next_obs=np.asarray(next_l),
        true_rewards=np.asarray(rew_l),
        qpos=np.asarray(qpos_l) if mujoco else None,
        qvel=np.asarray(qvel_l) if mujoco else None,
        state=None if mujoco else np.asarray(state_l),
        env_id=env_id,
    )


def with_fields(seg: Segment, **changes: Any) -> Segment:
    fields = {name: getattr(seg, name) for name in (
        "obs", "actions", "next_obs", "true_rewards", "infos", "qpos", "qvel", "state",
        "failed", "env_id", "timestep", "episode", "start")}
    fields.update(changes)
    return Segment(**fields)


@pytest.fixture(scope="module")
def hopper_segs() -> tuple[Segment, Segment]:
    return record("Hopper-v5", 8, seed=0), record("Hopper-v5", 5, seed=1)


def _robot_mask(frames: np.ndarray) -> np.ndarray:
    """Pixels of the hopper's brown body (floor and sky are grey, white, black, blue)."""
    f = frames.astype(int)
    return (f[..., 0] - f[..., 2] > 60) & (f[..., 0] > 100)


def test_mujoco_clip_in_background_thread_is_not_black(
    hopper_segs: tuple[Segment, Segment],
) -> None:
    seg = hopper_segs[0]
    # The same steps with the torso tilted: restoring the state must change the picture.
    tilted_qpos = seg.qpos.copy()  # type: ignore[union-attr]
    tilted_qpos[:, 2] += 0.8
    tilted = with_fields(seg, qpos=tilted_qpos)

    def work() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        with ClipRenderer("Hopper-v5", width=96, height=64) as r:
            return r.render(seg), r.render(seg), r.render(tilted)

    frames, again, tilted_frames = in_thread(work)
    assert frames.shape == (8, 64, 96, 3)
    assert frames.dtype == np.uint8
    assert frames.mean() > 40 and frames.std() > 20, "frames are black or blank"
    assert _robot_mask(frames).sum(axis=(1, 2)).min() > 20, "the hopper is not in the picture"
    np.testing.assert_array_equal(frames, again)  # restoring state is deterministic
    assert np.mean(_robot_mask(frames) != _robot_mask(tilted_frames)) > 0.005


def test_camera_follows_a_hopper_that_moved_away(hopper_segs: tuple[Segment, Segment]) -> None:
    seg = hopper_segs[1]
    far_qpos = seg.qpos.copy()  # type: ignore[union-attr]
    far_qpos[:, 0] += 5.0  # 5 m forward: out of a static camera's view
    far = with_fields(seg, qpos=far_qpos)

    def work() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        with ClipRenderer("Hopper-v5", width=80, height=80) as r:
            near, far_ = r.render(seg), r.render(far)
        # A camera chosen by the caller is left alone: this one stays where it is.
        chosen = {"default_camera_config": {"distance": 3.0, "lookat": np.array([0, 0, 1.15])}}
        with ClipRenderer("Hopper-v5", width=80, height=80, env_kwargs=chosen) as r:
            static = r.render(far)
        return near, far_, static

    near_frames, far_frames, static_frames = in_thread(work)
    assert _robot_mask(static_frames).sum() == 0
    near_mask, far_mask = _robot_mask(near_frames), _robot_mask(far_frames)
    assert far_mask.sum() > 0.8 * near_mask.sum() > 0
    # Same place in the picture: the view moved with the hopper.
    near_x, far_x = np.nonzero(near_mask)[2].mean(), np.nonzero(far_mask)[2].mean()
    assert abs(near_x - far_x) < 3


def test_pair_has_same_length_and_size_and_mp4_decodes(
    hopper_segs: tuple[Segment, Segment],
) -> None:
    left, right = hopper_segs  # 8 and 5 steps

    def work() -> tuple[bytes, bytes]:
        with ClipRenderer("Hopper-v5", width=64, height=48) as r:
            return render_pair(r, left, right, fps=30)

    left_mp4, right_mp4 = in_thread(work)
    assert left_mp4[4:8] == b"ftyp"
    a, b = decode_mp4(left_mp4), decode_mp4(right_mp4)
    assert a.shape == b.shape == (8, 48, 64, 3)
    assert a.mean() > 40 and b.mean() > 40
    # The shorter clip holds its last frame (up to compression noise).
    assert np.abs(b[5:].astype(int) - b[4:5]).mean() < 2.0


def test_encode_mp4_pads_odd_sizes_and_is_faststart() -> None:
    rng = np.random.default_rng(0)
    frames = np.repeat(rng.integers(0, 255, size=(1, 33, 47, 3), dtype=np.uint8), 5, axis=0)
    frames[:, :, :10] = 0  # a black stripe survives compression
    data = encode_mp4(frames, fps=10)
    decoded = decode_mp4(data)
    assert decoded.shape == (5, 34, 48, 3)
    assert decoded[:, :, :8].mean() < 20
    # faststart: the index ("moov") precedes the media data ("mdat"), so browsers can
    # start playing before the whole clip has arrived.
    assert 0 < data.find(b"moov") < data.find(b"mdat")


def test_encode_mp4_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match=r"uint8 RGB frames of shape \(k, H, W, 3\)"):
        encode_mp4(np.zeros((3, 8, 8), dtype=np.uint8), fps=10)
    with pytest.raises(ValueError, match=r"uint8 RGB"):
        encode_mp4(np.zeros((3, 8, 8, 3), dtype=np.float32), fps=10)
    with pytest.raises(ValueError, match="fps must be > 0"):
        encode_mp4(np.zeros((3, 8, 8, 3), dtype=np.uint8), fps=0)


def _dark_centroid_x(frame: np.ndarray) -> float:
    dark = frame.mean(axis=2) < 100  # the cart and pole are drawn dark on white
    return float(np.nonzero(dark)[1].mean()) / frame.shape[1]


def test_cartpole_clip_by_state_restore() -> None:
    seg = record("CartPole-v1", 4, mujoco=False)
    state = seg.state.copy()  # type: ignore[union-attr]
    state[:2, 0] = -1.5  # cart on the left for two steps, then on the right
    state[2:, 0] = 1.5
    seg = with_fields(seg, state=state)

    def work() -> np.ndarray:
        with ClipRenderer("CartPole-v1", width=120, height=90) as r:
            return r.render(seg)

    frames = in_thread(work)
    assert frames.shape == (4, 90, 120, 3)
    assert frames.dtype == np.uint8
    assert _dark_centroid_x(frames[0]) < 0.4
    assert _dark_centroid_x(frames[3]) > 0.6


def test_renderer_used_from_another_thread_gives_clear_error() -> None:
    seg = record("CartPole-v1", 2, mujoco=False)
    renderer = in_thread(lambda: ClipRenderer("CartPole-v1", width=32, height=32))
    with pytest.raises(RendererThreadError, match="created in 'clip-worker'.*black frames"):
        renderer.render(seg)
    with pytest.raises(RendererThreadError, match="close"):
        renderer.close()


def test_segment_without_state_is_unavailable(hopper_segs: tuple[Segment, Segment]) -> None:
    bare = with_fields(hopper_segs[0], qpos=None, qvel=None)

    def work() -> None:
        with ClipRenderer("Hopper-v5", width=32, height=32) as r:
            r.render(bare)

    with pytest.raises(ClipsUnavailable, match="no recorded MuJoCo state.*synthetic teacher"):
        in_thread(work)

    cart = with_fields(record("CartPole-v1", 2, mujoco=False), state=None)

    def work_cart() -> None:
        with ClipRenderer("CartPole-v1", width=32, height=32) as r:
            r.render(cart)

    with pytest.raises(ClipsUnavailable, match="no recorded simulator state") as info:
        in_thread(work_cart)
    assert info.value.reason == str(info.value)


class _NoRenderEnv(gymnasium.Env[np.ndarray, np.int64]):
    metadata = {"render_modes": []}

    def __init__(self, **kwargs: Any) -> None:
        self.observation_space = gymnasium.spaces.Box(-1.0, 1.0, (1,))
        self.action_space = gymnasium.spaces.Discrete(2)
        self.render_mode = kwargs.get("render_mode")


def test_env_without_rgb_array_is_unavailable() -> None:
    gymnasium.register("PrefrlTestNoRender-v0", entry_point=_NoRenderEnv)
    try:
        with pytest.raises(ClipsUnavailable, match="cannot render images.*'rgb_array'"):
            ClipRenderer("PrefrlTestNoRender-v0")
    finally:
        del gymnasium.registry["PrefrlTestNoRender-v0"]


def test_failed_steps_are_marked(hopper_segs: tuple[Segment, Segment]) -> None:
    seg = with_fields(
        hopper_segs[1], failed=np.array([False, False, False, True, True])
    )

    def work() -> np.ndarray:
        with ClipRenderer("Hopper-v5", width=64, height=64) as r:
            return r.render(seg)

    frames = in_thread(work)
    border = np.concatenate([frames[:, :2].reshape(5, -1, 3), frames[:, -2:].reshape(5, -1, 3),
                             frames[:, :, :2].reshape(5, -1, 3)], axis=1)  # (k, n, 3)
    is_red = np.all(border == FAILED_COLOR, axis=2).mean(axis=1)  # share of red border pixels
    np.testing.assert_array_equal(is_red > 0.99, [False, False, False, True, True])
    assert np.all(is_red[:3] < 0.01)


def test_mark_failed_hand_worked() -> None:
    frames = np.full((2, 8, 8, 3), 100, dtype=np.uint8)
    out = mark_failed(frames, np.array([False, True]))
    np.testing.assert_array_equal(out[0], frames[0])
    np.testing.assert_array_equal(out[1, 0, 0], FAILED_COLOR)
    np.testing.assert_array_equal(out[1, 2, 2], [139, 76, 76])  # 0.7·100 + 0.3·(230, 20, 20)
    assert frames[1, 0, 0, 1] == 100  # input untouched
    # Every value of every channel tints as 0.7·v + 0.3·red, rounded (to within float32's
    # rounding of the halves).
    every = np.broadcast_to(np.arange(256, dtype=np.uint8)[None, :, None, None],
                            (1, 256, 16, 3)).copy()
    tinted = mark_failed(every, np.array([True]))[0, :, 8].astype(int)
    expected = np.rint(0.7 * np.arange(256)[:, None] + 0.3 * FAILED_COLOR).astype(int)
    assert np.abs(tinted[8:-8] - expected[8:-8]).max() <= 1
    with pytest.raises(ValueError, match="failed has shape"):
        mark_failed(frames, np.array([True]))


def test_fit_frame_keeps_aspect_and_pads_with_background() -> None:
    frame = np.full((40, 60, 3), 255, dtype=np.uint8)
    frame[:, 20:40] = 0  # black band in the middle third
    out = fit_frame(frame, 30, 30)
    assert out.shape == (30, 30, 3)
    # 60 wide → 30: scale 0.5, the image is 20 high, centred with 5 rows of padding.
    assert np.all(out[:5] == 255) and np.all(out[-5:] == 255)
    assert out[15, 15].max() < 10 and out[15, 2].min() > 245


def test_pad_frames() -> None:
    frames = np.arange(2 * 2 * 2 * 3, dtype=np.uint8).reshape(2, 2, 2, 3)
    out = pad_frames(frames, 4)
    assert out.shape == (4, 2, 2, 3)
    np.testing.assert_array_equal(out[3], frames[1])
    with pytest.raises(ValueError, match="shorter"):
        pad_frames(frames, 1)


def test_segment_from_other_env_is_rejected() -> None:
    seg = record("CartPole-v1", 2, mujoco=False)

    def work() -> None:
        with ClipRenderer("Acrobot-v1", width=32, height=32) as r:
            r.render(seg)

    with pytest.raises(ValueError, match="comes from 'CartPole-v1'.*'Acrobot-v1'"):
        in_thread(work)


def test_closing_one_renderer_keeps_the_other_working(
    hopper_segs: tuple[Segment, Segment],
) -> None:
    """Several renderers in one thread, closed and collected in any order, stay correct."""
    seg = hopper_segs[1]

    def work() -> list[np.ndarray]:
        out = []
        with ClipRenderer("Hopper-v5", width=48, height=48) as r:
            out.append(r.render(seg))
            ClipRenderer("InvertedPendulum-v5", width=48, height=48).close()
            out.append(r.render(seg))
        # A replacement made after closing (and collecting) the first one.
        replacement = ClipRenderer("Hopper-v5", width=48, height=48)
        del r
        gc.collect()
        out.append(replacement.render(seg))
        # A second one made while the first is alive; then the first goes away.
        second = ClipRenderer("Hopper-v5", width=48, height=48)
        replacement.close()
        del replacement
        gc.collect()
        out.append(second.render(seg))
        second.close()
        return out

    frames = in_thread(work)
    assert frames[0].mean() > 40
    for other in frames[1:]:
        np.testing.assert_array_equal(frames[0], other)


# Gymnasium's half-built viewer fails again in its __del__; that noise is not ours.
@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_no_opengl_is_unavailable_with_a_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MUJOCO_GL", "no-such-backend")
    with pytest.raises(ClipsUnavailable, match="could not render a frame.*MUJOCO_GL=egl"):
        ClipRenderer("InvertedPendulum-v5", width=32, height=32)


def test_a_clip_process_renders_what_a_clip_thread_renders(
    hopper_segs: tuple[Segment, Segment],
) -> None:
    from prefrl_nb.session.clip_process import ClipProcess

    left, right = hopper_segs

    def work() -> tuple[bytes, bytes]:
        with ClipRenderer("Hopper-v5", width=64, height=48) as r:
            return render_pair(r, left, right, fps=30)

    here = [decode_mp4(c) for c in in_thread(work)]
    process = ClipProcess("Hopper-v5", width=64, height=48)
    try:
        clips = process.render_pair(left, right, fps=30)
        assert clips is not None
        there = [decode_mp4(c) for c in clips]
        for a, b in zip(here, there, strict=True):
            assert a.shape == b.shape == (8, 48, 64, 3)
            assert np.abs(a.astype(int) - b).mean() < 1.0
        # What cannot be shown is said in the parent, in the same words, and the child lives on.
        bare = with_fields(left, qpos=None, qvel=None)
        with pytest.raises(ClipsUnavailable, match="no recorded MuJoCo state"):
            process.render_pair(bare, right, fps=30)
        assert process.render_pair(left, right, fps=30) is not None
    finally:
        process.close()


def test_a_clip_process_that_dies_is_started_again_once(
    hopper_segs: tuple[Segment, Segment],
) -> None:
    import signal

    from prefrl_nb.session.child import ChildError
    from prefrl_nb.session.clip_process import ClipProcess

    left, right = hopper_segs
    process = ClipProcess("Hopper-v5", width=32, height=32)
    try:
        assert process.render_pair(left, right, fps=30) is not None
        os.kill(process._child.pid, signal.SIGKILL)  # as a crash of software GL would
        process._child._proc.wait()
        clips = process.render_pair(left, right, fps=30)
        assert clips is not None and decode_mp4(clips[0]).shape[1:] == (32, 32, 3)
        assert process.restarts == 1
        # Dying again on the retry is reported, not retried forever.
        real_start = process._start

        def start_a_dead_child() -> Any:
            child = real_start()
            os.kill(child.pid, signal.SIGKILL)
            child._proc.wait()
            return child

        os.kill(process._child.pid, signal.SIGKILL)
        process._child._proc.wait()
        process._start = start_a_dead_child  # type: ignore[method-assign]
        with pytest.raises(ChildError, match="died"):
            process.render_pair(left, right, fps=30)
    finally:
        process.close()


def test_the_renderer_leaves_no_mujoco_log_beside_the_notebook(tmp_path: Any) -> None:
    # HalfCheetah's model makes MuJoCo warn; unrouted, MuJoCo writes MUJOCO_LOG.TXT into
    # the working directory (a notebook's folder). A fresh interpreter: the route is
    # process-wide, and this test must see the renderer set it up itself.
    import subprocess
    import sys

    code = ("import warnings; warnings.simplefilter('ignore')\n"
            "from prefrl_nb.media.clips import ClipRenderer\n"
            "r = ClipRenderer('HalfCheetah-v5', width=32, height=32); r.close()\n")
    env = {**os.environ, "MUJOCO_GL": "egl",
           "PYTHONPATH": os.pathsep.join([os.getcwd(), *sys.path])}
    subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, check=True,
                   timeout=120)
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_hopper_floor_is_drawn_with_few_quads_and_looks_the_same(
    hopper_segs: tuple[Segment, Segment],
) -> None:
    import mujoco

    seg = hopper_segs[0]

    def work() -> tuple[np.ndarray, np.ndarray, float]:
        with ClipRenderer("Hopper-v5", width=96, height=96) as r:
            model = r.env.unwrapped.model
            floor = int(np.flatnonzero(model.geom_type == mujoco.mjtGeom.mjGEOM_PLANE)[0])
            spacing = float(model.geom_size[floor, 2])
            fast = r.render(seg)
            model.geom_size[floor, 2] = 0.125  # the env's own grid: 102,400 quads
            return fast, r.render(seg), spacing

    fast, fine, spacing = in_thread(work)
    assert spacing >= 2 * 20 / 16
    assert fast.mean() > 40
    assert np.abs(fast.astype(int) - fine).max() <= 2


def test_a_pair_that_fails_to_render_leaves_no_encoder_running(
    hopper_segs: tuple[Segment, Segment],
) -> None:
    import dataclasses

    left = hopper_segs[0]
    stateless = dataclasses.replace(hopper_segs[1], qpos=None, qvel=None)

    def children() -> set[int]:
        path = f"/proc/{os.getpid()}/task/{os.getpid()}/children"
        with open(path) as f:
            return {int(p) for p in f.read().split()}

    before = children()

    def work() -> None:
        with ClipRenderer("Hopper-v5", width=32, height=32) as r:
            render_pair(r, left, stateless, fps=30)

    with pytest.raises(ClipsUnavailable, match="no recorded MuJoCo state"):
        in_thread(work)
    assert children() <= before, "an ffmpeg started for the pair is still running"


def test_an_encoder_ended_unfed_prints_nothing() -> None:
    # A session that stops mid-pair ends the pair's encoders before any frame: no video is
    # wanted, and nothing may reach the notebook (the kernel captures its children's
    # stderr), neither ffmpeg's warning nor imageio-ffmpeg's. A fed encoder still encodes.
    import subprocess
    import sys

    code = ("import numpy as np\n"
            "from prefrl_nb.media.clips import Mp4Encoder, decode_mp4\n"
            "Mp4Encoder(32, 32, 10).abandon()\n"
            "data = Mp4Encoder(32, 32, 10).finish(np.zeros((3, 32, 32, 3), np.uint8))\n"
            "print(decode_mp4(data).shape)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "(3, 32, 32, 3)"
    assert done.stderr == ""
