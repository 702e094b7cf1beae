"""What one CNN reward fit costs on an Atari game, and what it learns.

Plays the game with uniformly random actions through the session's own env and rollout
buffer, cuts 25-step segments as the session does, labels ``--labels`` pairs with the
perfect teacher (the game's score) into a session database, and fits the reward model as
the fit process does (:func:`prefrl_nb.session.fit_process.fit_from_state`: read the
labels from the database, fit, state back): a first fit on the first ``--initial`` labels
(the initial batch, in full, as the agent waits for it) and then warm refits as labels
arrive, every ``--step`` labels up to ``--labels``, with early stopping as beside a running
agent; or, with ``--pace``, at a person's pace: each refit on the labels answered while the
last one ran, so that a cheaper refit runs more often. Each variant (``--variant``) runs the
same labels, in this process, one after the other; CPU seconds are this process's (one
torch thread), which other work on the machine moves far less than wall time (though by up
to a third on a loaded two-core machine: memory and caches are shared).

Besides the fit's own held-out accuracy (each member on its 1/e of the labels), every fit
is scored on ``--test-pairs`` fresh pairs of fresh segments from the same play: accuracy on
the non-tied ones and the correlation of predicted and true segment returns.

Usage::

    python -m bench.bench_pixel_fit ALE/Pong-v5 --variant paper --variant fast

The last line printed is one JSON object with every figure; with ``--record`` it is also
appended to ``docs/results/pixel_fit.jsonl``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results" / "pixel_fit.jsonl"

VARIANTS: dict[str, dict[str, Any]] = {
    # The fit as it was: the paper's net, batches of 64, every member evaluated on its
    # training pairs after every epoch, the session's epochs (fit_epochs) with a patience
    # of 5 in refits.
    "paper": {"cnn": "paper", "evaluate_train": True, "batch_size": 64},
    # One epoch each, to price an epoch of the paper's fit where its whole schedule would
    # take too long to run here.
    "paper-1epoch": {"cnn": "paper", "evaluate_train": True, "batch_size": 64, "epochs": 1,
                     "refit_epochs": 1},
    "small": {"cnn": "small", "evaluate_train": True, "batch_size": 64},
    "small-batchloss": {"cnn": "small", "evaluate_train": False, "batch_size": 64},
    "small-fast": {"cnn": "small", "evaluate_train": False, "batch_size": 64, "epochs": 20,
                   "refit_epochs": 8, "patience": 1},
    "paper-fast": {"cnn": "paper", "evaluate_train": False, "batch_size": 64, "epochs": 20,
                   "refit_epochs": 8, "patience": 1},
    # small-fast with the fit process's FrameCache: segments decoded once and kept as the
    # fit's tensors, the return correlation on at most 128 of them.
    "small-fast-cache": {"cnn": "small", "evaluate_train": False, "batch_size": 64,
                         "epochs": 20, "refit_epochs": 8, "patience": 1, "cache": True},
    # What a session does now: Config's defaults (batches of 8), the fit process's cache
    # and its schedule (IMAGE_FIT_EPOCHS, IMAGE_REFIT_EPOCHS, IMAGE_REFIT_PATIENCE); rows
    # say which CNN that was ("resolved").
    "session": {"cache": True},
    "session-paper": {"cnn": "paper", "cache": True},
    "session-small": {"cnn": "small", "cache": True},
    # The session's refits before they were capped: every epoch a pass over all of each
    # member's pairs, the held-out loss on all its held-out ones.
    "session-paper-all": {"cnn": "paper", "cache": True, "refit_pairs": (None, None)},
    "session-small-all": {"cnn": "small", "cache": True, "refit_pairs": (None, None)},
    # Other caps on the refits (training pairs an epoch, held-out pairs).
    "session-paper-32": {"cnn": "paper", "cache": True, "refit_pairs": (32, 32)},
    "session-paper-128": {"cnn": "paper", "cache": True, "refit_pairs": (128, 64)},
}
"""Named settings: ``RewardEnsemble`` arguments, and the epochs of the first fit and of
each refit (None: the session's :func:`~prefrl_nb.session.fit_process.fit_epochs`) and the
refits' patience (the session's ``Config.fit_patience`` when not given)."""
_FIT_KEYS = ("epochs", "refit_epochs", "patience", "cache", "refit_pairs")


def play_segments(env_id: str, n: int, seed: int, steps_per_segment: int = 25) -> Any:
    """``n`` segments cut as a session cuts them from random play, ``steps_per_segment``
    steps of play per segment cut (so that segments overlap little), in batches of 20."""
    from prefrl_nb import Config
    from prefrl_nb.envs.make import ATARI_SEGMENT_LENGTH, make_env
    from prefrl_nb.envs.session_env import step_nbytes
    from prefrl_nb.rl.agent import build_vec_env, make_rollout_buffer

    cfg = Config(env_id=env_id, seed=seed)
    probe = make_env(cfg)
    probe.reset(seed=seed)
    buffer = make_rollout_buffer(cfg, ATARI_SEGMENT_LENGTH, step_nbytes(probe), image=True)
    probe.close()
    venv, env = build_vec_env(cfg, buffer)
    env.reset()
    rng = np.random.default_rng(seed)
    n_actions = int(env.action_space.n)  # type: ignore[attr-defined]
    done, batch = 0, 20
    while done < n:
        for _ in range(batch * steps_per_segment):
            env.step(rng.integers(0, n_actions, (1,)))
        out = buffer.sample(min(batch, n - done), ATARI_SEGMENT_LENGTH, rng)
        done += len(out)
        yield out
    venv.close()


def slim(seg: Any) -> Any:
    """What scoring a segment needs: observations, actions, true rewards."""
    from prefrl_nb.data.segments import Segment

    return Segment(obs=seg.obs, actions=seg.actions, next_obs=seg.obs,
                   true_rewards=seg.true_rewards)


def test_scores(ensemble: Any, segments: list[Any]) -> dict[str, Any]:
    """Accuracy on the non-tied consecutive pairs of ``segments`` and the correlation of
    predicted with true returns over all of them."""
    from prefrl_nb.reward.stats import correlation

    predicted = np.concatenate([
        ensemble.segment_scores(np.stack([s.obs for s in part]),
                                np.stack([s.actions for s in part]))[1]
        for part in (segments[i:i + 50] for i in range(0, len(segments), 50))])
    true = np.array([s.true_return for s in segments])
    d_pred, d_true = predicted[0::2] - predicted[1::2], true[0::2] - true[1::2]
    decided = d_true != 0
    acc = float(np.mean(np.sign(d_pred[decided]) == np.sign(d_true[decided])))
    corr = correlation(predicted, true, min_points=2)
    return {"test_accuracy": round(acc, 3), "test_pairs_decided": int(decided.sum()),
            "test_correlation": None if corr is None else round(float(corr), 3)}


def run_variant(name: str, args: argparse.Namespace, segments_db: Path, labels: list[Any],
                test: list[Any]) -> dict[str, Any]:
    """Fit as a session does on ``labels`` (left id, right id, label) arriving in steps."""
    import shutil

    import torch

    from prefrl_nb import Config
    from prefrl_nb.data.segments import Comparison
    from prefrl_nb.data.store import PreferenceDB
    from prefrl_nb.envs.make import make_env
    from prefrl_nb.reward.ensemble import RewardEnsemble
    from prefrl_nb.reward.settings import ensemble_kwargs
    from prefrl_nb.session.fit_process import (
        IMAGE_REFIT_HELD_OUT,
        IMAGE_REFIT_PAIRS,
        FrameCache,
        fit_from_state,
    )

    settings = VARIANTS[name]
    cfg = Config(env_id=args.env_id, seed=args.seed, device="cpu")
    env = make_env(cfg)
    kwargs = ensemble_kwargs(cfg, env.observation_space, env.action_space, False)
    env.close()
    kwargs.update({k: v for k, v in settings.items() if k not in _FIT_KEYS})
    if args.lr is not None:
        kwargs["lr"] = args.lr
    torch.manual_seed(0)
    path = Path(tempfile.mkdtemp()) / "fit.sqlite"
    shutil.copy(segments_db, path)
    ensemble = RewardEnsemble(**kwargs)
    fitter = RewardEnsemble(**kwargs)  # the fit process's own
    cache = None if not settings.get("cache") else FrameCache(
        *settings.get("refit_pairs", (IMAGE_REFIT_PAIRS, IMAGE_REFIT_HELD_OUT)))
    rng = np.random.default_rng(args.seed)
    fits = []
    done = 0
    # As the session: the initial batch fitted in full, then a refit per --step labels, or
    # with --pace a refit as soon as the last one ends, on the labels answered meanwhile.
    n, first = args.initial, True
    while True:
        with PreferenceDB(str(path), verify=False) as db:
            db.add_comparisons([Comparison(left, right, label, "teacher:perfect", time.time())
                                for left, right, label in labels[done:n]])
        done = n
        patience = None if first else settings.get("patience", cfg.fit_patience)
        epochs = settings.get("epochs" if first else "refit_epochs")
        with PreferenceDB(str(path), verify=False) as db:  # as the fit process reads it
            c0, t0 = time.process_time(), time.perf_counter()
            result = fit_from_state(fitter, db, False, ensemble.state_dict(),
                                    rng.bit_generator.state, None, patience, epochs=epochs,
                                    cache=cache)
            cpu, wall = time.process_time() - c0, time.perf_counter() - t0
        assert result is not None
        ensemble.load_state_dict(result.state)
        rng.bit_generator.state = result.rng_state
        r = result.report
        fits.append({
            "labels": n, "cpu_seconds": round(cpu, 2), "wall_seconds": round(wall, 2),
            "epochs": r.epochs, "cpu_seconds_per_epoch": round(cpu / r.epochs, 2),
            "val_accuracy": round(r.val_accuracy, 3),
            "return_correlation": None if r.return_correlation is None
            else round(r.return_correlation, 3),
            **test_scores(ensemble, test),
        })
        print(f"{name}: {fits[-1]}", flush=True)
        if n >= args.labels:
            break
        step = args.step if args.pace is None else max(1, math.floor(cpu / args.pace))
        n, first = min(args.labels, n + step), False
    from prefrl_nb.session import fit_process

    resolved = {"cnn": fitter.cnn, "batch_size": fitter.batch_size, "lr": fitter.lr,
                "evaluate_train": fitter.fitting.evaluate_train,
                "image_fit_epochs": fit_process.IMAGE_FIT_EPOCHS,
                "image_refit_epochs": fit_process.IMAGE_REFIT_EPOCHS,
                "image_refit_patience": fit_process.IMAGE_REFIT_PATIENCE,
                "refit_pairs": None if cache is None else cache.refit_pairs,
                "refit_held_out": None if cache is None else cache.refit_held_out}
    return {"variant": name, "settings": settings, "resolved": resolved, "fits": fits,
            "cpu_seconds_last": fits[-1]["cpu_seconds"],
            "test_accuracy_last": fits[-1]["test_accuracy"],
            "test_correlation_last": fits[-1]["test_correlation"],
            "cpu_seconds_total": round(sum(f["cpu_seconds"] for f in fits), 1)}


def main() -> None:
    import torch

    torch.set_num_threads(1)
    p = argparse.ArgumentParser()
    p.add_argument("env_id", nargs="?", default="ALE/Pong-v5")
    p.add_argument("--labels", type=int, default=200)
    p.add_argument("--initial", type=int, default=50)
    p.add_argument("--step", type=int, default=50)
    p.add_argument("--pace", type=float, default=None, metavar="SECONDS",
                   help="instead of --step: a label every SECONDS of the fit's CPU time (a "
                        "person answering while the fit process refits on a core of its "
                        "own); each refit starts when the last ends, on the labels "
                        "answered meanwhile (at least one)")
    p.add_argument("--test-pairs", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--variant", action="append", choices=sorted(VARIANTS))
    p.add_argument("--lr", type=float, default=None, help="the reward model's learning rate")
    p.add_argument("--record", action="store_true", help="append to pixel_fit.jsonl")
    args = p.parse_args()
    variants = args.variant or ["paper"]

    from bench.results import append_row, commit, machine, versions

    load = machine()
    from prefrl_nb.data.store import PreferenceDB
    from prefrl_nb.teachers import PerfectTeacher

    t0 = time.perf_counter()
    segments_db = Path(tempfile.mkdtemp()) / "segments.sqlite"
    teacher = PerfectTeacher()
    labels: list[Any] = []
    test: list[Any] = []
    with PreferenceDB(str(segments_db), cache_bytes=0) as db:
        for batch in play_segments(args.env_id, 2 * (args.labels + args.test_pairs), args.seed):
            for left, right in zip(batch[0::2], batch[1::2], strict=True):
                if len(labels) < args.labels:
                    ids = db.add_segments([left, right])
                    labels.append((ids[0], ids[1], teacher.judge(left, right)))
                else:
                    test += [slim(left), slim(right)]
    play_seconds = time.perf_counter() - t0
    runs = [run_variant(v, args, segments_db, labels, test) for v in variants]
    base = runs[0]["cpu_seconds_last"]
    summary = {
        "bench": "pixel_fit", "env": args.env_id, "labels": args.labels,
        "initial": args.initial, "step": None if args.pace else args.step,
        "pace_seconds": args.pace, "test_pairs": args.test_pairs,
        "seed": args.seed, "lr": args.lr, "play_seconds": round(play_seconds, 1), "runs": runs,
        "labels_tied": sum(label == "equal" for *_, label in labels),
        "speedup_last_vs_first": {r["variant"]: round(base / r["cpu_seconds_last"], 1)
                                  for r in runs},
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024),
        "machine": load, "load_1min_end": round(os.getloadavg()[0], 2),
        "versions": versions(), **commit(), "date": time.strftime("%Y-%m-%d"),
    }
    if args.record:
        append_row(RESULTS, summary)
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
