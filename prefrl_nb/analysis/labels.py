"""After the labelling: the labels as a table, agreement, calibration, offline refits.

What a researcher asks of a session file once the labelling is done:

- **which answers are there?** :func:`label_table` lists every comparison with the true
  returns of its two segments (where the task has a reward) and what the true reward
  would have answered;
- **how consistent are the labellers?** :func:`doubly_labelled` finds pairs answered by
  two labellers, :func:`agreement` scores two lists of answers (raw agreement and Cohen's
  κ, which discounts the agreement two labellers reach by chance);
- **does the reward model know how sure to be?** :func:`predicted_preferences` gives the
  ensemble's P̂[left ≻ right] for stored pairs and :func:`reliability` bins it against the
  answers (a reliability diagram and its expected calibration error);
- **would other settings have fitted better?** :func:`cross_validate` refits a reward
  model of any settings offline, with every pair predicted by a model that never saw it;
- **did the labels survive a copy?** :func:`compare_labels` lists every difference
  between the labels of two databases (an export and its re-import);
- **how good is a reward model on behaviour it never saw?** :func:`play_segments` cuts
  fresh segments from any policy's episodes, for :func:`return_correlation` to score;
- **would it lead the agent astray?** :func:`rank_behaviours` scores several behaviours
  (the agent's, a reference's, keeping still, random actions) with r̂ and with the true
  reward, and lists the pairs that r̂ orders the wrong way round.

Every function takes segments as they are stored in the database; the absorbing-state
flag the session's reward model reads (:mod:`prefrl_nb.reward.features`) is added here,
from the ensemble's own ``absorbing_flag``.
"""

from __future__ import annotations

import dataclasses
import html
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from prefrl_nb.config import Config
from prefrl_nb.data.codec import encode_segment
from prefrl_nb.data.segments import Comparison, Segment, Step, label_to_mu
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.envs.info import INFO_ABSORBING, numeric_info
from prefrl_nb.envs.make import make_env
from prefrl_nb.reward.ensemble import RewardEnsemble, stack_segments
from prefrl_nb.reward.features import segment_features
from prefrl_nb.reward.stats import correlation
from prefrl_nb.teachers.simulated import PerfectTeacher, RewardFn

_MIRROR = {"left": "right", "right": "left", "equal": "equal", "cant_tell": "cant_tell"}


# ---------------------------------------------------------------------------------------
# The labels as a table
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LabelRow:
    """One answer, with what the true reward says about its pair."""

    id: int
    """Comparison id in the database."""
    query_id: int | None
    labeller: str
    """``kind:name``, e.g. ``human:ana``."""
    label: str
    """``left``, ``right``, ``equal`` or ``cant_tell``."""
    left_id: int
    right_id: int
    timestep: int
    """Policy timestep the segments came from."""
    response_time: float | None
    true_left: float | None
    """True return of the left segment, or None where the task has no reward."""
    true_right: float | None
    true_label: str | None
    """What a perfect teacher answers from the true returns (None without them)."""

    @property
    def true_gap(self) -> float | None:
        """|true return difference| of the pair, or None."""
        if self.true_left is None or self.true_right is None:
            return None
        return abs(self.true_left - self.true_right)


def label_table(
    db: PreferenceDB, comparisons: Sequence[Comparison] | None = None,
) -> list[LabelRow]:
    """Every comparison of ``db`` (or the given ones) as a :class:`LabelRow`, in id order.

    Args:
        db: The session's database.
        comparisons: Which comparisons; None: all of ``db.comparisons()``.
    """
    comps = db.comparisons() if comparisons is None else list(comparisons)
    ids = sorted({c.left_id for c in comps} | {c.right_id for c in comps})
    returns = {i: s.true_return for i, s in zip(ids, db.get_segments(ids), strict=True)}
    judge = PerfectTeacher()  # deterministic: it draws random numbers but never uses them
    rows = []
    for c in comps:
        assert c.id is not None  # read from the database: stored
        left, right = returns[c.left_id], returns[c.right_id]
        truth = None
        if left is not None and right is not None:
            truth = str(judge.decide(np.array([left]), np.array([right]))[0])
        rows.append(LabelRow(
            id=c.id, query_id=c.query_id, labeller=c.labeller, label=c.label,
            left_id=c.left_id, right_id=c.right_id, timestep=c.timestep,
            response_time=c.response_time, true_left=left, true_right=right, true_label=truth,
        ))
    return rows


def table_html(
    rows: Sequence[Any], columns: Sequence[str] | None = None, *, max_rows: int | None = None,
) -> str:
    """A plain HTML table of dataclass rows (for ``IPython.display.HTML``).

    Args:
        rows: Dataclass instances of one type.
        columns: Field or property names to show; None: every field.
        max_rows: Show at most this many rows (the first ones) and say how many are left.
    """
    if columns is None:
        columns = [f.name for f in dataclasses.fields(rows[0])] if rows else []
    shown = list(rows if max_rows is None else rows[:max_rows])

    def cell(value: Any) -> str:
        if value is None:
            return "–"
        if isinstance(value, float):
            return f"{value:.3g}"
        return html.escape(str(value))

    head = "".join(f"<th>{html.escape(c)}</th>" for c in columns)
    body = "".join(
        "<tr>" + "".join(f"<td>{cell(getattr(r, c))}</td>" for c in columns) + "</tr>"
        for r in shown
    )
    more = "" if len(shown) == len(rows) else (
        f"<caption style='caption-side:bottom'>… and {len(rows) - len(shown)} more</caption>")
    return f"<table>{more}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"


# ---------------------------------------------------------------------------------------
# Agreement
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Agreement:
    """How often two lists of answers about the same pairs agree."""

    n: int
    """Pairs compared."""
    agree: int
    """Pairs with the same answer."""
    rate: float
    """agree / n (NaN when n = 0)."""
    kappa: float
    """Cohen's κ = (rate − chance) / (1 − chance), where chance is the agreement of two
    labellers answering independently with the same answer frequencies: 1 is perfect
    agreement, 0 no better than chance. NaN when chance = 1 (one answer throughout)."""


def agreement(a: Sequence[str], b: Sequence[str]) -> Agreement:
    """Agreement of two labellers' answers, ``a[i]`` and ``b[i]`` about the same pair i.

    Args:
        a: Answers, shape ``(n,)``: ``left``, ``right``, ``equal`` or ``cant_tell``.
        b: Answers about the same pairs, in the same left/right order.
    """
    if len(a) != len(b):
        raise ValueError(f"{len(a)} answers against {len(b)}: give one of each per pair")
    x, y = np.asarray(a, dtype=str), np.asarray(b, dtype=str)
    n = len(x)
    if n == 0:
        return Agreement(0, 0, math.nan, math.nan)
    agree = int(np.sum(x == y))
    rate = agree / n
    labels = np.union1d(x, y)
    chance = float(sum(np.mean(x == lab) * np.mean(y == lab) for lab in labels))
    kappa = math.nan if chance >= 1.0 else (rate - chance) / (1.0 - chance)
    return Agreement(n, agree, rate, kappa)


def doubly_labelled(rows: Sequence[LabelRow]) -> list[tuple[LabelRow, LabelRow]]:
    """Pairs of segments answered by two different labellers.

    A pair shown the other way round counts too: the second answer is mirrored
    (``left`` ↔ ``right``) so that both read in the first answer's order. Where a pair has
    more than two answers, the first answer of each of the first two labellers is used.

    Returns:
        (first answer, second answer) per pair, ordered by the first answer's id; the
        second's ``label``, ``left_id``/``right_id`` and true returns are given in the
        first one's order.
    """
    by_pair: dict[frozenset[int], list[LabelRow]] = {}
    for r in rows:
        by_pair.setdefault(frozenset((r.left_id, r.right_id)), []).append(r)
    out = []
    for answers in by_pair.values():
        first = answers[0]
        second = next((r for r in answers[1:] if r.labeller != first.labeller), None)
        if second is None:
            continue
        if second.left_id != first.left_id:
            second = dataclasses.replace(
                second, label=_MIRROR[second.label], left_id=second.right_id,
                right_id=second.left_id, true_left=second.true_right,
                true_right=second.true_left,
                true_label=None if second.true_label is None else _MIRROR[second.true_label],
            )
        out.append((first, second))
    return sorted(out, key=lambda p: p[0].id)


# ---------------------------------------------------------------------------------------
# Calibration
# ---------------------------------------------------------------------------------------


def _inputs(
    ensemble: RewardEnsemble, segments: Sequence[Segment],
) -> tuple[np.ndarray, np.ndarray]:
    """Stacked (obs, actions) of stored segments as ``ensemble`` reads them: (S, k, ...)."""
    return stack_segments(segment_features(segments, ensemble.absorbing_flag))


def predicted_preferences(
    ensemble: RewardEnsemble, left: Sequence[Segment], right: Sequence[Segment],
) -> np.ndarray:
    """The ensemble's P̂[left ≻ right] per pair: the mean of its members' Bradley–Terry
    probabilities (without the random-answer term).

    Args:
        ensemble: A fitted reward ensemble (e.g. ``wb.reward_model``).
        left: Left segments as stored in the database, P of them, of one length.
        right: Right segments, likewise.

    Returns:
        P̂, shape ``(P,)``, float64.
    """
    lo, la = _inputs(ensemble, left)
    ro, ra = _inputs(ensemble, right)
    return ensemble.preference_probs(lo, la, ro, ra).mean(axis=0)


def answer_probability(p_hat: np.ndarray, noise: float) -> np.ndarray:
    """P[a labeller answers left] = (1 − noise) · P̂ + noise / 2: the model the ensemble is
    fitted with, where a labeller answers at random with probability ``noise``."""
    return (1.0 - noise) * np.asarray(p_hat, dtype=np.float64) + noise / 2.0


def answers_mu(labels: Sequence[str]) -> np.ndarray:
    """μ per answer (1 left, 0 right, 0.5 equal; NaN for can't tell), shape ``(n,)``."""
    return np.array([np.nan if (m := label_to_mu(lab)) is None else m for lab in labels])


@dataclass(frozen=True)
class Reliability:
    """Predicted probabilities against answer frequencies, in equal-width bins."""

    edges: np.ndarray
    """Bin edges, shape ``(B + 1,)``, from 0 to 1."""
    counts: np.ndarray
    """Pairs per bin, shape ``(B,)``."""
    predicted: np.ndarray
    """Mean predicted probability per bin, shape ``(B,)`` (NaN for an empty bin)."""
    observed: np.ndarray
    """Mean μ per bin, shape ``(B,)``: the frequency of ``left`` answers, an ``equal``
    counting one half (NaN for an empty bin)."""
    ece: float
    """Expected calibration error Σ_b (n_b / n) · |predicted_b − observed_b|."""


def reliability(p: np.ndarray, mu: np.ndarray, *, bins: int = 5) -> Reliability:
    """Bin predicted probabilities and compare each bin's mean with its answers' mean.

    Args:
        p: Predicted P[left ≻ right] per pair, shape ``(n,)``, in [0, 1].
        mu: The answers as μ, shape ``(n,)``; NaN entries ("can't tell") are left out.
        bins: Number of equal-width bins on [0, 1].
    """
    p, mu = np.asarray(p, dtype=np.float64), np.asarray(mu, dtype=np.float64)
    if p.shape != mu.shape or p.ndim != 1:
        raise ValueError(f"p and mu must be of one shape (n,), got {p.shape} and {mu.shape}")
    keep = ~np.isnan(mu)
    p, mu = p[keep], mu[keep]
    if len(p) == 0:
        raise ValueError("no answers to compare with: every μ is NaN (can't tell)")
    if np.any((p < 0) | (p > 1)):
        raise ValueError("predicted probabilities must lie in [0, 1]")
    edges = np.linspace(0.0, 1.0, bins + 1)
    # p = 1 falls in the last bin, not in a bin of its own.
    idx = np.minimum(np.searchsorted(edges, p, side="right") - 1, bins - 1)
    counts = np.bincount(idx, minlength=bins)
    with np.errstate(invalid="ignore", divide="ignore"):
        predicted = np.bincount(idx, weights=p, minlength=bins) / counts
        observed = np.bincount(idx, weights=mu, minlength=bins) / counts
    filled = counts > 0
    ece = float(np.sum(counts[filled] * np.abs(predicted[filled] - observed[filled])) / len(p))
    return Reliability(edges, counts, predicted, observed, ece)


# ---------------------------------------------------------------------------------------
# Offline refits
# ---------------------------------------------------------------------------------------


def fit_offline(
    ensemble_kwargs: Mapping[str, Any], left: Sequence[Segment], right: Sequence[Segment],
    mu: np.ndarray, *, epochs: int, seed: int = 0,
) -> RewardEnsemble:
    """A fresh ensemble fitted from scratch on stored comparisons.

    Args:
        ensemble_kwargs: Arguments of :class:`RewardEnsemble`, e.g.
            ``{**wb.reward_model_kwargs(), "n_members": 1}``.
        left: Left segments as stored in the database (``db.training_set()[0]``).
        right: Right segments, likewise.
        mu: μ per pair, shape ``(P,)``.
        epochs: Passes over the data.
        seed: Seeds the bootstrap draws and the batch order.
    """
    ensemble = RewardEnsemble(**ensemble_kwargs)
    flag = ensemble.absorbing_flag
    ensemble.fit(segment_features(left, flag), segment_features(right, flag), mu,
                 epochs=epochs, rng=np.random.default_rng(seed), warm_start=False)
    return ensemble


def predicted_returns(ensemble: RewardEnsemble, segments: Sequence[Segment]) -> np.ndarray:
    """Predicted return Σ_t r̂(o_t, a_t) of stored segments (normalized r̂), shape ``(S,)``."""
    obs, act = _inputs(ensemble, segments)
    return ensemble.predict(obs, act).sum(axis=-1).astype(np.float64)


def return_correlation(ensemble: RewardEnsemble, segments: Sequence[Segment]) -> float:
    """Pearson correlation of predicted and true segment returns (NaN if either is
    constant or a segment has no true reward)."""
    true = [s.true_return for s in segments]
    if len(segments) < 2 or any(t is None for t in true):
        return math.nan
    r = correlation(predicted_returns(ensemble, segments), np.asarray(true, dtype=np.float64),
                    min_points=2)
    return math.nan if r is None else r


@dataclass(frozen=True)
class CrossValidation:
    """Out-of-fold predictions of one reward-model setting."""

    p_hat: np.ndarray
    """P̂[left ≻ right] of every pair by the model that did not see it, shape ``(P,)``."""
    p_answer: np.ndarray
    """The same with the random-answer term of the setting's ``noise``, shape ``(P,)``."""
    accuracy: float
    """Share of non-tie answers (μ ≠ ½) whose side P̂ predicts (P̂ = ½ counts as wrong)."""
    log_loss: float
    """Mean cross-entropy of ``p_answer`` against μ (lower is better)."""
    ece: float
    """Expected calibration error of ``p_answer`` (:func:`reliability`, 5 bins)."""
    return_correlation: float
    """Mean over folds of the correlation of predicted and true returns of the held-out
    pairs' segments (NaN without true rewards)."""


def fold_of_pairs(
    left: Sequence[Segment], right: Sequence[Segment], *, folds: int, seed: int = 0,
) -> np.ndarray:
    """Cut pairs into ``folds`` parts at random, keeping answers about one pair together.

    Two comparisons of the same two segments (by content, either way round) are one pair:
    a second opinion must not be tested by a model fitted on the first.

    Args:
        left: Left segments, P of them.
        right: Right segments, likewise.
        folds: Number of parts, at least 2 and at most the number of distinct pairs.
        seed: Seeds the shuffle.

    Returns:
        The part of every comparison, shape ``(P,)``, values in ``[0, folds)``; the parts'
        sizes in distinct pairs differ by at most one.
    """
    keys = [frozenset((encode_segment(a), encode_segment(b)))
            for a, b in zip(left, right, strict=True)]
    groups = list(dict.fromkeys(keys))  # distinct pairs, in first-seen order
    if folds < 2 or len(groups) < folds:
        raise ValueError(
            f"need at least 2 folds and one distinct pair per fold; got {folds} folds and "
            f"{len(groups)} distinct pairs"
        )
    order = np.random.default_rng(seed).permutation(len(groups))
    fold_of_group = {groups[g]: i % folds for i, g in enumerate(order)}
    return np.array([fold_of_group[k] for k in keys], dtype=np.int64)


def cross_validate(
    ensemble_kwargs: Mapping[str, Any], left: Sequence[Segment], right: Sequence[Segment],
    mu: np.ndarray, *, folds: int = 3, epochs: int, seed: int = 0,
) -> CrossValidation:
    """Fit one setting ``folds`` times, each time holding out a share of the pairs.

    The pairs are shuffled once with ``seed`` and cut into ``folds`` parts; every part is
    predicted by a model fitted on the others. Two answers about the same two segments
    (a second opinion) always fall in one part, so that no model is tested on a pair it
    was fitted on.

    Args:
        ensemble_kwargs: Arguments of :class:`RewardEnsemble`.
        left: Left segments as stored in the database, P of them.
        right: Right segments, likewise.
        mu: μ per pair, shape ``(P,)``, in [0, 1] (no "can't tell").
        folds: Parts, at least 2.
        epochs: Passes over the data per fit.
        seed: Seeds the split and every fit.
    """
    mu = np.asarray(mu, dtype=np.float64)
    n = len(mu)
    fold = fold_of_pairs(left, right, folds=folds, seed=seed)
    p_hat = np.full(n, np.nan)
    corrs = []
    noise = 0.0
    for f in range(folds):
        train, test = np.flatnonzero(fold != f).tolist(), np.flatnonzero(fold == f)
        model = fit_offline(
            ensemble_kwargs, [left[i] for i in train], [right[i] for i in train], mu[train],
            epochs=epochs, seed=seed + f,
        )
        test_left, test_right = [left[i] for i in test.tolist()], [right[i] for i in test.tolist()]
        p_hat[test] = predicted_preferences(model, test_left, test_right)
        corrs.append(return_correlation(model, test_left + test_right))
        noise = model.noise
    p_answer = answer_probability(p_hat, noise)
    decided = mu != 0.5
    accuracy = float(np.mean((p_hat[decided] > 0.5) == (mu[decided] > 0.5)))
    q = np.clip(p_answer, 1e-12, 1 - 1e-12)
    log_loss = float(np.mean(-(mu * np.log(q) + (1 - mu) * np.log(1 - q))))
    return CrossValidation(
        p_hat=p_hat, p_answer=p_answer, accuracy=accuracy, log_loss=log_loss,
        ece=reliability(p_answer, mu).ece,
        return_correlation=float(np.nanmean(corrs)) if np.any(np.isfinite(corrs)) else math.nan,
    )


# ---------------------------------------------------------------------------------------
# Copies of the labels
# ---------------------------------------------------------------------------------------

_COMPARED_FIELDS = ("label", "labeller", "created_at", "response_time", "disagreement",
                    "timestep")


def compare_labels(a: PreferenceDB, b: PreferenceDB) -> list[str]:
    """Every difference between the comparisons of two databases; empty when equal.

    Database ids differ between copies, so comparisons are matched in id order and
    compared by their answer, labeller, times, disagreement and timestep, and by the
    content of their two segments (every stored array, bit for bit). Whether a comparison
    answered a query is compared, not the query's id.

    Returns:
        One line per difference (at most 20, then a count).
    """
    ca, cb = a.comparisons(), b.comparisons()
    diffs = []
    if len(ca) != len(cb):
        diffs.append(f"{len(ca)} comparisons against {len(cb)}")
    for i, (x, y) in enumerate(zip(ca, cb, strict=False)):
        for name in _COMPARED_FIELDS:
            if getattr(x, name) != getattr(y, name):
                diffs.append(f"comparison #{i}: {name} {getattr(x, name)!r} ≠ "
                             f"{getattr(y, name)!r}")
        if (x.query_id is None) != (y.query_id is None):
            diffs.append(f"comparison #{i}: answers a query in one copy only")
        segs_x = a.get_segments([x.left_id, x.right_id])
        segs_y = b.get_segments([y.left_id, y.right_id])
        for side, sx, sy in zip(("left", "right"), segs_x, segs_y, strict=True):
            if encode_segment(sx) != encode_segment(sy) or (
                (sx.env_id, sx.timestep, sx.episode, sx.start)
                != (sy.env_id, sy.timestep, sy.episode, sy.start)
            ):
                diffs.append(f"comparison #{i}: the {side} segments differ")
    if len(diffs) > 20:
        diffs = [*diffs[:20], f"… and {len(diffs) - 20} more differences"]
    return diffs


# ---------------------------------------------------------------------------------------
# Fresh segments
# ---------------------------------------------------------------------------------------


def play_segments(
    config: Config, policy: Callable[[np.ndarray], Any] | None, *, episodes: int,
    segment_length: int, seed: int = 0, max_steps: int | None = None,
    reward_fn: RewardFn | None = None,
) -> list[Segment]:
    """Segments cut end to end from ``episodes`` fresh episodes of ``policy`` on the task.

    Each episode (at most ``max_steps`` steps) is cut into whole segments of
    ``segment_length`` steps; a remainder shorter than that is dropped. With
    ``config.termination == "absorb"`` an episode that ends by failing is followed, as in a
    session, by frozen steps of its final state (``config.absorb_steps``, by default one
    segment length; true reward 0, flagged absorbing), so that segments show failures and
    what follows them. The true rewards are the env's own, or ``reward_fn``'s.

    Args:
        config: The task (``env_id``, ``env_kwargs`` or ``env_factory``, ``termination``).
        policy: ``policy(obs) -> action``, e.g. ``lambda o: model.predict(o)[0]`` for an
            SB3 model; ``None`` samples uniform random actions (seeded).
        episodes: Episodes to play, reset with seeds ``seed``, ``seed + 1``, ….
        segment_length: Steps per segment.
        seed: Seeds the resets and the random actions.
        max_steps: Stop an episode after this many steps (default: the env's own limit).
        reward_fn: Score each step with ``reward_fn(obs, action, next_obs, info)`` instead
            of the env's reward, as ``PerfectTeacher(reward_fn=...)`` judges it (frozen
            steps after a failure score 0): the segments' true returns are then the
            teacher's, and :func:`return_correlation` says how well a reward model learned
            a taste that no env reward states.

    Raises:
        ValueError: ``episodes`` or ``segment_length`` below 1, or ``reward_fn`` not callable.
    """
    if episodes < 1 or segment_length < 1:
        raise ValueError(
            f"play_segments needs episodes >= 1 and segment_length >= 1; got {episodes} "
            f"and {segment_length}"
        )
    if reward_fn is not None and not callable(reward_fn):
        raise ValueError(
            "reward_fn must be a function reward_fn(obs, action, next_obs, info) -> float, "
            f"got {type(reward_fn).__name__}"
        )
    hold = 0
    if config.termination == "absorb":
        hold = segment_length if config.absorb_steps is None else config.absorb_steps
    env = make_env(config)
    env.action_space.seed(seed)
    out: list[Segment] = []
    try:
        for episode in range(episodes):
            obs, _ = env.reset(seed=seed + episode)
            steps: list[Step] = []
            done = False
            while not done and (max_steps is None or len(steps) < max_steps):
                action = env.action_space.sample() if policy is None else policy(obs)
                nxt, reward, terminated, truncated, info = env.step(action)
                live = numeric_info(info) | ({INFO_ABSORBING: 0.0} if hold else {})
                if reward_fn is not None:
                    reward = reward_fn(np.asarray(obs), np.asarray(action), np.asarray(nxt), live)
                steps.append(Step(obs=np.asarray(obs), action=np.asarray(action),
                                  next_obs=np.asarray(nxt), true_reward=float(reward),
                                  info=live))
                if terminated and hold:
                    last = steps[-1]
                    steps += [Step(obs=last.next_obs, action=np.zeros_like(last.action),
                                   next_obs=last.next_obs, true_reward=0.0,
                                   info={**last.info, INFO_ABSORBING: 1.0}, failed=True)] * hold
                obs, done = nxt, terminated or truncated
            out += [Segment.from_steps(steps[start:start + segment_length],
                                       env_id=config.env_id, episode=episode, start=start)
                    for start in range(0, len(steps) - segment_length + 1, segment_length)]
    finally:
        env.close()
    return out


# ---------------------------------------------------------------------------------------
# Behaviours the agent never showed
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BehaviourScore:
    """How a reward model scores one behaviour (segments of one policy's episodes)."""

    name: str
    segments: int
    true_return: float
    """Mean true return of its segments."""
    predicted_return: float
    """Mean predicted return Σ r̂ of its segments (normalized r̂, as the agent gets it)."""
    correlation: float
    """Pearson correlation of predicted and true returns within this behaviour (NaN if
    either is constant)."""


@dataclass(frozen=True)
class BehaviourRanking:
    """Whether a reward model orders behaviours as the true reward does
    (:func:`rank_behaviours`)."""

    scores: tuple[BehaviourScore, ...]
    pooled_correlation: float
    """Predicted against true return over the segments of every behaviour together."""
    misordered: tuple[tuple[str, str], ...]
    """Pairs ``(a, b)`` where r̂ scores behaviour a above b although b's true return is
    higher: the model would lead an agent from b towards a."""

    def table(self) -> str:
        """The scores as a fixed-width text table, best true return first."""
        rows = sorted(self.scores, key=lambda s: -s.true_return)
        lines = [f"{'behaviour':24s} {'segments':>8s} {'true return':>12s} "
                 f"{'predicted':>10s} {'r within':>9s}"]
        for s in rows:
            lines.append(f"{s.name:24s} {s.segments:8d} {s.true_return:12.2f} "
                         f"{s.predicted_return:10.2f} {s.correlation:9.2f}")
        lines.append(f"pooled correlation {self.pooled_correlation:.2f}; "
                     f"misordered pairs: {len(self.misordered)} of "
                     f"{len(self.scores) * (len(self.scores) - 1) // 2}")
        return "\n".join(lines)


def rank_behaviours(
    ensemble: RewardEnsemble, config: Config,
    policies: Mapping[str, Callable[[np.ndarray], Any] | None], *, episodes: int,
    segment_length: int, seed: int = 0, min_gap: float = 0.0,
) -> BehaviourRanking:
    """Score several behaviours with a reward model and with the true reward.

    A reward model can be right on the behaviour it was labelled on and wrong between
    behaviours: it may score the agent's own habits above a better behaviour the agent
    never showed, and the agent then never goes there to be corrected. Give the agent's
    policy beside others (a trained reference, keeping still, random actions) and this says
    whether r̂ orders them as the truth does.

    Args:
        ensemble: The reward model (e.g. ``wb.reward_model``).
        config: The task (see :func:`play_segments`).
        policies: Name → ``policy(obs) -> action``; ``None`` for uniform random actions.
        episodes: Episodes per policy; each is cut into whole segments.
        segment_length: Steps per segment (e.g. ``wb.segment_length``).
        seed: Seeds the resets (the same for every policy) and the random actions.
        min_gap: A pair counts as misordered only if the true means differ by more than
            this.

    Raises:
        ValueError: fewer than one policy, or a policy's episodes are shorter than one
            segment.
    """
    if not policies:
        raise ValueError("rank_behaviours needs at least one policy")
    scores, preds, trues = [], [], []
    for name, policy in policies.items():
        segs = play_segments(config, policy, episodes=episodes, segment_length=segment_length,
                             seed=seed)
        if not segs:
            raise ValueError(f"policy {name!r} gave no whole segment of {segment_length} steps "
                             f"in {episodes} episodes: use shorter segments or more episodes")
        true = np.asarray([s.true_return for s in segs], dtype=np.float64)
        pred = predicted_returns(ensemble, segs)
        r = correlation(pred, true, min_points=2)
        scores.append(BehaviourScore(name, len(segs), float(true.mean()), float(pred.mean()),
                                     math.nan if r is None else r))
        preds.append(pred)
        trues.append(true)
    pooled = correlation(np.concatenate(preds), np.concatenate(trues), min_points=2)
    misordered = tuple(
        (a.name, b.name) for a in scores for b in scores
        if a.predicted_return > b.predicted_return and b.true_return > a.true_return + min_gap
    )
    return BehaviourRanking(tuple(scores), math.nan if pooled is None else pooled, misordered)
