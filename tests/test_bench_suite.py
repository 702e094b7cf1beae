"""bench.bench_suite reads the suite's outcome and its slowest tests from pytest's report."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from bench.bench_suite import parse_junit


def test_a_junit_report_gives_each_outcome_and_the_slowest_first(tmp_path: Path) -> None:
    (tmp_path / "test_some.py").write_text(
        "import time, pytest\n"
        "def test_slow():\n    time.sleep(0.3)\n"
        "def test_fails():\n    assert False\n"
        "@pytest.mark.skip(reason='shown')\ndef test_skipped():\n    pass\n"
        "@pytest.fixture\ndef broken():\n    raise RuntimeError\n"
        "def test_errors(broken):\n    pass\n"
    )
    report = tmp_path / "junit.xml"
    subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                    "-p", "no:randomly", f"--junitxml={report}", str(tmp_path / "test_some.py")],
                   cwd=tmp_path, capture_output=True, timeout=120)
    got = parse_junit(report)
    assert (got["passed"], got["failed"], got["errors"], got["skipped"], got["tests"]) == (
        1, 1, 1, 1, 4)
    name, seconds = got["slowest"][0]
    assert name.endswith("test_slow") and seconds >= 0.3
    assert [t for _, t in got["slowest"]] == sorted((t for _, t in got["slowest"]), reverse=True)
