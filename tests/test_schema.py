"""Opening a file: one that is not ours, too new or damaged is refused and left unchanged;
an empty one becomes a database."""

from __future__ import annotations

import hashlib
import sqlite3
from pathlib import Path

import pytest

from prefrl_nb.data.errors import CorruptDatabaseError, NotADatabaseError, SchemaTooNewError
from prefrl_nb.data.schema import SCHEMA_VERSION
from prefrl_nb.data.segments import Comparison
from prefrl_nb.data.store import PreferenceDB
from tests.segments_for_tests import tiny_segment


def file_state(path: Path) -> tuple[str, int, list[str]]:
    """Content hash, mtime and the side files next to ``path``."""
    side = sorted(p.name for p in path.parent.iterdir() if p.name != path.name)
    return hashlib.sha256(path.read_bytes()).hexdigest(), path.stat().st_mtime_ns, side


def make_db(path: Path, n_segments: int = 3, n_comparisons: int = 2) -> None:
    with PreferenceDB(path) as db:
        ids = db.add_segments([tiny_segment(float(i)) for i in range(n_segments)])
        db.add_comparisons([
            Comparison(ids[i % n_segments], ids[(i + 1) % n_segments], "left", "human:a", 0.0)
            for i in range(n_comparisons)
        ])
    assert not Path(f"{path}-wal").exists()


def test_new_schema_is_refused_and_left_unchanged(tmp_path: Path) -> None:
    path = tmp_path / "s.db"
    make_db(path)
    con = sqlite3.connect(path)
    con.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    con.close()
    before = file_state(path)
    with pytest.raises(SchemaTooNewError, match=f"schema version {SCHEMA_VERSION + 1}.*upgrade"):
        PreferenceDB(path)
    assert file_state(path) == before


def test_text_file_is_refused_and_left_unchanged(tmp_path: Path) -> None:
    path = tmp_path / "notes.db"
    path.write_text("my labels\nleft, right\n")
    before = file_state(path)
    with pytest.raises(NotADatabaseError, match="is not an SQLite database.*new file name"):
        PreferenceDB(path)
    assert file_state(path) == before
    with pytest.raises(NotADatabaseError, match="is a directory"):
        PreferenceDB(tmp_path)


def test_other_programs_sqlite_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "other.db"
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE users (name TEXT)")
    con.commit()
    con.close()
    before = file_state(path)
    with pytest.raises(NotADatabaseError, match="another program.*'users'"):
        PreferenceDB(path)
    assert file_state(path) == before


@pytest.mark.parametrize("damage", ["middle_page", "header"])
def test_corrupt_file_is_refused_and_left_unchanged(tmp_path: Path, damage: str) -> None:
    path = tmp_path / "s.db"
    # Small rows only: every page is a b-tree page, so damage anywhere is detectable.
    make_db(path, n_segments=40, n_comparisons=300)
    data = bytearray(path.read_bytes())
    page = 4096
    pages = len(data) // page
    assert pages >= 8
    if damage == "middle_page":
        mid = pages // 2
        data[mid * page : (mid + 1) * page] = b"\xff" * page
    else:
        data[16:24] = b"\x00\x03\x07\x09\x00\x00\x00\x00"  # page size 3, bad versions
    path.write_bytes(bytes(data))
    before = file_state(path)
    with pytest.raises(CorruptDatabaseError, match="damaged") as info:
        PreferenceDB(path)
    assert str(path) in str(info.value)
    assert file_state(path) == before


def test_empty_file_becomes_a_database(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "dir" / "s.db"
    path.parent.mkdir(parents=True)
    path.touch()
    with PreferenceDB(path) as db:
        db.add_segment(tiny_segment())
    with PreferenceDB(path) as db:
        assert db.num_segments() == 1
    with PreferenceDB(tmp_path / "new" / "s.db") as db:  # parents created
        assert db.num_segments() == 0
