"""A throwaway PostgreSQL server for the tests, and the two engines as a parameter.

The server is a cluster of its own in a temporary folder, started once per test run on a
free port and stopped at the end. ``initdb`` refuses to run as root, so as root (CI) the
cluster belongs to the ``postgres`` user. Without the PostgreSQL binaries the tests that
need a server are skipped, unless ``PREFRL_REQUIRE_POSTGRES=1`` (CI), which makes that a
failure.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import tempfile
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

SUPERUSER = "prefrl"


def _bin_dirs() -> list[str]:
    """Where the server's programs may be: $PREFRL_POSTGRES_BIN, then Debian's folders,
    newest version first."""
    debian = sorted(Path("/usr/lib/postgresql").glob("*/bin"),
                    key=lambda p: int(p.parent.name) if p.parent.name.isdigit() else 0,
                    reverse=True)
    return [os.environ.get("PREFRL_POSTGRES_BIN", ""), *map(str, debian)]


def _bin_dir() -> Path | None:
    for d in _bin_dirs():
        if d and (Path(d) / "initdb").is_file() and (Path(d) / "pg_ctl").is_file():
            return Path(d)
    found = shutil.which("initdb")
    return Path(found).parent if found and shutil.which("pg_ctl") else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """A running test cluster: :meth:`url` gives a session URL on it."""

    def __init__(self, folder: Path, port: int, bin_dir: Path, as_user: list[str]) -> None:
        self.folder, self.port, self.bin_dir, self._as_user = folder, port, bin_dir, as_user

    @property
    def base_url(self) -> str:
        return f"postgresql://{SUPERUSER}@127.0.0.1:{self.port}/postgres"

    def url(self, session: str | None = None) -> str:
        """A URL of a new session (a fresh name unless given)."""
        name = session or f"t{uuid.uuid4().hex[:12]}"
        return f"{self.base_url}?session={name}"

    def pg_ctl(self, *args: str) -> None:
        subprocess.run([*self._as_user, str(self.bin_dir / "pg_ctl"), "-D",
                        str(self.folder / "data"), *args],
                       check=True, capture_output=True, timeout=60)

    def start(self) -> None:
        self.pg_ctl("-o", f"-p {self.port} -k {self.folder} -c listen_addresses=127.0.0.1 "
                    "-c fsync=off -c max_connections=200", "-l", str(self.folder / "log"),
                    "-w", "start")

    def stop(self) -> None:
        self.pg_ctl("-m", "fast", "-w", "stop")


def start_server() -> Server | None:
    """Start a cluster; None where PostgreSQL is not installed (and not required)."""
    bin_dir = _bin_dir()
    if bin_dir is None:
        if os.environ.get("PREFRL_REQUIRE_POSTGRES") == "1":
            raise RuntimeError("PREFRL_REQUIRE_POSTGRES=1 but no PostgreSQL binaries (initdb, "
                               "pg_ctl) in /usr/lib/postgresql/*/bin, $PREFRL_POSTGRES_BIN "
                               "or on PATH: apt-get install postgresql")
        return None
    folder = Path(tempfile.mkdtemp(prefix="prefrl-pg-"))
    as_user: list[str] = []
    if os.geteuid() == 0:  # initdb refuses root: the cluster belongs to postgres
        shutil.chown(folder, "postgres")
        as_user = ["runuser", "-u", "postgres", "--"]
    subprocess.run([*as_user, str(bin_dir / "initdb"), "-D", str(folder / "data"), "-A",
                    "trust", "-U", SUPERUSER, "--no-sync"],
                   check=True, capture_output=True, timeout=120)
    # The test superuser logs in without a password; every other role (a labeller's)
    # needs its own, so that a wrong one is refused as on a real server.
    hba = folder / "data" / "pg_hba.conf"
    hba.write_text("local all all trust\n"
                   f"host all {SUPERUSER} 127.0.0.1/32 trust\n"
                   "host all all 127.0.0.1/32 scram-sha-256\n")
    server = Server(folder, _free_port(), bin_dir, as_user)
    server.start()
    return server


@pytest.fixture(scope="session")
def postgres() -> Iterator[Server]:
    """A PostgreSQL server for this test run (skipped where none is installed)."""
    server = start_server()
    if server is None:
        pytest.skip("PostgreSQL is not installed (set PREFRL_REQUIRE_POSTGRES=1 to fail)")
    try:
        yield server
    finally:
        try:
            server.stop()
        finally:
            shutil.rmtree(server.folder, ignore_errors=True)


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
