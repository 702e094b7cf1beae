"""Every notebook runs to the end under nbmake, a synthetic teacher answering its panels.

Each notebook is copied to a temporary folder first, so the session files it writes
(``runs/…``) stay out of the repository. ``PREFRL_AUTO_TEACHER=perfect`` makes every
labelling panel answer its own pairs, ``PREFRL_QUICK=1`` lets a notebook choose smaller
budgets, and a notebook's last cells assert what it teaches (the quickstart: the agent
learned to balance).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from prefrl_nb.data.local_server import find_postgres

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))
NEEDS_POSTGRES = {"08_class_session"}
"""Notebooks that start a throwaway PostgreSQL server (:mod:`prefrl_nb.data.local_server`):
skipped where PostgreSQL is not installed, as the other server tests are, unless
``PREFRL_REQUIRE_POSTGRES=1``; then the notebook runs and fails with its own message."""


def test_there_are_notebooks() -> None:
    assert any(nb.name == "01_quickstart.ipynb" for nb in NOTEBOOKS)


# A notebook takes 2–4 minutes on a fast 2-core machine and up to 9 on a slow one (05, AMD
# EPYC, 2026-12-21), more beside the other test worker: it gets longer than the suite's 10.
@pytest.mark.timeout(1500)
@pytest.mark.parametrize("notebook", NOTEBOOKS, ids=[nb.stem for nb in NOTEBOOKS])
def test_notebook_runs_unattended(notebook: Path, tmp_path: Path) -> None:
    if notebook.stem in NEEDS_POSTGRES and find_postgres() is None and (
            os.environ.get("PREFRL_REQUIRE_POSTGRES") != "1"):
        pytest.skip("PostgreSQL is not installed (set PREFRL_REQUIRE_POSTGRES=1 to fail)")
    work = tmp_path / notebook.name
    shutil.copy(notebook, work)
    env = {**os.environ, "PREFRL_AUTO_TEACHER": "perfect", "PREFRL_QUICK": "1", "MUJOCO_GL": "egl"}
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "--nbmake", "--nbmake-timeout=900",
         "-p", "no:cacheprovider", "-q", str(work)],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=1440,
    )
    assert result.returncode == 0, f"{notebook.name} failed under nbmake:\n{result.stdout[-6000:]}"
