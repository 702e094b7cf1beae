"""A synthetic crowd labelling one session: r̂'s held-out accuracy with and without
learning each labeller's reliability, against perfect labellers alone.

Run from the repository root::

    .venv/bin/python -m bench.bench_crowd [--seeds 0 1 2 3 4] [--labels 700]

Per seed: segments of Pendulum-v1 under random actions (a real env, its true reward)
are stored in an SQLite session; ``--labels`` pairs of them are asked and each is
answered by one labeller of a crowd of 4 perfect, 2 ``MistakeTeacher(0.3)`` and 1
adversary (``MistakeTeacher(1.0)``: always the other way), drawn at random per pair, each
answer stored under its labeller's name as a session stores it. r̂ (the session's default
ensemble) is fitted from the database as a session's fit process does, with
``Experimental(labeller_reliability=False)`` and ``=True``; the baselines are the same
pairs answered by perfect labellers only (the same number of labels), and the crowd's
answers with the three unreliable labellers' left out (fewer labels). Accuracy: the
share of fresh pairs, between segments no fit saw, that r̂ orders as the true returns do.

Rows go to ``docs/results/crowd.jsonl``; the figures (mean ± sd and lowest over seeds,
and the learned ε per kind of labeller) are printed last as one JSON line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np

from bench.random_segments import random_action_segments
from bench.results import record
from prefrl_nb.data.segments import Segment

ENV = "Pendulum-v1"
STEPS = 25
"""Steps of a segment."""
CROWD = (("perfect", 0.0, 4), ("mistake(0.3)", 0.3, 2), ("adversary", 1.0, 1))
"""Kinds of labeller: name, flip probability, how many."""


def segments(n: int, seed: int) -> list[Segment]:
    """``n`` segments of random-action Pendulum episodes, with their true rewards."""
    return random_action_segments(ENV, n, STEPS, seed)


def crowd(seed: int) -> list[Any]:
    """The labellers, one teacher each, seeded apart."""
    from prefrl_nb.teachers import MistakeTeacher, PerfectTeacher

    out: list[Any] = []
    for kind, eps, count in CROWD:
        for i in range(count):
            name = f"{kind}-{i}"
            s = 1000 * seed + len(out)
            out.append(PerfectTeacher(name=name, seed=s) if eps == 0
                       else MistakeTeacher(eps, name=name, seed=s))
    return out


def label(db: Any, pairs: list[tuple[int, int]], teachers: list[Any], rng: np.random.Generator
          ) -> None:
    """Ask ``pairs`` and let a labeller drawn at random answer each, under its name."""
    queries = db.add_queries([(a, b, None) for a, b in pairs], timestep=0)
    who = rng.integers(len(teachers), size=len(queries))
    for q, i in zip(queries, who, strict=True):
        teachers[int(i)].answer_query(db, q)


def fit_accuracy(path: Path, reliability: bool, seed: int, test: tuple[Any, Any, np.ndarray]
                 ) -> tuple[float, dict[str, float], int]:
    """Fit a fresh default ensemble to the session at ``path``; its accuracy on ``test``
    (left obs/actions, right obs/actions, true return differences), ε per labeller, labels."""
    import gymnasium as gym

    from prefrl_nb.data.store import PreferenceDB
    from prefrl_nb.reward.ensemble import RewardEnsemble
    from prefrl_nb.session.fit_process import fit_from_db

    env = gym.make(ENV)
    ensemble = RewardEnsemble(env.observation_space, env.action_space, seed=seed,
                              labeller_reliability=reliability)
    with PreferenceDB(path) as db:
        done = fit_from_db(ensemble, db, False, np.random.default_rng(seed), None)
    assert done is not None
    (lo, la), (ro, ra), diff = test
    d = ensemble.segment_scores(lo, la)[1] - ensemble.segment_scores(ro, ra)[1]
    return float(np.mean(np.sign(d) == np.sign(diff))), ensemble.labeller_noise(), done[1]


def run_seed(seed: int, n_labels: int, folder: Path) -> dict[str, Any]:
    from prefrl_nb.data.store import PreferenceDB
    from prefrl_nb.reward.encoding import stack_segments
    from prefrl_nb.teachers import PerfectTeacher

    rng = np.random.default_rng(seed)
    train_segs = segments(max(200, n_labels // 2), seed)
    test_segs = segments(400, 10_000 + seed)
    # The same pairs for every variant.
    pairs: set[tuple[int, int]] = set()
    while len(pairs) < n_labels:
        i, j = (int(x) for x in rng.choice(len(train_segs), size=2, replace=False))
        if (j, i) not in pairs:
            pairs.add((i, j))
    chosen = sorted(pairs)
    t_pairs = [tuple(int(x) for x in rng.choice(len(test_segs), size=2, replace=False))
               for _ in range(2_000)]
    true = np.array([s.true_return for s in test_segs])
    diff = np.array([true[i] - true[j] for i, j in t_pairs])
    test = (stack_segments([test_segs[i] for i, _ in t_pairs]),
            stack_segments([test_segs[j] for _, j in t_pairs]), diff)

    def session(name: str, teachers: list[Any], keep: set[str] | None = None) -> Path:
        path = folder / f"{name}-{seed}.sqlite"
        with PreferenceDB(path) as db:
            ids = db.add_segments(train_segs)
            label(db, [(ids[i], ids[j]) for i, j in chosen], teachers,
                  np.random.default_rng(seed + 1))
            if keep is not None:  # a lecturer leaving the unreliable labellers out
                for c in db.comparisons():
                    if c.labeller not in keep:
                        assert c.id is not None
                        db.undo(c.id)
        return path

    teachers = crowd(seed)
    crowd_db = session("crowd", teachers)
    perfect_db = session("perfect", [PerfectTeacher(name=f"perfect-{i}") for i in range(7)])
    good = {t.labeller for t in teachers if t.eps == 0}
    subset_db = session("subset", crowd(seed), keep=good)
    row: dict[str, Any] = {"seed": seed, "labels": n_labels, "env": ENV, "steps": STEPS}
    for variant, path, rel in (("crowd", crowd_db, False), ("crowd_reliability", crowd_db, True),
                               ("perfect", perfect_db, False),
                               ("perfect_subset", subset_db, False)):
        t0 = time.process_time()
        acc, eps, n = fit_accuracy(path, rel, seed, test)
        row[variant] = {"accuracy": round(acc, 4), "labels": n,
                        "cpu_s": round(time.process_time() - t0, 1)}
        if rel:
            row[variant]["flip_rate"] = {k.removeprefix("teacher:"): round(v, 3)
                                         for k, v in eps.items()}
    # Given answers that were wrong, by kind (the crowd's truth of who did what).
    with PreferenceDB(crowd_db) as db:
        wrong: dict[str, list[int]] = {}
        for c in db.comparisons():
            left, right = db.get_segments([c.left_id, c.right_id])
            assert left.true_return is not None and right.true_return is not None
            correct = "left" if left.true_return > right.true_return else "right"
            wrong.setdefault(c.labeller.removeprefix("teacher:"), []).append(
                int(c.label != correct))
    row["wrong_share"] = {k: round(float(np.mean(v)), 3) for k, v in sorted(wrong.items())}
    return row


def _stat(values: list[float]) -> dict[str, float]:
    return {"mean": round(statistics.fmean(values), 4),
            "sd": round(statistics.stdev(values), 4) if len(values) > 1 else 0.0,
            "lowest": round(min(values), 4)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--labels", type=int, default=700)
    args = parser.parse_args()
    import torch

    torch.set_num_threads(1)
    folder = Path(tempfile.mkdtemp(prefix="prefrl-crowd-"))
    rows = []
    for seed in args.seeds:
        try:
            row = run_seed(seed, args.labels, folder)
        except Exception:  # noqa: BLE001 - a crash is a row too
            row = {"seed": seed, "labels": args.labels, "crash": traceback.format_exc()}
        record("crowd", row)
        rows.append(row)
        print(json.dumps(row), flush=True)
    ok = [r for r in rows if "crash" not in r]
    summary: dict[str, Any] = {"labels": args.labels, "seeds": [r["seed"] for r in ok],
                               "crashed": [r["seed"] for r in rows if "crash" in r]}
    for variant in ("crowd", "crowd_reliability", "perfect", "perfect_subset"):
        if ok:
            summary[variant] = _stat([r[variant]["accuracy"] for r in ok])
    if ok:
        summary["reliability_minus_crowd"] = _stat(
            [r["crowd_reliability"]["accuracy"] - r["crowd"]["accuracy"] for r in ok])
        kinds: dict[str, list[float]] = {}
        for r in ok:
            for name, eps in r["crowd_reliability"]["flip_rate"].items():
                kinds.setdefault(name.rsplit("-", 1)[0], []).append(eps)
        summary["flip_rate"] = {k: _stat(v) for k, v in kinds.items()}
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
