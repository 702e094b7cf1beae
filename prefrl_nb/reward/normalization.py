"""r̂'s outputs normalized: each member to zero mean and unit std on recent steps (paper §2.2.1).

The ensemble keeps a window of the most recent encoded steps (:class:`NormalizationWindow`)
and each member's raw reward on them; the mean and std of those rewards normalize that
member, and r̂ is the mean of the normalized members. A :class:`Snapshot` is one published
model: a net with the statistics that normalize it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from prefrl_nb.data.segments import Segment
from prefrl_nb.reward.encoding import InputLayout
from prefrl_nb.reward.nets import EnsembleNet


@dataclass(frozen=True)
class Snapshot:
    """A published model, its weights and normalization together: never modified once
    assigned to ``RewardEnsemble._snapshot``."""

    net: EnsembleNet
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


class NormalizationWindow:
    """The last ``size`` encoded steps seen and each member's raw reward on them under the
    published net (so new steps cost one forward pass of the new steps only).

    A ring buffer; the owner serializes access (``RewardEnsemble`` holds its state lock).
    """

    def __init__(self, n_members: int, size: int) -> None:
        self.size = size
        self.obs: Tensor | None = None
        """Encoded observations, ``(size, ...)``; None until the first steps arrive."""
        self.act: Tensor | None = None
        """Encoded actions, ``(size, A)``."""
        self.raw = torch.zeros(n_members, size)
        """Each member's raw reward on each step, ``(M, size)``."""
        self.n = 0
        """Steps held (at most ``size``)."""
        self.pos = 0
        """Where the next step goes."""

    def clear(self) -> None:
        """Forget every step held."""
        self.n = self.pos = 0

    def append(self, o: Tensor, a: Tensor, raw: Tensor) -> None:
        """Add encoded steps ``o`` ``(N, ...)``, ``a`` ``(N, A)`` and their raw rewards
        ``raw`` ``(M, N)``, dropping the oldest beyond ``size``."""
        w = self.size
        o, a, raw = o[-w:], a[-w:], raw[:, -w:]
        if self.obs is None or self.act is None:
            self.obs = torch.zeros((w, *o.shape[1:]), dtype=o.dtype)
            self.act = torch.zeros((w, *a.shape[1:]), dtype=a.dtype)
        idx = (self.pos + torch.arange(len(o))) % w
        self.obs[idx], self.act[idx], self.raw[:, idx] = o, a, raw
        self.pos = int((self.pos + len(o)) % w)
        self.n = min(w, self.n + len(o))

    def seed(self, segments: Sequence[Segment], layout: InputLayout,
             rng: np.random.Generator) -> None:
        """Fill the window with (a sample of) these segments' steps; their raw rewards are
        0 until :meth:`rescore`."""
        obs = np.concatenate([s.obs for s in segments])
        act = np.concatenate([s.actions for s in segments])
        if len(obs) > self.size:
            pick = np.sort(rng.choice(len(obs), self.size, replace=False))
            obs, act = obs[pick], act[pick]
        o, a, _ = layout.encode(obs, act)
        self.append(o, a, torch.zeros(self.raw.shape[0], len(o)))

    def seed_encoded(self, o: Tensor, a: Tensor, rng: np.random.Generator) -> None:
        """:meth:`seed` from encoded steps ``o`` ``(N, ...)`` and ``a`` ``(N, A)``: the
        same sample of them."""
        if len(o) > self.size:
            pick = torch.from_numpy(np.sort(rng.choice(len(o), self.size, replace=False)))
            o, a = o[pick], a[pick]
        self.append(o, a, torch.zeros(self.raw.shape[0], len(o)))

    def steps(self) -> tuple[Tensor, Tensor]:
        """The steps held, in buffer order: observations ``(n, ...)`` and actions ``(n, A)``."""
        assert self.obs is not None and self.act is not None
        return self.obs[: self.n], self.act[: self.n]

    def rescore(self, raw: Tensor) -> None:
        """Replace the raw rewards of :meth:`steps` by a new net's, ``(M, n)``."""
        self.raw[:, : self.n] = raw

    def stats(self) -> tuple[Tensor, Tensor]:
        """Each member's mean and std of its raw rewards on the window, ``(M, 1)`` each."""
        raw = self.raw[:, : self.n].double()
        mean = raw.mean(1, keepdim=True)
        std = raw.std(1, correction=0, keepdim=True)
        # A member with (nearly) constant output would be blown up by 1/std; leave it unscaled.
        std = torch.where(std > 1e-6, std, torch.ones_like(std))
        return mean.float(), std.float()

    def oldest_first(self) -> tuple[Tensor | None, Tensor | None, Tensor | None]:
        """Copies of the observations, actions and raw rewards held, oldest step first
        (None each before any step arrived)."""
        if self.obs is None or self.act is None:
            return None, None, None
        order = torch.arange(self.pos - self.n, self.pos) % self.size
        # Indexing by a tensor copies already (a second copy of the window's frames, 54 MiB
        # with the paper's Atari net, was in every state saved or sent).
        return self.obs[order], self.act[order], self.raw[:, order]
