"""Each labeller's reliability, learned with r̂: a per-labeller rate of flipped answers.

In the spirit of Dawid–Skene and Crowd-PrefRL, labeller l answers as the Bradley–Terry
model says with probability 1 − ε_l and gives the opposite answer with probability ε_l:

    P(answer as given) = (1 − ε_l) · P + ε_l · (1 − P),

P being the model's probability of the given answer (with the paper's random-answer
term, :func:`~prefrl_nb.reward.loss.log_preferences`). ε_l = sigmoid(θ_l) is a parameter
of each ensemble member, fitted with its reward net on its own loss, under a Beta(1, b)
prior towards small rates (−log prior = (b − 1) · softplus(θ) up to a constant, spread
over the member's training pairs). A labeller who answers at random ends near ½ (their
answers then count for nothing); one who always flips ends near 1 (their answers count,
flipped). ε is only identified against the others: without a majority who answer well,
flipping every label and r̂ fits as well, which the prior and the start at a small rate
rule out. Shapes: M members, B pairs, L labellers.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from prefrl_nb.reward.loss import log_preferences

FLIP_START = 0.05
"""ε of a labeller not seen before (their θ starts at logit(FLIP_START))."""
PRIOR_B = 5.0
"""The Beta(1, b) prior of ε: mean 1/6, log density (b − 1) · log(1 − ε)."""
FLIP_LR = 0.1
"""Adam's step size for θ: the reward net's (3e-4) would need thousands of steps to
move a labeller's θ from the start to an adversary's, and a refit takes ~200."""


def flipped_loss(d: Tensor, mu: Tensor, flip_logit: Tensor, *, noise: float) -> Tensor:
    """The loss of each pair under its labeller's flip rate ε = sigmoid(``flip_logit``).

    −[μ log P′ + (1 − μ) log(1 − P′)] with P′ = (1 − ε) · P + ε · (1 − P), computed
    from log P and log(1 − P) with ``logaddexp``, finite for any ``d`` and θ.

    Args:
        d: R̂_left − R̂_right, ``(M, B)``.
        mu: μ per pair, ``(B,)`` or ``(M, B)``.
        flip_logit: θ of each pair's labeller, ``(M, B)``.
        noise: The random-answer probability of :func:`~prefrl_nb.reward.loss.
            log_preferences`.

    Returns:
        Per-pair losses, ``(M, B)``.

    >>> d, mu = torch.tensor([[2.0]]), torch.tensor([1.0])  # left better, by 2
    >>> never, always = torch.tensor([[-1e4]]), torch.tensor([[1e4]])
    >>> round(float(flipped_loss(d, mu, never, noise=0.0)), 4)  # −log σ(2)
    0.1269
    >>> round(float(flipped_loss(d, mu, always, noise=0.0)), 4)  # −log σ(−2)
    2.1269
    >>> round(float(flipped_loss(d, mu, torch.zeros(1, 1), noise=0.0)), 4)  # ε = ½: log 2
    0.6931
    """
    log_p, log_q = log_preferences(d, noise)
    log_keep, log_flip = F.logsigmoid(-flip_logit), F.logsigmoid(flip_logit)
    log_p2 = torch.logaddexp(log_keep + log_p, log_flip + log_q)
    log_q2 = torch.logaddexp(log_keep + log_q, log_flip + log_p)
    return -(mu * log_p2 + (1.0 - mu) * log_q2)


def flip_prior(flip_logit: Tensor) -> Tensor:
    """−log of the Beta(1, :data:`PRIOR_B`) prior of every member's labellers, up to a
    constant: ``(M, L)`` → ``(M,)``."""
    return (PRIOR_B - 1.0) * F.softplus(flip_logit).sum(-1)


class LabellerNoise:
    """The labellers an ensemble has seen and each member's θ for each, ``(M, L)``.

    Args:
        n_members: M.
    """

    def __init__(self, n_members: int) -> None:
        self.names: list[str] = []
        self.logits = torch.zeros(n_members, 0)

    def indices(self, labellers: Sequence[str]) -> np.ndarray:
        """Each answer's labeller as an index into :attr:`names` ``(P,)`` int64; a name
        not seen before gets θ = logit(:data:`FLIP_START`) in every member."""
        known = {name: i for i, name in enumerate(self.names)}
        new = [n for n in dict.fromkeys(labellers) if n not in known]
        if new:
            start = math.log(FLIP_START / (1 - FLIP_START))
            self.logits = torch.cat(
                [self.logits, torch.full((self.logits.shape[0], len(new)), start)], dim=1)
            for name in new:
                known[name] = len(self.names)
                self.names.append(name)
        return np.fromiter((known[n] for n in labellers), dtype=np.int64, count=len(labellers))

    def reset(self) -> None:
        """Forget every labeller (a fit from fresh weights)."""
        self.names = []
        self.logits = torch.zeros(self.logits.shape[0], 0)

    def rates(self) -> dict[str, float]:
        """ε per labeller, the mean over members."""
        eps = torch.sigmoid(self.logits.double()).mean(0)
        return {name: float(eps[i]) for i, name in enumerate(self.names)}

    def state(self) -> dict[str, object]:
        return {"names": list(self.names), "logits": self.logits.clone()}

    def load(self, state: dict[str, object]) -> None:
        names, logits = state["names"], state["logits"]
        assert isinstance(names, list) and isinstance(logits, Tensor)
        if logits.shape != (self.logits.shape[0], len(names)):
            raise ValueError(f"saved labeller rates of shape {tuple(logits.shape)} do not fit "
                             f"{self.logits.shape[0]} members and {len(names)} labellers")
        self.names = [str(n) for n in names]
        self.logits = logits.clone().float()
