"""The imitation library's side of the grid: its virtual environment, its names for the
tasks, what its worker is told, and the row made from what the worker measured.

imitation 1.0.1 pins gymnasium 0.29 and stable-baselines3 2.2, older than this
project's, so it runs in a virtual environment of its own, ``bench/.venv-imitation``
(git-ignored), made from the package index the first time an ``imitation-*`` row is to
run: torch first, on its own (the pinned CPU build lies on the standard machine's disk;
a torch left to imitation's open range pulls a multi-GB CUDA build), then imitation and
seals with the versions they were measured with. ``bench/imitation_worker.py`` runs in it.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.grid import GridError, Row, Variant, family
from bench.results import REPO

VENV = REPO / "bench" / ".venv-imitation"
WORKER = REPO / "bench" / "imitation_worker.py"
TORCH = "torch==2.13.0"
"""Installed first and alone; the CPU wheel of the standard machine."""
REQUIREMENTS = (
    "imitation==1.0.1", "seals==0.2.1", "gymnasium[mujoco]==0.29.1",
    "stable-baselines3==2.2.1", "mujoco==4.0.1",
    # gymnasium 0.29's env checker uses np.bool8, which numpy 2 removed.
    "numpy==1.26.4",
    # imitation's HF datasets would pick pyarrow 26, which needs numpy 2 and fails to
    # import; 21 is the oldest datasets takes, and it loads beside numpy 1.26 (labels
    # files read into imitation: prefrl_nb/data/labels_format.py).
    "pyarrow==21.0.0",
)
"""The rest, installed on top (imitation would pick the same gymnasium and SB3)."""
_MARKER = "prefrl-requirements.txt"

_MUJOCO = ("Ant", "HalfCheetah", "Hopper", "Humanoid", "HumanoidStandup",
           "InvertedDoublePendulum", "InvertedPendulum", "Pusher", "Reacher", "Swimmer",
           "Walker2d")
_CLASSIC = ("CartPole-v1", "Pendulum-v1", "Acrobot-v1", "MountainCar-v0",
            "MountainCarContinuous-v0")


# --------------------------------------------------------------------------- the venv
def venv_commands(venv: Path, base_python: str) -> list[list[str]]:
    """The commands that make the venv, in order (each must succeed)."""
    python = str(venv / "bin" / "python")
    return [
        [base_python, "-m", "venv", str(venv)],
        [python, "-m", "pip", "install", "--quiet", TORCH],
        [python, "-m", "pip", "install", "--quiet", *REQUIREMENTS],
    ]


def ensure_venv(venv: Path = VENV) -> Path:
    """The venv's python, making the venv first if it is missing or was made from other
    requirements (a few minutes; later calls return at once).

    Raises:
        RuntimeError: a command failed (its output's end is in the message).
    """
    python = venv / "bin" / "python"
    wanted = "\n".join([TORCH, *REQUIREMENTS]) + "\n"
    venv.parent.mkdir(parents=True, exist_ok=True)
    # Two invocations starting at once: one makes it, the other waits and reuses it.
    with open(venv.with_name(venv.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        marker = venv / _MARKER
        if python.exists() and marker.exists() and marker.read_text() == wanted:
            return python
        if venv.exists():
            shutil.rmtree(venv)
        print(f"making {venv} for imitation (a few minutes, once)", flush=True)
        t0 = time.monotonic()
        for command in venv_commands(venv, sys.executable):
            done = subprocess.run(command, capture_output=True, text=True)
            if done.returncode != 0:
                tail = "\n".join((done.stdout + done.stderr).splitlines()[-20:])
                raise RuntimeError(f"{' '.join(command)} failed ({done.returncode}):\n{tail}")
        marker.write_text(wanted)
        print(f"made {venv} in {time.monotonic() - t0:.0f} s", flush=True)
    return python


# --------------------------------------------------------------------------- the tasks
@dataclass(frozen=True)
class ImitationEnvs:
    """Where an imitation row trains and where it is scored."""

    train: str
    """imitation's env id for training."""
    score: str
    """The standard task in imitation's gymnasium, for the curve and the final return."""
    score_kwargs: dict[str, Any] = field(default_factory=dict)
    """``gymnasium.make`` arguments of ``score`` (seals' observations include x)."""
    note: str = ""
    """How the ids map, for the row."""

    @property
    def fixed_horizon(self) -> bool:
        return self.train.startswith("seals/")


def imitation_envs(env_id: str, *, fixed_horizon: bool) -> ImitationEnvs:
    """imitation's counterpart of a prefrl-nb task: MuJoCo ``-v5`` is ``-v4`` under
    gymnasium 0.29 (same model and reward, obs and termination as v4 defines them);
    classic control ids are the same. ``fixed_horizon``: seals' version (no early
    termination; MuJoCo observations include the x position), scored on the standard
    v4 task with that observation.

    Raises:
        GridError: imitation has no such task here.
    """
    name = family(env_id)
    if name in _MUJOCO and env_id.endswith(("-v4", "-v5")):
        standard = f"{name}-v4"
    elif env_id in _CLASSIC:
        standard = env_id
    else:
        raise GridError(f"imitation variants have no counterpart of {env_id}: use a classic "
                        f"control task ({', '.join(_CLASSIC)}) or a MuJoCo -v5 task")
    if not fixed_horizon:
        note = "" if standard == env_id else f"{env_id} trained and scored as {standard}"
        return ImitationEnvs(train=standard, score=standard, note=note)
    if name == "CartPole":
        return ImitationEnvs(train="seals/CartPole-v0", score="CartPole-v1",
                             note=f"{env_id} trained as seals/CartPole-v0, scored as "
                                  "CartPole-v1")
    if name not in _MUJOCO or name in ("InvertedPendulum", "InvertedDoublePendulum",
                                       "Pusher", "Reacher", "HumanoidStandup"):
        raise GridError(f"seals has no fixed-horizon version of {env_id}")
    kwargs = {"exclude_current_positions_from_observation": False}
    return ImitationEnvs(train=f"seals/{name}-v1", score=standard, score_kwargs=kwargs,
                         note=f"{env_id} trained as seals/{name}-v1, scored as {standard} "
                              "with the x position observed")


# --------------------------------------------------------------------------- the worker
def worker_spec(row: Row, v: Variant, config: Any, *, segment_length: int,
                final_episodes: int, out: Path) -> dict[str, Any]:
    """What the worker runs: the row's budgets and seed, and the prefrl-nb config's
    counterparts (``bench/imitation_worker.py`` says which)."""
    if config.algorithm != "ppo":
        raise GridError(f"imitation variants train PPO, not {config.algorithm}")
    envs = imitation_envs(row.env, fixed_horizon=v.fixed_horizon)
    return {
        "train_env": envs.train, "train_env_kwargs": {}, "eval_env": envs.score,
        "eval_env_kwargs": envs.score_kwargs,
        # Episodes that end early have other lengths: imitation refuses them unless told.
        "allow_variable_horizon": not envs.fixed_horizon,
        "setting": v.imitation_setting, "seed": row.seed, "total_timesteps": row.steps,
        "comparisons": row.labels, "fragment_length": segment_length,
        "initial_comparison_frac": config.initial_label_fraction,
        "rounds": config.lockstep_rounds, "n_members": config.n_members,
        "oversampling": config.oversampling, "algorithm_kwargs": config.algorithm_kwargs,
        "eval_every": config.eval_every or max(1, row.steps // 10),
        "eval_episodes": config.eval_episodes, "final_episodes": final_episodes,
        "log_dir": str(out / "imitation-log"), "env_note": envs.note,
    }


RESULT_FIELDS = ("final_return", "eval_curve", "labels_used", "timesteps", "train_seconds",
                 "peak_rss_mib", "num_iterations", "steps_per_iteration", "reward_model",
                 "versions")
"""What the worker's result holds (``imitation_worker.run``)."""


def parse_result(output: str) -> dict[str, Any]:
    """The worker's result from its stdout (its last ``result:`` line).

    Raises:
        RuntimeError: no result line, or one without every field.
    """
    lines = [x for x in output.splitlines() if x.startswith("result: ")]
    if not lines:
        raise RuntimeError("the imitation worker printed no result line")
    result: dict[str, Any] = json.loads(lines[-1].removeprefix("result: "))
    missing = [f for f in RESULT_FIELDS if f not in result]
    if missing:
        raise RuntimeError(f"the imitation worker's result lacks {', '.join(missing)}")
    return result


def measured_fields(result: dict[str, Any], spec: dict[str, Any]) -> dict[str, Any]:
    """The row's measured fields from the worker's result (the rest of the row is the
    runner's, as for every variant)."""
    return {
        "final_return": float(result["final_return"]),
        "eval_curve": [[int(t), float(r)] for t, r in result["eval_curve"]],
        "labels_used": int(result["labels_used"]), "timesteps": int(result["timesteps"]),
        "train_seconds": float(result["train_seconds"]),
        "reward_model": result["reward_model"],
        # The worker is the process that trains; it starts no children.
        "peak_rss_mib": int(result["peak_rss_mib"]), "fit_process_peak_rss_mib": 0,
        "clip_process_peak_rss_mib": 0,
        "versions": result["versions"],
        "imitation": {
            **{k: v for k, v in spec.items() if k not in ("log_dir", "final_episodes")},
            "num_iterations": result["num_iterations"],
            "steps_per_iteration": result["steps_per_iteration"],
        },
    }


def run_worker(spec: dict[str, Any], *, python: Path | None = None,
               worker: Path = WORKER) -> dict[str, Any]:
    """Run the worker, its output shown as it comes; its result.

    Args:
        spec: What it runs (``worker_spec``).
        python: The interpreter (default: the imitation venv's, made if missing).
        worker: The script (tests give a stand-in).

    Raises:
        RuntimeError: the worker failed (its last lines are in the message).
    """
    python = python or ensure_venv()
    # Only the venv's own packages: not this checkout's (PYTHONPATH) nor progress bars.
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", TQDM_DISABLE="1")
    proc = subprocess.Popen([str(python), str(worker), json.dumps(spec)], cwd=REPO, env=env,
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    assert proc.stdout is not None
    lines = []
    previous = None
    if threading.current_thread() is threading.main_thread():
        # A row stopped with SIGTERM (the runner interrupted) stops its worker too.
        previous = signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        for line in proc.stdout:  # shown in the row's log as it comes
            lines.append(line)
            print(line, end="", flush=True)
        proc.wait()
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(30)
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    if proc.returncode != 0:
        # A Python error's last line names it, e.g. imitation's "ValueError: No
        # trajectories are long enough for the desired fragment length of 60."
        last = next((x.strip() for x in reversed(lines) if x.strip()), "no output")
        raise RuntimeError(f"the imitation worker failed (exit code {proc.returncode}): "
                           f"{last}")
    return parse_result("".join(lines))


def _exit_on_sigterm(signum: int, frame: Any) -> None:
    raise SystemExit(128 + signum)
