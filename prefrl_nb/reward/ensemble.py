"""The reward model r̂(o, a): an ensemble of predictors fitted to preferences (paper §2.2.3).

:class:`RewardEnsemble` is the one object that holds r̂: it predicts, fits, renormalizes and
saves, with the method's pieces in their own modules: the Bradley–Terry loss with its 10 %
random answers (:mod:`~prefrl_nb.reward.loss`), each member's bootstrap resample and 1/e
hold-out (:mod:`~prefrl_nb.reward.splits`), the L2 controller (:mod:`~prefrl_nb.reward.l2`),
the input encoding (:mod:`~prefrl_nb.reward.encoding`), the members as one batched net
(:mod:`~prefrl_nb.reward.nets`), the training loop (:mod:`~prefrl_nb.reward.training`), r̂ as
the mean of independently normalized members (:mod:`~prefrl_nb.reward.normalization`) and
the saved state (:mod:`~prefrl_nb.reward.serialization`).

Threads: the RL side calls :meth:`RewardEnsemble.predict` while :meth:`RewardEnsemble.fit`
runs in another thread. ``fit`` trains a private copy and publishes the new weights together
with their normalization statistics as one immutable snapshot, by a single reference
assignment; ``predict`` reads that reference once per call, so it always scores with one
consistent model, old or new, never a half-trained or half-normalized one.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor

from prefrl_nb.data.segments import Segment
from prefrl_nb.reward.encoding import EncodedSegments, InputLayout, Pairs, encode_comparisons
from prefrl_nb.reward.loss import preference_probability
from prefrl_nb.reward.nets import (
    CNNS,
    EnsembleNet,
    check_net_options,
    chunk_steps,
    forward_in_chunks,
)
from prefrl_nb.reward.normalization import NormalizationWindow, Snapshot
from prefrl_nb.reward.reliability import LabellerNoise
from prefrl_nb.reward.serialization import check_fits, ensemble_state, model_config, net_params
from prefrl_nb.reward.splits import VAL_FRACTION, member_splits
from prefrl_nb.reward.stats import correlation as correlation_of
from prefrl_nb.reward.training import (
    FitReport,
    FitSettings,
    fit_report,
    return_correlation,
    train_members,
    unique_segments,
)

IMAGE_BATCH_SIZE = 8
"""Comparisons per gradient step on images: a batch of 64 Atari pairs is 9,600 frames for
three members, whose activations held ~1 GiB at the peak of a fit's backward pass; 8 pairs
~0.14 GiB with the small CNN."""
CORRELATION_SEGMENTS = 128
"""The most segments :meth:`RewardEnsemble.fit_encoded` reports its return correlation on."""


def _check_fit_args(epochs: int, patience: int | None) -> None:
    if epochs < 1:
        raise ValueError(f"epochs must be at least 1, got {epochs}")
    if patience is not None and patience < 1:
        raise ValueError(f"patience must be at least 1 epoch or None, got {patience}")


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
        batch_size: Comparisons per gradient step (per member); None: 64 for vectors,
            :data:`IMAGE_BATCH_SIZE` for images.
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
        cnn: The image trunk (:data:`~prefrl_nb.reward.nets.CNNS`): ``"paper"``, the
            paper's Atari net on the frames as they are, or ``"small"``, a cheaper one on
            frames averaged over 2×2 pixels. Vector observations ignore it.
        evaluate_train: After every epoch, evaluate each member on its training pairs
            for the L2 controller's training loss; False: take the mean loss of the
            epoch's batches instead (a pass less over the data, with the weights as they
            were during the epoch). None: True for vectors, False for images.
        labeller_reliability: Learn each labeller's rate of flipped answers with r̂
            (:mod:`prefrl_nb.reward.reliability`): :meth:`fit` then needs each answer's
            labeller, and :meth:`labeller_noise` gives the rates.
    """

    def __init__(
        self, observation_space: gym.Space, action_space: gym.Space, *, n_members: int = 3,
        hidden_sizes: Sequence[int] = (64, 64), dropout: float = 0.0, lr: float = 3e-4,
        batch_size: int | None = None, l2_init: float = 1e-4, l2_max: float = 1.0,
        noise: float = 0.1,
        norm_window: int | None = None, seed: int = 0, absorbing_flag: bool = False,
        input_norm: bool = False, device: str | torch.device = "cpu", l2_adaptive: bool = True,
        temporal_crop: float | None = None, val_fraction: float = VAL_FRACTION,
        cnn: str = "paper", evaluate_train: bool | None = None,
        labeller_reliability: bool = False,
    ) -> None:
        if cnn not in CNNS:
            raise ValueError(f"unknown cnn {cnn!r}: use one of {', '.join(map(repr, CNNS))}")
        self._layout = InputLayout(observation_space, action_space, image_pool=CNNS[cnn].pool)
        check_net_options(self._layout, n_members=n_members, hidden_sizes=hidden_sizes,
                          dropout=dropout, absorbing_flag=absorbing_flag, input_norm=input_norm)
        image = self._layout.image is not None
        self.fitting = FitSettings(
            lr=lr, batch_size=batch_size or (IMAGE_BATCH_SIZE if image else 64), noise=noise,
            l2_max=l2_max, l2_adaptive=l2_adaptive, temporal_crop=temporal_crop,
            val_fraction=val_fraction,
            evaluate_train=not image if evaluate_train is None else evaluate_train,
        )
        """How the members are fitted (checked: the arguments of these names)."""
        self.observation_space = observation_space
        self.action_space = action_space
        self.n_members = int(n_members)
        self.hidden_sizes = tuple(int(h) for h in hidden_sizes)
        self.dropout = float(dropout)
        self.seed = int(seed)
        self.device = torch.device(device)
        self.absorbing_flag = bool(absorbing_flag)
        self.input_norm = bool(input_norm)
        self.cnn = cnn
        self.norm_window = int(norm_window or (2_000 if image else 10_000))
        self._chunk_steps = chunk_steps(image)
        self._rng = np.random.default_rng(seed)
        self._l2 = np.full(self.n_members, min(float(l2_init), self.fitting.l2_max))
        self._fit_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._window = NormalizationWindow(self.n_members, self.norm_window)
        self.labeller_reliability = bool(labeller_reliability)
        self._noise = LabellerNoise(self.n_members)
        net = self._new_net(torch.Generator().manual_seed(seed))
        ones = torch.ones(self.n_members, 1)
        self._snapshot = Snapshot(net, torch.zeros(self.n_members, 1), ones, 0)

    # -- the fitting settings, by their constructor names ---------------------------------

    @property
    def lr(self) -> float:
        """Adam's learning rate."""
        return self.fitting.lr

    @property
    def batch_size(self) -> int:
        """Comparisons per gradient step (per member)."""
        return self.fitting.batch_size

    @property
    def noise(self) -> float:
        """Probability that a labeller answers at random."""
        return self.fitting.noise

    @property
    def l2_max(self) -> float:
        """Upper bound of λ."""
        return self.fitting.l2_max

    @property
    def l2_adaptive(self) -> bool:
        """Whether λ adapts after every epoch."""
        return self.fitting.l2_adaptive

    @property
    def temporal_crop(self) -> float | None:
        """The shortest temporal crop, a fraction of the segment; None: whole segments."""
        return self.fitting.temporal_crop

    @property
    def val_fraction(self) -> float:
        """The share of the comparisons each member holds out."""
        return self.fitting.val_fraction

    # -- the published model -----------------------------------------------------------

    def _new_net(self, gen: torch.Generator | None) -> EnsembleNet:
        """A net of this ensemble's shape, its weights drawn with ``gen`` (None: left
        undrawn, for a state about to be loaded)."""
        net = EnsembleNet(
            self.n_members, self._layout, self.hidden_sizes, self.dropout, gen,
            absorbing_flag=self.absorbing_flag, input_norm=self.input_norm, cnn=self.cnn,
        )
        return net.to(self.device).requires_grad_(False)

    @property
    def reads_images(self) -> bool:
        """Whether observations are images (read by the CNN)."""
        return self._layout.image is not None

    def encode(self, obs: Any, act: Any) -> tuple[Tensor, Tensor, tuple[int, ...]]:
        """Steps as the net reads them: encoded observations ``(N, ...)``, actions
        ``(N, A)`` and the batch shape (:meth:`InputLayout.encode
        <prefrl_nb.reward.encoding.InputLayout.encode>`)."""
        return self._layout.encode(obs, act)

    @property
    def version(self) -> int:
        """Counts published models: 0 for the initial random one, +1 per fit or update."""
        return self._snapshot.version

    def labeller_noise(self) -> dict[str, float]:
        """Each labeller's learned rate of flipped answers ε (the mean over members), by
        labeller id; empty without ``labeller_reliability`` or before a fit."""
        with self._state_lock:
            return self._noise.rates()

    @property
    def l2(self) -> tuple[float, ...]:
        """The current L2 coefficient λ of every member."""
        return tuple(float(x) for x in self._l2)

    def _raw(self, net: EnsembleNet, obs: Tensor, act: Tensor) -> Tensor:
        """Raw rewards ``(M, N)`` of encoded steps (on the CPU), in chunks of bounded size."""
        return forward_in_chunks(net, obs, act, self.device, self._chunk_steps)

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

    def _predict(self, snap: Snapshot, obs: np.ndarray, act: np.ndarray) -> np.ndarray:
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
                self._window.clear()
            self._window.append(o, a, self._raw(snap.net, o, a))
            mean, std = self._window.stats()
            self._snapshot = Snapshot(snap.net, mean, std, snap.version + 1)

    # -- fitting -----------------------------------------------------------------------

    def fit(
        self, left: Sequence[Segment], right: Sequence[Segment], mu: np.ndarray | Sequence[float],
        *, epochs: int = 10, rng: np.random.Generator | None = None, warm_start: bool = True,
        patience: int | None = None, cancelled: Callable[[], bool] | None = None,
        labellers: Sequence[str] | None = None,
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
            cancelled: Asked before every gradient step; True ends the fit with
                :class:`~prefrl_nb.reward.training.FitCancelled`, nothing published.
            labellers: Who gave each answer, ``(P,)`` labeller ids; needed with
                ``labeller_reliability`` (ignored without).

        Returns:
            A :class:`FitReport`.

        Raises:
            ValueError: no comparisons, mismatched counts or shapes, μ outside [0, 1] or NaN,
                NaN/inf in the segments, or no ``labellers`` with ``labeller_reliability``.
            FloatingPointError: the loss became NaN or inf; the published model is unchanged.
            FitCancelled: ``cancelled()`` said so; the published model is unchanged.
        """
        start = time.perf_counter()
        _check_fit_args(epochs, patience)
        pairs, keys = encode_comparisons(self._layout, left, right, mu)
        who = self._labellers(len(pairs.mu), labellers)
        segments = unique_segments(left, right)
        return self._fit(
            pairs, keys, start, epochs=epochs, rng=rng, warm_start=warm_start,
            patience=patience, cancelled=cancelled,
            seed_window=lambda r: self._window.seed(segments, self._layout, r),
            correlation=lambda: return_correlation(self.predict, segments), labellers=who)

    def fit_encoded(
        self, pairs: Pairs, keys: np.ndarray, steps: EncodedSegments, *, epochs: int = 10,
        rng: np.random.Generator | None = None, warm_start: bool = True,
        patience: int | None = None, cancelled: Callable[[], bool] | None = None,
        labellers: Sequence[str] | None = None, epoch_pairs: int | None = None,
        held_out_pairs: int | None = None,
    ) -> FitReport:
        """:meth:`fit` on comparisons encoded already (images: a fit process keeps each
        segment's tensors from one fit to the next rather than decoding it again).

        Args:
            pairs: The encoded comparisons, as :func:`~prefrl_nb.reward.encoding.
                encode_comparisons` gives them.
            keys: Their content keys ``(P,)`` (:func:`~prefrl_nb.reward.splits.pair_keys`).
            steps: The distinct segments of the pairs, encoded, for the normalization
                window and the return correlation.
            epochs, rng, warm_start, patience, cancelled, labellers: As :meth:`fit`.
            epoch_pairs, held_out_pairs: At most this many of each member's training
                pairs an epoch (drawn anew each epoch) and held-out pairs a fit (None: all;
                :func:`~prefrl_nb.reward.training.train_members`): a refit whose cost does
                not grow with the labels.
        """
        start = time.perf_counter()
        _check_fit_args(epochs, patience)
        who = self._labellers(len(pairs.mu), labellers)
        obs, act = steps.obs.flatten(0, 1), steps.act.flatten(0, 1)

        def correlation() -> float | None:
            true = steps.true_returns
            if true is None or len(true) < 2:
                return None
            # At most CORRELATION_SEGMENTS of them, evenly spread: the report's figure for
            # a pass over a fraction of the frames.
            pick = np.unique(np.linspace(0, len(true) - 1, CORRELATION_SEGMENTS).astype(int))
            k = steps.obs.shape[1]
            snap = self._snapshot
            o, a = steps.obs[pick].flatten(0, 1), steps.act[pick].flatten(0, 1)
            z = snap.normalized(self._raw(snap.net, o, a)).mean(0).reshape(len(pick), k)
            return correlation_of(z.sum(-1).double().numpy(), true[pick], min_points=2)

        return self._fit(
            pairs, keys, start, epochs=epochs, rng=rng, warm_start=warm_start,
            patience=patience, cancelled=cancelled,
            seed_window=lambda r: self._window.seed_encoded(obs, act, r),
            correlation=correlation, labellers=who, epoch_pairs=epoch_pairs,
            held_out_pairs=held_out_pairs)

    def _labellers(self, n: int, labellers: Sequence[str] | None) -> list[str] | None:
        """The labeller of each of ``n`` answers, checked; None without reliability."""
        if not self.labeller_reliability:
            return None
        if labellers is None or len(labellers) != n:
            got = "none" if labellers is None else f"{len(labellers)}"
            raise ValueError(
                f"labeller_reliability needs the labeller of each of the {n} comparisons, "
                f"got {got}: pass labellers=[...] (PreferenceDB.training_set_with_labellers() "
                "reads them with the comparisons)")
        return [str(x) for x in labellers]

    def _fit(
        self, pairs: Pairs, keys: np.ndarray, start: float, *, epochs: int,
        rng: np.random.Generator | None, warm_start: bool, patience: int | None,
        cancelled: Callable[[], bool] | None, seed_window: Callable[[np.random.Generator], None],
        correlation: Callable[[], float | None], labellers: list[str] | None = None,
        epoch_pairs: int | None = None, held_out_pairs: int | None = None,
    ) -> FitReport:
        rng = self._rng if rng is None else rng
        with self._fit_lock:
            train, val = member_splits(keys, self.n_members, salt=self.seed, rng=rng,
                                       val_fraction=self.fitting.val_fraction)
            if warm_start:
                net = copy.deepcopy(self._snapshot.net)
            else:
                net = self._new_net(torch.Generator().manual_seed(int(rng.integers(2**62))))
            flip = None
            if self.labeller_reliability:
                noise = copy.deepcopy(self._noise)
                if not warm_start:
                    noise.reset()
                assert labellers is not None
                who = noise.indices(labellers)
                pairs = dataclasses.replace(pairs, labeller=torch.from_numpy(who))
                flip = noise.logits
            if net.input_norm and not bool(net.in_set):
                # Every pair's left segment, then every pair's right one.
                sides = torch.cat([pairs.left, pairs.right])
                net.set_input_norm(pairs.obs[sides].reshape(-1, *pairs.obs.shape[2:]),
                                   pairs.act[sides].reshape(-1, pairs.act.shape[-1]))
            trained = train_members(net, pairs, train, val, self._l2, self.fitting, epochs, rng,
                                    patience, device=self.device, chunk=self._chunk_steps,
                                    cancelled=cancelled, flip=flip, epoch_pairs=epoch_pairs,
                                    held_out_pairs=held_out_pairs)
            with self._state_lock:
                self._l2 = trained.l2
                if trained.flip is not None:
                    noise.logits = trained.flip
                    self._noise = noise
                if self._window.n == 0:
                    seed_window(rng)
                self._window.rescore(self._raw(net, *self._window.steps()))
                mean, std = self._window.stats()
                new = Snapshot(net, mean, std, self._snapshot.version + 1)
                self._snapshot = new  # the atomic swap: predict sees old or new, never a mix
            corr = correlation()
        return fit_report(trained, n_train=int(train.shape[1]), n_val=int(val.shape[1]),
                          correlation=corr, seconds=time.perf_counter() - start,
                          version=new.version)

    # -- saving ------------------------------------------------------------------------

    def _config(self) -> dict[str, Any]:
        return model_config(
            self._layout, n_members=self.n_members, hidden_sizes=self.hidden_sizes,
            norm_window=self.norm_window, absorbing_flag=self.absorbing_flag,
            input_norm=self.input_norm, cnn=self.cnn,
        )

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to restore the ensemble: plain tensors and Python values.

        Loadable with ``torch.load(path, weights_only=True)``; the layout is in
        :mod:`~prefrl_nb.reward.serialization`.
        """
        with self._state_lock:
            state = ensemble_state(self._config(), self._snapshot, self._l2, self._window)
            if self.labeller_reliability:
                state["labeller_noise"] = self._noise.state()
            return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore what :meth:`state_dict` saved, into an ensemble built for the same spaces.

        Raises:
            ValueError: the state was saved by an ensemble of a different shape.
        """
        check_fits(state, self._config())
        net = self._new_net(None)
        net.load_state_dict(net_params(state, net.input_norm, self._layout.act_dim))
        # Wait for a running fit, so that its result cannot overwrite what is loaded here.
        with self._fit_lock, self._state_lock:
            self._l2 = np.asarray(state["l2"], dtype=np.float64).copy()
            self._window = NormalizationWindow(self.n_members, self.norm_window)
            if state["window_obs"] is not None and len(state["window_obs"]):
                o, a = state["window_obs"], state["window_act"]
                raw = state.get("window_raw")  # absent in states saved before 2026-12-15
                if raw is None or tuple(raw.shape) != (self.n_members, len(o)):
                    raw = self._raw(net, o, a)
                self._window.append(o, a, raw)
            self._snapshot = Snapshot(
                net, state["norm_mean"].clone(), state["norm_std"].clone(), int(state["version"])
            )
            self._noise = LabellerNoise(self.n_members)
            if self.labeller_reliability and state.get("labeller_noise") is not None:
                self._noise.load(state["labeller_noise"])
