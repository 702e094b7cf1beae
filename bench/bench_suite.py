"""How long the test suite takes: the README's test command, timed, with its slowest tests.

Run from the repository root::

    .venv/bin/python -m bench.bench_suite            # the suite as `make pytest` runs it
    .venv/bin/python -m bench.bench_suite --record   # and keep the row

It runs pytest exactly as ``make pytest`` does (two workers, the longest tests first), with a
JUnit XML report in a temporary folder, and reads from it the tests that passed, failed,
errored and were skipped, and the slowest tests. The wall time is the whole pytest command's,
installs and lint excluded (``make test`` adds ruff and mypy, about half a minute). The load
when it started is in the row: a suite that shares the cores with other work takes longer.
The last line printed is one JSON object; with ``--record`` it is appended to
``docs/results/suite.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
SLOWEST = 15


def parse_junit(path: Path) -> dict[str, Any]:
    """Counts and the slowest tests of a JUnit XML report (pytest's ``--junitxml``)."""
    root = ET.parse(path).getroot()
    cases = []
    counts = {"passed": 0, "failed": 0, "errors": 0, "skipped": 0}
    for case in root.iter("testcase"):
        outcome = "passed"
        for child in case:
            if child.tag in ("failure", "error", "skipped"):
                outcome = {"failure": "failed", "error": "errors", "skipped": "skipped"}[child.tag]
                break
        counts[outcome] += 1
        name = f"{case.get('classname', '')}::{case.get('name', '')}"
        cases.append((float(case.get("time", 0.0)), name))
    cases.sort(reverse=True)
    total = sum(t for t, _ in cases)
    return {**counts, "tests": len(cases), "test_seconds_summed": round(total, 1),
            "slowest": [[name.removeprefix("tests."), round(t, 1)]
                        for t, name in cases[:SLOWEST]]}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--record", action="store_true",
                        help="append the row to docs/results/suite.jsonl")
    parser.add_argument("--workers", type=int, default=int(os.environ.get("PYTEST_WORKERS", 2)))
    parser.add_argument("pytest_args", nargs="*", help="more arguments for pytest")
    args = parser.parse_args(argv)
    from bench.results import machine

    started_on = machine()  # the load before the suite, not during it
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "junit.xml"
        command = [sys.executable, "-m", "pytest", "tests", "-n", str(args.workers),
                   "--dist", "load", "--maxschedchunk", "1", "-q", "-p", "no:cacheprovider",
                   f"--junitxml={report}", *args.pytest_args]
        t0 = time.monotonic()
        done = subprocess.run(command, cwd=REPO)
        seconds = time.monotonic() - t0
        if not report.exists():
            print(f"pytest wrote no report (exit status {done.returncode})", file=sys.stderr)
            return done.returncode or 1
        counts = parse_junit(report)
    row = {"seconds": round(seconds, 1), "minutes": round(seconds / 60, 2),
           "exit_status": done.returncode, "workers": args.workers,
           "browser_required": os.environ.get("PREFRL_REQUIRE_BROWSER") == "1", **counts}
    if args.record:
        from bench.results import record

        # The machine as the suite started (record() would read the load after it).
        path = record("suite", {**row, "machine_at_start": started_on})
        print(f"recorded in {path}", file=sys.stderr)
    print(json.dumps(row))
    return 0 if done.returncode == 0 else done.returncode


if __name__ == "__main__":
    raise SystemExit(main())
