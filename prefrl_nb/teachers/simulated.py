"""Synthetic teachers: labellers that answer queries from a per-step reward.

A teacher compares two segments by their returns, computed from the segments' true
rewards or from any user function ``reward_fn(obs, action, next_obs, info) -> float``.
The second form is how a behaviour that has no reward function in the environment (hop
backwards, keep the cart on the left) is taught without a person at the screen.

Besides the perfect teacher and the Boltzmann-rational one, the kinds are B-Pref's
simulated teachers (Lee et al. 2021, "B-Pref: Benchmarking Preference-Based
Reinforcement Learning"): stochastic (β), myopic (γ), mistake (ε), skip and equal. One
class, :class:`SimulatedTeacher`, has every knob; the named classes fix the others.
:mod:`prefrl_nb.teachers.spec` builds them by name (``make_teacher("mistake", eps=0.1)``) or
from a spec such as ``"mistake:eps=0.1"``.

A teacher is a labeller like a person: :meth:`SimulatedTeacher.answer_query` writes its
answer through the same database call the labelling panel uses.

>>> import numpy as np
>>> from prefrl_nb.data.segments import Segment
>>> def seg(rewards):
...     k = len(rewards)
...     return Segment(obs=np.zeros((k, 1)), actions=np.zeros((k, 1)),
...                    next_obs=np.zeros((k, 1)), true_rewards=np.asarray(rewards, float))
>>> PerfectTeacher().judge(seg([1.0, 2.0]), seg([0.0, 0.5]))
'left'
>>> MyopicTeacher(gamma=0.5).judge(seg([4.0, 0.0]), seg([0.0, 3.0]))
'right'
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from prefrl_nb.data.segments import Comparison, Label, Query, Segment, check_labeller
from prefrl_nb.envs.info import INFO_ABSORBING

if TYPE_CHECKING:  # only for annotations: judging needs no database
    from prefrl_nb.data.store import PreferenceDB

RewardFn = Callable[[np.ndarray, np.ndarray, np.ndarray, Mapping[str, Any]], float]
"""``reward_fn(obs, action, next_obs, info) -> float``, applied to each step of a segment."""


def _fmt(x: float) -> str:
    return f"{x:g}"


class SimulatedTeacher:
    """A synthetic labeller with all of B-Pref's knobs.

    For each pair (left, right) the teacher decides, in this order (B-Pref's order):

    1. **skip**: if ``|R_left| < skip_threshold`` and ``|R_right| < skip_threshold``
       ("both clips show nothing of interest") → ``"cant_tell"``;
    2. **equal**: if ``|R_left − R_right| < equal_threshold`` → ``"equal"``;
    3. **prefer**: with ``β = inf``, the higher myopic return ``R^γ`` wins (exactly equal
       → ``"equal"``); with finite β, ``P[left] = sigmoid(β (R^γ_left − R^γ_right))`` is
       sampled;
    4. **mistake**: a left/right answer from step 3 is flipped with probability ε.

    Here ``R = Σ_t r_t`` is the plain return and ``R^γ = Σ_t γ^(k−1−t) r_t`` the myopic
    one, which weighs late steps more. As in B-Pref, the skip and equal thresholds look
    at the plain return; γ only shapes the preference.

    Randomness comes from the teacher's own seeded generator; every pair draws the same
    amount, so :meth:`judge_many` on n pairs gives the same answers as n calls of
    :meth:`judge`.

    Args:
        beta: rationality β > 0; ``math.inf`` (default) answers deterministically.
        gamma: myopia γ in (0, 1]; 1 weighs every step the same.
        eps: probability ε in [0, 1] of flipping a left/right answer.
        skip_threshold: answer ``"cant_tell"`` when both |returns| are below it
            (``None``: never).
        equal_threshold: answer ``"equal"`` when the returns differ by less than it
            (``None``: only exactly equal returns of a deterministic teacher).
        reward_fn: per-step reward ``reward_fn(obs, action, next_obs, info) -> float``
            used instead of the segments' true rewards.
        seed: seed of the teacher's random generator.
        name: the part of :attr:`labeller` after ``"teacher:"``; by default built from
            the knobs, e.g. ``"mistake(eps=0.1)"``.
    """

    def __init__(
        self,
        *,
        beta: float = math.inf,
        gamma: float = 1.0,
        eps: float = 0.0,
        skip_threshold: float | None = None,
        equal_threshold: float | None = None,
        reward_fn: RewardFn | None = None,
        seed: int = 0,
        name: str | None = None,
    ) -> None:
        # float() first so that values from the command line ("0.1") work too.
        beta, gamma, eps = float(beta), float(gamma), float(eps)
        skip_threshold = None if skip_threshold is None else float(skip_threshold)
        equal_threshold = None if equal_threshold is None else float(equal_threshold)
        if not beta > 0:  # also rejects NaN
            raise ValueError(
                f"teacher rationality beta must be > 0 (math.inf for a perfect teacher), "
                f"got {beta}"
            )
        if not 0 < gamma <= 1:
            raise ValueError(f"teacher myopia gamma must be in (0, 1] (1: not myopic), got {gamma}")
        if not 0 <= eps <= 1:
            raise ValueError(f"teacher mistake probability eps must be in [0, 1], got {eps}")
        for what, thr in (("skip_threshold", skip_threshold), ("equal_threshold", equal_threshold)):
            if thr is not None and not thr >= 0:
                raise ValueError(
                    f"teacher {what} must be >= 0 (or None to turn it off), got {thr}"
                )
        if reward_fn is not None and not callable(reward_fn):
            raise TypeError(
                "reward_fn must be a function reward_fn(obs, action, next_obs, info) -> float, "
                f"got {type(reward_fn).__name__}"
            )
        self.beta = beta
        self.gamma = gamma
        self.eps = eps
        self.skip_threshold = skip_threshold
        self.equal_threshold = equal_threshold
        self.reward_fn = reward_fn
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.labeller: str = check_labeller(f"teacher:{name or self._default_name()}")
        """Labeller id written with every answer, e.g. ``"teacher:mistake(eps=0.1)"``."""

    def _default_name(self) -> str:
        parts = []
        if math.isfinite(self.beta):
            parts.append(f"boltzmann(beta={_fmt(self.beta)})")
        if self.gamma != 1.0:
            parts.append(f"myopic(gamma={_fmt(self.gamma)})")
        if self.eps > 0:
            parts.append(f"mistake(eps={_fmt(self.eps)})")
        if self.skip_threshold is not None:
            parts.append(f"skip(threshold={_fmt(self.skip_threshold)})")
        if self.equal_threshold is not None:
            parts.append(f"equal(threshold={_fmt(self.equal_threshold)})")
        name = "+".join(parts) or "perfect"
        if self.reward_fn is not None:
            # Two teachers with different reward functions must not share a labeller id.
            fn_name = getattr(self.reward_fn, "__name__", "")
            name += f"[{fn_name if fn_name.isidentifier() else 'reward_fn'}]"
        return name

    def __repr__(self) -> str:
        return f"{type(self).__name__}(labeller={self.labeller!r})"

    # ------------------------------------------------------------------ rewards

    def segment_rewards(self, seg: Segment) -> np.ndarray:
        """The per-step rewards the teacher judges ``seg`` by.

        Returns:
            Rewards, shape ``(k,)``: ``reward_fn`` applied to each step if the teacher
            has one, else the segment's true rewards. Steps held in the absorbing state
            after a failure (``infos["prefrl_absorbing"]``) earn 0 from a ``reward_fn``,
            as they do from the true reward: the episode is over.

        Raises:
            ValueError: if the teacher has no ``reward_fn`` and the segment no true rewards,
                or ``reward_fn`` returns NaN or inf.
        """
        if self.reward_fn is not None:
            fn = self.reward_fn
            r = np.asarray(
                [
                    float(fn(seg.obs[t], seg.actions[t], seg.next_obs[t], seg.info_at(t)))
                    for t in range(len(seg))
                ],
                dtype=np.float64,
            )
            if not np.all(np.isfinite(r)):
                t = int(np.flatnonzero(~np.isfinite(r))[0])
                raise ValueError(
                    f"teacher {self.labeller!r}: reward_fn returned {r[t]} at step {t}; "
                    "it must return a finite number for every step"
                )
            absorbing = seg.infos.get(INFO_ABSORBING)
            if absorbing is not None:
                r = np.where(np.asarray(absorbing) > 0, 0.0, r)
            return r
        if seg.true_rewards is None:
            raise ValueError(
                f"teacher {self.labeller!r} has no reward to judge by: the segment "
                f"(env {seg.env_id or 'unknown'!r}) has no true rewards. Pass "
                "reward_fn=lambda obs, action, next_obs, info: ... to the teacher"
            )
        return np.asarray(seg.true_rewards, dtype=np.float64)

    def _myopic_weights(self, k: int) -> np.ndarray:
        """γ^(k−1−t) for t = 0..k−1, shape ``(k,)``: the last step weighs 1."""
        return self.gamma ** np.arange(k - 1, -1, -1, dtype=np.float64)

    def returns(self, seg: Segment) -> tuple[float, float]:
        """(plain return R, myopic return R^γ) of one segment."""
        r = self.segment_rewards(seg)
        return float(r.sum()), float(r @ self._myopic_weights(len(r)))

    # ----------------------------------------------------------------- judging

    def judge(self, left: Segment, right: Segment) -> Label:
        """Answer one pair: ``"left"``, ``"right"``, ``"equal"`` or ``"cant_tell"``."""
        return self.judge_many([(left, right)])[0]

    def judge_many(self, pairs: Sequence[tuple[Segment, Segment]]) -> list[Label]:
        """Answer many pairs (segments may have different lengths); decisions vectorized.

        Returns:
            One label per pair, in order.
        """
        if not pairs:
            return []
        rets = np.asarray(
            [[*self.returns(left), *self.returns(right)] for left, right in pairs],
            dtype=np.float64,
        )  # (n, 4): R_left, R^γ_left, R_right, R^γ_right
        labels = self.decide(rets[:, 0], rets[:, 2], rets[:, 1], rets[:, 3])
        return [cast(Label, str(x)) for x in labels]

    def judge_rewards(self, rewards_left: np.ndarray, rewards_right: np.ndarray) -> np.ndarray:
        """Answer n pairs of equal-length segments given their per-step rewards.

        Fully vectorized; the cheap path for evaluating a teacher over many pairs.

        Args:
            rewards_left: rewards of the left segments, shape ``(n, k)``.
            rewards_right: rewards of the right segments, shape ``(n, k)``.

        Returns:
            Labels, shape ``(n,)``, dtype ``str``.
        """
        rl = np.asarray(rewards_left, dtype=np.float64)
        rr = np.asarray(rewards_right, dtype=np.float64)
        if rl.ndim != 2 or rl.shape != rr.shape:
            raise ValueError(
                "judge_rewards needs two reward arrays of the same shape (n_pairs, k); "
                f"got {rl.shape} and {rr.shape}"
            )
        w = self._myopic_weights(rl.shape[1])
        return self.decide(rl.sum(axis=1), rr.sum(axis=1), rl @ w, rr @ w)

    def decide(
        self,
        return_left: np.ndarray,
        return_right: np.ndarray,
        myopic_left: np.ndarray | None = None,
        myopic_right: np.ndarray | None = None,
    ) -> np.ndarray:
        """The teacher's answers for n pairs given their returns (see the class docstring).

        Args:
            return_left: plain returns R of the left segments, shape ``(n,)``.
            return_right: plain returns R of the right segments, shape ``(n,)``.
            myopic_left: myopic returns R^γ of the left segments, shape ``(n,)``;
                defaults to ``return_left`` (γ = 1).
            myopic_right: likewise for the right segments.

        Returns:
            Labels, shape ``(n,)``, dtype ``str``.
        """
        r_l = np.asarray(return_left, dtype=np.float64).reshape(-1)
        r_r = np.asarray(return_right, dtype=np.float64).reshape(-1)
        g_l = r_l if myopic_left is None else np.asarray(myopic_left, np.float64).reshape(-1)
        g_r = r_r if myopic_right is None else np.asarray(myopic_right, np.float64).reshape(-1)
        n = len(r_l)
        if not (len(r_r) == len(g_l) == len(g_r) == n):
            raise ValueError(
                f"decide needs returns of equal length; got {len(r_l)}, {len(r_r)}, "
                f"{len(g_l)}, {len(g_r)}"
            )
        # Two uniforms per pair, drawn row by row, whatever the knobs: one call on n pairs
        # then consumes the stream exactly like n calls on one pair each.
        u = self.rng.random((n, 2))
        diff = g_l - g_r
        if math.isinf(self.beta):
            left = diff > 0
            tie = diff == 0
        else:
            # sigmoid(β Δ) written with tanh: no overflow for large |β Δ|.
            p_left = 0.5 * (1.0 + np.tanh(0.5 * self.beta * diff))
            left = u[:, 0] < p_left
            tie = np.zeros(n, dtype=bool)
        left ^= (u[:, 1] < self.eps) & ~tie
        labels = np.where(left, "left", "right").astype("<U9")
        labels[tie] = "equal"
        if self.equal_threshold is not None:
            labels[np.abs(r_l - r_r) < self.equal_threshold] = "equal"
        if self.skip_threshold is not None:
            skip = (np.abs(r_l) < self.skip_threshold) & (np.abs(r_r) < self.skip_threshold)
            labels[skip] = "cant_tell"
        return labels

    # ---------------------------------------------------------------- database

    def answer_query(self, db: PreferenceDB, query: Query) -> Comparison:
        """Load the query's two segments, judge them, and record the answer.

        Uses the same ``db.answer`` call the labelling panel uses for a person.

        Returns:
            The stored comparison.
        """
        left, right = db.get_segments([query.left_id, query.right_id])
        label = self.judge(left, right)
        return db.answer(query.id, label, self.labeller)


class PerfectTeacher(SimulatedTeacher):
    """The higher return wins; exactly equal returns → ``"equal"``."""

    def __init__(
        self, *, reward_fn: RewardFn | None = None, seed: int = 0, name: str | None = None
    ) -> None:
        super().__init__(reward_fn=reward_fn, seed=seed, name=name)


class BoltzmannTeacher(SimulatedTeacher):
    """Boltzmann-rational: ``P[left] = sigmoid(β (R_left − R_right))``, sampled.

    B-Pref calls it the *stochastic* teacher; large β approaches the perfect teacher,
    small β a coin flip.
    """

    def __init__(
        self,
        beta: float,
        *,
        reward_fn: RewardFn | None = None,
        seed: int = 0,
        name: str | None = None,
    ) -> None:
        super().__init__(beta=beta, reward_fn=reward_fn, seed=seed, name=name)


StochasticTeacher = BoltzmannTeacher
"""B-Pref's name for the Boltzmann-rational teacher."""


class MyopicTeacher(SimulatedTeacher):
    """Prefers by the myopic return ``Σ_t γ^(k−1−t) r_t``: late steps weigh more."""

    def __init__(
        self,
        gamma: float,
        *,
        reward_fn: RewardFn | None = None,
        seed: int = 0,
        name: str | None = None,
    ) -> None:
        super().__init__(gamma=gamma, reward_fn=reward_fn, seed=seed, name=name)


class MistakeTeacher(SimulatedTeacher):
    """The perfect answer, flipped with probability ε."""

    def __init__(
        self,
        eps: float,
        *,
        reward_fn: RewardFn | None = None,
        seed: int = 0,
        name: str | None = None,
    ) -> None:
        super().__init__(eps=eps, reward_fn=reward_fn, seed=seed, name=name)


class SkipTeacher(SimulatedTeacher):
    """Perfect, but ``"cant_tell"`` when both |returns| are below ``threshold``."""

    def __init__(
        self,
        threshold: float,
        *,
        reward_fn: RewardFn | None = None,
        seed: int = 0,
        name: str | None = None,
    ) -> None:
        super().__init__(skip_threshold=threshold, reward_fn=reward_fn, seed=seed, name=name)


class EqualTeacher(SimulatedTeacher):
    """Perfect, but ``"equal"`` when the returns differ by less than ``threshold``."""

    def __init__(
        self,
        threshold: float,
        *,
        reward_fn: RewardFn | None = None,
        seed: int = 0,
        name: str | None = None,
    ) -> None:
        super().__init__(equal_threshold=threshold, reward_fn=reward_fn, seed=seed, name=name)
