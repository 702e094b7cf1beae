"""The headline of the results: today's default method over every run of it, the named
options alike, their denominators, every crash, and the distributions of the throughput
and memory benchmarks. ``bench.report`` writes it at the top of the summary in
``docs/benchmarks.md``; every number is computed here from the rows.

A run counts once wherever it was recorded: a lockstep run repeats to the last digit on
one machine, so rows of the same task, steps, labels, seed, variant and machine with the
same final return (one run reused by two experiments' files) are one run; rows that differ
are two runs, and both count. Runs on two machines are two runs of that seed. Left out:
rows whose code differed from their commit (``dirty``), and the files of
:data:`NOT_TODAYS_METHOD`, each named under the table with its reason.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.grid import CONVERGED_STEPS, VARIANTS, crashed, family, steps_text
from bench.report import (
    THROUGHPUT_TARGETS,
    Stat,
    _date,
    _fill,
    _num,
    _seed_list,
    _stat,
    machine_of,
)

FRESH_SEEDS = range(20, 30)
"""Seeds no run had used when they were chosen for the final table (issue 34)."""
TUNING_SEEDS = frozenset((*range(0, 5), *range(10, 15)))
"""Seeds 0–4 tuned the method and set the notebooks' bars; 10–14 have since been used to
choose among options (``explore_steps``, ``lockstep_fit_lag``, the zoo's agent)."""
THRESHOLDS = (0.6, 0.8, 0.9)
"""Shares of runs reaching these fractions of the same-steps baseline (the targets read
'at least 0.6 / 0.8 / 0.9 of PPO on the true reward')."""
SAME_STEPS = ("ppo-default", "ppo-tuned", "ppo-paper")
"""Baselines at the session's steps; the strongest by mean final return is the
denominator (the harder one)."""
CONVERGED = ("ppo-tuned-1M", "ppo-paper-1M")
"""Own converged references: PPO for 1M steps."""
RANDOM = ("random-policy",)
"""Uniformly random actions: where returns are negative (Reacher's), the same-steps column
is the normalized score (R − R_random) ÷ (R_PPO − R_random), per seed."""
NOT_TODAYS_METHOD: dict[str, str] = {
    "reacher-seg50": "50-step segments, the default before segments were cut at half an "
                     "episode; its row predates the field that records the length used, so "
                     "the runner cannot tell it from today's",
}
"""Results files whose ``prefrl`` rows are labelled today's method but did not run it."""
ZOO_FILE = "zoo-published-1M.json"
"""rl-baselines3-zoo's published 1M-step scores, with their source (in the results folder)."""


# --------------------------------------------------------------------------- runs
@dataclass(frozen=True)
class Run:
    """One run of a setting: a finished one has a final return, a crashed one an error."""

    seed: int
    machine: str
    file: str
    final: float | None
    error: str | None
    row: dict[str, Any]


def seed_kind(seed: int) -> str:
    """``fresh`` (20–29), ``tuning`` (0–4, 10–14) or ``other``."""
    return "fresh" if seed in FRESH_SEEDS else "tuning" if seed in TUNING_SEEDS else "other"


def pool(files: Sequence[tuple[str, Sequence[dict[str, Any]]]],
         keep: Callable[[str], bool]) -> tuple[dict[tuple[Any, ...], list[Run]], list[str]]:
    """Every run of the variants ``keep`` accepts, by (env, steps, labels, variant), each
    once (the module's docstring), from labelled rows (``bench.report.labelled``).

    Returns:
        The runs, and a line per file or kind of row left out.
    """
    out: dict[tuple[Any, ...], list[Run]] = defaultdict(list)
    seen: set[tuple[Any, ...]] = set()
    left_out: Counter[str] = Counter()
    for name, rows in files:
        for r in rows:
            if not keep(r["variant"]):
                continue
            if name in NOT_TODAYS_METHOD:
                left_out[f"`{name}`: {NOT_TODAYS_METHOD[name]}"] += 1
                continue
            if r.get("dirty"):
                left_out[f"`{name}`: its code differed from its commit (`dirty`)"] += 1
                continue
            key = (r["env"], int(r["steps"]), int(r["labels"]), r["variant"])
            machine = machine_of(r)
            if crashed(r):
                ident: tuple[Any, ...] = (*key, int(r["seed"]), machine, "crash", r["error"],
                                          r.get("attempt") or r.get("started_at"))
                run = Run(int(r["seed"]), machine, name, None, str(r["error"]), r)
            else:
                final = float(r["final_return"])
                ident = (*key, int(r["seed"]), machine, round(final, 6))
                run = Run(int(r["seed"]), machine, name, final, None, r)
            if ident not in seen:
                seen.add(ident)
                out[key].append(run)
    notes = [f"{text} ({n} run{'s' * (n > 1)})" for text, n in sorted(left_out.items())]
    return dict(out), notes


Table = dict[tuple[int, str], float]
"""A baseline's runs: (seed, machine) → final return (the mean where recorded twice)."""


def baseline_tables(files: Sequence[tuple[str, Sequence[dict[str, Any]]]]
                    ) -> dict[tuple[str, int, str], Table]:
    """Every baseline on the true reward, by (env, steps, variant)."""
    runs, _ = pool(files, lambda v: v in SAME_STEPS or v in CONVERGED or v in RANDOM
                   or v in OWN_AGENT)
    out: dict[tuple[str, int, str], Table] = {}
    for (env, steps, _, variant), group in runs.items():
        finals: dict[tuple[int, str], list[float]] = defaultdict(list)
        for run in group:
            if run.final is not None:
                finals[(run.seed, run.machine)].append(run.final)
        out[(env, steps, variant)] = {k: float(np.mean(v)) for k, v in finals.items()}
    return out


def strongest(tables: dict[tuple[str, int, str], Table], env: str, steps: int | None,
              names: Sequence[str]) -> tuple[str, Table] | None:
    """Of the baselines ``names`` of ``env`` (at ``steps``; None: any steps), the one with
    the higher mean final return over its runs."""
    found = [(float(np.mean(list(t.values()))), name, t) for (e, s, name), t in tables.items()
             if e == env and name in names and t and (steps is None or s == steps)]
    if not found:
        return None
    _, name, table = max(found, key=lambda x: x[0])
    return name, table


def _same_seed(run: Run, table: Table) -> tuple[float, bool] | None:
    """The table's return for the run's seed on its machine, else the mean of that seed's
    on other machines (True: another machine's); None: the seed has none."""
    if (run.seed, run.machine) in table:
        return table[(run.seed, run.machine)], False
    others = [v for (seed, _), v in table.items() if seed == run.seed]
    return (float(np.mean(others)), True) if others else None


def ratio(run: Run, table: Table) -> tuple[float, bool] | None:
    """The run's final return ÷ the baseline's run of the same seed on its machine, else
    on another (True: another machine's), where that return is positive."""
    assert run.final is not None
    got = _same_seed(run, table)
    if got is None or got[0] <= 0:
        return None
    return run.final / got[0], got[1]


def normalized(run: Run, table: Table, floor: Table) -> tuple[float, bool] | None:
    """(R − R_random) ÷ (R_base − R_random), each of the run's seed (:func:`_same_seed`),
    where the baseline is above the random policy."""
    assert run.final is not None
    base, low = _same_seed(run, table), _same_seed(run, floor)
    if base is None or low is None or base[0] <= low[0]:
        return None
    return (run.final - low[0]) / (base[0] - low[0]), base[1] or low[1]


OWN_AGENT = ("sac-true",)
"""Baselines that are only some session's own agent on the true reward (:func:`same_agent`)."""


def same_agent(variant: str, env: str | None = None) -> str:
    """The baseline that trains the session's own agent on the true reward: ``sac-true``
    for the SAC session ``sac``, the zoo's tuned PPO for the ``agent-zoo*`` variants and
    for sessions on ``env`` whose task takes the zoo's agent by default
    (``prefrl_nb.task_defaults``), else the session's algorithm with SB3's defaults
    (``ppo-default``)."""
    v = VARIANTS.get(variant)
    if v is not None and v.overrides.get("algorithm") == "sac":
        return "sac-true"
    if v is not None and v.agent_settings == "zoo":
        return "ppo-tuned"
    if v is not None and v.is_session and env is not None:
        from bench.grid import Row, build_row_config
        from prefrl_nb.task_defaults import rules_taken

        # Steps and labels any variant accepts: the agent does not depend on them.
        row = Row(env=env, steps=10_000_000, labels=100, seed=0, variant=variant)
        train, _ = build_row_config(row, {})
        if any(rule.name == "zoo-agent" for rule in rules_taken(train)):
            return "ppo-tuned"
    return "ppo-default"


def zoo_scores(results_dir: Path) -> dict[str, Any]:
    """The zoo's published scores (``ZOO_FILE``); empty where the file is missing."""
    path = results_dir / ZOO_FILE
    return json.loads(path.read_text()) if path.exists() else {}


def zoo_score(zoo: dict[str, Any], env: str, algo: str) -> dict[str, Any] | None:

    return next((s for s in zoo.get("scores", []) if s["algo"] == algo
                 and s["family"] == family(env)), None)


# --------------------------------------------------------------------------- cells
def _stat_cell(values: Sequence[float], of: int, against: str, crossed: bool) -> str:

    if not values:
        return "—"
    text = _stat(Stat.of(values), decimals=2, lowest=True)
    if len(values) < of:
        text += f", {len(values)} of {of} runs"
    return text + (f" vs {against}" if against else "") + " †" * crossed


def _seeds_cell(runs: Sequence[Run]) -> str:

    by_kind: dict[str, set[int]] = defaultdict(set)
    for run in runs:
        by_kind[seed_kind(run.seed)].add(run.seed)
    return "; ".join(f"{_seed_list(sorted(by_kind[k]))} {k}"
                     for k in ("tuning", "other", "fresh") if by_kind[k])


def _machines_cell(runs: Sequence[Run]) -> str:
    counts = Counter(run.machine for run in runs)
    return ", ".join(f"{m} ×{n}" for m, n in sorted(counts.items()))


def _crashed_cell(runs: Sequence[Run]) -> str:
    seeds = Counter(run.seed for run in runs if run.error is not None)
    if not seeds:
        return "0"
    listed = ", ".join(f"{s}" + (f" ×{n}" if n > 1 else "") for s, n in sorted(seeds.items()))
    return f"{sum(seeds.values())} (seed{'s' * (len(seeds) > 1)} {listed})"


@dataclass(frozen=True)
class Line:
    """One setting of the headline tables, every cell as text."""

    env: str
    steps: int
    labels: int
    variant: str
    cells: tuple[str, ...]
    fresh: int
    """Finished runs on fresh seeds."""


def divided(done: Sequence[Run], base: tuple[str, Table] | None,
            floor: tuple[str, Table] | None) -> tuple[list[float], str]:
    """Each finished run ÷ the baseline ``base`` of its seed (with ``floor``, a random
    policy's runs: the normalized score), and the cell that shows them."""
    if base is None:
        return [], "—"
    got_all = [g for r in done if (g := (normalized(r, base[1], floor[1]) if floor is not None
                                         else ratio(r, base[1]))) is not None]
    values = [g[0] for g in got_all]
    cell = _stat_cell(values, len(done), base[0], any(g[1] for g in got_all))
    return values, ("normalized " + cell if floor is not None and values else cell)


def lines(runs: dict[tuple[Any, ...], list[Run]], tables: dict[tuple[str, int, str], Table],
          zoo: dict[str, Any]) -> list[Line]:
    """A line per setting: n, crashes, seeds, machines, final return, lowest, ÷ the
    strongest same-steps baseline with the shares reaching :data:`THRESHOLDS`, ÷ the
    session's own agent on the true reward (:func:`same_agent`), ÷ own converged PPO, ÷ the
    zoo's published PPO and SAC."""
    out = []
    for (env, steps, labels, variant), group in sorted(runs.items()):
        done = [r for r in group if r.final is not None]
        n_crashed = len(group) - len(done)
        finals = [float(r.final) for r in done if r.final is not None]
        same = strongest(tables, env, steps, SAME_STEPS)
        floor = strongest(tables, env, None, RANDOM)
        negative = same is not None and np.mean(list(same[1].values())) <= 0
        ratios, at_steps = divided(done, same, floor if negative else None)
        agent = same_agent(variant, env)
        own = (agent, tables[(env, steps, agent)]) if tables.get((env, steps, agent)) else None
        own_agent = divided(done, own, floor if negative else None)[1]
        # A crashed run reaches no share of anything: it counts in every denominator.
        divisible = same is not None and (floor is not None or not negative)
        shares = [f"{sum(x >= t for x in ratios)} of {len(ratios) + n_crashed}"
                  if ratios or (divisible and n_crashed) else "—" for t in THRESHOLDS]
        far = divided(done, strongest(tables, env, None, CONVERGED), None)[1] if (
            steps < CONVERGED_STEPS) else "—"
        zoo_cells = []
        for algo in ("ppo", "sac"):
            score = zoo_score(zoo, env, algo)
            if score is None or score["mean_reward"] <= 0 or not finals:
                zoo_cells.append("—")
            else:
                zoo_cells.append(_stat_cell([f / score["mean_reward"] for f in finals],
                                            len(done), "", False))
        stat = Stat.of(finals)
        cells = (str(len(done)), _crashed_cell(group), _seeds_cell(group),
                 _machines_cell(group), _stat(stat), "—" if stat is None else _num(stat.min),
                 at_steps, *shares, own_agent, far, *zoo_cells)
        out.append(Line(env, steps, labels, variant, cells,
                        sum(seed_kind(r.seed) == "fresh" for r in done)))
    return out


_HEAD = ("n | crashed | seeds | machines | final return | lowest | ÷ PPO, same steps "
         "| ≥ 0.6 | ≥ 0.8 | ≥ 0.9 | ÷ same agent, same steps | ÷ own PPO 1M | ÷ zoo PPO 1M "
         "| ÷ zoo SAC 1M |")


def _table(entries: Sequence[Line], with_variant: bool) -> list[str]:
    head = "| task | steps | labels | " + "variant | " * with_variant + _HEAD
    width = head.count("|") - 1
    body = [f"| {x.env} | {steps_text(x.steps)} | {x.labels} | "
            + f"{x.variant} | " * with_variant + " | ".join(x.cells) + " |" for x in entries]
    return [head, "|" + "---|" * width, *(body or ["| (none) |" + " |" * (width - 1)])]


def _is_option(variant: str) -> bool:
    v = VARIANTS.get(variant)
    return v is not None and v.kind == "prefrl" and variant != "prefrl"


def denominator_notes(runs: dict[tuple[Any, ...], list[Run]],
                      tables: dict[tuple[str, int, str], Table], zoo: dict[str, Any]
                      ) -> list[str]:
    """Per task of ``runs``: which baseline each ratio column divided by, over how many of
    its runs and with what mean; where a column has none, that it has none."""

    out = []
    for env in sorted({k[0] for k in runs}):
        parts = []
        for steps in sorted({k[1] for k in runs if k[0] == env}):
            same = strongest(tables, env, steps, SAME_STEPS)
            if same is None:
                parts.append(f"no PPO on the true reward at {steps_text(steps)} steps")
                continue
            offered = [f"{name} {_num(float(np.mean(list(t.values()))))} (n={len(t)})"
                       for (e, s, name), t in sorted(tables.items())
                       if e == env and s == steps and name in SAME_STEPS and t]
            parts.append(f"÷ PPO at {steps_text(steps)} steps against **{same[0]}**, the "
                         f"strongest of {', '.join(offered)}")
            floor = strongest(tables, env, None, RANDOM)
            if np.mean(list(same[1].values())) <= 0 and floor is None:
                parts.append("its returns are negative, so no ratio is taken; a normalized "
                             "score, (R − R_random) ÷ (R_PPO − R_random), needs a random "
                             "policy's return (variant `random-policy`), which no row "
                             "records yet")
            elif np.mean(list(same[1].values())) <= 0 and floor is not None:
                seeds = sorted({s for s, _ in floor[1]})
                parts.append(
                    "its returns are negative, so the column is the normalized score "
                    "(R − R_random) ÷ (R_PPO − R_random) of each run's seed, R_random "
                    f"from `random-policy` ({_num(float(np.mean(list(floor[1].values()))))} "
                    f"over {len(floor[1])} runs, seeds {', '.join(map(str, seeds))}), and "
                    "the shares are of that score")
        conv = strongest(tables, env, None, CONVERGED)
        if conv is None:
            parts.append("÷ own PPO 1M blank: no run of PPO for 1M steps yet")
        else:
            seeds = sorted({s for s, _ in conv[1]})
            parts.append(f"÷ own PPO 1M against **{conv[0]}**, "
                         f"{_num(float(np.mean(list(conv[1].values()))))} over "
                         f"{len(conv[1])} run{'s' * (len(conv[1]) > 1)} (seeds "
                         f"{', '.join(map(str, seeds))}); runs of other seeds have none")
        found = [s for algo in ("ppo", "sac") if (s := zoo_score(zoo, env, algo))]

        if found:
            parts.append("÷ zoo " + ", ".join(
                f"{s['algo'].upper()} {_num(s['mean_reward'])} ({s['env_id']})" for s in found))
        elif family(env) in zoo.get("missing", {}):
            parts.append(f"÷ zoo blank: {zoo['missing'][family(env)]}")
        else:
            parts.append("÷ zoo blank: no published 1M-step score recorded for it")
        out.append(f"- {env}: " + "; ".join(parts) + ".")
    return out


def crash_list(files: Sequence[tuple[str, Sequence[dict[str, Any]]]]) -> list[str]:
    """A line per crashed run of any grid file, with its error."""

    out = []
    for name, rows in files:
        for r in rows:
            if crashed(r):
                labels = f", {r['labels']} labels" if int(r["labels"]) else ""
                out.append(f"- `{name}`: {r['env']} {steps_text(int(r['steps']))}{labels}, "
                           f"seed {r['seed']}, {r['variant']} ({machine_of(r)}, "
                           f"{(r.get('commit') or '?')[:7]}, {_date(r)[:10]}): "
                           f"`{str(r['error']).replace('`', chr(39))}`")
    return sorted(out)


@dataclass(frozen=True)
class FreshGoal:
    """What the default must reach on fresh seeds at one task and label budget."""

    steps: int
    """The grid's budget of agent steps for the task."""
    share: float | None
    """Mean final return ÷ the session's own agent on the true reward at the same steps
    (Reacher: its normalized score); None: the task's maximum on every seed instead."""
    floor: float | None = None
    """No seed below this share."""
    converged: float | None = None
    """Mean ÷ our own converged PPO (1M steps) of the same seeds."""
    maximum: float | None = None
    """The task's highest return, reached on every seed."""


FRESH_GOALS: dict[tuple[str, int], FreshGoal] = {
    ("CartPole-v1", 50): FreshGoal(50_000, None, maximum=500.0),
    ("InvertedPendulum-v5", 50): FreshGoal(50_000, None, maximum=1000.0),
    **{(env, 700): FreshGoal(300_000, 0.9, floor=0.7, converged=0.8)
       for env in ("Hopper-v5", "Walker2d-v5", "HalfCheetah-v5")},
    **{(env, 100): FreshGoal(300_000, 0.7, floor=0.5)
       for env in ("Hopper-v5", "Walker2d-v5", "HalfCheetah-v5")},
    ("Reacher-v5", 700): FreshGoal(300_000, 0.8),
}
"""The defaults' goals (issue 34), judged on fresh seeds with at least
:data:`FRESH_GOAL_SEEDS` finished."""
FRESH_GOAL_SEEDS = 5


def fresh_goals(runs: dict[tuple[Any, ...], list[Run]],
                tables: dict[tuple[str, int, str], Table], with_variant: bool = False
                ) -> list[str]:
    """A table line per goal of :data:`FRESH_GOALS`: the default's runs on fresh seeds at
    that task and budget (the grid's steps), each ÷ its own agent on the true reward of the
    same seed and ÷ our converged PPO, and met or missed as computed (a crashed run reaches
    no share: it counts as below every floor)."""
    def verdict(ok: bool | None) -> str:
        return "—" if ok is None else "met" if ok else "**missed**"

    out = []
    for (env, labels), goal in FRESH_GOALS.items():
        found = [(k, [r for r in group if seed_kind(r.seed) == "fresh"])
                 for k, group in runs.items()
                 if k[0] == env and k[1] == goal.steps and k[2] == labels]
        found = [(k, g) for k, g in found if g]
        if not found:
            if not with_variant:
                out.append(f"| {env} | {steps_text(goal.steps)} | {labels} | 0 | — | — | — "
                           "| — | not run on fresh seeds |")
            continue
        for (_, steps, _, variant), group in sorted(found, key=lambda kv: kv[0][1:]):
            done = [r for r in group if r.final is not None]
            crashes = len(group) - len(done)
            finals = [float(r.final) for r in done if r.final is not None]
            stat = Stat.of(finals)
            enough = len(done) >= FRESH_GOAL_SEEDS
            cells = [env, steps_text(steps), str(labels), *[variant] * with_variant,
                     f"{len(done)}"
                     + (f" (+{crashes} crashed)" if crashes else "")
                     + f", seeds {_seed_list(sorted({r.seed for r in group}))}", _stat(stat),
                     "—" if stat is None else _num(stat.min)]
            if goal.maximum is not None:
                ok = None if not enough else crashes == 0 and all(
                    f >= goal.maximum for f in finals)
                cells += [f"the maximum ({_num(goal.maximum)}) on every seed", "—",
                          verdict(ok)]
                out.append("| " + " | ".join(cells) + " |")
                continue
            floor = strongest(tables, env, None, RANDOM)
            agent = same_agent(variant, env)
            own = tables.get((env, steps, agent))
            same = strongest(tables, env, steps, SAME_STEPS)
            negative = same is not None and np.mean(list(same[1].values())) <= 0
            ratios, share_cell = divided(done, (agent, own) if own else None,
                                         floor if negative else None)
            target = f"≥ {goal.share:g}" + (f", no seed < {goal.floor:g}" if goal.floor else "")
            judged = enough and len(ratios) == len(done)
            ok_share = None if not judged else (
                float(np.mean(ratios)) >= (goal.share or 0) and crashes == 0
                and (goal.floor is None or min(ratios) >= goal.floor))
            conv_cell, ok_conv = "—", None
            if goal.converged is not None:
                ref = strongest(tables, env, None, CONVERGED)
                conv, conv_cell = divided(done, ref, None)
                ok_conv = None if not (enough and conv) else float(np.mean(conv)) >= goal.converged
                conv_cell += f" (goal ≥ {goal.converged:g})"
            verdicts = [f"same steps: {verdict(ok_share)}"] + (
                [f"converged: {verdict(ok_conv)}"] if goal.converged else [])
            if not enough:
                verdicts = [f"not judged: {len(done)} of {FRESH_GOAL_SEEDS} seeds"]
            elif not judged:
                verdicts = [f"not judged: {len(ratios)} of {len(done)} runs have a "
                            "same-seed baseline"] + verdicts[1:]
            cells += [f"{share_cell} ({target})", conv_cell, "; ".join(verdicts)]
            out.append("| " + " | ".join(cells) + " |")
    return ["| task | steps | labels | " + "variant | " * with_variant + "fresh runs | final "
            "return | lowest | ÷ own agent, same steps (goal) | ÷ own PPO 1M (goal) | goals |",
            "|" + "---|" * (9 + with_variant), *(out or ["| (none) |" + " |" * 9])]


INTRO = (
    "Today's default method (`prefrl`), every run of it in any grid file pooled by task, "
    "steps and label budget, each run once (a lockstep run recorded in two files counts "
    "once; a seed run on two machines counts twice, as two runs). n: runs that finished; "
    "crashed: runs that ended in an error, which count in every share's denominator. "
    "Seeds: tuning (0–4 tuned the method, 10–14 chose among options), fresh (20–29, "
    "chosen before any run), other. Final return: mean ± sd over the finished runs and the "
    "lowest. ÷ PPO, same steps: per run against the same seed's run (on its machine where "
    "there is one, else another's, †) of the strongest PPO on the true reward at the same "
    "steps over all files, named in the cell (where returns are negative, as Reacher's: "
    "the normalized score against a random policy, named so); ≥ 0.6 / 0.8 / 0.9: how "
    "many runs reach that share of it. ÷ same agent: the same against the baseline that "
    "trains the session's own agent (SB3's defaults, `ppo-default`; the zoo's for "
    "`agent-zoo*`), what the goals 'of the same algorithm' read. ÷ own PPO 1M: the same "
    "against our own PPO runs "
    "of 1M steps (the converged reference), where a run of the same seed exists. ÷ zoo "
    "PPO / SAC 1M: each run's final return ÷ rl-baselines3-zoo's published score after 1M "
    "steps (one trained agent; source below). —: no such reference, or returns that are "
    "not positive.")


def section(files: Sequence[tuple[str, Sequence[dict[str, Any]]]], results_dir: Path,
            others: dict[str, Sequence[dict[str, Any]]]) -> list[str]:
    """The headline's lines: the default's table and its notes, the options' table, the
    crashes, and the throughput and memory distributions.

    Args:
        files: The grid files (name, labelled rows).
        results_dir: Where the zoo's scores lie.
        others: The other benchmarks' rows, by file name.
    """

    zoo = zoo_scores(results_dir)
    tables = baseline_tables(files)
    default, left_out = pool(files, lambda v: v == "prefrl")
    options, _ = pool(files, _is_option)
    default_lines = lines(default, tables, zoo)
    fresh = sum(x.fresh for x in default_lines)
    out = ["#### The default, every run", "", _fill(INTRO), "",
           *_table(default_lines, with_variant=False), ""]
    out += [_fill(f"Finished runs of the default on fresh seeds: {fresh}"
                  + (", so no figure above comes from a seed that chose nothing." if not fresh
                     else ".")), ""]
    out += ["Denominators:", "", *denominator_notes(default, tables, zoo), ""]
    source = zoo.get("source")
    if source:
        out += [_fill(f"The zoo's scores: `{source['file']}` of {source['repository']} at "
                      f"commit {source['commit'][:12]}, copied into "
                      f"`docs/results/{ZOO_FILE}`. {zoo.get('version_note', '')}"), ""]
    if left_out:
        out += ["Left out of the default's runs:", "", *[f"- {x}" for x in left_out], ""]
    out += ["#### The default on fresh seeds, against its goals", "", _fill(
        "The default's runs on fresh seeds (20–29) only, at each task and budget that has a "
        f"goal, judged with at least {FRESH_GOAL_SEEDS} finished: the mean of each run ÷ "
        "its own agent on the true reward of the same seed at the same steps (Reacher: the "
        "normalized score against random actions), the lowest run against the floor, and "
        "the mean ÷ our own PPO of 1M steps of the same seeds; met or missed as computed "
        "from the rows (a crashed run misses)."), "", *fresh_goals(default, tables), "",
        _fill("The named options run on fresh seeds, against the same goals (an option that "
              "meets one where the default misses is a candidate for its task's default):"),
        "", *fresh_goals(options, tables, with_variant=True), ""]
    out += ["#### Named options, every run", "", _fill(
        "Each option (`python -m bench.reproduce grids` lists them) pooled as the default is "
        "above, with the same columns; read a line against the default's of the same task, "
        "steps and budget."), "", *_table(lines(options, tables, zoo), with_variant=True), ""]
    from bench.first_learning import table as first_learning_table

    out += first_learning_table(files)
    crashes = crash_list(files)
    out += ["#### Crashed runs", ""]
    out += crashes or [_fill(
        "None recorded. Until 2026-12-24 a run that crashed wrote no row, so older crashes "
        "(imitation's runs that stopped with its own error) are missing from every table; "
        "the archive names them.")]
    out += ["", *distributions(others)]
    return out


# --------------------------------------------------------------------------- other benchmarks
def distributions(others: dict[str, Sequence[dict[str, Any]]]) -> list[str]:
    """Throughput and memory over every repeat and run, against their targets."""

    out = ["#### Throughput and memory, every repeat", ""]
    groups: dict[tuple[str, bool, float], list[float]] = defaultdict(list)
    days: dict[tuple[str, bool, float], set[str]] = defaultdict(set)
    machines: dict[tuple[str, bool, float], set[str]] = defaultdict(set)
    for r in others.get("throughput", []):
        key = (str(r.get("env")), bool(r.get("viewer")), float(r.get("interval") or 1.0))
        pairs = zip(r.get("session_fps") or [], r.get("plain_fps") or [], strict=False)
        groups[key] += [s / p for s, p in pairs if p]
        days[key].add(str(r.get("date") or r.get("started_at") or "?")[:10])
        machines[key].add(machine_of(r))
    for (env, viewer, interval), ratios in sorted(groups.items()):
        stat = Stat.of(ratios)
        if stat is None:
            continue
        target = THROUGHPUT_TARGETS.get((viewer, interval))
        met = "" if target is None else (
            f", {sum(x >= target for x in ratios)} of {len(ratios)} at least the target "
            f"{target}")
        out.append(f"- Throughput, {env}, {'a viewer' if viewer else 'no viewer'}, an answer "
                   f"every {interval:g} s: session ÷ plain PPO {_stat(stat, decimals=3)} over "
                   f"all {len(ratios)} repeats ({len(days[(env, viewer, interval)])} days, "
                   f"{', '.join(sorted(machines[(env, viewer, interval)]))}), lowest "
                   f"{_num(stat.min, 2)}{met}.")
    memory = others.get("session_memory", [])
    pss = [float(r["peak_total_pss_mib"]) for r in memory if r.get("peak_total_pss_mib")]
    rss = [float(r["total_peak_rss_mib"]) for r in memory if r.get("total_peak_rss_mib")]
    if pss:
        full = [float(r["peak_total_pss_mib"]) for r in memory if r.get("peak_total_pss_mib")
                and int(r.get("timesteps") or 0) >= CONVERGED_STEPS]
        out.append(f"- Memory, a Hopper session at 700 labels with a viewer: summed Pss "
                   f"{_stat(Stat.of(pss))} MiB over all {len(pss)} runs, highest "
                   f"{_num(max(pss))}, {sum(x <= 1024 for x in pss)} of {len(pss)} within the "
                   f"1 GiB target ({len(full)} of them 1M steps long: "
                   f"{', '.join(_num(x) for x in full) or 'none'} MiB); the sum of the "
                   f"processes' peak RSS, which counts shared pages in every process, "
                   f"{_stat(Stat.of(rss))} MiB, highest {_num(max(rss))}.")
    if len(out) == 2:
        out.append("No throughput or memory rows yet.")
    return out
