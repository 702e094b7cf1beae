"""Frame operations, by hand-worked numbers."""

from __future__ import annotations

import numpy as np
import pytest

from prefrl_nb.media.frames import (
    FAILED_COLOR,
    fit_frame,
    mark_failed,
    observation_frame,
    pad_frames,
)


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


def test_observation_frame_takes_the_newest_picture_as_rgb() -> None:
    grey = np.arange(6, dtype=np.uint8).reshape(2, 3)
    np.testing.assert_array_equal(observation_frame(grey), np.repeat(grey[:, :, None], 3, 2))
    # A stack of 4 grey frames, channels first (as SB3's VecTransposeImage gives): the last
    # one is the newest.
    stack = np.stack([np.full((5, 6), v, dtype=np.uint8) for v in (10, 20, 30, 40)])
    assert observation_frame(stack).shape == (5, 6, 3)
    assert np.all(observation_frame(stack) == 40)
    # Three channels are RGB, channels last or first alike.
    rgb = np.zeros((5, 6, 3), dtype=np.uint8)
    rgb[..., 0] = 200
    np.testing.assert_array_equal(observation_frame(rgb), rgb)
    np.testing.assert_array_equal(observation_frame(rgb.transpose(2, 0, 1)), rgb)
    with pytest.raises(ValueError, match="must be uint8"):
        observation_frame(np.zeros((5, 6), dtype=np.float32))
