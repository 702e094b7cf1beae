"""The reward model r̂(o, a): an ensemble fitted to preferences (paper §2.2.3).

Each member scores one step, r̂_m(o, a). A segment's predicted return is the sum of its
steps' scores, and the Bradley–Terry model turns two returns into a preference:
P̂[σ1 ≻ σ2] = sigmoid(R̂1 − R̂2). The paper's refinements, all here:

- an **ensemble** of members, each fitted on its own **bootstrap resample** of the data;
- **1/e of the data held out** per member for validation, and an **L2 coefficient adapted**
  per member so that validation loss stays within 1.1–1.5 × training loss;
- a **10 % chance of a random answer**: P = 0.9 · P̂ + 0.05, so the loss stays bounded;
- r̂ = mean of the **independently normalized** members (zero mean, unit std on recent steps).

The members are one network with batched weights: weights of shape ``(M, in, out)``
(``torch.baddbmm``) and grouped convolutions, so every forward pass over
(members, pairs, steps) is a single call. Shapes: M members, P pairs, k steps, N steps.

Threads: the RL side calls :meth:`RewardEnsemble.predict` while :meth:`RewardEnsemble.fit`
runs in another thread. ``fit`` trains a private copy and publishes the new weights together
with their normalization statistics as one immutable snapshot, by a single reference
assignment; ``predict`` reads that reference once per call, so it always scores with one
consistent model, old or new, never a half-trained or half-normalized one.
"""

from __future__ import annotations

import copy
import functools
import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from prefrl_nb.data.segments import Segment
from prefrl_nb.reward.stats import correlation

VAL_FRACTION = 1.0 / math.e
"""Share of the comparisons each member holds out for validation (the paper's 1/e)."""
L2_BAND = (1.1, 1.5)
"""Target range of validation loss ÷ training loss for the L2 controller."""
LEAKY_SLOPE = 0.01
"""Negative slope of the leaky ReLUs (the paper's α = 0.01)."""
CONV_LAYERS = ((7, 3), (5, 2), (3, 1), (3, 1))
"""(kernel, stride) of the image trunk: the paper's Atari predictor, 16 filters each."""
CONV_FILTERS = 16
ABSORBING_LR_SCALE = 10.0
"""Step size of the absorbing state's reward relative to the net's (see ``_train``)."""
_FORMAT = 1
"""Version of :meth:`RewardEnsemble.state_dict`'s layout."""


# ---------------------------------------------------------------------------------------
# The loss
# ---------------------------------------------------------------------------------------


def preference_loss(
    left_returns: Tensor, right_returns: Tensor, mu: Tensor, *, noise: float = 0.1,
    reduction: Literal["mean", "none"] = "mean",
) -> Tensor:
    """Bradley–Terry cross-entropy with a ``noise`` chance of a uniformly random answer.

    P = (1 − noise) · sigmoid(R̂_left − R̂_right) + noise / 2, and the loss of one pair is
    −[μ log P + (1 − μ) log(1 − P)]. A tie (μ = 0.5) pulls P towards ½.

    Args:
        left_returns: Predicted returns R̂ of the left segments, shape ``(P,)`` or ``(M, P)``.
        right_returns: Predicted returns of the right segments, same shape.
        mu: μ = P[left ≻ right] per pair, shape ``(P,)`` (broadcasts over members).
        noise: Probability that the labeller answers uniformly at random, in [0, 1).
        reduction: ``"mean"``: one scalar; ``"none"``: the loss of every pair.

    Returns:
        The mean loss (a scalar), or per-pair losses of the broadcast shape.
    """
    if not 0.0 <= noise < 1.0:
        raise ValueError(f"noise must be in [0, 1), got {noise}")
    d = left_returns - right_returns
    if noise == 0.0:
        log_p, log_q = F.logsigmoid(d), F.logsigmoid(-d)
    else:
        # log P = log((1-ε)·σ(d) + ε/2), computed as logaddexp(log(1-ε) + logσ(d), log(ε/2)):
        # logσ never underflows to -inf for a large |d| (as log(σ(d)) would), and logaddexp
        # never takes the log of a sum that rounded to 0, so the loss and its gradient stay
        # finite for any reward difference. 1 - P = (1-ε)·σ(-d) + ε/2 by symmetry.
        log_keep = math.log1p(-noise)
        log_rand = torch.full_like(d, math.log(noise / 2))
        log_p = torch.logaddexp(log_keep + F.logsigmoid(d), log_rand)
        log_q = torch.logaddexp(log_keep + F.logsigmoid(-d), log_rand)
    loss = -(mu * log_p + (1.0 - mu) * log_q)
    return loss.mean() if reduction == "mean" else loss


def preference_probability(return_diff: np.ndarray) -> np.ndarray:
    """Bradley–Terry P̂[σ1 ≻ σ2] = sigmoid(R̂1 − R̂2), without the random-answer term.

    Written as (1 + tanh(d/2)) / 2, which equals the sigmoid and never overflows.

    Args:
        return_diff: R̂1 − R̂2, any shape.

    Returns:
        Probabilities of the same shape, float64.
    """
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(return_diff, dtype=np.float64)))


# ---------------------------------------------------------------------------------------
# Data: stacking segments, the per-member split and bootstrap, the L2 controller
# ---------------------------------------------------------------------------------------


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


def validation_size(n: int, fraction: float = VAL_FRACTION) -> int:
    """How many of ``n`` comparisons a member holds out: round(n · fraction) (the paper's
    1/e by default), at least 1 if n ≥ 2."""
    if n < 2:
        return 0
    return max(1, round(n * fraction))


_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


def _mix64(z: np.ndarray) -> np.ndarray:
    """splitmix64's finalizer: scrambles uint64 keys so that every bit depends on every bit."""
    z = z ^ (z >> np.uint64(30))
    z = z * _MIX1
    z = z ^ (z >> np.uint64(27))
    z = z * _MIX2
    return z ^ (z >> np.uint64(31))


def pair_keys(
    left_obs: np.ndarray, left_act: np.ndarray, right_obs: np.ndarray, right_act: np.ndarray,
) -> np.ndarray:
    """A 64-bit content key per pair, the same for the same pair in every fit.

    The key hashes each segment's first and last observation and all its actions,
    vectorized over pairs (a multiply–add over 32-bit words, then a 64-bit mix).

    Args:
        left_obs: Shape ``(P, k, *obs_shape)``; the others alike.

    Returns:
        Keys of shape ``(P,)``, dtype uint64.
    """
    p = len(left_obs)
    parts = [left_obs[:, [0, -1]], left_act, right_obs[:, [0, -1]], right_act]
    raw = np.concatenate(
        [np.ascontiguousarray(x).reshape(p, -1).view(np.uint8) for x in parts], axis=1
    )
    pad = -raw.shape[1] % 4
    if pad:
        raw = np.concatenate([raw, np.zeros((p, pad), dtype=np.uint8)], axis=1)
    words = raw.view(np.uint32).astype(np.uint64)  # (P, W)
    weights = np.random.default_rng(0x9E3779B9).integers(
        1, 2**63, size=words.shape[1], dtype=np.uint64
    ) | np.uint64(1)
    # uint64 arithmetic on arrays wraps modulo 2**64, which is what a hash wants.
    return _mix64((words * weights).sum(axis=1, dtype=np.uint64))


def member_splits(
    keys: np.ndarray, n_members: int, *, salt: int, rng: np.random.Generator,
    val_fraction: float = VAL_FRACTION,
) -> tuple[np.ndarray, np.ndarray]:
    """Each member's validation hold-out and bootstrap resample of the rest.

    Member m ranks the pairs by a member-specific scramble of their content keys and holds
    out the first round(n · val_fraction), n/e by default. The hold-out is therefore random
    per member but *the same in every fit*: fits warm-start from the previous weights, and
    a split drawn afresh each fit would soon put pairs a member was trained on into its
    validation set, making validation loss look like training loss and the L2 controller
    useless. The bootstrap (|train| draws with replacement from the member's training
    pairs) is drawn anew from ``rng``.

    Args:
        keys: Content keys of the pairs, shape ``(P,)`` uint64 (:func:`pair_keys`).
        n_members: M.
        salt: Makes the ranking specific to this ensemble (its seed).
        rng: Source of the bootstrap draws.
        val_fraction: The share of pairs each member holds out (:func:`validation_size`).

    Returns:
        ``train`` of shape ``(M, P - n_val)`` (indices, with repeats) and ``val`` of shape
        ``(M, n_val)`` (distinct indices, disjoint from that member's training pairs).
    """
    n = len(keys)
    n_val = validation_size(n, val_fraction)
    salts = _mix64(np.arange(n_members, dtype=np.uint64) + np.uint64(salt * 1_000_003 + 1))
    ranked = np.argsort(_mix64(keys[None, :] ^ salts[:, None]), axis=1, kind="stable")
    val, rest = ranked[:, :n_val], ranked[:, n_val:]
    draws = rng.integers(0, rest.shape[1], size=rest.shape)
    return np.take_along_axis(rest, draws, axis=1), val


def adapt_l2(
    l2: np.ndarray, train_loss: np.ndarray, val_loss: np.ndarray, *, factor: float = 1.25,
    bounds: tuple[float, float] = (1e-6, 1.0),
) -> np.ndarray:
    """One step of the L2 controller that keeps val loss within 1.1–1.5 × train loss.

    Args:
        l2: λ per member, shape ``(M,)``.
        train_loss: Each member's loss on its training pairs, shape ``(M,)``.
        val_loss: Each member's loss on its held-out pairs, shape ``(M,)``.
        factor: λ is multiplied by it when the member overfits (ratio > 1.5) and divided by
            it when it underfits (ratio < 1.1).
        bounds: λ is clamped to this range; a λ of 0 (regularization off) stays 0.

    Returns:
        The new λ per member, shape ``(M,)``.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.asarray(val_loss, np.float64) / np.asarray(train_loss, np.float64)
    new = np.where(ratio > L2_BAND[1], l2 * factor, np.where(ratio < L2_BAND[0], l2 / factor, l2))
    # λ = 0 means no regularization: it stays off.
    return np.where(np.asarray(l2) > 0, np.clip(new, bounds[0], bounds[1]), 0.0)


# ---------------------------------------------------------------------------------------
# Spaces: what an observation and an action look like to the network
# ---------------------------------------------------------------------------------------


class _Layout:
    """How observations and actions of two gym spaces are checked and encoded."""

    def __init__(self, observation_space: gym.Space, action_space: gym.Space) -> None:
        self.obs_shape: tuple[int, ...]
        self.image: tuple[int, int, int] | None = None  # (C, H, W) for image observations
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
                self.image = self._image_chw(self.obs_shape)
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
            o_enc = _tensor(o.reshape((n, *self.image)), np.uint8)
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


# ---------------------------------------------------------------------------------------
# The network: M members with batched weights
# ---------------------------------------------------------------------------------------


def _uniform(gen: torch.Generator | None, shape: tuple[int, ...], fan_in: int) -> nn.Parameter:
    # torch's default init for Linear/Conv2d: U(-1/√fan_in, 1/√fan_in), drawn per member.
    if gen is None:  # every weight is loaded next: nothing to draw
        return nn.Parameter(torch.empty(shape))
    bound = 1.0 / math.sqrt(fan_in)
    return nn.Parameter((torch.rand(shape, generator=gen) * 2 - 1) * bound)


class _MemberLinear(nn.Module):
    """M independent linear layers, weight ``(M, in, out)``, bias ``(M, 1, out)``."""

    def __init__(self, m: int, n_in: int, n_out: int, gen: torch.Generator | None) -> None:
        super().__init__()
        self.weight = _uniform(gen, (m, n_in, n_out), n_in)
        self.bias = _uniform(gen, (m, 1, n_out), n_in)

    def forward(self, x: Tensor) -> Tensor:
        """``(M, N, in)`` per member, or ``(N, in)`` shared by all → ``(M, N, out)``."""
        if x.dim() == 2:
            return torch.matmul(x, self.weight) + self.bias
        return torch.baddbmm(self.bias, x, self.weight)


class _MemberConv(nn.Module):
    """M independent conv layers as one grouped convolution, weight ``(M·out, in, k, k)``."""

    def __init__(
        self, m: int, c_in: int, c_out: int, kernel: int, stride: int, padding: int,
        gen: torch.Generator | None,
    ) -> None:
        super().__init__()
        self.m, self.stride, self.padding = m, stride, padding
        fan_in = c_in * kernel * kernel
        self.weight = _uniform(gen, (m * c_out, c_in, kernel, kernel), fan_in)
        self.bias = _uniform(gen, (m * c_out,), fan_in)

    def forward(self, x: Tensor, *, shared: bool) -> Tensor:
        """``(N, M·in, H, W)`` per member, or ``(N, in, H, W)`` shared → ``(N, M·out, H', W')``."""
        # With one input for all members, an ungrouped conv with M·out filters computes every
        # member's output without copying the input M times.
        groups = 1 if shared else self.m
        return F.conv2d(x, self.weight, self.bias, self.stride, self.padding, groups=groups)


def _conv_out(size: int, kernel: int, stride: int, padding: int) -> int:
    return (size + 2 * padding - kernel) // stride + 1


class _EnsembleNet(nn.Module):
    """r̂_m(o, a) for all M members in one forward pass."""

    in_shift: Tensor
    in_scale: Tensor
    act_shift: Tensor
    act_scale: Tensor
    in_set: Tensor

    def __init__(
        self, m: int, layout: _Layout, hidden_sizes: Sequence[int], dropout: float,
        gen: torch.Generator | None, *, absorbing_flag: bool = False,
        input_norm: bool = False,
    ) -> None:
        super().__init__()
        self.m, self.dropout = m, dropout
        self.absorbing_flag = absorbing_flag
        self.input_norm = input_norm and layout.image is None
        # One reward per member for the absorbing state (see RewardEnsemble).
        self.absorbing = nn.Parameter(torch.zeros(m, 1)) if absorbing_flag else None
        self.convs = nn.ModuleList()
        if layout.image is not None:
            c, h, w = layout.image
            # Unpadded, as in the paper's Atari net, when the frame is large enough for it;
            # small frames (tests, tiny grids) get "same"-style padding instead.
            pad = not self._fits(h, w)
            for kernel, stride in CONV_LAYERS:
                p = kernel // 2 if pad else 0
                self.convs.append(_MemberConv(m, c, CONV_FILTERS, kernel, stride, p, gen))
                h, w = _conv_out(h, kernel, stride, p), _conv_out(w, kernel, stride, p)
                c = CONV_FILTERS
            n_in = c * h * w + layout.act_dim
        else:
            n_obs = layout.obs_dim - int(absorbing_flag)
            n_in = n_obs + layout.act_dim
            if self.input_norm:
                # Observations standardized by the first fit's labelled steps, then fixed.
                self.register_buffer("in_shift", torch.zeros(n_obs))
                self.register_buffer("in_scale", torch.ones(n_obs))
                self.register_buffer("in_set", torch.zeros((), dtype=torch.bool))
                # Box actions too (one-hot actions keep shift 0 and scale 1).
                self.standardize_actions = layout.act_discrete is None
                self.register_buffer("act_shift", torch.zeros(layout.act_dim))
                self.register_buffer("act_scale", torch.ones(layout.act_dim))
        self.fcs = nn.ModuleList()
        for size in hidden_sizes:
            self.fcs.append(_MemberLinear(m, n_in, int(size), gen))
            n_in = int(size)
        self.out = _MemberLinear(m, n_in, 1, gen)

    @staticmethod
    def _fits(h: int, w: int) -> bool:
        """Whether an h×w frame survives the unpadded conv stack."""
        for kernel, stride in CONV_LAYERS:
            h, w = _conv_out(h, kernel, stride, 0), _conv_out(w, kernel, stride, 0)
            if h < 1 or w < 1:
                return False
        return True

    def _act(self, x: Tensor, gen: torch.Generator | None) -> Tensor:
        x = F.leaky_relu(x, LEAKY_SLOPE)
        if gen is not None and self.dropout > 0:
            # Our own mask rather than F.dropout so that training is reproducible from a seed.
            keep = (torch.rand(x.shape, generator=gen) >= self.dropout).to(x.device)
            x = x * keep / (1.0 - self.dropout)
        return x

    def forward(
        self, obs: Tensor, act: Tensor, *, shared: bool, dropout_gen: torch.Generator | None = None,
    ) -> Tensor:
        """Raw rewards of every member.

        Args:
            obs: Encoded observations, ``(N, ...)`` shared by all members or ``(M, N, ...)``.
            act: Encoded actions, ``(N, A)`` or ``(M, N, A)``.
            shared: Whether all members see the same steps.
            dropout_gen: Training mode: dropout drawn from this generator; ``None``: eval.

        Returns:
            Raw rewards, shape ``(M, N)``.
        """
        m = self.m
        if len(self.convs):
            x = obs.to(torch.float32) * (1.0 / 255.0)
            if not shared:  # (M, N, C, H, W) → (N, M·C, H, W): members become conv groups
                x = x.transpose(0, 1).reshape(x.shape[1], -1, *x.shape[3:])
            for i, conv in enumerate(self.convs):
                x = self._act(conv(x, shared=shared and i == 0), dropout_gen)
            h = x.reshape(x.shape[0], m, -1).transpose(0, 1)  # (M, N, F)
            a = act.expand(m, *act.shape) if shared else act
            h = torch.cat([h, a], dim=-1)
        else:
            o = obs[..., :-1] if self.absorbing is not None else obs
            if self.input_norm:
                o = (o - self.in_shift) * self.in_scale
                act = (act - self.act_shift) * self.act_scale
            h = torch.cat([o, act], dim=-1)  # (N, D) shared or (M, N, D)
        for fc in self.fcs:
            h = self._act(fc(h), dropout_gen)
        raw = self.out(h).squeeze(-1)  # (M, N, 1) → (M, N)
        if self.absorbing is not None:
            flagged = obs[..., -1] > 0.5  # (N,) shared or (M, N)
            raw = torch.where(flagged, self.absorbing, raw)
        return raw

    def set_input_norm(self, obs: Tensor, act: Tensor) -> None:
        """Standardize observations and (Box) actions by these encoded steps (live ones
        only), once."""
        if not self.input_norm or bool(self.in_set):
            return
        if self.absorbing is not None:
            live = obs[:, -1] < 0.5
            obs, act = obs[live, :-1], act[live]
        if len(obs) < 2:
            return
        for x, shift, scale, on in ((obs, self.in_shift, self.in_scale, True),
                                    (act, self.act_shift, self.act_scale,
                                     self.standardize_actions)):
            if not on:
                continue
            x = x.to(torch.float64)
            std = x.std(0, correction=0)
            # A constant entry (a fixed target, padding, an unused action) is left as it is.
            shift.copy_(x.mean(0).to(torch.float32))
            scale.copy_(torch.where(std > 1e-6, 1.0 / std, torch.ones_like(std)).to(torch.float32))
        self.in_set.fill_(True)

    def weight_sq_norms(self) -> Tensor:
        """Σ w² per member over all weights (not biases), shape ``(M,)``."""
        total = torch.zeros(self.m, device=self.out.weight.device)
        for layer in [*self.convs, *self.fcs, self.out]:
            total = total + layer.weight.reshape(self.m, -1).pow(2).sum(1)
        return total


# ---------------------------------------------------------------------------------------
# The ensemble
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FitReport:
    """What one call of :meth:`RewardEnsemble.fit` did. Losses are means over pairs."""

    train_loss: float
    """Mean over members of the loss on their own (bootstrap) training pairs, last epoch."""
    val_loss: float
    """Mean over members of the loss on their held-out pairs (NaN when nothing is held out)."""
    val_accuracy: float
    """Mean over members of the fraction of held-out non-tie pairs whose predicted return
    difference has the sign of the answer (NaN when there are none)."""
    l2: tuple[float, ...]
    """λ per member after this fit's adaptation; the next fit starts from it."""
    epochs: int
    seconds: float
    """Wall time of the whole call."""
    n_train: int
    """Training pairs per member (bootstrap draws)."""
    n_val: int
    """Held-out pairs per member."""
    return_correlation: float | None
    """Pearson correlation between predicted (normalized ensemble) and true returns of the
    fitted segments; ``None`` when some segment has no true reward or either is constant."""
    train_losses: tuple[float, ...] = ()
    """Per member, shape ``(M,)``."""
    val_losses: tuple[float, ...] = ()
    """Per member, shape ``(M,)``."""
    val_accuracies: tuple[float, ...] = ()
    """Per member, shape ``(M,)``."""
    version: int = 0
    """Version of the model this fit published (see :attr:`RewardEnsemble.version`)."""
    timesteps: int | None = None
    """The agent's timesteps when a session published this model (the agent trains on it
    from its next rollout); None for a fit outside a session."""


@dataclass(frozen=True)
class _Pairs:
    """Encoded comparisons for fitting: P pairs of k-step segments."""

    obs_l: Tensor
    """Left observations, ``(P, k, obs_dim)`` float32 or ``(P, k, C, H, W)`` uint8."""
    act_l: Tensor
    """Left actions, ``(P, k, act_dim)``."""
    obs_r: Tensor
    act_r: Tensor
    mu: Tensor
    """μ per pair, ``(P,)``."""


@dataclass(frozen=True)
class _Snapshot:
    """A published model: never modified once assigned to ``RewardEnsemble._snapshot``."""

    net: _EnsembleNet
    mean: Tensor
    """Per-member mean of raw outputs on the normalization window, shape ``(M, 1)``."""
    std: Tensor
    """Per-member std of raw outputs on the normalization window, shape ``(M, 1)``."""
    version: int
    scale: Tensor = field(init=False)
    """1 / std, shape ``(M, 1)``: normalized = raw · scale + shift, one fused op."""
    shift: Tensor = field(init=False)
    """−mean / std, shape ``(M, 1)``."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "scale", 1.0 / self.std)
        object.__setattr__(self, "shift", -self.mean / self.std)

    def normalized(self, raw: Tensor) -> Tensor:
        """(raw − mean) / std per member, ``(M, N)`` → ``(M, N)``."""
        return torch.addcmul(self.shift, raw, self.scale)


class RewardEnsemble:
    """An ensemble of reward predictors r̂(o, a) fitted to preferences.

    Vector observations go through an MLP (leaky ReLU, ``hidden_sizes``); uint8 images of
    shape (H, W, C), (C, H, W) or (H, W) through the paper's small CNN (16 filters, 7×7/3,
    5×5/2, 3×3/1, 3×3/1) followed by ``hidden_sizes``. Discrete actions are one-hot encoded;
    Box actions are used as they are, flattened.

    Thread safety: :meth:`predict`, :meth:`member_predict`, :meth:`raw_rewards` and
    :meth:`preference_probs` may be called from any thread at any time. :meth:`fit`,
    :meth:`update_normalization` and :meth:`load_state_dict` publish a new immutable model
    snapshot with one reference assignment at their end (see the module docstring); fits
    from two threads run one after the other.

    Args:
        observation_space: The environment's observation space.
        action_space: The environment's action space.
        n_members: M, the ensemble size.
        hidden_sizes: Fully connected hidden layers of each member.
        dropout: Dropout probability after every hidden layer while fitting.
        lr: Adam learning rate.
        batch_size: Comparisons per gradient step (per member).
        l2_init: Initial L2 coefficient λ of every member (0: no L2 at all).
        l2_max: Upper bound of λ. On a few hundred labels the controller meets the default
            bound of 1 within a few dozen epochs, which flattens r̂ (see
            ``bench/bench_small_data_fit.py``); a lower bound keeps it fitting.
        l2_adaptive: Adapt λ after every epoch to keep the validation loss at 1.1–1.5×
            the training loss (the paper's refinement); False: λ stays ``l2_init``.
        noise: Probability that a labeller answers at random (the paper's 10 %).
        norm_window: Most recent steps kept for the normalization statistics; ``None``:
            10,000 for vector observations, 2,000 for images.
        seed: Seeds the initial weights, the validation splits and the default fit rng.
        device: Where the network computes (``"cpu"``, ``"cuda"``). Inputs, outputs, the
            normalization window and saved states stay on the CPU; each forward pass moves
            its (chunk of) steps to the device. Random draws (initial weights, dropout)
            come from CPU generators, so a seed gives the same initial net everywhere.
        input_norm: Standardize each entry of (vector) observations, and of Box actions,
            by the mean and std of the labelled steps of the first fit, then keep that
            scale: an entry that matters but spans little (Reacher's fingertip-to-target
            vector, ±0.2, beside joint velocities of ±15) then weighs as much as any other
            at the network's input. (States saved before actions were standardized load
            with their actions read as they are.)
        temporal_crop: SURF's temporal cropping (Park et al., 2022), an augmentation for
            few labels: in every gradient step each member sees each pair's two segments
            cut to one random length of at least this fraction of them, each at its own
            random start, under the pair's own label. None: whole segments. The held-out
            loss is always on whole segments.
        val_fraction: The share of the comparisons each member holds out to adapt its L2
            coefficient and report its held-out accuracy (the paper's 1/e); the rest is
            bootstrapped for training. A smaller share leaves each member more labels to
            fit.
        absorbing_flag: The last entry of each (vector) observation says "this step is in
            the absorbing state" (see :mod:`prefrl_nb.reward.features`). Flagged steps get
            one learned reward per member instead of the net's output: the absorbing state
            is a single state, so its reward must not depend on the frozen observation or
            on the placeholder action, which a net would confuse with real ones (a zero
            action looks like CartPole's "push left"). The net reads the observation
            without the flag.
    """

    def __init__(
        self, observation_space: gym.Space, action_space: gym.Space, *, n_members: int = 3,
        hidden_sizes: Sequence[int] = (64, 64), dropout: float = 0.0, lr: float = 3e-4,
        batch_size: int = 64, l2_init: float = 1e-4, l2_max: float = 1.0, noise: float = 0.1,
        norm_window: int | None = None, seed: int = 0, absorbing_flag: bool = False,
        input_norm: bool = False, device: str | torch.device = "cpu", l2_adaptive: bool = True,
        temporal_crop: float | None = None, val_fraction: float = VAL_FRACTION,
    ) -> None:
        if n_members < 1:
            raise ValueError(f"n_members must be at least 1, got {n_members}")
        if not 0.0 <= dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {dropout}")
        if not (lr > 0 and math.isfinite(lr)):
            raise ValueError(f"learning rate must be a positive number, got {lr}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {batch_size}")
        if not 0.0 <= noise < 1.0:
            raise ValueError(f"noise must be in [0, 1), got {noise}")
        if temporal_crop is not None and (isinstance(temporal_crop, bool)
                                          or not 0.0 < temporal_crop <= 1.0):
            raise ValueError("temporal_crop must be a fraction of the segment in (0, 1] "
                             f"(the shortest crop) or None, got {temporal_crop!r}")
        self.temporal_crop = None if temporal_crop is None else float(temporal_crop)
        if isinstance(val_fraction, bool) or not (
                isinstance(val_fraction, int | float) and 0.0 < val_fraction < 1.0):
            raise ValueError("val_fraction must be the share of comparisons each member holds "
                             f"out, in (0, 1) (the paper's 1/e ≈ 0.37), got {val_fraction!r}")
        self.val_fraction = float(val_fraction)
        if not 1e-6 <= l2_max < math.inf:
            raise ValueError(f"l2_max must be a number >= 1e-6 (λ's lower bound), got {l2_max}")
        if any(int(h) < 1 for h in hidden_sizes):
            raise ValueError(f"hidden sizes must be positive, got {tuple(hidden_sizes)}")
        self.observation_space = observation_space
        self.action_space = action_space
        self.n_members = int(n_members)
        self.hidden_sizes = tuple(int(h) for h in hidden_sizes)
        self.dropout = float(dropout)
        self.lr = float(lr)
        self.batch_size = int(batch_size)
        self.noise = float(noise)
        self.seed = int(seed)
        self.device = torch.device(device)
        self._layout = _Layout(observation_space, action_space)
        lay = self._layout
        if absorbing_flag and (
            lay.image is not None or lay.obs_discrete is not None or len(lay.obs_shape) != 1
            or lay.obs_dim < 2
        ):
            raise ValueError(
                "absorbing_flag needs vector observations whose last entry is the flag, "
                f"got an observation space {observation_space}"
            )
        self.absorbing_flag = bool(absorbing_flag)
        if input_norm and lay.image is not None:
            raise ValueError("input_norm is for vector observations; image observations are "
                             "already scaled to [0, 1]")
        self.input_norm = bool(input_norm)
        image = self._layout.image is not None
        self.norm_window = int(norm_window or (2_000 if image else 10_000))
        # Bounds the steps in one forward pass, and with it the activations' memory: each
        # member's hidden layers hold chunk × width floats. 65,536 vector steps took ~250 MiB
        # at the peak of a fit on 700 labels (bench/bench_session_memory.py); 8,192 ~30 MiB,
        # still one call for an agent's 2,048-step rollout.
        self._chunk_steps = 512 if image else 8_192
        self._rng = np.random.default_rng(seed)
        self.l2_max = float(l2_max)
        self.l2_adaptive = bool(l2_adaptive)
        self._l2 = np.full(self.n_members, min(float(l2_init), self.l2_max))
        self._fit_lock = threading.Lock()
        self._state_lock = threading.Lock()
        # The normalization window: recent encoded steps, and each member's raw output on them
        # under the published net (so new steps cost one forward pass of the new steps only).
        self._win_obs: Tensor | None = None
        self._win_act: Tensor | None = None
        self._win_raw = torch.zeros(self.n_members, self.norm_window)
        self._win_n = 0
        self._win_pos = 0
        net = self._new_net(torch.Generator().manual_seed(seed))
        ones = torch.ones(self.n_members, 1)
        self._snapshot = _Snapshot(net, torch.zeros(self.n_members, 1), ones, 0)

    # -- the published model -----------------------------------------------------------

    def _new_net(self, gen: torch.Generator | None) -> _EnsembleNet:
        """A net of this ensemble's shape, its weights drawn with ``gen`` (None: left
        undrawn, for a state about to be loaded)."""
        net = _EnsembleNet(
            self.n_members, self._layout, self.hidden_sizes, self.dropout, gen,
            absorbing_flag=self.absorbing_flag, input_norm=self.input_norm,
        )
        return net.to(self.device).requires_grad_(False)

    @property
    def version(self) -> int:
        """Counts published models: 0 for the initial random one, +1 per fit or update."""
        return self._snapshot.version

    @property
    def l2(self) -> tuple[float, ...]:
        """The current L2 coefficient λ of every member."""
        return tuple(float(x) for x in self._l2)

    def _raw(self, net: _EnsembleNet, obs: Tensor, act: Tensor) -> Tensor:
        """Raw rewards ``(M, N)`` of encoded steps (on the CPU), in chunks of bounded size."""
        dev = self.device
        with torch.no_grad():
            n = obs.shape[0]
            if n <= self._chunk_steps:
                return net(obs.to(dev), act.to(dev), shared=True).cpu()
            return torch.cat(
                [
                    net(obs[i:i + self._chunk_steps].to(dev),
                        act[i:i + self._chunk_steps].to(dev), shared=True).cpu()
                    for i in range(0, n, self._chunk_steps)
                ],
                dim=1,
            )

    def raw_rewards(self, obs: Tensor | np.ndarray, act: Tensor | np.ndarray) -> Tensor:
        """Unnormalized r̂_m(o, a) of every member, without gradients.

        Args:
            obs: Observations, shape ``(*batch, *obs_shape)``, e.g. ``(P, k, 11)``.
            act: Actions, shape ``(*batch, *act_shape)``.

        Returns:
            Raw rewards, shape ``(M, *batch)``.
        """
        o, a, batch = self._layout.encode(obs, act)
        return self._raw(self._snapshot.net, o, a).reshape(self.n_members, *batch)

    def member_predict(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """Each member's normalized reward.

        Args:
            obs: Observations, shape ``(N, *obs_shape)`` (any leading batch shape works).
            act: Actions, shape ``(N, *act_shape)``.

        Returns:
            Shape ``(M, N)``, float32: (raw − mean_m) / std_m.
        """
        snap = self._snapshot  # read once: one consistent model for the whole call
        o, a, batch = self._layout.encode(obs, act)
        z = snap.normalized(self._raw(snap.net, o, a))
        return z.reshape(self.n_members, *batch).numpy()

    def predict(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """r̂(o, a): the mean of the independently normalized members.

        Args:
            obs: Observations, shape ``(N, *obs_shape)`` (any leading batch shape works).
            act: Actions, shape ``(N, *act_shape)``.

        Returns:
            Rewards, shape ``(N,)``, float32.
        """
        return self._predict(self._snapshot, obs, act)

    def predictor(self) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """:meth:`predict` of the model published now, whatever is published later: what
        scores one rollout of the agent (a fit or a normalization refresh meanwhile shows
        only in the next predictor)."""
        return functools.partial(self._predict, self._snapshot)

    def _predict(self, snap: _Snapshot, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        o, a, batch = self._layout.encode(obs, act)
        z = snap.normalized(self._raw(snap.net, o, a)).mean(0)
        return z.reshape(batch).numpy()

    def segment_returns(self, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
        """Each member's raw predicted return R̂ = Σ_t r̂_m(o_t, a_t) of each segment.

        Args:
            obs: Observations, shape ``(S, k, *obs_shape)``.
            act: Actions, shape ``(S, k, *act_shape)``.

        Returns:
            Returns, shape ``(M, S)``, float64.
        """
        return self.segment_scores(obs, act)[0]

    def segment_scores(self, obs: np.ndarray, act: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Both views of segments from one pass of one published model: each member's raw
        return R̂_m = Σ_t r̂_m(o_t, a_t) (:meth:`segment_returns`) and r̂'s return
        Σ_t r̂(o_t, a_t) (the sum of :meth:`predict` over each segment's steps, up to float
        rounding).

        Args:
            obs: Observations, shape ``(S, k, *obs_shape)``.
            act: Actions, shape ``(S, k, *act_shape)``.

        Returns:
            Raw member returns ``(M, S)`` float64 and predicted returns ``(S,)`` float64.
        """
        snap = self._snapshot  # one model for both: a fit may publish meanwhile
        o, a, batch = self._layout.encode(obs, act)
        if len(batch) != 2:
            raise ValueError(
                f"segments must have shape (S, k, *obs_shape); got observations {np.shape(obs)}"
            )
        raw = self._raw(snap.net, o, a).reshape(self.n_members, *batch)
        member = raw.sum(-1).double()  # (M, S)
        # Σ_t (raw_t · scale + shift) = R_raw · scale + k · shift, per member; then the mean.
        k = batch[1]
        predicted = (member * snap.scale.double() + k * snap.shift.double()).mean(0)
        return member.numpy(), predicted.numpy()

    def preference_probs(
        self, left_obs: np.ndarray, left_act: np.ndarray, right_obs: np.ndarray,
        right_act: np.ndarray,
    ) -> np.ndarray:
        """P̂[left ≻ right] = sigmoid(R̂_left − R̂_right) of every member (no random-answer term).

        Args:
            left_obs: Shape ``(P, k, *obs_shape)``; ``left_act`` ``(P, k, *act_shape)``.
            right_obs: Shape ``(P, k', *obs_shape)``; ``right_act`` alike.

        Returns:
            Probabilities, shape ``(M, P)``, float64.
        """
        if len(left_obs) != len(right_obs):
            raise ValueError(f"{len(left_obs)} left segments but {len(right_obs)} right ones")
        d = self.segment_returns(left_obs, left_act) - self.segment_returns(right_obs, right_act)
        return preference_probability(d)

    # -- normalization -----------------------------------------------------------------

    def update_normalization(
        self, obs: np.ndarray, act: np.ndarray, *, replace: bool = False,
    ) -> None:
        """Add recent steps to the normalization window and publish the new statistics.

        Each member's output is normalized with the mean and std of its raw outputs on the
        most recent ``norm_window`` steps seen here (recomputed with the new weights after
        every fit).

        Args:
            obs: Observations, shape ``(N, *obs_shape)``.
            act: Actions, shape ``(N, *act_shape)``.
            replace: The window holds these steps only (the last ``norm_window`` of them),
                none of those it held before.
        """
        o, a, _ = self._layout.encode(obs, act)
        if o.shape[0] == 0:
            return
        with self._state_lock:
            snap = self._snapshot
            if replace:
                self._win_n = self._win_pos = 0
            self._append_window(o, a, self._raw(snap.net, o, a))
            mean, std = self._window_stats()
            self._snapshot = _Snapshot(snap.net, mean, std, snap.version + 1)

    def _append_window(self, o: Tensor, a: Tensor, raw: Tensor) -> None:
        w = self.norm_window
        o, a, raw = o[-w:], a[-w:], raw[:, -w:]
        if self._win_obs is None or self._win_act is None:
            self._win_obs = torch.zeros((w, *o.shape[1:]), dtype=o.dtype)
            self._win_act = torch.zeros((w, *a.shape[1:]), dtype=a.dtype)
        idx = (self._win_pos + torch.arange(len(o))) % w
        self._win_obs[idx], self._win_act[idx], self._win_raw[:, idx] = o, a, raw
        self._win_pos = int((self._win_pos + len(o)) % w)
        self._win_n = min(w, self._win_n + len(o))

    def _window_stats(self) -> tuple[Tensor, Tensor]:
        raw = self._win_raw[:, : self._win_n].double()
        mean = raw.mean(1, keepdim=True)
        std = raw.std(1, correction=0, keepdim=True)
        # A member with (nearly) constant output would be blown up by 1/std; leave it unscaled.
        std = torch.where(std > 1e-6, std, torch.ones_like(std))
        return mean.float(), std.float()

    # -- fitting -----------------------------------------------------------------------

    def fit(
        self, left: Sequence[Segment], right: Sequence[Segment], mu: np.ndarray | Sequence[float],
        *, epochs: int = 10, rng: np.random.Generator | None = None, warm_start: bool = True,
        patience: int | None = None,
    ) -> FitReport:
        """Fit every member to the comparisons (σ_left, σ_right, μ) and publish the result.

        Training happens on a copy of the published weights (``warm_start``) or on fresh
        ones; the new model and its normalization statistics replace the old ones in one
        step at the end, so ``predict`` keeps working meanwhile. The default of 10 epochs
        takes a few seconds on one CPU thread for 1,000 comparisons of 50 Hopper steps;
        the workbench refits as labels arrive, so each fit continues the previous one.

        Args:
            left: Left segments, P of them, all of one length k.
            right: Right segments, same count and shapes.
            mu: μ = P[left ≻ right] per pair, shape ``(P,)``: 1, 0, or 0.5 for a tie;
                "can't tell" answers must be left out.
            epochs: Passes over each member's bootstrap resample.
            rng: Bootstrap draws and batch order; ``None``: the ensemble's own generator.
            warm_start: Start from the published weights (else from a fresh initialization).
            patience: Stop early once the held-out loss (mean over members) has not
                improved for this many epochs in a row; ``None``: run all ``epochs``. A
                warm refit on a few new labels then costs a few epochs, not ``epochs``.

        Returns:
            A :class:`FitReport`.

        Raises:
            ValueError: no comparisons, mismatched counts or shapes, μ outside [0, 1] or NaN,
                or NaN/inf in the segments.
            FloatingPointError: the loss became NaN or inf; the published model is unchanged.
        """
        start = time.perf_counter()
        if epochs < 1:
            raise ValueError(f"epochs must be at least 1, got {epochs}")
        if patience is not None and patience < 1:
            raise ValueError(f"patience must be at least 1 epoch or None, got {patience}")
        pairs, keys = self._comparisons(left, right, mu)
        rng = self._rng if rng is None else rng
        with self._fit_lock:
            train, val = member_splits(keys, self.n_members, salt=self.seed, rng=rng,
                                       val_fraction=self.val_fraction)
            if warm_start:
                net = copy.deepcopy(self._snapshot.net)
            else:
                net = self._new_net(torch.Generator().manual_seed(int(rng.integers(2**62))))
            if net.input_norm and not bool(net.in_set):
                net.set_input_norm(
                    torch.cat([pairs.obs_l, pairs.obs_r]).reshape(-1, *pairs.obs_l.shape[2:]),
                    torch.cat([pairs.act_l, pairs.act_r]).reshape(-1, pairs.act_l.shape[-1]))
            l2, (train_loss, _), (val_loss, val_acc), ran = self._train(
                net, pairs, train, val, epochs, rng, patience
            )
            segments = _unique(left, right)
            with self._state_lock:
                self._l2 = l2
                if self._win_n == 0:
                    self._seed_window(segments, rng)
                assert self._win_obs is not None and self._win_act is not None
                win_o, win_a = self._win_obs[: self._win_n], self._win_act[: self._win_n]
                self._win_raw[:, : self._win_n] = self._raw(net, win_o, win_a)
                mean, std = self._window_stats()
                new = _Snapshot(net, mean, std, self._snapshot.version + 1)
                self._snapshot = new  # the atomic swap: predict sees old or new, never a mix
            corr = self._return_correlation(segments)
        held_out = val.shape[1] > 0
        return FitReport(
            train_loss=float(train_loss.mean()),
            val_loss=float(val_loss.mean()) if held_out else math.nan,
            val_accuracy=float(val_acc.mean()) if np.all(np.isfinite(val_acc)) else math.nan,
            l2=tuple(float(x) for x in l2),
            epochs=ran,
            seconds=time.perf_counter() - start,
            n_train=int(train.shape[1]),
            n_val=int(val.shape[1]),
            return_correlation=corr,
            train_losses=tuple(float(x) for x in train_loss),
            val_losses=tuple(float(x) for x in val_loss) if held_out else (),
            val_accuracies=tuple(float(x) for x in val_acc),
            version=new.version,
        )

    def _comparisons(
        self, left: Sequence[Segment], right: Sequence[Segment], mu: np.ndarray | Sequence[float],
    ) -> tuple[_Pairs, np.ndarray]:
        """Check and encode the comparisons; also return their content keys ``(P,)``."""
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
        obs_l, act_l, _ = self._layout.encode(lo, la)
        obs_r, act_r, _ = self._layout.encode(ro, ra)
        pairs = _Pairs(
            obs_l.reshape(n, k, *obs_l.shape[1:]), act_l.reshape(n, k, -1),
            obs_r.reshape(n, k, *obs_r.shape[1:]), act_r.reshape(n, k, -1),
            torch.as_tensor(mu_np, dtype=torch.float32),
        )
        return pairs, pair_keys(lo, la, ro, ra)

    def _train(
        self, net: _EnsembleNet, pairs: _Pairs, train: np.ndarray, val: np.ndarray,
        epochs: int, rng: np.random.Generator, patience: int | None = None,
    ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray], int]:
        """Train ``net`` in place; adapt λ after every epoch.

        Args:
            train: Each member's bootstrap pairs, shape ``(M, n_train)``.
            val: Each member's held-out pairs, shape ``(M, n_val)``.
            patience: Stop once the mean held-out loss has not improved for this many
                epochs (None, or nothing held out: all ``epochs``).

        Returns:
            The new λ ``(M,)``, (train loss, train accuracy) and (val loss, val accuracy)
            per member after the last epoch, each ``(M,)``, and the epochs run.
        """
        net.requires_grad_(True)
        dropout_gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
        # Drawn only when cropping, so that fits without it take the same draws as before.
        crop_gen = (None if self.temporal_crop is None
                    else torch.Generator().manual_seed(int(rng.integers(2**62))))
        # The absorbing reward is one number per member; at the net's step size it would
        # take thousands of steps to move by one unit.
        layers = [p for name, p in net.named_parameters() if name != "absorbing"]
        groups: list[dict[str, Any]] = [{"params": layers, "lr": self.lr}]
        if net.absorbing is not None:
            groups.append({"params": [net.absorbing], "lr": self.lr * ABSORBING_LR_SCALE})
        optimizer = torch.optim.Adam(groups)
        l2 = self._l2.copy()
        best, since_best, ran = math.inf, 0, 0
        for epoch in range(epochs):
            ran = epoch + 1
            order = rng.permuted(train, axis=1)  # each member shuffles its own resample
            l2_t = torch.as_tensor(l2, dtype=torch.float32, device=self.device)
            for s in range(0, order.shape[1], self.batch_size):
                idx = torch.from_numpy(order[:, s:s + self.batch_size])  # (M, B)
                crop = None if crop_gen is None else self._crop_masks(
                    idx.shape, pairs.obs_l.shape[1], crop_gen)
                r_left, r_right = self._pair_returns(net, pairs, idx, dropout_gen, crop)
                data_loss = preference_loss(
                    r_left, r_right, pairs.mu[idx].to(self.device), noise=self.noise,
                    reduction="none",
                ).mean(1)  # (M,)
                # Members share no weights, so summing their losses trains each on its own.
                loss = (data_loss + l2_t * net.weight_sq_norms()).sum()
                if not bool(torch.isfinite(loss.detach())):
                    raise FloatingPointError(
                        f"the reward-model loss became {loss.detach().item()} in epoch "
                        f"{epoch + 1}: lower the learning rate (now {self.lr}) or check the "
                        "inputs for huge values; the published model was left unchanged"
                    )
                optimizer.zero_grad(set_to_none=True)
                loss.backward()
                optimizer.step()
            on_train = self._evaluate(net, pairs, train)
            on_val = self._evaluate(net, pairs, val)
            if val.shape[1] > 0:
                if self.l2_adaptive:
                    l2 = adapt_l2(l2, on_train[0], on_val[0], bounds=(1e-6, self.l2_max))
                if patience is not None:
                    loss_now = float(np.nanmean(on_val[0]))
                    if loss_now < best * (1 - 1e-4):  # losses are >= 0
                        best, since_best = loss_now, 0
                    else:
                        since_best += 1
                        if since_best >= patience:
                            break
        net.requires_grad_(False)
        return l2, on_train, on_val, ran

    def _crop_masks(self, shape: tuple[int, ...], k: int, gen: torch.Generator) -> Tensor:
        """Which steps of each pair's left and right segment a member sees, ``(M, 2B, k)``:
        one random length per member and pair (at least ``temporal_crop`` of ``k``), a
        random start for each segment."""
        m, b = shape
        assert self.temporal_crop is not None
        shortest = min(k, max(1, math.ceil(self.temporal_crop * k)))
        length = torch.randint(shortest, k + 1, (m, b), generator=gen).repeat(1, 2)  # (M, 2B)
        start = (torch.rand((m, 2 * b), generator=gen) * (k - length + 1)).long()
        t = torch.arange(k)
        return (t >= start[..., None]) & (t < (start + length)[..., None])

    @staticmethod
    def _pair_returns(
        net: _EnsembleNet, pairs: _Pairs, idx: Tensor, dropout_gen: torch.Generator | None,
        crop: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Each member's predicted returns of its own pairs ``idx`` ``(M, B)``: two ``(M, B)``.
        With ``crop`` ``(M, 2B, k)``, only the steps it marks count (left segments first)."""
        m, b = idx.shape
        k = pairs.obs_l.shape[1]
        dev = net.out.weight.device
        obs = torch.cat([pairs.obs_l[idx], pairs.obs_r[idx]], dim=1).to(dev)  # (M, 2B, k, ...)
        act = torch.cat([pairs.act_l[idx], pairs.act_r[idx]], dim=1).to(dev)  # (M, 2B, k, A)
        raw = net(obs.flatten(1, 2), act.flatten(1, 2), shared=False, dropout_gen=dropout_gen)
        raw = raw.reshape(m, 2 * b, k)
        if crop is not None:
            raw = raw * crop.to(dev)
        returns = raw.sum(-1)  # (M, 2B)
        return returns[:, :b], returns[:, b:]

    def _evaluate(
        self, net: _EnsembleNet, pairs: _Pairs, idx: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Per-member mean loss and accuracy on pairs ``idx`` ``(M, n)``: two ``(M,)`` arrays.

        Accuracy counts the non-tie pairs whose predicted return difference has the sign of
        the answer (an exact 0 counts as wrong); NaN where a member has no such pair.
        """
        m, n = idx.shape
        if n == 0:
            return np.full(m, np.nan), np.full(m, np.nan)
        chunk = max(1, self._chunk_steps // (2 * pairs.obs_l.shape[1]))
        with torch.no_grad():
            d = torch.cat(
                [
                    torch.sub(*self._pair_returns(net, pairs, torch.from_numpy(part), None)).cpu()
                    for part in np.array_split(idx, range(chunk, n, chunk), axis=1)
                ],
                dim=1,
            )  # (M, n)
        mu = pairs.mu[torch.from_numpy(idx)]
        loss = preference_loss(d, torch.zeros_like(d), mu, noise=self.noise, reduction="none")
        correct = ((d > 0) & (mu > 0.5)) | ((d < 0) & (mu < 0.5))
        with np.errstate(invalid="ignore", divide="ignore"):
            acc = correct.sum(1).double().numpy() / (mu != 0.5).sum(1).double().numpy()
        return loss.mean(1).double().numpy(), acc

    def _seed_window(self, segments: Sequence[Segment], rng: np.random.Generator) -> None:
        """Fill an empty normalization window with (a sample of) the fitted segments' steps."""
        obs = np.concatenate([s.obs for s in segments])
        act = np.concatenate([s.actions for s in segments])
        if len(obs) > self.norm_window:
            pick = np.sort(rng.choice(len(obs), self.norm_window, replace=False))
            obs, act = obs[pick], act[pick]
        o, a, _ = self._layout.encode(obs, act)
        self._append_window(o, a, torch.zeros(self.n_members, len(o)))

    def _return_correlation(self, segments: Sequence[Segment]) -> float | None:
        true = [s.true_return for s in segments]
        if len(segments) < 2 or any(t is None for t in true):
            return None
        obs, act = stack_segments(segments)
        predicted = self.predict(obs, act).sum(-1).astype(np.float64)  # (S,)
        return correlation(predicted, np.asarray(true, dtype=np.float64), min_points=2)

    # -- saving ------------------------------------------------------------------------

    def _config(self) -> dict[str, Any]:
        lay = self._layout
        return {
            "n_members": self.n_members,
            "hidden_sizes": list(self.hidden_sizes),
            "obs_shape": list(lay.obs_shape),
            "obs_dim": lay.obs_dim,
            "image": None if lay.image is None else list(lay.image),
            "act_shape": list(lay.act_shape),
            "act_dim": lay.act_dim,
            "norm_window": self.norm_window,
            "absorbing_flag": self.absorbing_flag,
            "input_norm": self.input_norm,
        }

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to restore the ensemble: plain tensors and Python values.

        Loadable with ``torch.load(path, weights_only=True)``.
        """
        with self._state_lock:
            snap = self._snapshot
            n, pos, w = self._win_n, self._win_pos, self.norm_window
            order = torch.arange(pos - n, pos) % w  # oldest step first
            return {
                "format": _FORMAT,
                "config": self._config(),
                "params": {k: v.detach().cpu().clone() for k, v in snap.net.state_dict().items()},
                "l2": torch.as_tensor(self._l2, dtype=torch.float64),
                "norm_mean": snap.mean.clone(),
                "norm_std": snap.std.clone(),
                "window_obs": None if self._win_obs is None else self._win_obs[order].clone(),
                "window_act": None if self._win_act is None else self._win_act[order].clone(),
                # r̂ of the window by this net: loading need not compute it again.
                "window_raw": None if self._win_obs is None else self._win_raw[:, order].clone(),
                "version": snap.version,
            }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore what :meth:`state_dict` saved, into an ensemble built for the same spaces.

        Raises:
            ValueError: the state was saved by an ensemble of a different shape.
        """
        if state.get("format") != _FORMAT:
            raise ValueError(f"unknown reward-model state format {state.get('format')!r}")
        saved, mine = dict(state["config"]), self._config()
        saved.setdefault("absorbing_flag", False)  # saved before the option existed
        saved.setdefault("input_norm", False)
        if saved != mine:
            diff = {k: (saved.get(k), mine[k]) for k in mine if saved.get(k) != mine[k]}
            raise ValueError(
                "the saved reward model does not fit this ensemble (saved, here): "
                f"{diff}; build the ensemble with the same spaces and sizes"
            )
        net = self._new_net(None)
        params = dict(state["params"])
        if net.input_norm and "act_shift" not in params:
            # Saved before actions were standardized too: they were read as they are.
            params["act_shift"] = torch.zeros(self._layout.act_dim)
            params["act_scale"] = torch.ones(self._layout.act_dim)
        net.load_state_dict(params)  # every parameter and buffer
        # Wait for a running fit, so that its result cannot overwrite what is loaded here.
        with self._fit_lock, self._state_lock:
            self._l2 = np.asarray(state["l2"], dtype=np.float64).copy()
            self._win_obs = self._win_act = None
            self._win_n = self._win_pos = 0
            if state["window_obs"] is not None and len(state["window_obs"]):
                o, a = state["window_obs"], state["window_act"]
                raw = state.get("window_raw")  # absent in states saved before 2026-12-15
                if raw is None or tuple(raw.shape) != (self.n_members, len(o)):
                    raw = self._raw(net, o, a)
                self._append_window(o, a, raw)
            self._snapshot = _Snapshot(
                net, state["norm_mean"].clone(), state["norm_std"].clone(), int(state["version"])
            )


def _unique(*groups: Sequence[Segment]) -> list[Segment]:
    """The distinct segment objects of some lists, in first-seen order."""
    seen: dict[int, Segment] = {}
    for group in groups:
        for s in group:
            seen.setdefault(id(s), s)
    return list(seen.values())
