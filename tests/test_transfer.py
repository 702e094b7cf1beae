"""Export and import: a round trip into a database that has rows (between the two engines,
each way), a broken export that changes nothing, and an export imported twice that keeps
one copy of each label (on both engines)."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from prefrl_nb.data.errors import ExportFormatError
from prefrl_nb.data.store import PreferenceDB
from tests.segments_for_tests import (
    assert_same_segment,
    cid,
    full_segment,
    sparse_segment,
    tiny_segment,
)


def test_export_import_round_trip(
    two_dbs: tuple[Callable[[str], str], Callable[[str], str]], tmp_path: Path,
) -> None:
    src_db, dst_db = two_dbs
    with PreferenceDB(src_db("src.db")) as src:
        src_name = src.name
        ids = src.add_segments([full_segment(seed=1), sparse_segment(), tiny_segment(3.0),
                                tiny_segment(4.0), tiny_segment(5.0, k=3)])
        q = src.add_query(ids[0], ids[1], 0.125, 500)
        src.add_query(ids[2], ids[3], None, 600)  # pending: not exported
        src.answer(q.id, "left", "human:ana", response_time=2.25)
        src.add_comparison(ids[1], ids[2], "cant_tell", "teacher:noisy", disagreement=0.5,
                           timestep=9, created_at=1.5)
        src.add_comparison(ids[2], ids[0], "equal", "teacher:perfect")
        src.add_comparison(ids[4], ids[2], "right", "teacher:perfect")
        src.set_config({"env_id": "Hopper-v5"})
        out = src.export(tmp_path / "export")
        src_comps = src.comparisons()
        src_segs = {i: src.get_segment(i) for i in ids}
        src_query = src.get_query(q.id)

    assert out == tmp_path / "export"
    assert sorted(p.name for p in out.iterdir()) == [
        "comparisons.jsonl", "manifest.json", "segments.npz"]
    lines = (out / "comparisons.jsonl").read_text().splitlines()
    assert len(lines) == 4 and json.loads(lines[0])["label"] == "left"
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["num_segments"] == 4  # the pending query's segment 4 is not used
    assert manifest["config"] == {"env_id": "Hopper-v5"}
    assert manifest["source"] == src_name  # no folder of the exporter's disk
    # Three different layouts (fields, dtypes, shapes): three groups of stacked arrays.
    assert [[m["id"] for m in g["segments"]] for g in manifest["groups"]] == [[1], [2], [3, 5]]
    assert manifest["groups"][0]["infos"] == ["x_velocity", "contact", "flag", "count"]
    with np.load(out / "segments.npz") as npz:  # readable with numpy alone
        assert npz["g0/obs"].dtype == np.float32 and npz["g0/obs"].shape == (4, 3)
        assert npz["g0/info/1"].shape == (4, 2) and "g1/qpos" not in npz
        assert npz["g2/obs"].shape == (2 + 3, 2)

    # Into an existing database that already has rows: every id moves.
    dst_path = dst_db("dst.db")
    with PreferenceDB(dst_path) as dst:
        dst.add_segments([tiny_segment(9.0)] * 5)
        dst.add_comparison(1, 2, "left", "human:bo")
    with PreferenceDB(dst_path) as dst:
        result = dst.import_from(out)
        assert set(result.segment_ids) == {ids[0], ids[1], ids[2], ids[4]}
        assert all(new != old for old, new in result.segment_ids.items())
        imported = dst.comparisons()[1:]
        assert len(imported) == 4
        for old, new in zip(src_comps, imported, strict=True):
            assert result.comparison_ids[cid(old)] == new.id
            assert new.left_id == result.segment_ids[old.left_id]
            assert new.right_id == result.segment_ids[old.right_id]
            assert (new.label, new.labeller, new.created_at, new.response_time,
                    new.disagreement, new.timestep) == (
                        old.label, old.labeller, old.created_at, old.response_time,
                        old.disagreement, old.timestep)
            assert (new.query_id is None) == (old.query_id is None)
            assert_same_segment(dst.get_segment(new.left_id), src_segs[old.left_id])
            assert_same_segment(dst.get_segment(new.right_id), src_segs[old.right_id])
        new_query = dst.get_query(result.query_ids[q.id])
        assert new_query.created_at == src_query.created_at
        assert new_query.disagreement == 0.125 and new_query.timestep == 500
        assert dst.pending_queries() == []  # answered queries come back answered
        assert dst.num_comparisons(trainable_only=True) == 4  # 1 old + 3 imported

    # Into a new file, via the class method; a second export of it is identical in content.
    with PreferenceDB.import_export(out, dst_db("new.db")) as fresh:
        assert [c.label for c in fresh.comparisons()] == ["left", "cant_tell", "equal", "right"]
        again = fresh.export(tmp_path / "export2")
    lines2 = (again / "comparisons.jsonl").read_text().splitlines()
    strip = [{k: v for k, v in json.loads(x).items() if k not in ("id", "left_id", "right_id",
                                                                   "query")} for x in lines]
    strip2 = [{k: v for k, v in json.loads(x).items() if k not in ("id", "left_id", "right_id",
                                                                    "query")} for x in lines2]
    assert strip == strip2


def test_import_of_a_broken_export_changes_nothing(
    new_db: Callable[[str], str], tmp_path: Path,
) -> None:
    with PreferenceDB(new_db("src.db")) as src:
        a, b = src.add_segments([tiny_segment(0.0), tiny_segment(1.0)])
        src.add_comparison(a, b, "left", "human:ana")
        out = src.export(tmp_path / "export")
    lines = (out / "comparisons.jsonl").read_text()
    (out / "comparisons.jsonl").write_text(lines + lines.replace(f'"left_id": {a}',
                                                                 '"left_id": 77'))
    with PreferenceDB(new_db("dst.db")) as dst:
        with pytest.raises(ExportFormatError, match=r"segments \[77\] missing"):
            dst.import_from(out)
        (out / "comparisons.jsonl").write_text(lines.replace('"left"', '"sideways"'))
        with pytest.raises(ExportFormatError, match="unknown answer 'sideways'"):
            dst.import_from(out)
        with pytest.raises(ExportFormatError, match="manifest.json is missing"):
            dst.import_from(tmp_path)
        assert dst.num_segments() == 0 and dst.num_comparisons() == 0


def test_importing_an_export_twice_keeps_one_copy_of_each_label(
    new_db: Callable[[str], str], tmp_path: Path,
) -> None:
    with PreferenceDB(new_db("src.db")) as src:
        a, b, c = src.add_segments([tiny_segment(0.0), tiny_segment(1.0), tiny_segment(2.0)])
        first = src.add_comparison(a, b, "left", "human:ana")
        src.add_comparison(b, c, "equal", "teacher:perfect")
        out = src.export(tmp_path / "export")
        src.add_comparison(a, c, "right", "human:ana")
        later = src.export(tmp_path / "export-later")  # overlaps the first export
    with PreferenceDB(new_db("dst.db")) as dst:
        once = dst.import_from(out)
        assert len(once.comparison_ids) == 2 and once.already_here == {}
        twice = dst.import_from(out)
        assert twice.comparison_ids == {} and twice.segment_ids == {}
        assert twice.already_here == once.comparison_ids
        merged = dst.import_from(later)
        assert len(merged.comparison_ids) == 1 and len(merged.already_here) == 2
        assert merged.already_here[cid(first)] == once.comparison_ids[cid(first)]
        assert dst.num_comparisons() == 3
        assert [x.label for x in dst.comparisons()] == ["left", "equal", "right"]
