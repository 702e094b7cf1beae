"""How long a person labels before the agent learns: labels and steps until a session's
evaluation first passes half its final value, from the grid's lockstep rows.

A lockstep session asks its labels on a schedule that is a pure function of its config and
its steps (:func:`prefrl_nb.session.schedule.lockstep_queries`), so every row that kept its
config and its evaluation curve says how many labels had been asked when the agent's
evaluation first reached half of the run's final return. A person answering one pair every
:data:`SECONDS_PER_ANSWER` seconds spends that many labels' time before seeing the agent
learn; the first batch (``initial_label_fraction`` of the budget) is answered before RL
starts at all. ``bench.report`` writes the table into ``docs/benchmarks.md``.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import numpy as np

from bench.report import _fill, _num

SECONDS_PER_ANSWER = 3.0
"""A person's pace in the issue that asked for this table (175 pairs ≈ 9 minutes)."""
HALF = 0.5


def first_learning(row: dict[str, Any]) -> dict[str, Any] | None:
    """For one finished lockstep row: the first evaluation at or above half the final
    return, and the labels asked by then. None where the row cannot say (no config, no
    curve, not lockstep, a final return that is not positive, a crash)."""
    from prefrl_nb.config import Config
    from prefrl_nb.session.schedule import lockstep_queries

    cfg_data, curve = row.get("config"), row.get("eval_curve")
    final = row.get("final_return")
    if not cfg_data or not curve or row.get("error") or final is None or final <= 0:
        return None
    try:
        cfg = Config.from_dict(dict(cfg_data))
    except (TypeError, ValueError):
        return None  # a config of an older layout
    if not cfg.lockstep:
        return None
    reached = next((int(t) for t, r in curve if r >= HALF * final), None)
    if reached is None:
        return None  # the last evaluations lie below half the separate final evaluation
    labels = lockstep_queries(cfg, reached)
    return {"steps": reached, "labels": labels, "initial": cfg.initial_labels,
            "person_minutes": labels * SECONDS_PER_ANSWER / 60,
            "first_batch_minutes": cfg.initial_labels * SECONDS_PER_ANSWER / 60}


def table(files: Sequence[tuple[str, Sequence[dict[str, Any]]]]) -> list[str]:
    """The section's lines: per task, steps, budget and variant, over its runs, the median
    and range of the labels and steps until the agent first passed half its final return,
    and a person's minutes of labelling for them."""
    groups: dict[tuple[str, int, int, str], list[dict[str, Any]]] = defaultdict(list)
    seen: set[tuple[Any, ...]] = set()
    for _name, rows in files:
        for r in rows:
            if not r.get("labels") or r.get("dirty"):
                continue  # baselines have no labels; uncommitted code is not reported
            key = (r["env"], int(r["steps"]), int(r["labels"]), r["variant"])
            ident = (*key, r.get("seed"), round(float(r.get("final_return") or 0.0), 6))
            got = first_learning(r)
            if got is None or ident in seen:
                continue
            seen.add(ident)
            groups[key].append(got)
    out = ["#### Time to first learning", "", _fill(
        "Labels a person answers before the agent's evaluation first passes half of its "
        "final return, from every lockstep run that kept its config and curve (a run "
        f"counted once): at one answer every {SECONDS_PER_ANSWER:.0f} s, the minutes of "
        "labelling those labels take, of which the first batch, asked before RL starts, "
        "is answered before the agent moves at all. Median over runs, the range in "
        "brackets. Evaluations come every `eval_every` steps, so the step is the first "
        "evaluation past half, not the moment."), ""]
    if not groups:
        return [*out, "No run says yet.", ""]
    out += ["| task | steps | labels | variant | runs | first batch | labels until half "
            "| minutes of labelling | agent's steps until half |",
            "|---|---|---|---|---|---|---|---|---|"]
    for (env, steps, budget, variant), runs in sorted(groups.items()):
        labels = np.array([x["labels"] for x in runs])
        minutes = np.array([x["person_minutes"] for x in runs])
        reached = np.array([x["steps"] for x in runs])
        first = runs[0]["initial"]
        out.append(
            f"| {env} | {steps:,} | {budget:,} | {variant} | {len(runs)} "
            f"| {first} ({first * SECONDS_PER_ANSWER / 60:.1f} min) "
            f"| {np.median(labels):.0f} [{labels.min()}–{labels.max()}] "
            f"| {_num(float(np.median(minutes)), 1)} [{_num(float(minutes.min()), 1)}–"
            f"{_num(float(minutes.max()), 1)}] "
            f"| {np.median(reached):,.0f} [{reached.min():,}–{reached.max():,}] |")
    return [*out, ""]
