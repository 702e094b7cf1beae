"""The throwaway PostgreSQL server a lecturer (or a test) starts on their own machine."""

from __future__ import annotations

import tempfile
from pathlib import Path

import pytest

from prefrl_nb.data import local_server
from prefrl_nb.data.local_server import PostgresNotInstalledError, start_local_server
from prefrl_nb.data.store import PreferenceDB
from tests.postgres_for_tests import start_server


def test_a_local_server_holds_sessions_across_a_restart_and_leaves_nothing_behind() -> None:
    server = start_server()
    if server is None:
        pytest.skip("PostgreSQL is not installed (set PREFRL_REQUIRE_POSTGRES=1 to fail)")
    try:
        url = server.url("kept")
        with PreferenceDB(url) as db:
            db.set_meta("note", {"x": 1})
        assert server.running()
        server.stop()
        assert not server.running()
        server.start()
        with PreferenceDB(url, create=False) as db:
            assert db.get_meta("note") == {"x": 1}
        folder = server.folder
        assert (folder / "data" / "PG_VERSION").is_file()
    finally:
        server.close()
    assert not folder.exists()
    server.close()  # twice is harmless
    with pytest.raises(RuntimeError, match="was closed"):
        server.start()


def test_without_postgresql_installed_the_message_says_what_to_install(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
) -> None:
    monkeypatch.setattr(local_server, "_candidate_dirs", lambda: [tmp_path])
    monkeypatch.setenv("PATH", str(tmp_path))
    assert local_server.find_postgres() is None
    before = set(Path(tempfile.gettempdir()).glob("prefrl-pg-*"))
    with pytest.raises(PostgresNotInstalledError,
                       match=r"no PostgreSQL server programs .*apt-get install postgresql"):
        start_local_server()
    assert set(Path(tempfile.gettempdir()).glob("prefrl-pg-*")) == before  # no folder made
