"""The reward nets: M ensemble members as one network with batched weights.

Each member scores one step, r̂_m(o, a). Linear layers hold weights of shape ``(M, in, out)``
(``torch.baddbmm``) and conv layers are grouped convolutions, so one forward pass covers
(members, pairs, steps). Vector observations go through an MLP with leaky ReLUs; uint8 images
through a small CNN first (:data:`CNNS`: the paper's Atari net, or a cheaper one on frames
halved in size). Shapes: M members, N steps.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from prefrl_nb.reward.encoding import InputLayout, standardization

LEAKY_SLOPE = 0.01
"""Negative slope of the leaky ReLUs (the paper's α = 0.01)."""
CONV_LAYERS = ((7, 3), (5, 2), (3, 1), (3, 1))
"""(kernel, stride) of the paper's Atari predictor's trunk, 16 filters each."""
CONV_FILTERS = 16
"""Filters of each layer of the paper's trunk."""


@dataclass(frozen=True)
class Cnn:
    """An image trunk: conv layers with leaky ReLUs on frames shrunk by ``pool`` first."""

    layers: tuple[tuple[int, int], ...]
    """(kernel, stride) of each conv layer."""
    filters: int
    """Filters of each layer."""
    pool: int
    """Frames are averaged over ``pool``×``pool`` pixels before the net reads them (at
    encoding, :class:`~prefrl_nb.reward.encoding.InputLayout`); 1: as they are."""


CNNS: dict[str, Cnn] = {
    "paper": Cnn(CONV_LAYERS, CONV_FILTERS, 1),
    # 42×42 frames, 8 filters: a fifth of the paper's net's CPU a fit, and less accuracy:
    # 0.74 against 0.83 on fresh Pong pairs at 200 labels (bench/bench_pixel_fit.py,
    # docs/method.md).
    "small": Cnn(((5, 2), (3, 2), (3, 1)), 8, 2),
}
"""The image trunks by name (``RewardEnsemble(cnn=...)``, ``Config.reward_cnn``)."""


def check_net_options(
    layout: InputLayout, *, n_members: int, hidden_sizes: Sequence[int], dropout: float,
    absorbing_flag: bool, input_norm: bool,
) -> None:
    """Raise ValueError for options an :class:`EnsembleNet` of ``layout`` cannot take."""
    if n_members < 1:
        raise ValueError(f"n_members must be at least 1, got {n_members}")
    if not 0.0 <= dropout < 1.0:
        raise ValueError(f"dropout must be in [0, 1), got {dropout}")
    if any(int(h) < 1 for h in hidden_sizes):
        raise ValueError(f"hidden sizes must be positive, got {tuple(hidden_sizes)}")
    if absorbing_flag and (
        layout.image is not None or layout.obs_discrete is not None
        or len(layout.obs_shape) != 1 or layout.obs_dim < 2
    ):
        raise ValueError(
            "absorbing_flag needs vector observations whose last entry is the flag, "
            f"got an observation space {layout.observation_space}"
        )
    if input_norm and layout.image is not None:
        raise ValueError("input_norm is for vector observations; image observations are "
                         "already scaled to [0, 1]")


def _uniform(gen: torch.Generator | None, shape: tuple[int, ...], fan_in: int) -> nn.Parameter:
    # torch's default init for Linear/Conv2d: U(-1/√fan_in, 1/√fan_in), drawn per member.
    if gen is None:  # every weight is loaded next: nothing to draw
        return nn.Parameter(torch.empty(shape))
    bound = 1.0 / math.sqrt(fan_in)
    return nn.Parameter((torch.rand(shape, generator=gen) * 2 - 1) * bound)


class MemberLinear(nn.Module):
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


class MemberConv(nn.Module):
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

    def on_frames(self, frames: Tensor, *, shared: bool) -> Tensor:
        """:meth:`forward` on uint8 frames, read as floats in [0, 1] (see
        :class:`_ConvOnFrames`)."""
        groups = 1 if shared else self.m
        if torch.is_grad_enabled() and self.weight.requires_grad:
            out: Tensor = _ConvOnFrames.apply(frames, self.weight, self.bias, self.stride,
                                              self.padding, groups)
            return out
        return F.conv2d(_floats(frames), self.weight, self.bias, self.stride, self.padding,
                        groups=groups)


def _conv_out(size: int, kernel: int, stride: int, padding: int) -> int:
    return (size + 2 * padding - kernel) // stride + 1


def _frames_channels_last(obs: Tensor, shared: bool) -> Tensor:
    """uint8 frames as the first conv reads them, channels last: ``(N, C, H, W)`` shared, or
    ``(M, N, C, H, W)`` → ``(N, M·C, H, W)`` (members become conv groups), in one copy.

    Channels last: oneDNN's grouped convolutions on a CPU took ~30 % less time and ~25 %
    less memory at the peak of a fit's backward pass than in NCHW.
    """
    if shared:
        return obs.contiguous(memory_format=torch.channels_last)
    m, n, c, h, w = obs.shape  # memory order (N, H, W, M, C), seen as (N, M·C, H, W)
    return obs.permute(1, 3, 4, 0, 2).contiguous().reshape(n, h, w, m * c).permute(0, 3, 1, 2)


def _floats(frames: Tensor) -> Tensor:
    """uint8 frames as floats in [0, 1], in their memory format, in one new tensor."""
    return frames.to(torch.float32).mul_(1.0 / 255.0)


class _ConvOnFrames(torch.autograd.Function):
    """The first conv layer on uint8 frames, keeping the frames for its backward pass as
    bytes and making their floats again there: the floats are the largest tensor of a
    fit's gradient step (135 MB for a batch of 8 Atari pairs with the paper's net, four
    times their bytes), and autograd would hold them from the forward pass to the end of
    the backward one. The weight and bias gradients are those of ``F.conv2d``: the same
    ``convolution_backward`` on the same floats."""

    @staticmethod
    def forward(
        ctx: torch.autograd.function.FunctionCtx, frames: Tensor, weight: Tensor, bias: Tensor,
        stride: int, padding: int, groups: int,
    ) -> Tensor:
        ctx.save_for_backward(frames, weight)
        ctx.conv = (stride, padding, groups)  # type: ignore[attr-defined]
        return F.conv2d(_floats(frames), weight, bias, stride, padding, groups=groups)

    @staticmethod
    def backward(
        ctx: torch.autograd.function.FunctionCtx, grad: Tensor,
    ) -> tuple[None, Tensor, Tensor, None, None, None]:
        frames, weight = ctx.saved_tensors  # type: ignore[attr-defined]
        stride, padding, groups = ctx.conv  # type: ignore[attr-defined]
        _, grad_weight, grad_bias = torch.ops.aten.convolution_backward(
            grad, _floats(frames), weight, [weight.shape[0]], [stride, stride],
            [padding, padding], [1, 1], False, [0, 0], groups, [False, True, True])
        return None, grad_weight, grad_bias, None, None, None


class EnsembleNet(nn.Module):
    """r̂_m(o, a) for all M members in one forward pass."""

    in_shift: Tensor
    in_scale: Tensor
    act_shift: Tensor
    act_scale: Tensor
    in_set: Tensor

    def __init__(
        self, m: int, layout: InputLayout, hidden_sizes: Sequence[int], dropout: float,
        gen: torch.Generator | None, *, absorbing_flag: bool = False,
        input_norm: bool = False, cnn: str = "paper",
    ) -> None:
        super().__init__()
        self.m, self.dropout = m, dropout
        self.absorbing_flag = absorbing_flag
        self.input_norm = input_norm and layout.image is None
        # One reward per member for the absorbing state (see RewardEnsemble).
        self.absorbing = nn.Parameter(torch.zeros(m, 1)) if absorbing_flag else None
        self.convs = nn.ModuleList()
        if layout.image is not None:
            c, h, w = layout.image  # as encoded: already pooled
            trunk = CNNS[cnn]
            # Unpadded, as in the paper's Atari net, when the frame is large enough for it;
            # small frames (tests, tiny grids) get "same"-style padding instead.
            pad = not self._fits(h, w, trunk.layers)
            for kernel, stride in trunk.layers:
                p = kernel // 2 if pad else 0
                self.convs.append(MemberConv(m, c, trunk.filters, kernel, stride, p, gen))
                h, w = _conv_out(h, kernel, stride, p), _conv_out(w, kernel, stride, p)
                c = trunk.filters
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
            self.fcs.append(MemberLinear(m, n_in, int(size), gen))
            n_in = int(size)
        self.out = MemberLinear(m, n_in, 1, gen)

    @staticmethod
    def _fits(h: int, w: int, layers: Sequence[tuple[int, int]]) -> bool:
        """Whether an h×w frame survives the unpadded conv stack."""
        for kernel, stride in layers:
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
            first: MemberConv = self.convs[0]  # type: ignore[assignment]
            x = self._act(first.on_frames(_frames_channels_last(obs, shared), shared=shared),
                          dropout_gen)
            for conv in self.convs[1:]:
                x = self._act(conv(x, shared=False), dropout_gen)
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
            if on:
                new_shift, new_scale = standardization(x)
                shift.copy_(new_shift)
                scale.copy_(new_scale)
        self.in_set.fill_(True)

    def weight_sq_norms(self) -> Tensor:
        """Σ w² per member over all weights (not biases), shape ``(M,)``."""
        total = torch.zeros(self.m, device=self.out.weight.device)
        for layer in [*self.convs, *self.fcs, self.out]:
            total = total + layer.weight.reshape(self.m, -1).pow(2).sum(1)
        return total


def chunk_steps(image: bool) -> int:
    """The most steps in one forward pass without gradients (see :func:`forward_in_chunks`)."""
    # Bounds the activations' memory: each member's hidden layers hold chunk × width floats.
    # 65,536 vector steps took ~250 MiB at the peak of a fit on 700 labels
    # (bench/bench_session_memory.py); 8,192 ~30 MiB, still one call for an agent's
    # 2,048-step rollout. 64 Atari steps: ~25 MiB of activations with the paper's CNN,
    # where 256 took ~100 MiB, at every query's and every normalization's scoring, and
    # half the CPU (blocks that size are reused, not mapped afresh; bench/
    # bench_pixel_memory.py). The same rewards on the 2-core AMD EPYC from 16 steps a
    # chunk up (a batch of one takes another kernel).
    return 64 if image else 8_192


def forward_in_chunks(
    net: EnsembleNet, obs: Tensor, act: Tensor, device: torch.device, chunk: int,
) -> Tensor:
    """Raw rewards ``(M, N)`` of encoded steps shared by all members, on the CPU, computed
    on ``device`` without gradients in chunks of at most ``chunk`` steps."""
    with torch.no_grad():
        n = obs.shape[0]
        if n <= chunk:
            return net(obs.to(device), act.to(device), shared=True).cpu()
        return torch.cat(
            [
                net(obs[i:i + chunk].to(device), act[i:i + chunk].to(device), shared=True).cpu()
                for i in range(0, n, chunk)
            ],
            dim=1,
        )
