"""ClipRenderer and ObservationClips: real MuJoCo and classic-control envs rendered to frames."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import gc
from typing import Any

import gymnasium
import numpy as np
import pytest

from prefrl_nb.data.segments import Segment
from prefrl_nb.media.frames import FAILED_COLOR
from prefrl_nb.media.render import ClipRenderer, ClipsUnavailable, RendererThreadError
from tests.clips_for_tests import hopper_pair, in_thread, record, with_fields


@pytest.fixture(scope="module")
def hopper_segs() -> tuple[Segment, Segment]:
    return hopper_pair()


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


def test_a_pendulum_clip_by_state_restore_shows_its_angle() -> None:
    # Pendulum has its state only after a reset: the renderer's env must restore it too.
    seg = record("Pendulum-v1", 2, mujoco=False)
    state = seg.state.copy()  # type: ignore[union-attr]
    state[0, 0], state[1, 0] = 0.0, np.pi  # up, then down
    seg = with_fields(seg, state=state)

    def work() -> np.ndarray:
        with ClipRenderer("Pendulum-v1", width=100, height=100) as r:
            return r.render(seg)

    frames = in_thread(work)
    assert frames.shape == (2, 100, 100, 3)
    # The rod is drawn red: above the centre when up, below it when down.
    red = [(f[..., 0].astype(int) - f[..., 2] > 80).nonzero()[0] for f in frames]
    assert red[0].mean() < 45 < 55 < red[1].mean()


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


def test_the_renderer_leaves_no_mujoco_log_beside_the_notebook(tmp_path: Any) -> None:
    # HalfCheetah's model makes MuJoCo warn; unrouted, MuJoCo writes MUJOCO_LOG.TXT into
    # the working directory (a notebook's folder). A fresh interpreter: the route is
    # process-wide, and this test must see the renderer set it up itself.
    import subprocess
    import sys

    code = ("import warnings; warnings.simplefilter('ignore')\n"
            "from prefrl_nb.media.render import ClipRenderer\n"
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


def test_the_old_clips_path_offers_every_name() -> None:
    """``prefrl_nb.clips`` (the one module before the split) still gives each of its names."""
    import importlib

    old = importlib.import_module("prefrl_nb.clips")
    names = {
        "ClipRenderer": "render", "ClipsUnavailable": "render", "RendererThreadError": "render",
        "ObservationClips": "render", "atari_clip_size": "render", "observation_frame": "frames",
        "fit_frame": "frames", "mark_failed": "frames", "pad_frames": "frames",
        "encode_mp4": "mp4", "decode_mp4": "mp4", "Mp4Encoder": "mp4", "render_pair": "pair",
    }
    for name, module in names.items():
        assert getattr(old, name).__module__ == f"prefrl_nb.media.{module}", name
    assert old.FAILED_COLOR.tolist() == [230, 20, 20] and old.ATARI_SCREEN == (160, 210)
    assert old.MAX_PLANE_QUADS == 16
