"""``prefrl-nb run``: a headless session with a synthetic teacher, and its report.

Example::

    prefrl-nb run CartPole-v1 --teacher perfect --labels 100 --timesteps 50000 \\
        --seed 0 --out runs/cartpole --baseline
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
import time
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, get_args

from prefrl_nb.config import ALGORITHMS, QuerySelection, Termination

if TYPE_CHECKING:
    from prefrl_nb.teachers.simulated import SimulatedTeacher


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="prefrl-nb", description="Deep RL from human preferences, in a notebook or headless."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    run = sub.add_parser("run", help="run a headless session with a synthetic teacher")
    run.add_argument("env_id", help="gymnasium env id, e.g. CartPole-v1 or Hopper-v5")
    run.add_argument("--teacher", default="perfect", metavar="SPEC",
                     help="synthetic teacher: a kind (perfect, boltzmann, stochastic, myopic, "
                          "mistake, skip, equal), then its parameters after a colon, e.g. "
                          "mistake:eps=0.1 or myopic:gamma=0.9,seed=3, as PREFRL_AUTO_TEACHER "
                          "takes it (default: perfect; seeded with --seed unless the spec "
                          "gives seed=)")
    run.add_argument("--teacher-param", action="append", default=[], metavar="NAME=VALUE",
                     help="a parameter of --teacher, written apart: --teacher mistake "
                          "--teacher-param eps=0.1 is --teacher mistake:eps=0.1 (repeatable)")
    run.add_argument("--labels", type=int, default=100, help="label budget (default 100)")
    run.add_argument("--timesteps", type=int, default=50_000, help="RL timesteps (default 50k)")
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--algorithm", default="ppo", choices=ALGORITHMS)
    run.add_argument("--segment-length", type=int, default=None)
    run.add_argument("--selection", default="disagreement", choices=get_args(QuerySelection))
    run.add_argument("--termination", default="absorb", choices=get_args(Termination))
    run.add_argument("--out", type=Path, required=True, help="output folder")
    run.add_argument("--db", default=None, metavar="PATH_OR_URL",
                     help="the session's database: a file (default: OUT/session.sqlite), or "
                          "a session on a PostgreSQL server that others join to label, "
                          "postgresql://user:password@host/dbname?session=NAME")
    run.add_argument("--baseline", action="store_true",
                     help="also train on the true reward with the same settings and report "
                          "the ratio")
    run.add_argument("--no-task-defaults", action="store_true",
                     help="the same defaults on every task: no setting chosen by the task "
                          "(e.g. HalfCheetah's zoo-tuned agent; prefrl_nb.task_defaults)")
    run.add_argument("--no-progress", action="store_true", help="no progress bar")
    run.add_argument("--tensorboard", type=Path, default=None, metavar="DIR",
                     help="write TensorBoard runs to DIR/<out folder name>/session (and "
                          "/baseline with --baseline)")
    labellers = sub.add_parser(
        "labellers", help="labellers of a session on a PostgreSQL server (roles of their own)")
    what = labellers.add_subparsers(dest="action", required=True)
    add = what.add_parser(
        "add", help="create a labeller's role (it may read the session and answer under its "
                    "own name only) and print the URL to hand out")
    add.add_argument("url", help="the session, postgresql://owner@host/dbname?session=NAME, "
                                 "as a user who may create roles")
    add.add_argument("name", help="the labeller's name: answers are stored as human:NAME")
    add.add_argument("--password", default=None,
                     help="the role's password (default: a new random one)")
    return parser.parse_args(argv)


def add_labeller_command(args: argparse.Namespace) -> int:
    """``prefrl-nb labellers add URL NAME``: print the labeller's URL."""
    from prefrl_nb.data.errors import DatabaseError
    from prefrl_nb.data.roles import add_labeller
    from prefrl_nb.data.store import PreferenceDB

    try:
        with PreferenceDB(args.url, create=False) as db:
            labeller, url = add_labeller(db, args.name, args.password)
    except (ValueError, DatabaseError, ImportError) as err:
        print(f"prefrl-nb: error: {err}", file=sys.stderr)
        return 2
    print(f"{labeller} may now join the session; hand out this URL (it holds the password):",
          file=sys.stderr)
    print(url)
    return 0


def teacher_spec(teacher: str, params: Sequence[str] = ()) -> str:
    """The one teacher spec that ``--teacher`` and its ``--teacher-param`` values write.

    >>> teacher_spec("mistake", ["eps=0.1"])
    'mistake:eps=0.1'
    >>> teacher_spec("myopic:gamma=0.9", ["seed=3"])
    'myopic:gamma=0.9,seed=3'
    """
    kind, _, written = teacher.partition(":")
    parts = [p.strip() for p in (written, *params) if p.strip()]
    return kind + (":" + ",".join(parts) if parts else "")


def teacher_from_args(args: argparse.Namespace) -> SimulatedTeacher:
    """The synthetic teacher that ``--teacher`` (and ``--teacher-param``) name, seeded with
    ``--seed`` unless the spec gives its own seed.

    Raises:
        ValueError: the spec is not one :func:`prefrl_nb.teachers.spec.teacher_from_spec`
            accepts; the message says what to write instead.
    """
    from prefrl_nb.teachers.spec import teacher_from_spec

    return teacher_from_spec(teacher_spec(args.teacher, args.teacher_param), seed=args.seed)


def config_from_args(args: argparse.Namespace) -> Any:
    """The session's ``Config`` from the ``run`` command's arguments."""
    from prefrl_nb.config import Config

    return Config(
        env_id=args.env_id, total_timesteps=args.timesteps, label_budget=args.labels,
        seed=args.seed, algorithm=args.algorithm, segment_length=args.segment_length,
        query_selection=args.selection, termination=args.termination, render_clips=False,
        tensorboard_log=None if args.tensorboard is None
        else str(args.tensorboard / args.out.resolve().name),
        task_defaults=not args.no_task_defaults,
    )


def task_default_lines(config: Any) -> list[str]:
    """What the task changed from the defaults every task has, a line per rule taken."""
    from prefrl_nb.task_defaults import rules_taken

    return [f"{config.env_id}: {rule.what} (chosen by the task, rule {rule.name!r}; "
            "--no-task-defaults for the same defaults on every task)"
            for rule in rules_taken(config)]


def run_session(
    config: Any, teacher: Any, out: Path, *, baseline: bool = False, progress: bool = True,
    eval_episodes: int = 5, stall_timeout: float | None = None, db: str | None = None,
) -> dict[str, Any]:
    """Run a whole session with ``teacher`` answering, then write the report to ``out``.

    Args:
        db: The session's database, a path or a PostgreSQL URL (default
            ``out/session.sqlite``); it must not hold a session yet.
        stall_timeout: Give up when neither the steps nor the labels moved for this many
            seconds (benchmarks); None: wait as long as it takes (a person labelling).

    Returns:
        The metrics written to ``out/metrics.json``.

    Raises:
        WorkbenchError: a worker failed, or the session stalled past ``stall_timeout``.
    """
    from tqdm import tqdm

    from prefrl_nb.data.postgres import is_url
    from prefrl_nb.rl.agent import rollout_steps
    from prefrl_nb.rl.baseline import train_on_true_reward
    from prefrl_nb.workbench import Workbench, WorkbenchError

    out.mkdir(parents=True, exist_ok=True)
    db_path: str | Path = (db if db is not None and is_url(db)
                           else Path(db or out / "session.sqlite"))
    if isinstance(db_path, Path) and db_path.exists():
        raise FileExistsError(f"{db_path} exists: choose a new --out folder (or --db) or "
                              "delete it")
    t0 = time.monotonic()
    with Workbench(config, db_path) as wb:  # a bad env or setting raises here, before the bar
        # An on-policy agent trains whole rollouts: a shorter budget still takes one.
        steps = max(config.total_timesteps, rollout_steps(config) or 0)
        if steps > config.total_timesteps:
            print(f"note: --timesteps {config.total_timesteps:,} is less than one rollout of "
                  f"{config.algorithm.upper()} ({steps:,} steps), which is trained whole: the "
                  f"agent will take {steps:,} steps", file=sys.stderr)
        bar = tqdm(total=steps, unit="step", disable=not progress,
                   desc=f"{config.env_id} on r̂", dynamic_ncols=True)
        try:
            with warnings.catch_warnings():  # said above, in the command line's words
                warnings.filterwarnings("ignore", message=r"Config\(total_timesteps=")
                wb.start()
            wb.teach(teacher)
            last, since = None, time.monotonic()
            while not wb.wait(finished=True, timeout=0.5, progress=False):  # a worker's error
                s = wb.status()
                if s.phase in ("stopped", "error"):
                    break
                if (s.timesteps, s.labels) != last:
                    last, since = (s.timesteps, s.labels), time.monotonic()
                elif stall_timeout is not None and time.monotonic() - since > stall_timeout:
                    raise WorkbenchError(
                        f"the session made no progress for {stall_timeout:.0f} s (phase "
                        f"{s.phase!r}, {s.timesteps} steps, {s.labels} labels; error: "
                        f"{s.error})")
                bar.n = s.timesteps
                bar.set_postfix(labels=f"{s.labels}/{s.label_budget}", fps=f"{s.fps:.0f}",
                                ret=f"{s.last_true_return or 0:.0f}", refresh=False)
                bar.refresh()
            bar.n = wb.status().timesteps
        finally:  # the bar's line ends before any error is printed below it
            bar.close()
        wb.stop()
        seconds = time.monotonic() - t0
        history = wb.history()
        status = wb.status()
        final = wb.evaluate(episodes=eval_episodes)
    metrics: dict[str, Any] = {
        "env_id": config.env_id, "algorithm": config.algorithm, "seed": config.seed,
        "timesteps": status.timesteps, "labels": status.labels, "label_budget": config.label_budget,
        "teacher": teacher.labeller, "seconds": seconds,
        "final_eval_return": final,
        "returns": [list(x) for x in history.returns],
        "eval_returns": [list(x) for x in history.eval_returns],
        "labels_over_time": [list(x) for x in history.labels],
        "fits": [{"labels": n, **_report_dict(r)} for n, r in history.fits],
        "true_pred_correlation": status.true_pred_correlation,
    }
    if baseline:
        t1 = time.monotonic()
        base = train_on_true_reward(
            config, final_episodes=eval_episodes, progress=progress,
            tensorboard=None if config.tensorboard_log is None
            else Path(config.tensorboard_log) / "baseline")
        metrics["baseline"] = {
            "returns": [list(x) for x in base.returns], "final_eval_return": base.final_return,
            "eval_returns": [list(x) for x in base.eval_returns],
            "seconds": time.monotonic() - t1,
        }
        metrics["return_ratio"] = _ratio(final, base.final_return)
    _write_report(out, metrics)
    return metrics


def _ratio(a: float | None, b: float | None) -> float | None:
    """``a / b``, where it means "this share of the baseline": None unless the baseline's
    return is positive (Pendulum's are negative: −1,351 ÷ −1,130 read as 1.2, better)."""
    if a is None or b is None or b <= 0:
        return None
    return a / b


def _report_dict(report: Any) -> dict[str, Any]:
    return {
        "train_loss": report.train_loss, "val_loss": report.val_loss,
        "val_accuracy": report.val_accuracy, "l2": list(report.l2),
        "return_correlation": report.return_correlation, "timesteps": report.timesteps,
    }


def _write_report(out: Path, metrics: dict[str, Any]) -> None:
    (out / "metrics.json").write_text(json.dumps(metrics, indent=1))
    with open(out / "returns.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["source", "timestep", "true_return"])
        for t, r in metrics["returns"]:
            w.writerow(["preferences", t, r])
        for t, r in metrics.get("baseline", {}).get("returns", []):
            w.writerow(["baseline", t, r])
    with open(out / "labels.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["timestep", "labels"])
        w.writerows(metrics["labels_over_time"])
    with open(out / "fits.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["labels", "train_loss", "val_loss", "val_accuracy", "return_correlation"])
        for fit in metrics["fits"]:
            w.writerow([fit["labels"], fit["train_loss"], fit["val_loss"], fit["val_accuracy"],
                        fit["return_correlation"]])
    from prefrl_nb.ui.plots import report_figure

    fig = report_figure(metrics)
    fig.savefig(out / "curves.png", dpi=100)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv)
    if args.command == "labellers":
        return add_labeller_command(args)
    from prefrl_nb.data.errors import DatabaseError
    from prefrl_nb.envs.make import UnsupportedEnvError

    try:
        teacher = teacher_from_args(args)
        config = config_from_args(args)
        for line in task_default_lines(config):
            print(line)
        metrics = run_session(config, teacher, args.out, baseline=args.baseline,
                              progress=not args.no_progress, db=args.db)
    except (ValueError, UnsupportedEnvError, FileExistsError, ImportError,
            DatabaseError) as err:
        print(f"prefrl-nb: error: {err}", file=sys.stderr)
        return 2
    print(f"final true return (deterministic eval): {metrics['final_eval_return']:.1f}")
    if "baseline" in metrics:
        ratio = metrics["return_ratio"]
        print(f"baseline on the true reward: {metrics['baseline']['final_eval_return']:.1f}; "
              + (f"ratio {ratio:.3f}" if ratio is not None else
                 "no ratio: the baseline's return is not positive (compare the returns)"))
    print(f"report: {args.out / 'metrics.json'}, {args.out / 'curves.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
