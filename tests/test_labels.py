"""The label table, agreement between labellers, and copies of the labels compared."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from prefrl_nb.analysis.labels import (
    LabelRow,
    agreement,
    compare_labels,
    doubly_labelled,
    label_table,
    table_html,
)
from prefrl_nb.data.store import PreferenceDB
from tests.analysis_for_tests import db_with_answers, segment


def test_label_table_gives_true_returns_and_the_true_answer(tmp_path: Path) -> None:
    with db_with_answers(tmp_path / "s.db", [
        ([1, 1, 1, 0, 0], [1, 1, 1, 1, 1], "left", "human:ana"),  # 3 vs 5: truth says right
        ([1, 1, 1, 1, 1], [1, 1, 1, 1, 1], "equal", "human:ben"),
        (None, None, "right", "human:ana"),  # a task without a true reward
    ]) as db:
        rows = label_table(db)
    assert [r.labeller for r in rows] == ["human:ana", "human:ben", "human:ana"]
    assert (rows[0].true_left, rows[0].true_right, rows[0].true_label) == (3.0, 5.0, "right")
    assert rows[0].true_gap == 2.0 and rows[0].label == "left"
    assert rows[0].response_time == 1.5 and rows[1].timestep == 100
    assert rows[1].true_label == "equal" and rows[1].true_gap == 0.0
    assert rows[2].true_left is None and rows[2].true_label is None and rows[2].true_gap is None


def test_label_table_of_chosen_comparisons(tmp_path: Path) -> None:
    with db_with_answers(tmp_path / "s.db", [
        ([1] * 5, [0] * 5, "left", "human:ana"), ([0] * 5, [1] * 5, "right", "human:ben"),
    ]) as db:
        rows = label_table(db, db.comparisons()[1:])
    assert len(rows) == 1 and rows[0].labeller == "human:ben"


def test_table_html_escapes_formats_and_truncates() -> None:
    rows = [LabelRow(id=i, query_id=None, labeller="human:<b>", label="left", left_id=1,
                     right_id=2, timestep=0, response_time=1 / 3, true_left=None,
                     true_right=None, true_label=None) for i in range(3)]
    out = table_html(rows, ["id", "labeller", "response_time", "true_left"], max_rows=2)
    assert out.count("<tr>") == 3  # header and two rows
    assert "human:&lt;b&gt;" in out and "<b>" not in out
    assert "<td>0.333</td>" in out and "<td>–</td>" in out
    assert "1 more" in out
    assert "1 more" not in table_html(rows)
    assert table_html(rows).count("<th>") == 11  # every field by default


def test_agreement_by_hand() -> None:
    # Raw 3 of 4. Chance: P(left) .5 × .25 + P(right) .5 × .75 = .5, so κ = (.75 − .5) / .5.
    a = agreement(["left", "left", "right", "right"], ["left", "right", "right", "right"])
    assert (a.n, a.agree, a.rate) == (4, 3, 0.75)
    assert a.kappa == pytest.approx(0.5)


def test_agreement_edge_cases() -> None:
    assert agreement(["left"] * 3, ["left"] * 3).rate == 1.0
    assert math.isnan(agreement(["left"] * 3, ["left"] * 3).kappa)  # chance is 1
    assert agreement(["left", "right"], ["right", "left"]).kappa == pytest.approx(-1.0)
    empty = agreement([], [])
    assert empty.n == 0 and math.isnan(empty.rate)
    with pytest.raises(ValueError, match="one of each"):
        agreement(["left"], [])


def test_doubly_labelled_mirrors_a_pair_shown_the_other_way_round(tmp_path: Path) -> None:
    with PreferenceDB(tmp_path / "s.db") as db:
        a, b, c = db.add_segments([segment([1] * 5), segment([0] * 5, seed=1),
                                   segment([2] * 5, seed=2)])
        for left, right, label, who in [
            (a, b, "left", "human:ana"),
            (b, a, "right", "human:ben"),  # the same pair, swapped: Ben agrees with Ana
            (a, c, "right", "human:ana"),
            (a, c, "left", "human:ana"),  # Ana twice: not a second labeller
        ]:
            db.answer(db.add_query(left, right, None, 0).id, label, who)
        rows = label_table(db)
    both = doubly_labelled(rows)
    assert len(both) == 1
    first, second = both[0]
    assert (first.labeller, second.labeller) == ("human:ana", "human:ben")
    assert (second.left_id, second.right_id) == (a, b)
    assert second.label == "left" and second.true_label == first.true_label == "left"
    assert (second.true_left, second.true_right) == (5.0, 0.0)
    assert agreement([first.label], [second.label]).rate == 1.0


def test_compare_labels_after_an_export_and_import(tmp_path: Path) -> None:
    answers: list[tuple[list[float] | None, list[float] | None, str, str]] = [
        ([1] * 5, [0] * 5, "left", "human:ana"), ([0] * 5, [0] * 5, "equal", "human:ben"),
        ([0] * 5, [1] * 5, "cant_tell", "teacher:perfect"),
    ]
    with db_with_answers(tmp_path / "a.db", answers) as db, \
            PreferenceDB(tmp_path / "b.db") as copy:
        copy.import_from(db.export(tmp_path / "export"))
        assert compare_labels(db, copy) == []

        # Another answer, another labeller, another segment: each is reported.
        with db_with_answers(tmp_path / "c.db", [
            ([1] * 5, [0] * 5, "right", "human:ana"), ([0] * 5, [0] * 5, "equal", "human:cy"),
            ([0] * 5, [1] * 5, "cant_tell", "teacher:perfect"),
        ]) as other:
            diffs = compare_labels(db, other)
        assert any("#0: label 'left' ≠ 'right'" in d for d in diffs)
        assert any("#1: labeller" in d for d in diffs)
        assert any("created_at" in d for d in diffs)  # answered at other times

        with PreferenceDB(tmp_path / "d.db") as short:
            short.import_from(db.export(tmp_path / "export"))
            short.undo(short.comparisons()[-1].id or -1)
            assert compare_labels(db, short) == ["3 comparisons against 2"]

        with PreferenceDB(tmp_path / "e.db") as moved:
            a, b = moved.add_segments([segment([1] * 5, seed=7), segment([0] * 5, seed=1)])
            orig = db.comparisons()[0]
            moved.add_comparison(
                a, b, orig.label, orig.labeller, response_time=orig.response_time,
                disagreement=orig.disagreement, timestep=orig.timestep,
                created_at=orig.created_at,
            )
            diffs = compare_labels(db, moved)
        assert "comparison #0: the left segments differ" in diffs
        assert "comparison #0: answers a query in one copy only" in diffs
        assert "comparison #0: the right segments differ" not in diffs


def test_every_name_notebooks_import_from_the_analysis_package() -> None:
    """``from prefrl_nb.analysis import ...`` (the notebooks' path) gives every public name of
    the four modules."""
    import importlib

    import prefrl_nb.analysis as analysis

    for module in ("labels", "calibration", "refits", "behaviours"):
        found = importlib.import_module(f"prefrl_nb.analysis.{module}")
        names = [n for n, v in vars(found).items() if not n.startswith("_")
                 and getattr(v, "__module__", None) == found.__name__]
        assert names, module
        for name in names:
            assert getattr(analysis, name) is getattr(found, name), name
    for name in ("play_segments", "return_correlation", "fit_offline", "rank_behaviours",
                 "predicted_returns", "cross_validate", "label_table", "reliability"):
        assert name in dir(analysis)
