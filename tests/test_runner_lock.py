"""One session, one runner: a second start is refused, reading stays allowed, a crash frees it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from prefrl_nb import Config, Workbench
from prefrl_nb.session.runner_lock import SessionBusyError
from prefrl_nb.teachers import PerfectTeacher

SMALL_PPO = {"n_steps": 256, "batch_size": 64, "n_epochs": 4}


def cartpole(**kw: object) -> Config:
    base: dict[str, object] = dict(env_id="CartPole-v1", total_timesteps=1_000_000,
                                   label_budget=12, render_clips=False,
                                   algorithm_kwargs=SMALL_PPO, lockstep=False)
    base.update(kw)
    return Config(**base)  # type: ignore[arg-type]


def test_a_second_runner_in_this_process_is_refused_and_reading_is_allowed(
    tmp_path: Path,
) -> None:
    path = tmp_path / "s.sqlite"
    wb = Workbench(cartpole(), path).start()
    try:
        wb.teach(PerfectTeacher())
        assert wb.wait(labels=3, timeout=180), wb.status()
        again = Workbench.open(path)  # a re-run cell: opening to read is fine
        assert again.num_labels() >= 3
        with pytest.raises(SessionBusyError, match="this process") as err:
            again.start()
        assert "stop()" in str(err.value)
        assert not again.status().running
        again.db.close()
    finally:
        wb.stop()
    # Stopped there: now it may run here.
    again = Workbench.open(path, total_timesteps=wb.status().timesteps + 300)
    again.start()
    again.teach(PerfectTeacher())
    assert again.wait(finished=True, timeout=180), again.status()
    again.close()
    wb.db.close()


HOLDER = textwrap.dedent("""
    import sys, time
    from prefrl_nb import Config, Workbench
    wb = Workbench.open(sys.argv[1])
    wb.start()
    print("running", flush=True)
    time.sleep(600)
""")


def test_another_process_is_named_and_a_killed_one_frees_the_session(tmp_path: Path) -> None:
    path = tmp_path / "s.sqlite"
    Workbench(cartpole(), path).close()
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, str(path)], stdout=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])},
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "running"
        wb = Workbench.open(path)
        with pytest.raises(SessionBusyError, match=f"process {proc.pid}"):
            wb.start()
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
    time.sleep(0.2)
    wb.start()  # the holder died: its hold went with it
    assert wb.status().running
    wb.close()
