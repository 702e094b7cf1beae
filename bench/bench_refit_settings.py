"""A session's labels refitted offline under other reward-model settings, scored held out.

Run from the repository root::

    .venv/bin/python -m bench.bench_refit_settings runs/reproduce/<grid>/<row>/session.sqlite \
        [--settings default input-norm ...] [--epochs 60] [--folds 3]

Every setting is cross-validated on the session's answers (``analysis.cross_validate``:
each fold predicted by an ensemble fitted from scratch on the others, with the session's
own reward-model arguments, ``Workbench.reward_model_kwargs``, changed as the setting
says). It prints each setting's held-out accuracy and log loss, and last one JSON
object; each run is appended to ``docs/results/refit_settings.jsonl``. It answers "is it
the fit or the labels": if no setting predicts held-out answers much better than the
session's own, more labels of the same kind, not another fit, are what is missing.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

SETTINGS: dict[str, dict[str, Any]] = {
    # name: RewardEnsemble arguments changed from the session's
    "default": {},
    "l2-cap-1e-3": {"l2_max": 1e-3},
    "l2-fixed": {"l2_adaptive": False},
    "input-norm": {"input_norm": True},
    "input-norm-val15": {"input_norm": True, "val_fraction": 0.15},
    "input-norm-256": {"input_norm": True, "hidden_sizes": (256, 256)},
    "input-norm-lr1e-3": {"input_norm": True, "lr": 1e-3},
    "input-norm-1-member": {"input_norm": True, "n_members": 1},
    "input-norm-5-members": {"input_norm": True, "n_members": 5},
}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("session", type=Path, help="a session's database (session.sqlite)")
    parser.add_argument("--settings", nargs="+", default=list(SETTINGS), metavar="NAME",
                        help=f"settings to fit (default: all of {', '.join(SETTINGS)})")
    parser.add_argument("--epochs", type=int, default=60, help="epochs per fit")
    parser.add_argument("--folds", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0, help="seeds the split and the fits")
    parser.add_argument("--no-record", action="store_true")
    args = parser.parse_args(argv)
    unknown = [s for s in args.settings if s not in SETTINGS]
    if unknown:
        parser.error(f"unknown setting(s) {', '.join(unknown)}; choose from "
                     f"{', '.join(SETTINGS)}")
    if not args.session.exists():
        raise SystemExit(f"no session database at {args.session}: give the path of a "
                         "session.sqlite (bench.reproduce keeps them under runs/reproduce/)")

    import torch

    from bench.results import record
    from prefrl_nb.analysis import cross_validate
    from prefrl_nb.workbench import Workbench

    torch.set_num_threads(1)
    wb = Workbench.open(args.session)
    try:
        left, right, mu = wb.db.training_set()
        kwargs = wb.reward_model_kwargs()
        config = wb.config
    finally:
        wb.close()
    if len(mu) < 2 * args.folds:
        raise SystemExit(f"{args.session} has {len(mu)} answers: too few for {args.folds} "
                         "folds")
    print(f"{config.env_id}, seed {config.seed}: {len(mu)} answers, {args.folds} folds, "
          f"{args.epochs} epochs a fit")
    print(f"{'setting':<24}{'accuracy':>9}{'log loss':>10}{'seconds':>9}")
    results = {}
    for name in args.settings:
        t0 = time.monotonic()
        cv = cross_validate({**kwargs, **SETTINGS[name]}, left, right, mu, folds=args.folds,
                            epochs=args.epochs, seed=args.seed)
        seconds = time.monotonic() - t0
        results[name] = {"accuracy": round(cv.accuracy, 4), "log_loss": round(cv.log_loss, 4),
                         "seconds": round(seconds, 1)}
        print(f"{name:<24}{cv.accuracy:>9.3f}{cv.log_loss:>10.3f}{seconds:>9.0f}", flush=True)
    summary = {
        "session": str(args.session), "env": config.env_id, "seed": config.seed,
        "answers": len(mu), "folds": args.folds, "epochs": args.epochs,
        "split_seed": args.seed, "settings": results,
    }
    if not args.no_record:
        record("refit_settings", summary)
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
