"""Operations on clip frames: the picture in an observation, fitting, marking failures,
padding.

Frames are uint8 RGB arrays, a clip of shape ``(k, H, W, 3)``; every function returns a new
array (or its input unchanged) and none keeps state.
"""

from __future__ import annotations

import numpy as np

FAILED_COLOR = np.array([230, 20, 20], dtype=np.uint8)
"""RGB of the border and tint that mark frames of failed steps."""
_TINT = np.clip(np.rint(0.7 * np.arange(256, dtype=np.float32)[:, None] + 0.3 * FAILED_COLOR),
                0, 255).astype(np.uint8)
"""(256, 3): each channel's value in a failed frame (see ``mark_failed``)."""


def observation_frame(obs: np.ndarray) -> np.ndarray:
    """The newest picture in an image observation, as RGB of shape ``(H, W, 3)``, uint8.

    Args:
        obs: shape ``(H, W)``, ``(H, W, C)`` or ``(C, H, W)``, dtype uint8.
    """
    obs = np.asarray(obs)
    if obs.dtype != np.uint8 or obs.ndim not in (2, 3):
        raise ValueError(
            f"an image observation must be uint8 of shape (H, W), (H, W, C) or (C, H, W); "
            f"got {obs.dtype} {obs.shape}"
        )
    if obs.ndim == 3:
        channels_last = int(np.argmin(obs.shape)) == 2
        hwc = obs if channels_last else obs.transpose(1, 2, 0)
        obs = hwc if hwc.shape[2] == 3 else hwc[:, :, -1]
    if obs.ndim == 2:
        obs = np.repeat(obs[:, :, None], 3, axis=2)
    return np.ascontiguousarray(obs)


def fit_frame(
    frame: np.ndarray, height: int, width: int, *, nearest: bool = False,
) -> np.ndarray:
    """Scale a frame to fit ``(height, width)`` without distortion, padding the rest.

    The padding takes the colour of the frame's top-left pixel (the background).

    Args:
        frame: image, shape ``(h, w, 3)``, dtype uint8.
        nearest: scale without smoothing (for pixel art), else bilinear.

    Returns:
        Image, shape ``(height, width, 3)``, dtype uint8.
    """
    h, w = frame.shape[:2]
    if (h, w) == (height, width):
        return frame
    from PIL import Image

    scale = min(height / h, width / w)
    new_h, new_w = max(1, round(h * scale)), max(1, round(w * scale))
    small = np.asarray(
        Image.fromarray(frame).resize(
            (new_w, new_h),
            Image.Resampling.NEAREST if nearest else Image.Resampling.BILINEAR,
        )
    )
    out = np.empty((height, width, 3), dtype=np.uint8)
    out[:] = frame[0, 0]
    top, left = (height - new_h) // 2, (width - new_w) // 2
    out[top : top + new_h, left : left + new_w] = small
    return out


def mark_failed(frames: np.ndarray, failed: np.ndarray) -> np.ndarray:
    """Give frames of failed steps a red border and a light red tint.

    Args:
        frames: clip, shape ``(k, H, W, 3)``, dtype uint8 (not modified).
        failed: per-frame flag, shape ``(k,)``.

    Returns:
        Marked copy of the clip, shape ``(k, H, W, 3)``, dtype uint8.
    """
    if failed.shape != frames.shape[:1]:
        raise ValueError(f"failed has shape {failed.shape}, expected ({len(frames)},)")
    if not failed.any():
        return frames
    out = frames.copy()
    h, w = frames.shape[1:3]
    b = max(2, min(h, w) // 32)  # 5 px at 160 px: visible in a small clip
    sel = out[failed]  # (m, H, W, 3)
    # Tint the picture so the whole frame reads "failed": one lookup per channel, the
    # same values as computing 0.7·v + 0.3·red per pixel, at a fifth of the time.
    for c in range(3):
        sel[..., c] = np.take(_TINT[:, c], sel[..., c])
    sel[:, :b] = FAILED_COLOR
    sel[:, -b:] = FAILED_COLOR
    sel[:, :, :b] = FAILED_COLOR
    sel[:, :, -b:] = FAILED_COLOR
    out[failed] = sel
    return out


def pad_frames(frames: np.ndarray, length: int) -> np.ndarray:
    """Lengthen a clip to ``length`` frames by repeating its last frame.

    Args:
        frames: clip, shape ``(k, H, W, 3)`` with ``k <= length``.

    Returns:
        Clip, shape ``(length, H, W, 3)``.
    """
    k = len(frames)
    if k > length:
        raise ValueError(f"cannot pad a clip of {k} frames to a shorter length {length}")
    if k == length:
        return frames
    return np.concatenate([frames, np.repeat(frames[-1:], length - k, axis=0)])
