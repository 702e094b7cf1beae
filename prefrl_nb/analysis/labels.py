"""The labels of a session as a table, their agreement, and copies compared.

What a researcher asks of a session file once the labelling is done:

- **which answers are there?** :func:`label_table` lists every comparison with the true
  returns of its two segments (where the task has a reward) and what the true reward
  would have answered; :func:`table_html` shows such rows in a notebook;
- **how consistent are the labellers?** :func:`doubly_labelled` finds pairs answered by
  two labellers, :func:`agreement` scores two lists of answers (raw agreement and Cohen's
  κ, which discounts the agreement two labellers reach by chance);
- **did the labels survive a copy?** :func:`compare_labels` lists every difference
  between the labels of two databases (an export and its re-import).

What a reward model makes of the labels is in :mod:`~prefrl_nb.analysis.calibration`,
:mod:`~prefrl_nb.analysis.refits` and :mod:`~prefrl_nb.analysis.behaviours`.
"""

from __future__ import annotations

import dataclasses
import html
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from prefrl_nb.data.codec import encode_segment
from prefrl_nb.data.segments import Comparison
from prefrl_nb.data.store import PreferenceDB
from prefrl_nb.teachers.simulated import PerfectTeacher

_MIRROR = {"left": "right", "right": "left", "equal": "equal", "cant_tell": "cant_tell"}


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
