"""The labeller table: counts, rates and agreement worked out by hand, and a labeller who
always answers the other way flagged, by agreement or by the flip rate the model learned,
with the reason."""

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
    assert not any(rows[w].flagged or rows[w].why for w in ("human:a", "human:b", "human:c"))
    assert rows["human:a"].model_agreement is None  # no model given
    # Each of a, b, c agrees with 2 of the 3 others on every pair: the rest's median 2/3.
    assert rows["human:flip"].why == ("agreement with the others 0 %, the rest 67 %",)
    assert ("⚠ far below the rest: agreement with the others 0 %, the rest 67 %"
            in stats_html(list(rows.values())))


def test_a_learned_flip_rate_far_above_the_rest_flags_too() -> None:
    # No pair answered twice and no model: agreement says nothing; ε alone flags.
    counts = {"human:a": 6, "human:b": 6, "human:c": 6, "human:adv": 5,
              "human:new": 2}  # new: too few answers to be flagged
    comps = [answer(100 * k + 2 * i, 100 * k + 2 * i + 1, "left", who, 10.0 * i)
             for k, (who, n) in enumerate(counts.items()) for i in range(n)]
    flips = {"human:a": 0.01, "human:b": 0.005, "human:c": 0.02, "human:adv": 0.9,
             "human:new": 0.8}
    rows = {r.labeller: r for r in labeller_stats(comps, flip_rates=flips)}
    assert {w for w, r in rows.items() if r.flagged} == {"human:adv"}
    # The rest's median: of 0.005, 0.01, 0.02 and 0.8 (new's, counted though not flagged).
    assert rows["human:adv"].why == ("flipped answers (ε) 90 %, the rest 2 %",)
    assert rows["human:adv"].agreement is None and rows["human:adv"].answers == 5
    page = stats_html(list(rows.values()))
    assert "<td>90 %</td><td>⚠ far below the rest: flipped answers (ε) 90 %, the rest 2 %" in page
    # The gap is FLAG_GAP above the rest's median: 0.2 above 0.015 is not yet flagged.
    near = labeller_stats(comps, flip_rates={**flips, "human:adv": 0.2})
    assert not any(r.flagged for r in near)


def test_a_labeller_far_behind_on_both_yardsticks_gets_both_reasons() -> None:
    comps = []
    for pair in range(6):
        for i, who in enumerate(("human:a", "human:b", "human:c")):
            comps.append(answer(2 * pair, 2 * pair + 1, "left", who, pair * 10.0 + i))
        comps.append(answer(2 * pair, 2 * pair + 1, "right", "human:adv", pair * 10.0 + 5))
    flips = {"human:a": 0.0, "human:b": 0.01, "human:c": 0.02, "human:adv": 0.95}
    rows = {r.labeller: r for r in labeller_stats(comps, flip_rates=flips)}
    assert rows["human:adv"].why == ("agreement with the others 0 %, the rest 67 %",
                                     "flipped answers (ε) 95 %, the rest 1 %")
    assert [w for w, r in rows.items() if r.flagged] == ["human:adv"]
