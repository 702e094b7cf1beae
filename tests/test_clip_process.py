"""ClipProcess: clips rendered in a child process, as a clip thread renders them."""

from __future__ import annotations

import os
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

from typing import Any

import numpy as np
import pytest

from prefrl_nb.data.segments import Segment
from prefrl_nb.media.mp4 import decode_mp4
from prefrl_nb.media.pair import render_pair
from prefrl_nb.media.render import ClipRenderer, ClipsUnavailable
from prefrl_nb.session.clip_process import _ClipMaker
from tests.clips_for_tests import hopper_pair, in_thread, with_fields


@pytest.fixture(scope="module")
def hopper_segs() -> tuple[Segment, Segment]:
    return hopper_pair()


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


class _ClipMakerTelling(_ClipMaker):
    """The clip process's handler, which also answers ``"modules"``: what its process
    has imported."""

    def __call__(self, request: Any) -> tuple[str, Any]:
        if request == "modules":
            return "ok", sorted(sys.modules)
        return super().__call__(request)


def test_the_clip_process_replays_atari_without_torch_or_sb3() -> None:
    from prefrl_nb.config import Config
    from prefrl_nb.envs.info import INFO_PRE_STATE
    from prefrl_nb.envs.session_env import make_session_env
    from prefrl_nb.session.child import Child

    env = make_session_env(Config(env_id="ALE/Pong-v5"))
    obs, _ = env.reset(seed=0)
    steps = []
    for _ in range(12):
        action = env.action_space.sample()
        nxt, *_, info = env.step(action)
        steps.append((obs, action, info[INFO_PRE_STATE]))
        obs = nxt
    env.close()
    frames = np.stack([s[0] for s in steps])
    seg = Segment(obs=frames, actions=np.array([s[1] for s in steps]), next_obs=frames,
                  state=np.stack([s[2] for s in steps]), env_id="ALE/Pong-v5")
    child = Child("prefrl-clips-test", "clip rendering", _ClipMakerTelling,
                  ("ALE/Pong-v5", 160, 210, {}))
    try:
        ok, (kind, clips) = child.call((seg, seg, 15))
        assert ok and kind == "ok"
        assert decode_mp4(clips[0]).shape == (12, 420, 320, 3)  # the colour screen, 2×
        ok, (_, modules) = child.call("modules")
        # The emulator and the encoder, not a deep-learning library (~150 MiB of Pss).
        assert "ale_py" in modules
        assert "torch" not in modules and "stable_baselines3" not in modules
    finally:
        child.close()
