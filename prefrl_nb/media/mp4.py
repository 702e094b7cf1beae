"""MP4 clips: encode frames as browser-playable H.264 and decode them back (ffmpeg)."""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import numpy as np


def encode_mp4(frames: np.ndarray, fps: int) -> bytes:
    """Encode frames as a browser-playable H.264 MP4 (yuv420p, ``+faststart``).

    Odd widths or heights are padded by one edge row/column (H.264 with yuv420p needs even
    sizes).

    Args:
        frames: clip, shape ``(k, H, W, 3)``, dtype uint8.
        fps: frames per second, > 0.

    Returns:
        The MP4 file's bytes.
    """
    frames = _checked_frames(frames)
    return Mp4Encoder(frames.shape[2], frames.shape[1], fps).finish(frames)


def _checked_frames(frames: np.ndarray) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or not len(frames):
        raise ValueError(
            "encode_mp4 needs uint8 RGB frames of shape (k, H, W, 3) with k >= 1; got "
            f"shape {frames.shape}, dtype {frames.dtype}"
        )
    return frames


class Mp4Encoder:
    """One clip's encoder: its ffmpeg process starts at once (~25 ms), so that a caller
    can start it before the frames exist; :meth:`finish` sends them and returns the MP4.

    Args:
        width: frame width in pixels.
        height: frame height in pixels.
        fps: frames per second, > 0.
    """

    def __init__(self, width: int, height: int, fps: int) -> None:
        import imageio_ffmpeg

        if fps <= 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        self.size = (int(width), int(height))
        w, h = width + width % 2, height + height % 2
        self._tmp = tempfile.TemporaryDirectory(prefix="prefrl-clip-")
        # +faststart rewrites the file to put the index first; ffmpeg needs a seekable
        # output for that, hence a file rather than a pipe.
        self._path = Path(self._tmp.name) / "clip.mp4"
        self._writer = imageio_ffmpeg.write_frames(
            str(self._path),
            (w, h),
            fps=fps,
            codec="libx264",
            pix_fmt_out="yuv420p",
            macro_block_size=1,  # we pad to even sizes; don't let it rescale
            # An encoder ended unfed (a session stopping mid-pair) is no fault; its
            # "Output file is empty" warning would reach the notebook through the kernel's
            # captured stderr. Errors still show.
            ffmpeg_log_level="error",
            output_params=[
                "-movflags", "+faststart", "-preset", "veryfast",
                # Clip-sized frames gain nothing from more threads; the cores are RL's.
                "-threads", "1",
            ],
        )
        try:
            self._writer.send(None)  # starts ffmpeg
        except BaseException:
            self._tmp.cleanup()
            raise

    def finish(self, frames: np.ndarray) -> bytes:
        """Encode ``frames`` (``(k, height, width, 3)`` uint8) and return the MP4's bytes."""
        try:
            frames = _checked_frames(frames)
            if frames.shape[1:3] != self.size[::-1]:
                raise ValueError(
                    f"frames of {frames.shape[2]}×{frames.shape[1]} sent to an encoder "
                    f"started for {self.size[0]}×{self.size[1]}"
                )
            h, w = frames.shape[1:3]
            if h % 2 or w % 2:
                frames = np.pad(frames, ((0, 0), (0, h % 2), (0, w % 2), (0, 0)), mode="edge")
            for frame in frames:
                self._writer.send(np.ascontiguousarray(frame))
            self._writer.close()
            return self._path.read_bytes()
        finally:
            self.abandon()

    def abandon(self) -> None:
        """End ffmpeg and remove the file (done by :meth:`finish`; safe to repeat)."""
        # An encoder ended before any frame (a session stopping mid-pair) leaves no video,
        # as intended: imageio-ffmpeg's warning that it is invalid would only alarm.
        logger = logging.getLogger("imageio_ffmpeg")
        logger.addFilter(_unfed_warning)
        try:
            self._writer.close()
        finally:
            logger.removeFilter(_unfed_warning)
        self._tmp.cleanup()


def _unfed_warning(record: logging.LogRecord) -> bool:
    """False for imageio-ffmpeg's warning that an encoder got no frames."""
    return not record.getMessage().startswith("No frames have been written")


def decode_mp4(data: bytes) -> np.ndarray:
    """Decode MP4 bytes back to frames.

    Returns:
        Frames, shape ``(k, H, W, 3)``, dtype uint8.
    """
    import imageio.v3 as iio

    return np.asarray(iio.imread(data, index=None, extension=".mp4", plugin="FFMPEG"))
