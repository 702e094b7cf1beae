"""The labeller table: counts, rates and agreement worked out by hand, and a labeller who
always answers the other way flagged."""

from __future__ import annotations

import pytest

from prefrl_nb.analysis.crowd import labeller_stats, stats_html
from prefrl_nb.data.segments import Comparison, Label


def answer(left: int, right: int, label: Label, who: str, t: float) -> Comparison:
    return Comparison(left_id=left, right_id=right, label=label, labeller=who, created_at=t)


def test_agreement_counts_mirrored_pairs_and_leaves_out_cant_tell() -> None:
    comps = [
        answer(1, 2, "left", "human:ana", 0.0), answer(1, 2, "left", "human:bo", 60.0),
        answer(3, 4, "right", "human:ana", 30.0), answer(4, 3, "right", "human:bo", 90.0),
        answer(5, 6, "equal", "human:ana", 60.0), answer(5, 6, "cant_tell", "human:bo", 120.0),
        answer(7, 8, "left", "human:ana", 120.0),  # ana alone
    ]
    predicted = {1: 2.0, 2: 1.0, 3: 0.0, 4: 1.0, 7: 0.0, 8: 1.0}
    ana, bo = labeller_stats(comps, predicted)
    # ana: 4 answers over 2 minutes = 1.5 a minute; shared 3, judged 2 (one can't tell),
    # agreed 1 (the mirrored 4-3 "right" is 3-4 "left", ana said "right"): 1/2.
    assert (ana.labeller, ana.answers, ana.per_minute, ana.shared) == ("human:ana", 4, 1.5, 3)
    assert ana.agreement == 0.5 and bo.agreement == 0.5
    # r̂ prefers 1 over 2 and 4 over 3 and 8 over 7: ana right on 1-2 and 3-4, wrong on 7-8.
    assert ana.model_agreement == pytest.approx(2 / 3)
    assert bo.model_agreement == 0.5  # 1-2 left: yes; 4-3 right (3 over 4): no
    assert bo.per_minute == 2.0  # 3 answers in 1 minute: 2 gaps
    assert not ana.flagged and not bo.flagged


def test_a_labeller_who_always_flips_is_flagged() -> None:
    comps = []
    for pair in range(8):
        left, right = 2 * pair, 2 * pair + 1
        for i, who in enumerate(("human:a", "human:b", "human:c")):
            comps.append(answer(left, right, "left", who, pair * 10.0 + i))
        comps.append(answer(left, right, "right", "human:flip", pair * 10.0 + 5))
    rows = {r.labeller: r for r in labeller_stats(comps)}
    assert rows["human:flip"].agreement == 0.0 and rows["human:flip"].flagged
    assert rows["human:a"].agreement == pytest.approx(2 / 3)
    assert not any(rows[w].flagged for w in ("human:a", "human:b", "human:c"))
    assert rows["human:a"].model_agreement is None  # no model given
    assert "far below the rest" in stats_html(list(rows.values()))
