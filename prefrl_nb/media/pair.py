"""The two clips of a query: rendered, padded to one length and encoded side by side."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING

from prefrl_nb.media.frames import pad_frames
from prefrl_nb.media.mp4 import Mp4Encoder

if TYPE_CHECKING:
    from prefrl_nb.data.segments import Segment
    from prefrl_nb.media.render import ClipRenderer, ObservationClips


def render_pair(
    renderer: ClipRenderer | ObservationClips, left: Segment, right: Segment, fps: int
) -> tuple[bytes, bytes]:
    """Render and encode the two clips of a query, of the same length and size.

    The shorter clip is padded with its last frame, so both play in step.

    Returns:
        (left MP4 bytes, right MP4 bytes).
    """
    k = max(len(left), len(right))
    size = (renderer.width, renderer.height)
    # Both ffmpeg processes start while this thread renders; ffmpeg encodes the left clip
    # while the right one renders. The pool's threads touch no GL state, so the
    # renderer's thread rule holds.
    with ThreadPoolExecutor(max_workers=2, thread_name_prefix="prefrl-encode") as pool:
        encoders = [pool.submit(Mp4Encoder, *size, fps) for _ in range(2)]
        unfed = list(encoders)  # encoders no finish() was given: they wait for frames
        try:
            a = pad_frames(renderer.render(left), k)
            left_mp4 = pool.submit(lambda: encoders[0].result().finish(a))
            unfed.remove(encoders[0])
            b = pad_frames(renderer.render(right), k)
            if a.shape != b.shape:
                raise ValueError(f"clips of a pair differ in shape: {a.shape} vs {b.shape}")
            unfed.clear()
            right_mp4 = encoders[1].result().finish(b)  # finish() ends its ffmpeg either way
            return left_mp4.result(), right_mp4
        except BaseException:
            for e in unfed:  # end their ffmpeg processes
                if e.exception() is None:
                    e.result().abandon()
            raise
