"""Resumable benchmark grid: one JSON line per (env, steps, labels, seed, variant).

Usage::

    python -m bench.reproduce grids                      # the named grids and the variants
    python -m bench.reproduce run --grid quick           # fills docs/results/quick.jsonl
    python -m bench.reproduce run --grid mujoco --jobs 4
    python -m bench.reproduce run --name hopper --env Hopper-v5 --steps 300000 \\
        --labels 350 700 --seeds 0 1 2 --variants prefrl ppo-default ppo-tuned
    python -m bench.reproduce report    # docs/benchmarks.md, docs/results/README.md, figures

Every finished run appends one line to ``docs/results/<name>.jsonl``, and so does every run
that crashes: a line with its ``error`` (see below), written by the row's process when the
run raises and by the runner when that process dies without one; only an interrupted run
(Ctrl-C, the runner stopped) leaves none. Rows already in the file are skipped, crashed ones
included (``--retry-crashed`` runs those again, beside their crash), so a grid can be filled
by several invocations, one after another or at the same time (a row being run by another
invocation is skipped too). Each row runs in a fresh process with one torch thread, so its
peak memory and its wall time are its own; ``--jobs N`` runs N rows at once.

A row (``SCHEMA`` 1) holds:

- the key: ``env``, ``steps``, ``labels`` (the budget; 0 for baselines), ``seed``,
  ``variant``;
- ``final_return``: mean true return of the final deterministic evaluation, on the
  standard task, over ``final_episodes`` episodes (``--eval-episodes``, 10 by default);
- ``eval_curve``: [timestep, mean true return] of the deterministic evaluations during
  training (``Config.eval_every``, ``eval_episodes`` episodes each), on the standard task
  or, for variants that change the env (``curve_on``: ``"training env"``), on that env;
- ``labels_used``, ``timesteps`` (steps actually trained), ``train_seconds`` and
  ``wall_seconds`` (training; the whole row with the final evaluation);
- ``peak_rss_mib``, ``fit_process_peak_rss_mib``, ``clip_process_peak_rss_mib``
  (``bench/memory.py``);
- for sessions ``reward_model`` (the last fit's validation accuracy and segment-return
  correlation), ``true_pred_correlation`` and ``fits`` (``count``, and the ``epochs``
  and ``seconds`` of all of them); for baselines ``hyperparameters``;
- ``overrides`` (``--set``), ``config`` (the whole ``Config``), ``commit`` and ``dirty``
  (code outside ``docs/`` differs from it), ``machine`` (cores, CPU model, memory, load),
  ``versions``, ``jobs`` (rows running at once), ``started_at`` (UTC).

A crashed run's row holds the key, ``error`` (``"<type>: <message>"``, e.g.
``"RuntimeError: the imitation worker failed (exit code 1): ValueError: …"``, or
``"ChildProcessError: …"`` when the row's process died), ``attempt`` (the run's folder
under ``--work-dir``, one per invocation), ``log``, ``overrides``, ``final_episodes``,
``config`` (where it could be built), ``commit``, ``dirty``, ``machine``, ``versions``,
``jobs``, ``started_at`` and ``wall_seconds``; no ``final_return``.

Rows of the ``imitation-*`` variants (the imitation library's PreferenceComparisons,
``bench/vs_imitation.py``, run by ``bench/imitation_worker.py`` in a virtual environment
of its own that the first such row makes) have the same fields, with ``versions`` those
of that environment (imitation, gymnasium, SB3, torch, …), ``peak_rss_mib`` the worker's,
``config`` the prefrl-nb config whose counterparts it ran with, and ``imitation``: the
worker's settings, the env ids it trained and was scored on (``env_note``: Hopper-v5 is
Hopper-v4 there) and its iterations.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from bench.grid import (
    GRIDS,
    VARIANTS,
    GridError,
    Row,
    Variant,
    build_row_config,
    done_keys,
    expand,
    row_key,
    validate,
    variant_named,
)
from bench.results import REPO, append_row, check_settings, commit, machine, read_rows, row_lock
from bench.results import versions as package_versions

os.environ.setdefault("MUJOCO_GL", "egl")

RESULTS_DIR = REPO / "docs" / "results"
WORK_DIR = REPO / "runs" / "reproduce"
SCHEMA = 1
"""Version of the row format (the module docstring); bumped when a field changes meaning."""

STALL_TIMEOUT = 900.0
"""Seconds a session may go without a new step or label before its row is given up."""

# Exit codes of a row process that ran nothing.
_BUSY, _DONE = 3, 4


# --------------------------------------------------------------------------- one row
def run_row(row: Row, *, final_episodes: int, overrides: dict[str, Any], out: Path,
            jobs: int = 1) -> dict[str, Any]:
    """Train one row and measure it; the returned dict is the row's line.

    Args:
        row: What to run.
        final_episodes: Episodes of the final deterministic evaluation.
        overrides: ``Config`` fields set for every row (``--set``).
        out: Folder for the session's database and checkpoints.
        jobs: Rows running at once on this machine (recorded: it changes the timings).
    """
    import torch

    from bench.memory import PeakMemory

    torch.set_num_threads(1)
    started = datetime.datetime.now(datetime.timezone.utc)
    provenance = {**commit(), "machine": machine(), "versions": package_versions()}
    train, task = build_row_config(row, overrides)
    t0 = time.monotonic()
    memory = PeakMemory()
    v = variant_named(row.variant)
    if v.kind == "random":
        measured = _run_random(train, final_episodes)
    elif v.is_baseline:
        measured = _run_baseline(v, train, final_episodes)
    elif v.kind == "imitation":
        # Its worker's own peak memory and package versions replace this process's.
        measured = _run_imitation(row, v, train, final_episodes, out)
    else:
        measured = _run_session(train, task, final_episodes, out)
    peaks = memory.stop()
    return {
        "schema": SCHEMA, "env": row.env, "steps": row.steps, "labels": row.labels,
        "seed": row.seed, "variant": row.variant, **peaks, **provenance,
        **measured, "final_episodes": final_episodes, "eval_episodes": train.eval_episodes,
        # A session's evaluations during training run on its own env (prefrl_nb.rl.agent), so a
        # variant that changes the env has its curve there; the final return is standard.
        "curve_on": "standard" if train.env_kwargs == task.env_kwargs else "training env",
        "wall_seconds": round(time.monotonic() - t0, 1),
        "overrides": overrides, "config": train.to_dict(), "jobs": jobs,
        "started_at": started.isoformat(timespec="seconds"),
    }


def _run_baseline(v: Variant, config: Any, final_episodes: int) -> dict[str, Any]:
    from bench.baselines import train_baseline

    hp = v.ppo_hyperparameters(config.env_id)
    print(f"progress: training {v.name} on the true reward", flush=True)
    t0 = time.monotonic()
    run = train_baseline(config, hyperparameters=hp, final_episodes=final_episodes)
    return {
        "final_return": run.final_return, "eval_curve": [list(p) for p in run.eval_returns],
        "labels_used": 0, "timesteps": config.total_timesteps,
        "train_seconds": round(time.monotonic() - t0, 1),
        "hyperparameters": run.hyperparameters,
    }


def _run_random(config: Any, final_episodes: int) -> dict[str, Any]:
    from bench.baselines import random_policy_return

    t0 = time.monotonic()
    final = random_policy_return(config, final_episodes=final_episodes)
    return {"final_return": final, "eval_curve": [], "labels_used": 0, "timesteps": 0,
            "train_seconds": round(time.monotonic() - t0, 1)}


def _run_imitation(row: Row, v: Variant, config: Any, final_episodes: int,
                   out: Path) -> dict[str, Any]:
    from bench.vs_imitation import measured_fields, run_worker, worker_spec
    from prefrl_nb.envs.make import default_segment_length, make_env

    # The session's own fragment length, unless --set segment_length gives one.
    probe = make_env(config)
    segment_length = config.segment_length or default_segment_length(probe)
    probe.close()
    out.mkdir(parents=True, exist_ok=True)
    spec = worker_spec(row, v, config, segment_length=segment_length,
                       final_episodes=final_episodes, out=out)
    print(f"progress: imitation {v.imitation_setting} on {spec['train_env']}, fragments of "
          f"{segment_length} steps", flush=True)
    return measured_fields(run_worker(spec), spec)


def _run_session(config: Any, task: Any, final_episodes: int, out: Path) -> dict[str, Any]:
    from bench.session_wait import wait_until_finished
    from prefrl_nb.rl.evaluation import evaluate_saved_policy
    from prefrl_nb.session.acting import RETURN_STATS_KEY
    from prefrl_nb.teachers import PerfectTeacher
    from prefrl_nb.workbench import Workbench

    out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    def report(s: Any) -> None:
        print(f"progress: {s.timesteps}/{s.total_timesteps} steps, {s.labels}/"
              f"{s.label_budget} labels, {s.fps:.0f} steps/s", flush=True)

    with Workbench(config, out / "session.sqlite") as wb:
        wb.start()
        wb.teach(PerfectTeacher(seed=config.seed))
        # Raises with the session's error if it fails, stops, or stalls (a lockstep fit
        # of 1,400 labels takes well under a minute on the standard machine).
        status = wait_until_finished(wb, stall_timeout=STALL_TIMEOUT, poll=30.0,
                                     on_poll=report)
        wb.stop()
        train_seconds = time.monotonic() - t0
        history = wb.history()
        scale = wb.db.get_meta(RETURN_STATS_KEY) or {}
        segment_length = wb.segment_length
        final = evaluate_saved_policy(config, wb.checkpoints.require_policy(),
                                      episodes=final_episodes, task=task)
    fit = status.fit
    return {
        "final_return": final,
        # Whether the agent's reward was scaled at the end (Config.scale_agent_reward).
        "agent_reward_scaled": bool(scale.get("scaling", False)),
        # The lowest r̂_abs the agent's reward was given, before any floor (None: no
        # failure reached it): whether a floor of B bound (Config.agent_absorbing_floor).
        "lowest_absorbing_value": scale.get("lowest_absorbing"),
        "segment_length_used": segment_length,
        "eval_curve": [list(p) for p in history.eval_returns],
        "labels_used": status.labels, "timesteps": status.timesteps,
        "train_seconds": round(train_seconds, 1),
        "reward_model": None if fit is None else {
            "val_accuracy": fit.val_accuracy, "return_correlation": fit.return_correlation},
        "true_pred_correlation": status.true_pred_correlation,
        # Every fit of the run: how many, their epochs and seconds summed (what the
        # agent waits for in lockstep; Config.lockstep_early_stopping).
        "fits": {"count": len(history.fits),
                 "epochs": sum(r.epochs for _, r in history.fits),
                 "seconds": round(sum(r.seconds for _, r in history.fits), 1)},
    }


def crash_row(row: Row, spec: dict[str, Any], error: str, *, started: datetime.datetime,
              wall_seconds: float) -> dict[str, Any]:
    """The line of a run that crashed: what identifies it, and its error.

    Args:
        row: The run.
        spec: What its process was given (``run_grid``).
        error: ``"<type>: <message>"``.
        started: When the run started (UTC).
        wall_seconds: How long it ran before it crashed.
    """
    line: dict[str, Any] = {
        "schema": SCHEMA, "env": row.env, "steps": row.steps, "labels": row.labels,
        "seed": row.seed, "variant": row.variant, "error": error,
        "attempt": Path(spec["out"]).name, "log": str(Path(spec["out"]) / "log.txt"),
        "overrides": spec["overrides"], "final_episodes": spec["final_episodes"],
    }
    try:
        line["config"] = build_row_config(row, spec["overrides"])[0].to_dict()
    except Exception:  # noqa: BLE001 - a config that cannot be built is what crashed
        pass
    return {**line, **commit(), "machine": machine(), "versions": package_versions(),
            "jobs": spec["jobs"], "started_at": started.isoformat(timespec="seconds"),
            "wall_seconds": round(wall_seconds, 1)}


def error_text(err: BaseException) -> str:
    """``"<type>: <message>"``, the message on one line."""
    message = " ".join(str(err).split())
    return f"{type(err).__name__}: {message}" if message else type(err).__name__


def row_main(spec_json: str) -> int:
    """Entry of a row process: run the row unless it is done or running elsewhere.

    A run that raises writes its crash's line (:func:`crash_row`) and re-raises, so its
    log ends with the traceback; one that is interrupted writes none.
    """
    spec = json.loads(spec_json)
    row, results = Row(**spec["row"]), Path(spec["results"])
    with row_lock(results, row) as mine:
        if not mine:
            return _BUSY
        if row.key in done_keys(read_rows(results),
                                with_crashes=not spec.get("retry_crashed", False)):
            return _DONE
        started = datetime.datetime.now(datetime.timezone.utc)
        t0 = time.monotonic()
        try:
            line = run_row(row, final_episodes=spec["final_episodes"],
                           overrides=spec["overrides"], out=Path(spec["out"]),
                           jobs=spec["jobs"])
        except Exception as err:
            append_row(results, crash_row(row, spec, error_text(err), started=started,
                                          wall_seconds=time.monotonic() - t0))
            raise
        append_row(results, line)
    print(f"progress: done, final return {line['final_return']:.1f}", flush=True)
    return 0


# --------------------------------------------------------------------------- the grid
@dataclass
class _Running:
    row: Row
    proc: subprocess.Popen[bytes]
    log: Path
    log_file: IO[bytes]
    number: int
    spec: dict[str, Any]
    """What its process was given."""
    t0: float = field(default_factory=time.monotonic)
    started: datetime.datetime = field(
        default_factory=lambda: datetime.datetime.now(datetime.timezone.utc))


def run_grid(
    rows: Sequence[Row], results: Path, *, jobs: int = 1, final_episodes: int = 10,
    overrides: dict[str, Any] | None = None, work_dir: Path = WORK_DIR,
    progress_every: float = 60.0, retry_crashed: bool = False,
) -> dict[str, Any]:
    """Run the rows not yet in ``results``, ``jobs`` at a time, each in its own process.

    A row that crashes appends its crash's line (:func:`crash_row`): its process does when
    the run raises, this runner when the process dies without having written one.

    Args:
        retry_crashed: Run rows whose only line is a crash again (the crash's line stays).

    Returns:
        Counts of rows run, skipped and failed, and the failures' logs.
    """
    overrides = overrides or {}
    # Row processes run in the repository root: hand them absolute paths.
    results, work_dir = results.resolve(), work_dir.resolve()
    settings = {"overrides": overrides, "final_episodes": final_episodes}
    existing = read_rows(results)
    check_settings(existing, settings, results)
    done = done_keys(existing, with_crashes=not retry_crashed)
    todo = [r for r in rows if r.key not in done]
    print(f"{results}: {len(rows)} rows, {len(rows) - len(todo)} done already, "
          f"{len(todo)} to run, {jobs} at a time", flush=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    # The row processes import this checkout's code, whatever is installed.
    path = [str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join(path)}
    counts: dict[str, Any] = {"ran": 0, "skipped": len(rows) - len(todo), "failed": []}
    running: list[_Running] = []
    pending = list(enumerate(todo, 1))
    last_report = time.monotonic()
    previous = None
    if threading.current_thread() is threading.main_thread():
        # A runner stopped with `kill` stops its rows too (Ctrl-C reaches them directly).
        previous = signal.signal(signal.SIGTERM, _exit_on_sigterm)
    try:
        while pending or running:
            while pending and len(running) < jobs:
                number, row = pending.pop(0)
                out = work_dir / results.stem / f"{row.slug}-{stamp}"
                out.mkdir(parents=True, exist_ok=True)
                spec = {"row": dataclasses.asdict(row), "results": str(results),
                        "final_episodes": final_episodes, "overrides": overrides,
                        "out": str(out), "jobs": jobs, "retry_crashed": retry_crashed}
                log = out / "log.txt"
                log_file = open(log, "wb")
                proc = subprocess.Popen(
                    [sys.executable, "-m", "bench.reproduce", "row", json.dumps(spec)],
                    cwd=REPO, env=env, stdin=subprocess.DEVNULL, stdout=log_file,
                    stderr=subprocess.STDOUT,
                )
                running.append(_Running(row, proc, log, log_file, number, spec))
                print(f"[{number}/{len(todo)}] start {row.describe()} (log {log})", flush=True)
            time.sleep(0.2)
            for r in [r for r in running if r.proc.poll() is not None]:
                running.remove(r)
                r.log_file.close()
                _finished(r, len(todo), results, counts)
            if running and time.monotonic() - last_report > progress_every:
                last_report = time.monotonic()
                for r in running:
                    print(f"[{r.number}/{len(todo)}] {r.row.describe()}: "
                          f"{_last_progress(r.log)} ({time.monotonic() - r.t0:.0f} s)",
                          flush=True)
    finally:
        for r in running:  # interrupted: the runs in flight write no line
            r.proc.terminate()
        for r in running:
            try:
                r.proc.wait(10)
            except subprocess.TimeoutExpired:
                r.proc.kill()
            r.log_file.close()
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return counts


def _exit_on_sigterm(signum: int, frame: Any) -> None:
    raise SystemExit(128 + signum)


def _finished(r: _Running, total: int, results: Path, counts: dict[str, Any]) -> None:
    code, head = r.proc.returncode, f"[{r.number}/{total}]"
    if code == 0:
        counts["ran"] += 1
        line = next(x for x in reversed(read_rows(results)) if row_key(x) == r.row.key)
        print(f"{head} done  {r.row.describe()}: final return {line['final_return']:.1f}, "
              f"{line['wall_seconds']:.0f} s", flush=True)
    elif code in (_BUSY, _DONE):
        counts["skipped"] += 1
        why = "running in another invocation" if code == _BUSY else "finished meanwhile"
        print(f"{head} skip  {r.row.describe()}: {why}", flush=True)
    else:
        counts["failed"].append({"row": r.row.describe(), "exit_code": code, "log": str(r.log)})
        tail = r.log.read_text(errors="replace").splitlines()[-15:]
        attempt = Path(r.spec["out"]).name
        if not any(row_key(x) == r.row.key and x.get("attempt") == attempt
                   for x in read_rows(results)):
            # The process died before it could say why (killed, out of memory, a crash of
            # the interpreter): the runner writes its crash's line.
            how = (f"killed by {signal.Signals(-code).name}" if code < 0 and
                   -code in signal.valid_signals() else f"exit code {code}")
            last = next((x.strip() for x in reversed(tail) if x.strip()), "no output")
            append_row(results, crash_row(
                r.row, r.spec, f"ChildProcessError: the row's process ended ({how}) without "
                f"writing its row; its log's last line: {last}", started=r.started,
                wall_seconds=time.monotonic() - r.t0))
        print(f"{head} FAILED {r.row.describe()} (exit code {code}), log {r.log}:\n  "
              + "\n  ".join(tail), file=sys.stderr, flush=True)


def _last_progress(log: Path) -> str:
    try:
        lines = [x for x in log.read_text(errors="replace").splitlines()
                 if x.startswith("progress: ")]
    except OSError:
        return "starting"
    return lines[-1].removeprefix("progress: ") if lines else "starting"


# --------------------------------------------------------------------------- command line
def parse_set(items: Sequence[str]) -> dict[str, Any]:
    """``NAME=VALUE`` pairs; a value is JSON if it parses (numbers, objects), else text."""
    out: dict[str, Any] = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise GridError(f"--set {item!r} must look like NAME=VALUE, e.g. n_members=5")
        try:
            out[name] = json.loads(value)
        except json.JSONDecodeError:
            out[name] = value
    return out


def parse_args(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m bench.reproduce", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("grids", help="list the named grids and the variants")
    run = sub.add_parser("run", help="run the rows of a grid not yet in its results file")
    run.add_argument("--grid", choices=sorted(GRIDS), help="a named grid (see `grids`)")
    run.add_argument("--name", help="results file docs/results/NAME.jsonl (default: the grid's "
                     "name; required with --env)")
    run.add_argument("--env", nargs="+", default=[], help="env ids, instead of --grid")
    run.add_argument("--steps", type=int, nargs="+", default=[], help="training steps, one "
                     "for all envs or one per env")
    run.add_argument("--labels", type=int, nargs="+", default=[100], help="label budgets")
    run.add_argument("--seeds", nargs="+", metavar="SEED", help="seeds, each a number or a "
                     "range, e.g. 20-24 (default: the grid's, or 0)")
    run.add_argument("--variants", nargs="+", help="variants (default: the grid's, or prefrl)")
    run.add_argument("--jobs", type=int, default=1, help="rows at once, one process each")
    run.add_argument("--eval-episodes", type=int, default=10,
                     help="episodes of the final deterministic evaluation (default 10)")
    run.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                     help="a Config field for every row, JSON value (repeatable), e.g. "
                          "--set 'algorithm_kwargs={\"n_steps\": 256}'")
    run.add_argument("--results-dir", type=Path, default=RESULTS_DIR)
    run.add_argument("--work-dir", type=Path, default=WORK_DIR,
                     help="sessions' databases and logs (default runs/reproduce)")
    run.add_argument("--progress-every", type=float, default=60.0,
                     help="seconds between progress lines of running rows")
    run.add_argument("--retry-crashed", action="store_true",
                     help="run rows whose only line is a crash again (the crash stays)")
    run.add_argument("--dry-run", action="store_true", help="list the rows to run, run none")
    rep = sub.add_parser("report", help="tables, figures and the docs section from results")
    rep.add_argument("--results-dir", type=Path, default=RESULTS_DIR)
    rep.add_argument("--docs", type=Path, default=REPO / "docs" / "benchmarks.md")
    row = sub.add_parser("row", help="run one row (used by `run`, one process per row)")
    row.add_argument("spec")
    return p.parse_args(argv)


def parse_seeds(items: Sequence[str]) -> list[int]:
    """``["20-24", "30"]`` → ``[20, 21, 22, 23, 24, 30]``: numbers and inclusive ranges,
    each seed once, in the order given."""
    seeds: list[int] = []
    for item in items:
        match = re.fullmatch(r"(\d+)(?:-(\d+))?", item.strip())
        if match is None:
            raise GridError(f"--seeds {item!r}: give numbers or ranges, e.g. 20-24 30")
        first, last = int(match[1]), int(match[2] or match[1])
        if last < first:
            raise GridError(f"--seeds {item!r}: a range runs upwards, e.g. 20-24")
        seeds += [s for s in range(first, last + 1) if s not in seeds]
    return seeds


def _grid_rows(args: argparse.Namespace) -> tuple[str, list[Row]]:
    seeds = parse_seeds(args.seeds) if args.seeds else None
    if args.grid and args.env:
        raise GridError("give --grid or --env, not both")
    if args.grid:
        g = GRIDS[args.grid]
        variants = tuple(args.variants) if args.variants else g.variants
        for v in variants:
            variant_named(v)
        return args.name or g.name, expand(g.settings, seeds or g.seeds, variants)
    if not args.env:
        raise GridError("give a named --grid (see `grids`) or --env with --steps")
    if not args.name:
        raise GridError("--name is required with --env: it names docs/results/NAME.jsonl")
    if not args.steps:
        raise GridError("--steps is required with --env, e.g. --steps 50000")
    if len(args.steps) not in (1, len(args.env)):
        raise GridError(f"--steps: give one value, or one per env ({len(args.env)})")
    steps = args.steps * len(args.env) if len(args.steps) == 1 else args.steps
    names: list[str] = args.variants or ["prefrl"]
    for v in names:
        variant_named(v)
    settings = [(e, s, tuple(args.labels)) for e, s in zip(args.env, steps, strict=True)]
    return args.name, expand(settings, seeds or [0], names)


def _list_grids() -> None:
    print("grids:")
    for g in GRIDS.values():
        print(f"  {g.name}: {g.doc}; {len(g.rows())} rows")
    print("variants:")
    for v in VARIANTS.values():
        print(f"  {v.name}: {v.doc}")


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.command == "row":
        return row_main(args.spec)
    if args.command == "grids":
        _list_grids()
        return 0
    if args.command == "report":
        from bench.report import write_report

        print(json.dumps(write_report(args.results_dir, args.docs)))
        return 0
    try:
        if not re.fullmatch(r"[A-Za-z0-9._-]+", args.name or args.grid or "x"):
            raise GridError(f"--name {args.name!r}: use letters, digits, '.', '_' or '-'")
        if args.jobs < 1 or args.eval_episodes < 1:
            raise GridError("--jobs and --eval-episodes must be at least 1")
        name, rows = _grid_rows(args)
        overrides = parse_set(args.set)
        validate(rows, overrides)
        for row in rows:
            try:
                build_row_config(row, overrides)
            except (TypeError, ValueError) as err:
                raise GridError(f"{row.describe()}: {err}") from None
        results = args.results_dir / f"{name}.jsonl"
        done = {row_key(r) for r in read_rows(results)}
        if args.dry_run:
            for row in rows:
                print(("done  " if row.key in done else "to run ") + row.describe())
            return 0
        if any(variant_named(r.variant).kind == "imitation" and r.key not in done
               for r in rows):
            from bench.vs_imitation import ensure_venv

            try:
                ensure_venv()  # once, here, rather than in the first rows at once
            except RuntimeError as err:
                raise GridError(f"cannot make imitation's virtual environment: {err}") from None
        counts = run_grid(rows, results, jobs=args.jobs, final_episodes=args.eval_episodes,
                          overrides=overrides, work_dir=args.work_dir,
                          progress_every=args.progress_every,
                          retry_crashed=args.retry_crashed)
    except GridError as err:
        print(f"bench.reproduce: error: {err}", file=sys.stderr)
        return 2
    from bench.report import summarize

    figures = [s.figures() for s in summarize(read_rows(results))]
    print(json.dumps({"results": str(results), **counts, "figures": figures}))
    return 1 if counts["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
