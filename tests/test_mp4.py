"""MP4 encoding and decoding through ffmpeg."""

from __future__ import annotations

import numpy as np
import pytest

from prefrl_nb.media.mp4 import decode_mp4, encode_mp4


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


def test_an_encoder_ended_unfed_prints_nothing() -> None:
    # A session that stops mid-pair ends the pair's encoders before any frame: no video is
    # wanted, and nothing may reach the notebook (the kernel captures its children's
    # stderr), neither ffmpeg's warning nor imageio-ffmpeg's. A fed encoder still encodes.
    import subprocess
    import sys

    code = ("import numpy as np\n"
            "from prefrl_nb.media.mp4 import Mp4Encoder, decode_mp4\n"
            "Mp4Encoder(32, 32, 10).abandon()\n"
            "data = Mp4Encoder(32, 32, 10).finish(np.zeros((3, 32, 32, 3), np.uint8))\n"
            "print(decode_mp4(data).shape)\n")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "(3, 32, 32, 3)"
    assert done.stderr == ""
