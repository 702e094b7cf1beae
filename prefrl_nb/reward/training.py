"""Fitting the ensemble to preferences: the training loop and what it reports.

:func:`train_members` runs the epochs: each member shuffles its own bootstrap resample,
takes Adam steps on the Bradley–Terry loss plus its own L2 penalty, optionally on SURF's
temporal crops (:func:`crop_masks`), and after every epoch is evaluated on its held-out
pairs, which adapts its λ (:mod:`prefrl_nb.reward.l2`) and may stop the fit early.
:class:`FitReport` is what :meth:`RewardEnsemble.fit
<prefrl_nb.reward.ensemble.RewardEnsemble.fit>` returns. Shapes: M members, B pairs a
batch, k steps a segment.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from prefrl_nb.data.segments import Segment
from prefrl_nb.reward.encoding import Pairs, stack_segments
from prefrl_nb.reward.l2 import L2_MIN, adapt_l2
from prefrl_nb.reward.loss import preference_loss
from prefrl_nb.reward.nets import EnsembleNet
from prefrl_nb.reward.reliability import FLIP_LR, flip_prior, flipped_loss
from prefrl_nb.reward.stats import correlation

ABSORBING_LR_SCALE = 10.0
"""Step size of the absorbing state's reward relative to the net's (see :func:`train_members`)."""


class FitCancelled(Exception):
    """A fit was asked to stop before it finished (``cancelled``); it changed nothing that
    anyone reads: the published model is the one before it."""


def _check(cancelled: Callable[[], bool] | None) -> None:
    if cancelled is not None and cancelled():
        raise FitCancelled("the fit was stopped before it finished")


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
class FitSettings:
    """How the members are fitted: :class:`~prefrl_nb.reward.ensemble.RewardEnsemble`'s
    arguments of these names (documented there), checked and converted here."""

    lr: float
    """Adam's learning rate."""
    batch_size: int
    """Comparisons per gradient step (per member)."""
    noise: float
    """Probability that a labeller answers at random."""
    l2_max: float
    """Upper bound of λ."""
    l2_adaptive: bool
    """Adapt λ after every epoch (else it stays where it is)."""
    temporal_crop: float | None
    """The shortest temporal crop, a fraction of the segment; None: whole segments."""
    val_fraction: float
    """The share of the comparisons each member holds out."""
    evaluate_train: bool = True
    """Evaluate each member on its training pairs after every epoch; False: its training
    loss is the mean of the epoch's batch losses."""

    def __post_init__(self) -> None:
        lr, temporal_crop, val_fraction = self.lr, self.temporal_crop, self.val_fraction
        if not (lr > 0 and math.isfinite(lr)):
            raise ValueError(f"learning rate must be a positive number, got {lr}")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be at least 1, got {self.batch_size}")
        if not 0.0 <= self.noise < 1.0:
            raise ValueError(f"noise must be in [0, 1), got {self.noise}")
        if temporal_crop is not None and (isinstance(temporal_crop, bool)
                                          or not 0.0 < temporal_crop <= 1.0):
            raise ValueError("temporal_crop must be a fraction of the segment in (0, 1] "
                             f"(the shortest crop) or None, got {temporal_crop!r}")
        if isinstance(val_fraction, bool) or not (
                isinstance(val_fraction, int | float) and 0.0 < val_fraction < 1.0):
            raise ValueError("val_fraction must be the share of comparisons each member holds "
                             f"out, in (0, 1) (the paper's 1/e ≈ 0.37), got {val_fraction!r}")
        if not L2_MIN <= self.l2_max < math.inf:
            raise ValueError(
                f"l2_max must be a number >= 1e-6 (λ's lower bound), got {self.l2_max}")
        # Kept as the types the fit uses (an int learning rate, numpy scalars, …).
        for name, kind in (("lr", float), ("batch_size", int), ("noise", float),
                           ("l2_max", float), ("l2_adaptive", bool), ("val_fraction", float),
                           ("evaluate_train", bool)):
            object.__setattr__(self, name, kind(getattr(self, name)))
        if temporal_crop is not None:
            object.__setattr__(self, "temporal_crop", float(temporal_crop))


@dataclass(frozen=True)
class Training:
    """What :func:`train_members` left: λ and the losses after its last epoch."""

    l2: np.ndarray
    """λ per member after the last epoch's adaptation, ``(M,)``."""
    train_loss: np.ndarray
    """Each member's loss on its training pairs, ``(M,)``."""
    val_loss: np.ndarray
    """Each member's loss on its held-out pairs, ``(M,)`` (NaN when nothing is held out)."""
    val_accuracy: np.ndarray
    """Each member's accuracy on its held-out non-tie pairs, ``(M,)`` (NaN: none)."""
    epochs: int
    """Epochs run (fewer than asked when it stopped early)."""
    flip: Tensor | None = None
    """Each member's θ per labeller after the fit, ``(M, L)`` (None: not modelled)."""


def train_members(
    net: EnsembleNet, pairs: Pairs, train: np.ndarray, val: np.ndarray, l2: np.ndarray,
    settings: FitSettings, epochs: int, rng: np.random.Generator, patience: int | None = None,
    *, device: torch.device, chunk: int, cancelled: Callable[[], bool] | None = None,
    flip: Tensor | None = None, epoch_pairs: int | None = None, held_out_pairs: int | None = None,
) -> Training:
    """Train every member of ``net`` in place on its own pairs; adapt λ after every epoch.

    Args:
        net: The members, trained in place.
        pairs: The encoded comparisons.
        train: Each member's bootstrap pairs, shape ``(M, n_train)``.
        val: Each member's held-out pairs, shape ``(M, n_val)``.
        l2: λ per member at the start, shape ``(M,)`` (not modified).
        settings: Learning rate, batch size, noise, the L2 controller, the crops.
        epochs: Passes over each member's bootstrap resample.
        rng: Batch order, and the seeds of the dropout and crop generators.
        patience: Stop once the mean held-out loss has not improved for this many
            epochs (None, or nothing held out: all ``epochs``).
        device: Where the net computes.
        chunk: The most steps in one forward pass when evaluating.
        cancelled: Asked before every gradient step and every evaluated chunk; True
            ends the fit (a session that stops does not wait for a long fit).
        flip: Each member's θ per labeller at the start, ``(M, L)`` (not modified):
            learn each labeller's flip rate with the net
            (:mod:`prefrl_nb.reward.reliability`; ``pairs.labeller`` says whose each
            answer is). None: every answer is taken as given.
        epoch_pairs: Each epoch trains each member on at most this many of its bootstrap
            pairs, a fresh random draw every epoch (None: all of them). A refit's cost then
            stays the same however many labels there are, where a pass over them all grows
            with every label.
        held_out_pairs: The held-out loss (early stopping, λ) is measured on at most this
            many of each member's held-out pairs, one draw for the whole fit (None: all).

    Returns:
        λ and the losses after the last epoch, as a :class:`Training`.

    Raises:
        FloatingPointError: the loss became NaN or inf.
        FitCancelled: ``cancelled()`` said so.
    """
    net.requires_grad_(True)
    dropout_gen = torch.Generator().manual_seed(int(rng.integers(2**62)))
    # Drawn only when cropping, so that fits without it take the same draws as before.
    crop_gen = (None if settings.temporal_crop is None
                else torch.Generator().manual_seed(int(rng.integers(2**62))))
    # The absorbing reward is one number per member; at the net's step size it would
    # take thousands of steps to move by one unit.
    layers = [p for name, p in net.named_parameters() if name != "absorbing"]
    groups: list[dict[str, Any]] = [{"params": layers, "lr": settings.lr}]
    if net.absorbing is not None:
        groups.append({"params": [net.absorbing], "lr": settings.lr * ABSORBING_LR_SCALE})
    theta: Tensor | None = None
    if flip is not None:
        if pairs.labeller is None:
            raise ValueError("learning labellers' flip rates needs each answer's labeller "
                             "(Pairs.labeller)")
        theta = flip.detach().clone().to(device).requires_grad_(True)
        groups.append({"params": [theta], "lr": FLIP_LR})
    optimizer = torch.optim.Adam(groups)
    l2 = l2.copy()
    for name, cap in (("epoch_pairs", epoch_pairs), ("held_out_pairs", held_out_pairs)):
        if cap is not None and cap < 1:
            raise ValueError(f"{name} must be at least 1 or None (all pairs), got {cap}")
    # Drawn only when capped, so that fits without caps take the same draws as before.
    if held_out_pairs is not None and val.shape[1] > held_out_pairs:
        val = val[:, np.sort(rng.choice(val.shape[1], held_out_pairs, replace=False))]
    best, since_best, ran = math.inf, 0, 0
    for epoch in range(epochs):
        ran = epoch + 1
        order = rng.permuted(train, axis=1)  # each member shuffles its own resample
        if epoch_pairs is not None:
            order = order[:, :epoch_pairs]
        l2_t = torch.as_tensor(l2, dtype=torch.float32, device=device)
        batch_losses = []
        for s in range(0, order.shape[1], settings.batch_size):
            _check(cancelled)
            idx = torch.from_numpy(order[:, s:s + settings.batch_size])  # (M, B)
            crop = None if crop_gen is None else crop_masks(
                idx.shape, pairs.segment_length, settings.temporal_crop, crop_gen)
            r_left, r_right = pair_returns(net, pairs, idx, dropout_gen, crop)
            if theta is None:
                data_loss = preference_loss(
                    r_left, r_right, pairs.mu[idx].to(device), noise=settings.noise,
                    reduction="none",
                ).mean(1)  # (M,)
            else:
                assert pairs.labeller is not None
                who = theta.gather(1, pairs.labeller[idx].to(device))  # (M, B)
                data_loss = flipped_loss(r_left - r_right, pairs.mu[idx].to(device), who,
                                         noise=settings.noise).mean(1)
                # The negative log posterior over the member's n pairs, divided by n (the
                # batch's mean stands for the pairs' sum / n).
                data_loss = data_loss + flip_prior(theta) / train.shape[1]
            # Members share no weights, so summing their losses trains each on its own.
            loss = (data_loss + l2_t * net.weight_sq_norms()).sum()
            if not bool(torch.isfinite(loss.detach())):
                raise FloatingPointError(
                    f"the reward-model loss became {loss.detach().item()} in epoch "
                    f"{epoch + 1}: lower the learning rate (now {settings.lr}) or check the "
                    "inputs for huge values; the published model was left unchanged"
                )
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            if not settings.evaluate_train:
                batch_losses.append(data_loss.detach().double().cpu() * idx.shape[1])
        flip_now = None if theta is None else theta.detach().cpu()
        if settings.evaluate_train:  # on the pairs the epoch trained on, when capped
            on_train = evaluate(net, pairs, train if epoch_pairs is None else order,
                                settings.noise, chunk, cancelled, flip_now)
        else:  # the epoch's mean batch loss: a pass over the data less (images)
            mean = (torch.stack(batch_losses).sum(0) / order.shape[1]).numpy()
            on_train = (mean, np.full(len(mean), np.nan))
        on_val = evaluate(net, pairs, val, settings.noise, chunk, cancelled, flip_now)
        if val.shape[1] > 0:
            if settings.l2_adaptive:
                l2 = adapt_l2(l2, on_train[0], on_val[0], bounds=(L2_MIN, settings.l2_max))
            if patience is not None:
                loss_now = float(np.nanmean(on_val[0]))
                if loss_now < best * (1 - 1e-4):  # losses are >= 0
                    best, since_best = loss_now, 0
                else:
                    since_best += 1
                    if since_best >= patience:
                        break
    net.requires_grad_(False)
    return Training(l2, on_train[0], on_val[0], on_val[1], ran,
                    None if theta is None else theta.detach().cpu())


def crop_masks(
    shape: tuple[int, ...], k: int, temporal_crop: float | None, gen: torch.Generator,
) -> Tensor:
    """SURF's temporal crops: which steps of each pair's left and right segment a member
    sees, ``(M, 2B, k)`` for ``shape`` (M, B): one random length per member and pair (at
    least ``temporal_crop`` of ``k``), a random start for each segment."""
    m, b = shape
    assert temporal_crop is not None
    shortest = min(k, max(1, math.ceil(temporal_crop * k)))
    length = torch.randint(shortest, k + 1, (m, b), generator=gen).repeat(1, 2)  # (M, 2B)
    start = (torch.rand((m, 2 * b), generator=gen) * (k - length + 1)).long()
    t = torch.arange(k)
    return (t >= start[..., None]) & (t < (start + length)[..., None])


def pair_returns(
    net: EnsembleNet, pairs: Pairs, idx: Tensor, dropout_gen: torch.Generator | None,
    crop: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Each member's predicted returns of its own pairs ``idx`` ``(M, B)``: two ``(M, B)``.
    With ``crop`` ``(M, 2B, k)``, only the steps it marks count (left segments first)."""
    m, b = idx.shape
    k = pairs.segment_length
    dev = net.out.weight.device
    obs, act = pairs.sides(idx)  # (M, 2B, k, ...), (M, 2B, k, A)
    obs, act = obs.to(dev), act.to(dev)
    raw = net(obs.flatten(1, 2), act.flatten(1, 2), shared=False, dropout_gen=dropout_gen)
    raw = raw.reshape(m, 2 * b, k)
    if crop is not None:
        raw = raw * crop.to(dev)
    returns = raw.sum(-1)  # (M, 2B)
    return returns[:, :b], returns[:, b:]


def evaluate(
    net: EnsembleNet, pairs: Pairs, idx: np.ndarray, noise: float, chunk_steps: int,
    cancelled: Callable[[], bool] | None = None, flip: Tensor | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-member mean loss and accuracy on pairs ``idx`` ``(M, n)``: two ``(M,)`` arrays,
    without gradients, ``chunk_steps`` steps at most in one forward pass (``cancelled``:
    as :func:`train_members`', asked before each).

    Accuracy counts the non-tie pairs whose predicted return difference has the sign of
    the answer as given (an exact 0 counts as wrong); NaN where a member has no such
    pair. With ``flip`` (each member's θ per labeller, ``(M, L)``) the loss is that of
    the labellers' flip rates (:func:`~prefrl_nb.reward.reliability.flipped_loss`).
    """
    m, n = idx.shape
    if n == 0:
        return np.full(m, np.nan), np.full(m, np.nan)
    chunk = max(1, chunk_steps // (2 * pairs.segment_length))
    with torch.no_grad():
        parts = []
        for part in np.array_split(idx, range(chunk, n, chunk), axis=1):
            _check(cancelled)
            parts.append(torch.sub(*pair_returns(net, pairs, torch.from_numpy(part), None)).cpu())
        d = torch.cat(parts, dim=1)  # (M, n)
    mu = pairs.mu[torch.from_numpy(idx)]
    if flip is None:
        loss = preference_loss(d, torch.zeros_like(d), mu, noise=noise, reduction="none")
    else:
        assert pairs.labeller is not None
        who = flip.gather(1, pairs.labeller[torch.from_numpy(idx)])
        loss = flipped_loss(d, mu, who, noise=noise)
    correct = ((d > 0) & (mu > 0.5)) | ((d < 0) & (mu < 0.5))
    with np.errstate(invalid="ignore", divide="ignore"):
        acc = correct.sum(1).double().numpy() / (mu != 0.5).sum(1).double().numpy()
    return loss.mean(1).double().numpy(), acc


def fit_report(
    trained: Training, *, n_train: int, n_val: int, correlation: float | None,
    seconds: float, version: int,
) -> FitReport:
    """The :class:`FitReport` of a fit: means over members and per-member values."""
    held_out = n_val > 0
    val_acc = trained.val_accuracy
    return FitReport(
        train_loss=float(trained.train_loss.mean()),
        val_loss=float(trained.val_loss.mean()) if held_out else math.nan,
        val_accuracy=float(val_acc.mean()) if np.all(np.isfinite(val_acc)) else math.nan,
        l2=tuple(float(x) for x in trained.l2),
        epochs=trained.epochs,
        seconds=seconds,
        n_train=n_train,
        n_val=n_val,
        return_correlation=correlation,
        train_losses=tuple(float(x) for x in trained.train_loss),
        val_losses=tuple(float(x) for x in trained.val_loss) if held_out else (),
        val_accuracies=tuple(float(x) for x in val_acc),
        version=version,
    )


def return_correlation(
    predict: Callable[[np.ndarray, np.ndarray], np.ndarray], segments: Sequence[Segment],
) -> float | None:
    """Pearson correlation of the segments' predicted returns (the sum of ``predict`` over
    each segment's steps) with their true returns; None without a true reward, for fewer
    than two segments, or when either is constant."""
    true = [s.true_return for s in segments]
    if len(segments) < 2 or any(t is None for t in true):
        return None
    obs, act = stack_segments(segments)
    predicted = predict(obs, act).sum(-1).astype(np.float64)  # (S,)
    return correlation(predicted, np.asarray(true, dtype=np.float64), min_points=2)


def unique_segments(*groups: Sequence[Segment]) -> list[Segment]:
    """The distinct segment objects of some lists, in first-seen order."""
    seen: dict[int, Segment] = {}
    for group in groups:
        for s in group:
            seen.setdefault(id(s), s)
    return list(seen.values())
