"""A throwaway PostgreSQL server for the tests, and the two engines as a parameter.

The server is the package's throwaway cluster (:mod:`prefrl_nb.data.local_server`: a
folder of its own, a free port, as the ``postgres`` user when run as root), started once
per test run and deleted at the end. Without the PostgreSQL binaries the tests that
need a server are skipped, unless ``PREFRL_REQUIRE_POSTGRES=1`` (CI), which makes that a
failure.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from prefrl_nb.data.local_server import (
    SUPERUSER,
    LocalServer,
    PostgresNotInstalledError,
    start_local_server,
)

__all__ = ["SUPERUSER", "Server", "postgres", "start_server"]

Server = LocalServer
"""A running test cluster (:class:`prefrl_nb.data.local_server.LocalServer`): :meth:`url`
gives a session URL on it; ``stop()`` and ``start()`` restart it."""


def start_server() -> Server | None:
    """Start a cluster; None where PostgreSQL is not installed (and not required)."""
    try:
        return start_local_server()
    except PostgresNotInstalledError as err:
        if os.environ.get("PREFRL_REQUIRE_POSTGRES") == "1":
            raise RuntimeError(f"PREFRL_REQUIRE_POSTGRES=1 but {err}") from err
        return None


@pytest.fixture(scope="session")
def postgres() -> Iterator[Server]:
    """A PostgreSQL server for this test run (skipped where none is installed)."""
    server = start_server()
    if server is None:
        pytest.skip("PostgreSQL is not installed (set PREFRL_REQUIRE_POSTGRES=1 to fail)")
    try:
        yield server
    finally:
        server.close()


@pytest.fixture(params=["sqlite", "postgres"])
def new_db(request: pytest.FixtureRequest, tmp_path: Path) -> Callable[[str], str]:
    """``new_db(name)``: where a new database called ``name`` goes, on each engine in
    turn: a file in ``tmp_path``, or a new session on the test server."""
    if request.param == "sqlite":
        return lambda name: str(tmp_path / name)
    server: Server = request.getfixturevalue("postgres")
    tag = uuid.uuid4().hex[:8]
    return lambda name: server.url(f"t{tag}_{name.replace('.', '_')}")


@pytest.fixture(params=["sqlite-sqlite", "sqlite-postgres", "postgres-sqlite",
                        "postgres-postgres"])
def two_dbs(
    request: pytest.FixtureRequest, tmp_path: Path,
) -> tuple[Callable[[str], str], Callable[[str], str]]:
    """``(source, destination)``: like :func:`new_db`, for each pair of engines (an export
    from one, imported into the other)."""
    tag = uuid.uuid4().hex[:8]

    def where(engine: str) -> Callable[[str], str]:
        if engine == "sqlite":
            return lambda name: str(tmp_path / name)
        server: Server = request.getfixturevalue("postgres")
        return lambda name: server.url(f"t{tag}_{name.replace('.', '_')}")

    src, dst = str(request.param).split("-")
    return where(src), where(dst)
