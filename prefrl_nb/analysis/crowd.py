"""The labellers of a shared session at a glance: who answered how much, how fast, and how
well they agree with each other and with the reward model.

:func:`labeller_stats` is a pure function of the answers (and, if given, of the reward
model's predicted segment returns); ``Workbench.labellers()`` calls it on the session's
database with its published model. A pair answered by two labellers (a second opinion,
``Config.overlap``) is the only place their agreement shows; the reward model gives every
answer a yardstick, but it was fitted on these answers too: it is not held out, and a
labeller it fits worse is not proven wrong. With ``Experimental(labeller_reliability=True)``
the model's learned rate of flipped answers per labeller is a third yardstick. A labeller
far behind the rest on one of them is flagged, with the reason (:data:`FLAG_GAP`).

Example:
    >>> from prefrl_nb.data.segments import Comparison
    >>> c = lambda lab, who, t: Comparison(left_id=1, right_id=2, label=lab, labeller=who,
    ...                                    created_at=t)
    >>> rows = labeller_stats([c("left", "human:ana", 0.0), c("right", "human:bo", 1.0)])
    >>> [(r.labeller, r.answers, r.shared, r.agreement) for r in rows]
    [('human:ana', 1, 1, 0.0), ('human:bo', 1, 1, 0.0)]
"""

from __future__ import annotations

import html
import math
import statistics
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from prefrl_nb.data.segments import Comparison

FLAG_GAP = 0.2
"""A labeller is flagged when their agreement is this far below the median of the rest's,
or the rate of flipped answers ε the reward model learned for them
(``Experimental.labeller_reliability``) this far above the median of the rest's (the same
gap: a labeller flipping a share ε of answers agrees with careful ones on about 1 − ε)."""
FLAG_MIN_ANSWERS = 5
"""…and rests on at least this many answers."""
_MIRROR = {"left": "right", "right": "left", "equal": "equal", "cant_tell": "cant_tell"}


@dataclass(frozen=True)
class LabellerStats:
    """One labeller's row of the table."""

    labeller: str
    answers: int
    """Comparisons answered ("can't tell" included)."""
    per_minute: float | None
    """Answers per minute between their first and last answer (None below two answers)."""
    shared: int
    """Their answers on pairs that another labeller answered too."""
    agreement: float | None
    """Share of those on which they gave the other labeller's answer ("can't tell" left
    out); None without any."""
    model_agreement: float | None
    """Share of their left/right answers that the reward model's predicted returns agree
    with; None without a model or without such answers."""
    flagged: bool
    """Agreement (with the others, else with the model) far below the rest's, or a learned
    flip rate far above the rest's (see :data:`FLAG_GAP`); ``why`` says which."""
    flip_rate: float | None = None
    """The rate ε of flipped answers the reward model learned for them
    (``Experimental.labeller_reliability``; None without it): near 0 a careful
    labeller, near ½ one who answers at random, near 1 one who answers the other way."""
    why: tuple[str, ...] = ()
    """Why they are flagged, one reason per yardstick, with their figure and the rest's
    median (e.g. ``"flipped answers (ε) 91 %, the rest 1 %"``); empty when not flagged."""


def labeller_stats(
    comparisons: Sequence[Comparison], predicted: Mapping[int, float] | None = None,
    flip_rates: Mapping[str, float] | None = None,
) -> list[LabellerStats]:
    """The table: one row per labeller, in the order of their first answer.

    Args:
        comparisons: The session's answers.
        predicted: The reward model's predicted return per segment id (None: no model
            column).
        flip_rates: ε per labeller id as the reward model learned it (None: no column).
    """
    by_labeller: dict[str, list[Comparison]] = defaultdict(list)
    by_pair: dict[frozenset[int], list[Comparison]] = defaultdict(list)
    for c in comparisons:
        by_labeller[c.labeller].append(c)
        by_pair[frozenset((c.left_id, c.right_id))].append(c)

    def read_as(c: Comparison, other: Comparison) -> str:
        """``c``'s answer in ``other``'s left/right order."""
        return c.label if c.left_id == other.left_id else _MIRROR[c.label]

    rows = []
    for who, mine in by_labeller.items():
        times = sorted(c.created_at for c in mine)
        span = times[-1] - times[0]
        per_minute = (len(mine) - 1) / (span / 60) if len(mine) > 1 and span > 0 else None
        shared = agree = judged = 0
        for c in mine:
            others = [o for o in by_pair[frozenset((c.left_id, c.right_id))]
                      if o.labeller != who]
            if not others:
                continue
            shared += 1
            for o in others:
                mine_label, theirs = read_as(c, o), o.label
                if "cant_tell" in (mine_label, theirs):
                    continue
                judged += 1
                agree += mine_label == theirs
        model = None
        if predicted is not None:
            decided = [c for c in mine if c.label in ("left", "right")
                       and c.left_id in predicted and c.right_id in predicted]
            hits = sum((predicted[c.left_id] > predicted[c.right_id]) == (c.label == "left")
                       for c in decided)
            model = hits / len(decided) if decided else None
        rows.append(LabellerStats(
            labeller=who, answers=len(mine), per_minute=per_minute, shared=shared,
            agreement=agree / judged if judged else None, model_agreement=model,
            flagged=False, flip_rate=None if flip_rates is None else flip_rates.get(who),
        ))
    return _flag(rows)


def _flag(rows: list[LabellerStats]) -> list[LabellerStats]:
    from dataclasses import replace

    def score(r: LabellerStats) -> float | None:
        return r.agreement if r.agreement is not None else r.model_agreement

    out = []
    for r in rows:
        why = []
        if r.answers >= FLAG_MIN_ANSWERS:
            mine = score(r)
            rest = [s for o in rows if o is not r and (s := score(o)) is not None]
            if mine is not None and rest and mine < statistics.median(rest) - FLAG_GAP:
                yardstick = "the others" if r.agreement is not None else "r̂"
                why.append(f"agreement with {yardstick} {_pct(mine)}, "
                           f"the rest {_pct(statistics.median(rest))}")
            flips = [o.flip_rate for o in rows if o is not r and o.flip_rate is not None]
            if (r.flip_rate is not None and flips
                    and r.flip_rate > statistics.median(flips) + FLAG_GAP):
                why.append(f"flipped answers (ε) {_pct(r.flip_rate)}, "
                           f"the rest {_pct(statistics.median(flips))}")
        out.append(replace(r, flagged=bool(why), why=tuple(why)))
    return out


def _pct(x: float | None) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{100 * x:.0f} %"


def stats_html(rows: Sequence[LabellerStats]) -> str:
    """The table as HTML, for a notebook (``IPython.display.HTML``)."""
    flips = any(r.flip_rate is not None for r in rows)
    head = ("<tr><th>labeller</th><th>answers</th><th>per minute</th><th>shared</th>"
            "<th>agreement</th><th>with r̂</th>"
            + ("<th>flipped (ε)</th>" if flips else "") + "<th></th></tr>")
    body = "".join(
        f"<tr><td>{html.escape(r.labeller)}</td><td>{r.answers}</td>"
        f"<td>{'–' if r.per_minute is None else f'{r.per_minute:.1f}'}</td>"
        f"<td>{r.shared}</td><td>{_pct(r.agreement)}</td><td>{_pct(r.model_agreement)}</td>"
        + (f"<td>{_pct(r.flip_rate)}</td>" if flips else "")
        + f"<td>{_why_html(r)}</td></tr>"
        for r in rows
    )
    return f"<table class='prefrl-labellers'>{head}{body}</table>"


def _why_html(r: LabellerStats) -> str:
    if not r.flagged:
        return ""
    return "⚠ far below the rest: " + "; ".join(html.escape(w) for w in r.why)
