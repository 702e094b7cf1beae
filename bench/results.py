"""The results file (one JSON line per finished run, append only) and where a run ran."""

from __future__ import annotations

import fcntl
import json
import os
import platform
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from bench.grid import GridError, Row

REPO = Path(__file__).resolve().parents[1]


def read_rows(path: Path) -> list[dict[str, Any]]:
    """Every complete row of a results file (a line cut short by a crash is skipped)."""
    if not path.exists():
        return []
    rows = []
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError:
            print(f"{path}:{n}: not a complete row, ignored", file=sys.stderr)
    return rows


def append_row(path: Path, row: dict[str, Any]) -> None:
    """Append one row as one line, under an exclusive lock, and make it durable."""
    path.parent.mkdir(parents=True, exist_ok=True)
    line = json.dumps(row, separators=(",", ":")) + "\n"
    with open(path, "a+b") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        f.seek(0, os.SEEK_END)
        if f.tell() > 0:
            f.seek(-1, os.SEEK_END)
            if f.read(1) != b"\n":
                f.write(b"\n")  # a line cut short by a crash stays on its own line
        f.write(line.encode())
        f.flush()
        os.fsync(f.fileno())


@contextmanager
def row_lock(results: Path, row: Row) -> Iterator[bool]:
    """Hold the row's lock file while it runs; yields False if another process holds it.

    An ``flock`` ends with its process, so a crashed run never leaves a stale lock.
    """
    lock_dir = results.parent / f".{results.stem}.locks"
    lock_dir.mkdir(parents=True, exist_ok=True)
    with open(lock_dir / f"{row.slug}.lock", "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            yield False
            return
        yield True


def check_settings(rows: list[dict[str, Any]], settings: dict[str, Any], path: Path) -> None:
    """A results file holds one setting: rows made with other ``--set`` overrides or final
    episodes would share keys with these but not be comparable.

    Raises:
        GridError: the file has rows made otherwise.
    """
    for row in rows:
        theirs = {"overrides": row.get("overrides", {}),
                  "final_episodes": row.get("final_episodes")}
        if theirs != settings:
            raise GridError(
                f"{path} holds rows made with {json.dumps(theirs)}, not {json.dumps(settings)}:"
                " run with the same --set/--eval-episodes, or choose another --name"
            )


# --------------------------------------------------------------------------- provenance
def commit() -> dict[str, Any]:
    """The code's commit and whether files outside ``docs/`` differ from it."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(REPO), *args], capture_output=True,
                              text=True, check=True).stdout.strip()

    try:
        head = git("rev-parse", "HEAD")
        # Results and the report are written under docs/ while a grid runs: not code.
        dirty = bool(git("status", "--porcelain", "--untracked-files=no", "--", ".",
                         ":(exclude)docs"))
    except (OSError, subprocess.CalledProcessError):
        return {"commit": None, "dirty": None}
    return {"commit": head, "dirty": dirty}


def record(name: str, summary: dict[str, Any]) -> Path:
    """Append a benchmark's summary, with the commit, machine and date, to
    ``docs/results/<name>.jsonl`` (every run is kept)."""
    import time

    path = REPO / "docs" / "results" / f"{name}.jsonl"
    append_row(path, {**summary, **commit(), "machine": machine(),
                      "date": time.strftime("%Y-%m-%d %H:%M")})
    return path


def machine() -> dict[str, Any]:
    """What the timings depend on: cores, CPU model, memory, load when the run started."""
    model = platform.processor() or platform.machine()
    memory_gib = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                memory_gib = round(int(line.split()[1]) / 2**20, 1)
    except OSError:
        pass
    return {"cores": os.cpu_count(), "usable_cores": len(os.sched_getaffinity(0)),
            "cpu_model": model, "memory_gib": memory_gib,
            "load_1min": round(os.getloadavg()[0], 2)}


def versions() -> dict[str, str]:
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for name in ("torch", "stable-baselines3", "gymnasium", "mujoco", "prefrl-nb"):
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            pass
    return out


