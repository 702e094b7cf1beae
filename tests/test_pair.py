"""render_pair: a query's two clips, of one length and size, rendered and encoded."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest

from prefrl_nb.data.segments import Segment
from prefrl_nb.media.mp4 import decode_mp4
from prefrl_nb.media.pair import render_pair
from prefrl_nb.media.render import ClipRenderer, ClipsUnavailable
from tests.clips_for_tests import hopper_pair, in_thread


@pytest.fixture(scope="module")
def hopper_segs() -> tuple[Segment, Segment]:
    return hopper_pair()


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
