"""How segments and steps become the reward net's input tensors.

:func:`stack_segments` turns segments into arrays of shape ``(P, k, ...)``;
:class:`InputLayout` checks a batch of steps against the environment's spaces and encodes
it: vector observations and Box actions flattened to float32, discrete ones one-hot, uint8
images kept as uint8 frames of shape ``(C, H, W)``; :func:`encode_comparisons` turns labelled
pairs into the :class:`Pairs` a fit trains on, and :class:`EncodedSegments` holds the
distinct segments of those pairs encoded once. :func:`standardization` gives the shift and
scale of the optional input normalization (the net applies them).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from prefrl_nb.data.segments import Segment
from prefrl_nb.reward.splits import pair_keys


def stack_segments(
    segments: Sequence[Segment], *, what: str = "segments",
) -> tuple[np.ndarray, np.ndarray]:
    """Stack segments into arrays of observations and actions.

    Args:
        segments: Segments of one length k and one observation/action shape.
        what: How to name the segments in an error message.

    Returns:
        ``obs`` of shape ``(P, k, *obs_shape)`` and ``actions`` of shape ``(P, k, *act_shape)``.

    Raises:
        ValueError: if there are no segments, or their lengths or shapes differ.
    """
    if len(segments) == 0:
        raise ValueError(f"no {what} given: need at least one segment")
    shapes = [(s.obs.shape, s.actions.shape) for s in segments]
    first = shapes[0]
    for i, shape in enumerate(shapes):
        if shape != first:
            raise ValueError(
                f"{what} differ in length or shape: #0 has obs {first[0]} and actions "
                f"{first[1]}, #{i} has obs {shape[0]} and actions {shape[1]}; segments "
                "fitted or compared together must all have the same length and shapes"
            )
    return np.stack([s.obs for s in segments]), np.stack([s.actions for s in segments])


class InputLayout:
    """How observations and actions of two gym spaces are checked and encoded."""

    def __init__(
        self, observation_space: gym.Space, action_space: gym.Space, *, image_pool: int = 1,
    ) -> None:
        self.observation_space = observation_space
        self.obs_shape: tuple[int, ...]
        self.image: tuple[int, int, int] | None = None  # (C, H, W) of encoded images
        self.image_pool = int(image_pool)
        """Encoded images are averaged over ``image_pool``×``image_pool`` pixels (a
        remainder of rows or columns is cut off); 1: as they are."""
        self.channels_last = False
        self.obs_discrete: int | None = None
        if isinstance(observation_space, gym.spaces.Discrete):
            self.obs_shape = ()
            self.obs_discrete = int(observation_space.n)
            self.obs_start = int(observation_space.start)
            self.obs_dim = self.obs_discrete
        elif isinstance(observation_space, gym.spaces.Box):
            self.obs_shape = tuple(int(x) for x in observation_space.shape)
            if observation_space.dtype == np.uint8 and len(self.obs_shape) in (2, 3):
                c, h, w = self._image_chw(self.obs_shape)
                self._frame = (c, h, w)
                p = self.image_pool
                if p > 1 and (h < p or w < p):
                    raise ValueError(f"frames of {h}×{w} pixels cannot be pooled by {p}")
                self.image = (c, h // p, w // p)
            self.obs_dim = int(np.prod(self.obs_shape))
        else:
            raise ValueError(
                f"observation space {observation_space} is not supported: use a Box (vectors, "
                "or uint8 images) or Discrete; flatten Dict/Tuple spaces with "
                "gymnasium.wrappers.FlattenObservation"
            )
        self.act_discrete: int | None = None
        if isinstance(action_space, gym.spaces.Discrete):
            self.act_shape: tuple[int, ...] = ()
            self.act_discrete = int(action_space.n)
            self.act_start = int(action_space.start)
            self.act_dim = self.act_discrete
        elif isinstance(action_space, gym.spaces.Box):
            self.act_shape = tuple(int(x) for x in action_space.shape)
            self.act_dim = int(np.prod(self.act_shape))
        else:
            raise ValueError(
                f"action space {action_space} is not supported: use Box or Discrete"
            )

    def _image_chw(self, shape: tuple[int, ...]) -> tuple[int, int, int]:
        if len(shape) == 2:
            return (1, shape[0], shape[1])
        # Channels are the smallest dimension: (84, 84, 4) is channels-last, (4, 84, 84) first.
        if int(np.argmin(shape)) == 2 and shape[2] < shape[0]:
            self.channels_last = True
            return (shape[2], shape[0], shape[1])
        return (shape[0], shape[1], shape[2])

    def encode(self, obs: Any, act: Any) -> tuple[Tensor, Tensor, tuple[int, ...]]:
        """Check a batch of steps and encode it for the network.

        Args:
            obs: Observations, shape ``(*batch, *obs_shape)`` (array or tensor).
            act: Actions, shape ``(*batch, *act_shape)``.

        Returns:
            ``obs`` flattened to ``(N, obs_dim)`` float32 (vectors, one-hot) or ``(N, C, H, W)``
            uint8 (images), ``act`` of shape ``(N, act_dim)`` float32, and ``batch``.
        """
        # Checks and conversions run in numpy: for the RL side's one-step calls they cost a
        # few microseconds where the same torch ops cost tens.
        o, a = _to_numpy(obs), _to_numpy(act)
        nd = len(self.obs_shape)
        if o.ndim < nd or o.shape[o.ndim - nd:] != self.obs_shape:
            raise ValueError(
                f"observations have shape {o.shape} but the observation space has "
                f"shape {self.obs_shape}: pass an array of shape (..., *{self.obs_shape})"
            )
        batch = tuple(o.shape[: o.ndim - nd])
        if a.shape != batch + self.act_shape:
            raise ValueError(
                f"actions have shape {a.shape} but observations have batch shape "
                f"{batch} and the action space has shape {self.act_shape}: expected "
                f"{batch + self.act_shape}"
            )
        n = math.prod(batch)
        if self.image is not None:
            if o.dtype != np.uint8:
                raise ValueError(
                    f"image observations must be uint8 (0–255), got {o.dtype}; pass the "
                    "environment's frames as they are"
                )
            o = o.reshape((n, *self.obs_shape))
            if self.channels_last:
                o = o.transpose(0, 3, 1, 2)
            o = o.reshape((n, *self._frame))
            if self.image_pool > 1:
                o = pool_frames(o, self.image_pool)
            o_enc = _tensor(o, np.uint8)
        elif self.obs_discrete is not None:
            o_enc = self._one_hot(o.reshape(n), self.obs_discrete, self.obs_start, "observations")
        else:
            o_enc = _finite(o.reshape(n, self.obs_dim), "observations", "the environment's")
        if self.act_discrete is not None:
            a_enc = self._one_hot(a.reshape(n), self.act_discrete, self.act_start, "actions")
        else:
            a_enc = _finite(a.reshape(n, self.act_dim), "actions", "the policy's")
        return o_enc, a_enc, batch

    @staticmethod
    def _one_hot(x: np.ndarray, n: int, start: int, what: str) -> Tensor:
        if x.dtype.kind not in "iub":
            if x.dtype.kind != "f" or not np.all(x == np.round(x)):
                raise ValueError(f"discrete {what} must be whole numbers, got dtype {x.dtype}")
        x = x.astype(np.int64) - start
        if len(x) and (x.min() < 0 or x.max() >= n):
            raise ValueError(
                f"discrete {what} must lie in [{start}, {start + n}), "
                f"got values in [{x.min() + start}, {x.max() + start}]"
            )
        return torch.from_numpy(np.eye(n, dtype=np.float32)[x])


def pool_frames(frames: np.ndarray, p: int) -> np.ndarray:
    """uint8 frames ``(N, C, H, W)`` averaged over p×p pixels, rounded: ``(N, C, H//p,
    W//p)`` uint8 (rows and columns beyond a multiple of p are cut off)."""
    n, c, h, w = frames.shape
    h, w = h - h % p, w - w % p
    total = np.zeros((n, c, h // p, w // p), dtype=np.uint16)
    for i in range(p):
        for j in range(p):
            total += frames[:, :, i:h:p, j:w:p]
    total += (p * p) // 2
    total //= p * p
    return total.astype(np.uint8)


def _to_numpy(x: Any) -> np.ndarray:
    if isinstance(x, Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _finite(x: np.ndarray, what: str, source: str) -> Tensor:
    """``x`` as a float32 tensor, checked after the cast so that overflow is caught too."""
    with np.errstate(over="ignore"):  # overflow becomes inf, reported just below
        x32 = _tensor(x, np.float32)
    if not np.isfinite(x32.numpy()).all():
        raise ValueError(
            f"{what} contain NaN or inf (or values beyond float32's range); "
            f"check {source} output"
        )
    return x32


def _tensor(x: np.ndarray, dtype: type) -> Tensor:
    """A tensor of ``x`` in ``dtype``, sharing memory where it can."""
    x = np.asarray(x, dtype=dtype)
    if not x.flags.writeable:  # torch warns about (and may not write to) read-only arrays
        x = x.copy()
    return torch.from_numpy(x)


def standardization(x: Tensor) -> tuple[Tensor, Tensor]:
    """Shift and scale that standardize each entry of steps ``x`` ``(N, D)``: (x − shift) ·
    scale has mean 0 and std 1. A constant entry (a fixed target, padding, an unused action)
    is left as it is: scale 1.

    Returns:
        ``shift`` and ``scale``, each ``(D,)`` float32 (computed in float64).
    """
    x = x.to(torch.float64)
    std = x.std(0, correction=0)
    return (x.mean(0).to(torch.float32),
            torch.where(std > 1e-6, 1.0 / std, torch.ones_like(std)).to(torch.float32))


@dataclass(frozen=True)
class Pairs:
    """Encoded comparisons for fitting: P pairs of k-step segments, each of the S segments
    they compare held once (a segment in two pairs, or an Atari segment's 25 × 4 frames in
    a fit's training set and its list of segments, is not copied for each)."""

    obs: Tensor
    """Observations of the segments, ``(S, k, obs_dim)`` float32 or ``(S, k, C, H, W)``
    uint8."""
    act: Tensor
    """Actions of the segments, ``(S, k, act_dim)``."""
    left: Tensor
    """The left segment of each pair, an index into ``obs`` and ``act``, ``(P,)`` int64."""
    right: Tensor
    """The right segment of each pair, ``(P,)`` int64."""
    mu: Tensor
    """μ per pair, ``(P,)``."""
    labeller: Tensor | None = None
    """Who answered each pair, an index into the ensemble's labellers, ``(P,)`` int64
    (None: not known, or not needed)."""

    @property
    def segment_length(self) -> int:
        """k, the steps of each segment."""
        return int(self.obs.shape[1])

    def sides(self, idx: Tensor) -> tuple[Tensor, Tensor]:
        """The segments of pairs ``idx`` ``(M, B)``, left ones first: observations
        ``(M, 2B, k, ...)`` and actions ``(M, 2B, k, A)`` (copies)."""
        which = torch.cat([self.left[idx], self.right[idx]], dim=1)  # (M, 2B)
        return self.obs[which], self.act[which]


@dataclass(frozen=True)
class EncodedSegments:
    """Distinct segments as the reward net reads them (S segments of k steps)."""

    obs: Tensor
    """Encoded observations, ``(S, k, ...)``."""
    act: Tensor
    """Encoded actions, ``(S, k, A)``."""
    true_returns: np.ndarray | None
    """True return of each, ``(S,)`` float64; None where some segment has none."""


def encode_comparisons(
    layout: InputLayout, left: Sequence[Segment], right: Sequence[Segment],
    mu: np.ndarray | Sequence[float],
) -> tuple[Pairs, np.ndarray]:
    """Check and encode comparisons (σ_left, σ_right, μ) for fitting.

    Returns:
        The encoded :class:`Pairs` and their content keys ``(P,)`` (:func:`pair_keys`).

    Raises:
        ValueError: no comparisons, mismatched counts or shapes, μ outside [0, 1] or NaN,
            or NaN/inf in the segments.
    """
    n = len(left)
    if n == 0:
        raise ValueError(
            "no comparisons to fit: the preference database is empty (or holds only "
            "'can't tell' answers); label some pairs first"
        )
    mu_np = np.asarray(mu, dtype=np.float64)
    if len(right) != n or mu_np.shape != (n,):
        raise ValueError(
            f"{n} left segments, {len(right)} right segments and μ of shape {mu_np.shape}: "
            "give one left segment, one right segment and one μ per comparison"
        )
    if not np.all(np.isfinite(mu_np)) or mu_np.min() < 0 or mu_np.max() > 1:
        raise ValueError(
            "μ must lie in [0, 1] (1: left better, 0: right better, 0.5: equal); "
            "drop 'can't tell' answers (μ None/NaN) before fitting"
        )
    lo, la = stack_segments(left, what="left segments")
    ro, ra = stack_segments(right, what="right segments")
    if lo.shape != ro.shape or la.shape != ra.shape:
        raise ValueError(
            f"left segments have obs {lo.shape[1:]} and right ones {ro.shape[1:]}; "
            "both sides must have the same length and shapes"
        )
    k = lo.shape[1]
    obs_l, act_l, _ = layout.encode(lo, la)
    obs_r, act_r, _ = layout.encode(ro, ra)
    # Segments 0..P-1 are the left ones, P..2P-1 the right ones.
    pairs = Pairs(
        torch.cat([obs_l, obs_r]).reshape(2 * n, k, *obs_l.shape[1:]),
        torch.cat([act_l, act_r]).reshape(2 * n, k, -1),
        torch.arange(n), torch.arange(n, 2 * n), torch.as_tensor(mu_np, dtype=torch.float32),
    )
    return pairs, pair_keys(lo, la, ro, ra)
