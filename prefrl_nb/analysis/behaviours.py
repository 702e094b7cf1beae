"""Behaviours the agent never showed: fresh segments of any policy, and whether a reward
model orders behaviours as the true reward does.

- **how good is a reward model on behaviour it never saw?** :func:`play_segments` cuts
  fresh segments from any policy's episodes, for
  :func:`~prefrl_nb.analysis.calibration.return_correlation` to score;
- **would it lead the agent astray?** :func:`rank_behaviours` scores several behaviours
  (the agent's, a reference's, keeping still, random actions) with r̂ and with the true
  reward, and lists the pairs that r̂ orders the wrong way round.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from prefrl_nb.analysis.calibration import predicted_returns
from prefrl_nb.config import Config
from prefrl_nb.data.segments import Segment, Step
from prefrl_nb.envs.info import INFO_ABSORBING, numeric_info
from prefrl_nb.envs.make import make_env
from prefrl_nb.reward.stats import correlation
from prefrl_nb.rl.episodes import play
from prefrl_nb.teachers.simulated import RewardFn

if TYPE_CHECKING:
    from prefrl_nb.reward.ensemble import RewardEnsemble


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

    def cut(episode: int, steps: list[Step]) -> None:
        out.extend(Segment.from_steps(steps[start:start + segment_length], env_id=config.env_id,
                                      episode=episode, start=start)
                   for start in range(0, len(steps) - segment_length + 1, segment_length))

    steps: list[Step] = []
    try:
        for t in play(env, policy, seeds=[seed + e for e in range(episodes)],
                      max_steps=max_steps):
            live = numeric_info(t.info) | ({INFO_ABSORBING: 0.0} if hold else {})
            reward = t.reward if reward_fn is None else reward_fn(t.obs, t.action, t.next_obs,
                                                                 live)
            steps.append(Step(obs=t.obs, action=t.action, next_obs=t.next_obs,
                              true_reward=float(reward), info=live))
            if t.terminated and hold:
                last = steps[-1]
                steps += [Step(obs=last.next_obs, action=np.zeros_like(last.action),
                               next_obs=last.next_obs, true_reward=0.0,
                               info={**last.info, INFO_ABSORBING: 1.0}, failed=True)] * hold
            if t.terminated or t.truncated:
                cut(t.episode, steps)
                steps = []
    finally:
        env.close()
    return out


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
