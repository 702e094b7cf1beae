"""The Bradley–Terry preference model and its loss (paper §2.2.3).

A segment's predicted return is the sum of its steps' rewards, R̂ = Σ_t r̂(o_t, a_t), and two
returns give a preference P̂[σ1 ≻ σ2] = sigmoid(R̂1 − R̂2). The loss is the cross-entropy
against the labeller's μ, with the paper's **10 % chance of a random answer**:
P = 0.9 · P̂ + 0.05, so that the loss stays bounded when reward differences are extreme.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor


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
    log_p, log_q = log_preferences(left_returns - right_returns, noise)
    loss = -(mu * log_p + (1.0 - mu) * log_q)
    return loss.mean() if reduction == "mean" else loss


def log_preferences(d: Tensor, noise: float) -> tuple[Tensor, Tensor]:
    """log P and log(1 − P) of P = (1 − noise) · sigmoid(d) + noise / 2, for return
    differences ``d`` = R̂_left − R̂_right of any shape; finite for any ``d``."""
    if not 0.0 <= noise < 1.0:
        raise ValueError(f"noise must be in [0, 1), got {noise}")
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
    return log_p, log_q


def preference_probability(return_diff: np.ndarray) -> np.ndarray:
    """Bradley–Terry P̂[σ1 ≻ σ2] = sigmoid(R̂1 − R̂2), without the random-answer term.

    Written as (1 + tanh(d/2)) / 2, which equals the sigmoid and never overflows.

    Args:
        return_diff: R̂1 − R̂2, any shape.

    Returns:
        Probabilities of the same shape, float64.
    """
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(return_diff, dtype=np.float64)))
