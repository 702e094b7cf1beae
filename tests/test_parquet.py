"""Labels as Parquet: a real session's round trip, the arrays pandas reads, picture
segments, an empty database, fields some segments lack, and the errors for files that are
not ours, of a newer version or inconsistent."""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from prefrl_nb.data import labels_format as lf
from prefrl_nb.data.errors import ExportFormatError
from prefrl_nb.data.segments import Segment
from prefrl_nb.data.store import PreferenceDB
from tests.labels_for_tests import cartpole_session
from tests.segments_for_tests import (
    assert_same_segment,
    cid,
    full_segment,
    sparse_segment,
    tiny_segment,
)

IDS = ["comparison_id", "query_id", "left_segment_id", "right_segment_id"]


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return cartpole_session(tmp_path_factory.mktemp("session") / "s.sqlite")


def stacked(x: np.ndarray) -> np.ndarray:
    """One row's array as pandas gives it (an array of arrays, one level per list level)
    stacked into one array; the function docs/labels_format.md shows."""
    return np.stack([stacked(e) for e in x]) if x.dtype == object else x


def test_a_session_goes_out_and_back_unchanged(session: Path, tmp_path: Path) -> None:
    with PreferenceDB(session) as db:
        out = db.export_parquet(tmp_path / "labels" / "a.parquet")
        comps = db.comparisons()
        segs = {i: db.get_segment(i) for c in comps for i in (c.left_id, c.right_id)}
        queries = {c.query_id: db.get_query(c.query_id) for c in comps if c.query_id}
        config = db.get_config()
    assert out == tmp_path / "labels" / "a.parquet" and not list(out.parent.glob("*.partial"))
    first = pq.read_table(out)
    assert first.num_rows == len(comps) == 8  # the pending query is not exported
    meta = first.schema.metadata
    assert meta[b"prefrl_nb.format"] == b"prefrl-nb-labels"
    assert meta[b"prefrl_nb.version"] == b"1" and meta[b"prefrl_nb.source"] == b"s.sqlite"
    assert config is not None and json.loads(meta[b"prefrl_nb.config"]) == config
    assert first.column("label").to_pylist()[-2:] == ["cant_tell", "equal"]
    assert first.column("mu").to_pylist()[-2:] == [None, 0.5]

    with PreferenceDB(tmp_path / "b.sqlite") as b:
        result = b.import_parquet(out)
        imported = b.comparisons()
        assert len(imported) == len(comps) and len(result.segment_ids) == len(segs)
        for old, new in zip(comps, imported, strict=True):
            assert result.comparison_ids[cid(old)] == new.id
            assert (new.left_id, new.right_id) == (
                result.segment_ids[old.left_id], result.segment_ids[old.right_id])
            assert (new.label, new.labeller, new.created_at, new.response_time,
                    new.disagreement, new.timestep) == (
                        old.label, old.labeller, old.created_at, old.response_time,
                        old.disagreement, old.timestep)
            assert_same_segment(b.get_segment(new.left_id), segs[old.left_id])
            assert_same_segment(b.get_segment(new.right_id), segs[old.right_id])
            if old.query_id is None:
                assert new.query_id is None
            else:
                assert new.query_id == result.query_ids[old.query_id]
                assert b.get_query(new.query_id).created_at == queries[old.query_id].created_at
        second = pq.read_table(b.export_parquet(tmp_path / "b.parquet"))
        again = b.import_parquet(out)  # a second time: nothing new
        assert again.comparison_ids == {} and again.segment_ids == {}
        assert set(again.already_here) == {cid(c) for c in comps}
        assert b.num_comparisons() == len(comps)
    # The same table, but for the ids the import gave.
    assert first.drop_columns(IDS).equals(second.drop_columns(IDS))
    assert [result.comparison_ids[i] for i in first.column("comparison_id").to_pylist()] == (
        second.column("comparison_id").to_pylist())
    assert [result.segment_ids[i] for i in first.column("left_segment_id").to_pylist()] == (
        second.column("left_segment_id").to_pylist())
    # Once the ids are a fresh database's, a round trip gives the very same table.
    with PreferenceDB(tmp_path / "c.sqlite") as c:
        c.import_parquet(tmp_path / "b.parquet")
        third = pq.read_table(c.export_parquet(tmp_path / "c.parquet"))
    assert third.equals(second)
    own = {b"prefrl_nb.exported_at", b"prefrl_nb.source"}  # each file's own
    assert {k: v for k, v in third.schema.metadata.items() if k not in own} == {
        k: v for k, v in second.schema.metadata.items() if k not in own}


def test_pandas_reads_each_row_and_its_arrays_in_their_shapes(
    session: Path, tmp_path: Path
) -> None:
    with PreferenceDB(session) as db:
        comps = db.comparisons()
        segs = db.get_segments([c.left_id for c in comps])
        out = db.export_parquet(tmp_path / "a.parquet")
    df = pd.read_parquet(out)
    assert list(df.label) == [c.label for c in comps]
    assert list(df.labeller) == [c.labeller for c in comps]
    assert df.mu.isna().tolist() == [c.label == "cant_tell" for c in comps]
    assert (pd.to_datetime(df.created_at, unit="s").dt.year >= 2024).all()
    for i, seg in enumerate(segs):
        obs = np.stack(df.left_obs[i])  # (k,) arrays of shape (4,): CartPole's vector
        assert obs.shape == seg.obs.shape == (len(seg), 4) and obs.dtype == np.float32
        assert np.array_equal(obs, seg.obs) and np.array_equal(stacked(df.left_obs[i]), obs)
        assert df.left_actions[i].dtype == np.int64 and df.left_actions[i].shape == (len(seg),)
        assert seg.true_rewards is not None
        assert np.array_equal(df.left_true_rewards[i], seg.true_rewards)
        assert np.array_equal(np.stack(df.left_next_obs[i])[-1], seg.next_obs[-1])
        assert df.left_failed[i].dtype == bool


def picture_segment(seed: int, k: int = 4) -> Segment:
    """Atari-like stacked frames: uint8 (k, 84, 84, 4), big enough that the database
    stores them deflated."""
    rng = np.random.default_rng(seed)
    frames = rng.integers(0, 255, size=(k + 4, 84, 84), dtype=np.uint8)
    stacks = np.stack([frames[t : t + 4] for t in range(k + 1)]).transpose(0, 2, 3, 1)
    return Segment(obs=stacks[:-1], actions=rng.integers(0, 6, size=k),
                   next_obs=stacks[1:], true_rewards=rng.normal(size=k), env_id="Pong")


def test_picture_segments_keep_their_frames(tmp_path: Path) -> None:
    with PreferenceDB(tmp_path / "a.sqlite") as db:
        ids = db.add_segments([picture_segment(0), picture_segment(1)])
        db.add_comparison(ids[0], ids[1], "right", "human:ana")
        out = db.export_parquet(tmp_path / "a.parquet")
        segs = db.get_segments(ids)
    kind = pq.read_schema(out).field("left_obs").type
    assert str(kind) == ("list<element: fixed_size_list<element: fixed_size_list<element: "
                         "fixed_size_list<element: uint8>[4]>[84]>[84]>")
    frames = stacked(pd.read_parquet(out).right_obs[0])
    assert frames.dtype == np.uint8 and frames.shape == (4, 84, 84, 4)
    assert np.array_equal(frames, segs[1].obs)
    with PreferenceDB(tmp_path / "b.sqlite") as b:
        result = b.import_parquet(out)
        for old in ids:
            assert_same_segment(b.get_segment(result.segment_ids[old]), segs[old - 1])


def test_fields_some_segments_lack_are_null_and_stay_absent(tmp_path: Path) -> None:
    rewarded = Segment(obs=np.zeros((2, 2)), actions=np.ones((2, 1), np.float32),
                       next_obs=np.full((2, 2), 3.0), true_rewards=np.array([1.0, -2.0]),
                       infos={"x": np.array([0.5, 0.25])}, failed=np.array([False, True]))
    with PreferenceDB(tmp_path / "a.sqlite") as db:
        ids = db.add_segments([rewarded, tiny_segment(2.0)])
        db.add_comparison(ids[0], ids[1], "left", "teacher:perfect", created_at=10.0)
        db.add_comparison(ids[1], ids[0], "right", "teacher:perfect", created_at=11.0)
        out = db.export_parquet(tmp_path / "a.parquet")
    table = pq.read_table(out)
    assert table.column("left_true_rewards").to_pylist() == [[1.0, -2.0], None]
    assert table.column("right_info_x").to_pylist() == [None, [0.5, 0.25]]
    assert "left_qpos" not in table.column_names  # no segment has one
    with PreferenceDB(tmp_path / "b.sqlite") as b:
        result = b.import_parquet(out)
        assert_same_segment(b.get_segment(result.segment_ids[ids[0]]), rewarded)
        assert_same_segment(b.get_segment(result.segment_ids[ids[1]]), tiny_segment(2.0))


def test_every_field_a_segment_holds_comes_back_bit_for_bit(tmp_path: Path) -> None:
    # MuJoCo-like (qpos, qvel, state, infos of four dtypes, -0.0) of two lengths on the
    # left; discrete actions of shape () and a next_obs that is not obs shifted on the right.
    lefts = [full_segment(k=4, seed=1), full_segment(k=6, seed=2)]
    rights = [sparse_segment(), sparse_segment(2)]
    with PreferenceDB(tmp_path / "a.sqlite") as db:
        ids = db.add_segments([*lefts, *rights])
        db.add_comparison(ids[0], ids[2], "left", "human:ana", response_time=1.25)
        db.add_comparison(ids[1], ids[3], "equal", "human:ana", disagreement=0.5)
        out = db.export_parquet(tmp_path / "a.parquet")
    with PreferenceDB(tmp_path / "b.sqlite") as b:
        result = b.import_parquet(out)
        for old, seg in zip(ids, [*lefts, *rights], strict=True):
            assert_same_segment(b.get_segment(result.segment_ids[old]), seg)
    assert pd.read_parquet(out).right_actions[1].shape == (2,)


def test_a_database_without_answers_gives_a_file_without_rows(tmp_path: Path) -> None:
    with PreferenceDB(tmp_path / "a.sqlite") as db:
        ids = db.add_segments([tiny_segment(1.0), tiny_segment(2.0)])
        db.add_query(ids[0], ids[1], disagreement=None, timestep=0)  # never answered
        out = db.export_parquet(tmp_path / "a.parquet")
    table = pq.read_table(out)
    assert table.num_rows == 0
    assert table.column_names == [*lf.COMPARISON_COLUMNS, *(
        f"{side}_{name}" for side in lf.SIDES for name in lf.SEGMENT_COLUMNS)]
    assert json.loads(table.schema.metadata[b"prefrl_nb.config"]) is None
    assert len(pd.read_parquet(out)) == 0
    with PreferenceDB(tmp_path / "b.sqlite") as b:
        result = b.import_parquet(out)
        assert result.comparison_ids == {} and b.num_segments() == 0
        assert pq.read_table(b.export_parquet(tmp_path / "b.parquet")).equals(table)


def test_segments_of_two_shapes_on_one_side_say_why_they_cannot_share_a_file(
    tmp_path: Path,
) -> None:
    with PreferenceDB(tmp_path / "a.sqlite") as db:
        ids = db.add_segments([full_segment(), tiny_segment(), tiny_segment(1.0)])
        db.add_comparison(ids[0], ids[2], "left", "human:ana")
        db.add_comparison(ids[1], ids[2], "left", "human:ana")
        with pytest.raises(ValueError, match=r"'left_obs' holds steps of float32 \(3,\) and "
                                             r"of float64 \(2,\).*a file of their own"):
            db.export_parquet(tmp_path / "a.parquet")
    assert not (tmp_path / "a.parquet").exists()


def test_files_that_are_not_labels_or_newer_or_inconsistent_are_refused(
    tmp_path: Path,
) -> None:
    with PreferenceDB(tmp_path / "a.sqlite") as db:
        ids = db.add_segments([tiny_segment(1.0), tiny_segment(2.0)])
        db.add_comparison(ids[0], ids[1], "left", "human:ana")
        good = pq.read_table(db.export_parquet(tmp_path / "a.parquet"))

    def written(table: pa.Table, name: str) -> Path:
        pq.write_table(table, tmp_path / name)
        return tmp_path / name

    (tmp_path / "notes.parquet").write_text("not parquet\n")
    pd.DataFrame({"label": ["left"]}).to_parquet(tmp_path / "other.parquet")
    newer = good.replace_schema_metadata({**good.schema.metadata, b"prefrl_nb.version": b"2"})
    wrong_mu = good.set_column(good.column_names.index("mu"), "mu", pa.array([0.0]))
    cases = [
        (tmp_path / "notes.parquet", "is not a Parquet file"),
        (tmp_path / "other.parquet", "not a prefrl-nb labels file"),
        (written(newer, "newer.parquet"), "version 2; this reader reads up to 1: upgrade"),
        (written(wrong_mu, "mu.parquet"), r"inconsistent.*'left' but has mu 0.0"),
        (written(good.drop_columns(["left_obs"]), "no_obs.parquet"),
         r"lacks the columns \['left_obs'\]"),
    ]
    with PreferenceDB(tmp_path / "b.sqlite") as b:
        for path, message in cases:
            with pytest.raises(ExportFormatError, match=message):
                b.import_parquet(path)
        assert b.num_comparisons() == 0 and b.num_segments() == 0  # nothing half-imported
        with pytest.raises(FileNotFoundError):
            b.import_parquet(tmp_path / "missing.parquet")


def test_without_pyarrow_the_error_says_which_extra_to_install(tmp_path: Path) -> None:
    code = (
        "import sys; sys.modules['pyarrow'] = None\n"  # as if it were not installed
        "from prefrl_nb.data.store import PreferenceDB\n"
        f"db = PreferenceDB({str(tmp_path / 'a.sqlite')!r})\n"
        "try:\n"
        f"    db.export_parquet({str(tmp_path / 'a.parquet')!r})\n"
        "except ImportError as e:\n"
        "    print(e)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "pip install 'prefrl-nb[parquet]'" in done.stdout


def test_labels_go_between_the_engines_as_parquet(
    two_dbs: tuple[Callable[[str], str], Callable[[str], str]], tmp_path: Path,
) -> None:
    src_db, dst_db = two_dbs
    with PreferenceDB(src_db("a.db")) as a:
        ids = a.add_segments([full_segment(seed=s) for s in (2, 3, 4)])
        q = a.add_query(ids[0], ids[1], 0.25, 40)
        a.answer(q.id, "left", "human:ana", response_time=1.5)
        a.add_comparison(ids[2], ids[1], "equal", "teacher:perfect", created_at=5.0)
        a.set_config({"env_id": "Hopper-v5"})
        out = a.export_parquet(tmp_path / "a.parquet")
        before = a.comparisons()
        segs = {i: a.get_segment(i) for i in ids}
    with PreferenceDB(dst_db("b.db")) as b:
        result = b.import_parquet(out)
        after = b.comparisons()
        assert [(c.label, c.labeller, c.created_at, c.response_time) for c in after] == [
            (c.label, c.labeller, c.created_at, c.response_time) for c in before]
        for old, new in result.segment_ids.items():
            assert_same_segment(b.get_segment(new), segs[old])
        assert b.import_parquet(out).comparison_ids == {}  # the same labels: not again


def test_labels_imported_into_a_workbench_count_against_its_budget(
    session: Path, tmp_path: Path,
) -> None:
    from prefrl_nb import Config, Workbench
    from prefrl_nb.teachers import PerfectTeacher

    with PreferenceDB(session) as db:
        db.export_parquet(tmp_path / "labels.parquet")
        given = db.num_comparisons()
    with Workbench(Config(env_id="CartPole-v1"), tmp_path / "probe.sqlite") as probe:
        asked = len(probe.db.import_parquet(tmp_path / "labels.parquet").query_ids)
    # The budget counts pairs asked: the imported ones, and four more.
    cfg = Config(env_id="CartPole-v1", total_timesteps=768, label_budget=asked + 4, seed=1,
                 render_clips=False, lockstep=False, eval_episodes=1,
                 algorithm_kwargs={"n_steps": 256, "batch_size": 64, "n_epochs": 1})
    with Workbench(cfg, tmp_path / "new.sqlite") as wb:
        wb.db.import_parquet(tmp_path / "labels.parquet")
        assert wb.num_labels() == given  # the session counted none of them before
        wb.start()
        wb.teach(PerfectTeacher())
        assert wb.wait(finished=True, timeout=300), wb.status()
        # It asked within the rest of its budget only (it once asked all of it again: up to
        # 16 queries for a budget of 10); an asynchronous session may end before asking all.
        assert asked <= wb.db.num_queries() <= cfg.label_budget
        assert wb.num_labels() == wb.db.num_comparisons() >= given
