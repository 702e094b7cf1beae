"""The segment blob: round trips bit for bit, read-only views, pictures stored deflated."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from prefrl_nb.data.codec import decode_segment, encode_segment
from prefrl_nb.data.segments import Segment
from prefrl_nb.data.store import PreferenceDB
from tests.segments_for_tests import assert_same_segment, full_segment, sparse_segment


def test_segment_blob_round_trip_and_read_only() -> None:
    for seg in (full_segment(), sparse_segment(), full_segment(k=1)):
        back = decode_segment(encode_segment(seg), env_id=seg.env_id, timestep=seg.timestep,
                              episode=seg.episode, start=seg.start)
        assert_same_segment(seg, back)
        assert not back.obs.flags.writeable and not back.next_obs.flags.writeable
    # A shifted next_obs stores only its last row.
    seg = full_segment(k=50)
    unshifted = Segment(obs=seg.obs, actions=seg.actions, next_obs=seg.next_obs.copy() + 1)
    shifted = Segment(obs=seg.obs, actions=seg.actions, next_obs=seg.next_obs)
    saved = len(encode_segment(unshifted)) - len(encode_segment(shifted))
    assert abs(saved - 49 * 3 * 4) <= 8  # 49 rows of 3 float32, give or take padding


def test_picture_segments_are_stored_deflated_and_come_back_exactly(tmp_path: Path) -> None:
    # 25 steps of 4 stacked 84x84 frames, as Atari sessions store them: each step's stack
    # repeats three frames of the last one; the screens are flat colour with a moving block.
    rng = np.random.default_rng(0)
    frames = np.full((28, 84, 84), 40, np.uint8)
    for t in range(28):
        frames[t, 10 + t:20 + t, 30:40] = 200
        frames[t, 70:, :] = rng.integers(0, 4, (14, 84), dtype=np.uint8)  # a noisy strip
    stacks = np.stack([frames[t:t + 4] for t in range(25)])  # (25, 4, 84, 84)
    state = rng.integers(0, 3, (25, 14_000), dtype=np.uint8)
    seg = Segment(obs=stacks[:-1].copy(), actions=np.arange(24), next_obs=stacks[1:].copy(),
                  true_rewards=np.zeros(24), state=state[:24])
    blob = encode_segment(seg)
    raw = seg.obs.nbytes + 4 * 84 * 84 + seg.state.nbytes  # next_obs keeps only its last row
    assert len(blob) < raw / 4
    back = decode_segment(blob)
    assert_same_segment(seg, back)
    assert not back.obs.flags.writeable and not back.next_obs.flags.writeable
    # One array for both: the next observations are the observations shifted by one.
    assert np.shares_memory(back.obs[1:], back.next_obs[:-1])
    # Only the pictures are deflated (their header entries carry a stored size); vector
    # segments stay raw, read back as views into the stored bytes.
    def deflated(b: bytes) -> set[str]:
        n = int.from_bytes(b[4:8], "little")
        return {e[0] for e in json.loads(b[8:8 + n])["arrays"] if len(e) == 5}

    assert deflated(blob) == {"obs", "next_obs", "state"}  # next_obs: its last stack
    assert deflated(encode_segment(full_segment())) == set()
    with PreferenceDB(tmp_path / "s.db") as db:
        sid = db.add_segment(seg)
    with PreferenceDB(tmp_path / "s.db") as db:
        assert_same_segment(seg, db.get_segment(sid))
