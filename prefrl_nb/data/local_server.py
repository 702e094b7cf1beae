"""A throwaway PostgreSQL server on this machine, for trying a shared session alone.

A class labels one session on a real server (see ``docs/many_labellers.md``). To try that
without one — a lecturer preparing the course notebook on a laptop, the project's tests, a
CI machine — :func:`start_local_server` starts a PostgreSQL cluster of its own in a new
temporary folder, on a free port of 127.0.0.1, from the PostgreSQL programs installed on
the machine (``initdb`` and ``pg_ctl``; Debian/Ubuntu: ``apt-get install postgresql``,
macOS: ``brew install postgresql``). Nothing is installed or configured system-wide, and
:meth:`LocalServer.close` (or the end of the Python process) stops it and deletes its
folder with every session in it.

    >>> from prefrl_nb.data.local_server import start_local_server
    >>> with start_local_server() as server:  # doctest: +SKIP
    ...     wb = Workbench(cfg, server.url("pendulum"))

Its superuser (:data:`SUPERUSER`) logs in from 127.0.0.1 without a password, as the
session's owner; every other role (a labeller's, made by ``prefrl-nb labellers add``)
needs its own password, as on a real server. ``initdb`` refuses to run as root, so as root
(a container, CI) the cluster belongs to the ``postgres`` user the PostgreSQL packages
create, and its programs run through ``runuser``. The server is fast rather than safe
(``fsync=off``): a crash of the machine may lose what it holds, which a throwaway server
may.
"""

from __future__ import annotations

import atexit
import os
import shutil
import socket
import subprocess
import tempfile
import uuid
from pathlib import Path

__all__ = ["SUPERUSER", "LocalServer", "PostgresNotInstalledError", "find_postgres",
           "start_local_server"]

SUPERUSER = "prefrl"
"""The local server's superuser: it owns the sessions made on it."""

INSTALL_HINT = ("install PostgreSQL (Debian/Ubuntu: apt-get install postgresql; Fedora: dnf "
                "install postgresql-server; macOS: brew install postgresql), or set "
                "PREFRL_POSTGRES_BIN to the folder holding initdb and pg_ctl")


class PostgresNotInstalledError(RuntimeError):
    """No PostgreSQL server programs on this machine, so no local server can start."""


def _candidate_dirs() -> list[Path]:
    """Where the server's programs may be: $PREFRL_POSTGRES_BIN, then Debian's folders
    (newest version first), then Homebrew's."""
    debian = sorted(Path("/usr/lib/postgresql").glob("*/bin"),
                    key=lambda p: int(p.parent.name) if p.parent.name.isdigit() else 0,
                    reverse=True)
    brew = sorted(Path("/opt/homebrew/opt").glob("postgresql*/bin")) + sorted(
        Path("/usr/local/opt").glob("postgresql*/bin"))
    env = os.environ.get("PREFRL_POSTGRES_BIN", "")
    return [Path(env)] * bool(env) + debian + brew


def find_postgres() -> Path | None:
    """The folder of the PostgreSQL server programs (``initdb``, ``pg_ctl``), or None."""
    for d in _candidate_dirs():
        if (d / "initdb").is_file() and (d / "pg_ctl").is_file():
            return d
    found = shutil.which("initdb")
    return Path(found).parent if found and shutil.which("pg_ctl") else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class LocalServer:
    """A PostgreSQL cluster in a folder of its own, listening on 127.0.0.1.

    Made by :func:`start_local_server`. :meth:`url` names a session on it; :meth:`stop`
    and :meth:`start` stop and start the server and keep its data (a server restart),
    :meth:`close` stops it for good and deletes the folder.

    Args:
        folder: The cluster's folder (its data in ``data/``, its log in ``log``).
        port: The TCP port on 127.0.0.1.
        bin_dir: The folder of ``pg_ctl``.
        as_user: The command prefix that runs the server's programs as their owner
            (``["runuser", "-u", "postgres", "--"]`` as root, else empty).
    """

    def __init__(self, folder: Path, port: int, bin_dir: Path, as_user: list[str]) -> None:
        self.folder, self.port, self.bin_dir, self._as_user = folder, port, bin_dir, as_user
        self._closed = False

    @property
    def base_url(self) -> str:
        """The URL of the server's ``postgres`` database as its superuser (no session)."""
        return f"postgresql://{SUPERUSER}@127.0.0.1:{self.port}/postgres"

    def url(self, session: str | None = None) -> str:
        """The URL of session ``session`` on this server (a fresh name unless given)."""
        name = session or f"t{uuid.uuid4().hex[:12]}"
        return f"{self.base_url}?session={name}"

    def pg_ctl(self, *args: str) -> None:
        """Run ``pg_ctl -D <data> ARGS`` as the cluster's owner.

        Raises:
            RuntimeError: pg_ctl failed; the message holds its output and the log's end.
        """
        cmd = [*self._as_user, str(self.bin_dir / "pg_ctl"), "-D", str(self.folder / "data"),
               *args]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        if done.returncode != 0:
            log = self.folder / "log"
            tail = log.read_text(errors="replace")[-1500:] if log.exists() else ""
            raise RuntimeError(f"pg_ctl {' '.join(args[-2:])} failed ({done.returncode}): "
                               f"{done.stderr.strip() or done.stdout.strip()}\n{tail}")

    def start(self) -> None:
        """Start the server (again, after :meth:`stop`), waiting until it accepts logins."""
        if self._closed:
            raise RuntimeError("this local server was closed (its folder is gone): start a "
                               "new one with start_local_server()")
        self.pg_ctl("-o", f"-p {self.port} -k {self.folder} -c listen_addresses=127.0.0.1 "
                    "-c fsync=off -c max_connections=200", "-l", str(self.folder / "log"),
                    "-w", "start")

    def stop(self) -> None:
        """Stop the server (fast shutdown: open connections are ended), keeping its data."""
        self.pg_ctl("-m", "fast", "-w", "stop")

    def running(self) -> bool:
        """Whether the server is up."""
        done = subprocess.run([*self._as_user, str(self.bin_dir / "pg_ctl"), "-D",
                               str(self.folder / "data"), "status"],
                              capture_output=True, timeout=30)
        return done.returncode == 0

    def close(self) -> None:
        """Stop the server if it runs and delete its folder (every session on it)."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.running():
                self.stop()
        finally:
            shutil.rmtree(self.folder, ignore_errors=True)

    def __enter__(self) -> LocalServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"LocalServer(127.0.0.1:{self.port}, {self.folder})"


def start_local_server(*, port: int | None = None) -> LocalServer:
    """Start a throwaway PostgreSQL server in a new temporary folder.

    It is stopped, and its folder deleted, by :meth:`LocalServer.close`, by a ``with``
    block, or when this Python process exits.

    Args:
        port: The TCP port on 127.0.0.1 (default: a free one).

    Raises:
        PostgresNotInstalledError: no PostgreSQL server programs on this machine; the
            message says what to install.
        RuntimeError: ``initdb`` or the server failed (the message holds its output).
    """
    bin_dir = find_postgres()
    if bin_dir is None:
        raise PostgresNotInstalledError(
            "no PostgreSQL server programs (initdb, pg_ctl) on this machine, so no local "
            f"server can start: {INSTALL_HINT}. (Or give the URL of a running server.)")
    as_user: list[str] = []
    if getattr(os, "geteuid", lambda: -1)() == 0:  # initdb refuses root: postgres owns it
        if shutil.which("runuser") is None or _no_user("postgres"):
            raise PostgresNotInstalledError(
                "as root a local PostgreSQL server must run as the 'postgres' user (initdb "
                "refuses root), and there is none here: the PostgreSQL packages create it "
                f"({INSTALL_HINT}), or run as an ordinary user")
        as_user = ["runuser", "-u", "postgres", "--"]
    folder = Path(tempfile.mkdtemp(prefix="prefrl-pg-"))
    server = LocalServer(folder, port or _free_port(), bin_dir, as_user)
    try:
        if as_user:
            shutil.chown(folder, "postgres")
        done = subprocess.run(
            [*as_user, str(bin_dir / "initdb"), "-D", str(folder / "data"), "-A", "trust",
             "-U", SUPERUSER, "--no-sync"], capture_output=True, text=True, timeout=120)
        if done.returncode != 0:
            raise RuntimeError(f"initdb failed ({done.returncode}): "
                               f"{done.stderr.strip() or done.stdout.strip()}")
        # The superuser logs in without a password (only from this machine); every other
        # role (a labeller's) needs its own, so that a wrong one is refused as on a real
        # server.
        (folder / "data" / "pg_hba.conf").write_text(
            "local all all trust\n"
            f"host all {SUPERUSER} 127.0.0.1/32 trust\n"
            "host all all 127.0.0.1/32 scram-sha-256\n")
        server.start()
    except BaseException:
        server._closed = True
        shutil.rmtree(folder, ignore_errors=True)
        raise
    atexit.register(server.close)
    return server


def _no_user(name: str) -> bool:
    import pwd

    try:
        pwd.getpwnam(name)
    except KeyError:
        return True
    return False
