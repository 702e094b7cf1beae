"""bench.headline: the default over every run, its denominators and the crashes, with
hand-worked numbers; the throughput and memory distributions."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from bench.headline import distributions, same_agent, section, seed_kind


def run(variant: str, seed: int, final: float | None, *, machine: str = "X",
        labels: int = 100, steps: int = 300_000, **extra: Any) -> dict[str, Any]:
    row: dict[str, Any] = {
        "env": "Hopper-v5", "steps": steps, "labels": 0 if variant.startswith("ppo") else labels,
        "seed": seed, "variant": variant, "machine": {"cores": 2, "cpu_model": machine},
        "commit": "0123456789abcdef", "dirty": False, "started_at": "2026-12-24T00:00:00+00:00",
        **extra}
    if final is None:
        row.update(error="RuntimeError: the fit process died", attempt=f"a{seed}")
    else:
        row["final_return"] = final
    return row


FILE_A = [
    run("prefrl", 20, 1000.0), run("prefrl", 21, 600.0), run("prefrl", 22, None),
    run("ppo-paper", 20, 1000.0), run("ppo-paper", 21, 1000.0), run("ppo-paper", 10, 1000.0),
    # Weaker than ppo-paper over its runs (500 against 1,000): not the denominator.
    run("ppo-default", 20, 500.0), run("ppo-default", 21, 500.0),
    run("ppo-paper-1M", 20, 2000.0, steps=1_000_000),
]
FILE_B = [
    run("prefrl", 20, 1000.0),  # the same run recorded again: counted once
    run("prefrl", 10, 2000.0, machine="Y"),  # its baseline ran on X only: †
    run("prefrl", 23, 5.0, dirty=True),  # code not its commit's: left out, and said so
    run("explore-30k", 20, 1500.0),
]
ZOO = {"source": {"repository": "https://example.org/zoo", "file": "benchmark.md",
                  "commit": "abcdef0123456789"},
       "scores": [{"algo": "ppo", "family": "Hopper", "env_id": "Hopper-v3",
                   "mean_reward": 2000.0},
                  {"algo": "sac", "family": "Hopper", "env_id": "Hopper-v3",
                   "mean_reward": 4000.0}]}


def test_seeds_are_tuning_fresh_or_other() -> None:
    assert [seed_kind(s) for s in (0, 4, 10, 14, 15, 20, 29, 30)] == [
        "tuning", "tuning", "tuning", "tuning", "other", "fresh", "fresh", "other"]


def test_the_same_agent_is_the_sessions_own_on_the_true_reward() -> None:
    # HalfCheetah's session agent is the zoo's by default; a variant that sets the
    # agent's observations keeps SB3's.
    assert [same_agent(v, "HalfCheetah-v5") for v in ("prefrl", "explore-30k", "obs-norm")] \
        == ["ppo-tuned", "ppo-tuned", "ppo-default"]
    assert same_agent("prefrl", "Hopper-v5") == "ppo-default"
    assert [same_agent(v) for v in ("prefrl", "obs-norm", "agent-zoo-norm", "agent-zoo",
                                    "sac")] == [
        "ppo-default", "ppo-default", "ppo-tuned", "ppo-tuned", "sac-true"]


def test_the_default_pools_every_run_once_and_counts_crashes_in_every_share(
    tmp_path: Path,
) -> None:
    (tmp_path / "zoo-published-1M.json").write_text(json.dumps(ZOO))
    text = "\n".join(section([("a", FILE_A), ("b", FILE_B)], tmp_path, {}))
    default = text.split("#### The default, every run")[1].split("####")[0]
    # Finished: 1,000 (seed 20), 600 (21), 2,000 (10 on Y): mean 1,200, sd 721, lowest 600.
    # ÷ ppo-paper of the same seed: 1.0, 0.6, 2.0 (seed 10's from X: †) → 1.20 ± 0.72.
    # Shares over the three and the crash: ≥ 0.6: 3 of 4; ≥ 0.8 and ≥ 0.9: 2 of 4.
    # ÷ the session's own agent, ppo-default (seeds 20 and 21 only): 2.0 and 1.2.
    # ÷ own PPO 1M: seed 20 only, 1,000 / 2,000. ÷ zoo: 0.5, 0.3, 1.0 and half of those.
    assert ("| Hopper-v5 | 300k | 100 | 3 | 1 (seed 22) | 10 tuning; 20–22 fresh "
            "| X ×3, Y ×1 | 1,200 ± 721 | 600 | 1.20 ± 0.72, lowest 0.60 vs ppo-paper † "
            "| 3 of 4 | 2 of 4 | 2 of 4 | 1.60 ± 0.57, lowest 1.20, 2 of 3 runs vs ppo-default "
            "| 0.50, 1 of 3 runs vs ppo-paper-1M "
            "| 0.60 ± 0.36, lowest 0.30 | 0.30 ± 0.18, lowest 0.15 |") in default
    assert "Finished runs of the default on fresh seeds: 2." in default
    assert ("÷ PPO at 300k steps against **ppo-paper**, the strongest of ppo-default 500 "
            "(n=2), ppo-paper 1,000 (n=3)") in default
    assert "- `b`: its code differed from its commit (`dirty`) (1 run)" in default
    assert "explore-30k" not in default
    options = text.split("#### Named options, every run")[1].split("####")[0]
    assert "| Hopper-v5 | 300k | 100 | explore-30k | 1 | 0 | 20 fresh | X ×1 | 1,500 |" \
        in options
    crashes = text.split("#### Crashed runs")[1].split("####")[0]
    assert ("- `a`: Hopper-v5 300k, 100 labels, seed 22, prefrl (X, 0123456, 2026-12-24): "
            "`RuntimeError: the fit process died`") in crashes


def test_a_task_without_converged_references_says_so(tmp_path: Path) -> None:
    rows = [{**r, "env": "Reacher-v5"} for r in FILE_A]
    rows = [{**r, "final_return": -r["final_return"]} if "final_return" in r else r
            for r in rows if r["variant"] != "ppo-paper-1M"]
    text = "\n".join(section([("a", rows)], tmp_path, {}))
    assert "| Reacher-v5 | 300k | 100 | 2 | 1 (seed 22) |" in text
    assert "÷ own PPO 1M blank: no run of PPO for 1M steps yet" in text
    assert "÷ zoo blank: no published 1M-step score recorded for it" in text
    assert "its returns are negative, so no ratio is taken" in text


def test_throughput_and_memory_quote_every_repeat() -> None:
    throughput = [
        {"env": "Hopper-v5", "viewer": False, "interval": 1.0, "session_fps": [90, 100],
         "plain_fps": [100, 100], "date": "2026-12-20 10:00"},
        {"env": "Hopper-v5", "viewer": False, "interval": 1.0, "session_fps": [80],
         "plain_fps": [100], "date": "2026-12-21 10:00"},
    ]
    memory = [{"peak_total_pss_mib": 900, "total_peak_rss_mib": 1200, "timesteps": 100_000},
              {"peak_total_pss_mib": 1100, "total_peak_rss_mib": 1400, "timesteps": 1_000_000}]
    text = "\n".join(distributions({"throughput": throughput, "session_memory": memory}))
    # 0.9, 1.0, 0.8: mean 0.900, sd 0.100; two of three reach 0.9.
    assert ("no viewer, an answer every 1 s: session ÷ plain PPO 0.900 ± 0.100 over all 3 "
            "repeats (2 days, ?), lowest 0.80, 2 of 3 at least the target 0.9.") in text
    assert ("summed Pss 1,000 ± 141 MiB over all 2 runs, highest 1,100, 1 of 2 within the "
            "1 GiB target (1 of them 1M steps long: 1,100 MiB)") in text


def test_where_returns_are_negative_the_column_is_the_score_normalized_by_a_random_policy(
    tmp_path: Path,
) -> None:
    rows = [{**run("prefrl", 20, -13.0), "env": "Reacher-v5"},
            {**run("prefrl", 21, -25.0), "env": "Reacher-v5"},
            {**run("prefrl", 22, None), "env": "Reacher-v5"},
            *[{**run(v, seed, final), "env": "Reacher-v5"} for v, final in (
                ("ppo-paper", -5.0), ("random-policy", -45.0)) for seed in (20, 21)]]
    text = "\n".join(section([("a", rows)], tmp_path, {}))
    # (−13 + 45) / (−5 + 45) = 0.8 and (−25 + 45) / 40 = 0.5: 0.65 ± 0.21; with the
    # crash, ≥ 0.6 and ≥ 0.8: 1 of 3, ≥ 0.9: 0 of 3.
    assert ("| -19.0 ± 8.5 | -25.0 | normalized 0.65 ± 0.21, lowest 0.50 vs ppo-paper "
            "| 1 of 3 | 1 of 3 | 0 of 3 | — |") in text
    assert "R_random from `random-policy` (-45.0 over 2 runs, seeds 20, 21)" in text


def test_a_setting_whose_every_run_crashed_reaches_no_share(tmp_path: Path) -> None:
    rows = [run("prefrl", 20, None), run("prefrl", 21, None), run("ppo-paper", 20, 1000.0)]
    text = "\n".join(section([("a", rows)], tmp_path, {}))
    assert ("| Hopper-v5 | 300k | 100 | 0 | 2 (seeds 20, 21) | 20, 21 fresh | X ×2 | — | — "
            "| — | 0 of 2 | 0 of 2 | 0 of 2 | — |") in text
    assert "Finished runs of the default on fresh seeds: 0, so no figure" in text


def test_the_fresh_seed_goals_are_judged_from_the_rows_with_five_seeds_and_a_floor(
    tmp_path: Path,
) -> None:
    def goals(finals: list[float | None]) -> str:
        rows = [run("ppo-default", 20 + i, 1000.0, labels=700) for i in range(5)]
        rows += [run("prefrl", 20 + i, f, labels=700) for i, f in enumerate(finals)]
        rows += [run("ppo-paper-1M", 20 + i, 2000.0, steps=1_000_000) for i in range(5)]
        rows.append(run("prefrl", 10, 50.0, labels=700))  # a tuning seed: not counted
        text = "\n".join(section([("a", rows)], tmp_path, {}))
        table = text.split("#### The default on fresh seeds, against its goals")[1]
        return next(line for line in table.splitlines()
                    if line.startswith("| Hopper-v5 | 300k | 700 |"))

    # Each ÷ its seed's ppo-default: 1.0 on four, 0.8 on one → 0.96 ≥ 0.9, lowest 0.8 ≥ 0.7;
    # ÷ ppo-paper-1M 0.48 < 0.8.
    line = goals([1000.0, 1000.0, 1000.0, 1000.0, 800.0])
    assert "| Hopper-v5 | 300k | 700 | 5, seeds 20–24 | " in line
    assert "0.96 ± 0.09, lowest 0.80 vs ppo-default (≥ 0.9, no seed < 0.7)" in line
    assert line.endswith("| same steps: met; converged: **missed** |")
    # A seed at 0.6 is below the floor though the mean is 0.92.
    assert "same steps: **missed**" in goals([1000.0, 1000.0, 1000.0, 1000.0, 600.0])
    # A crash misses; four finished are too few to judge.
    assert "same steps: **missed**" in goals([1000.0] * 5 + [None])
    assert line != (few := goals([1000.0] * 4)) and "not judged: 4 of 5 seeds" in few
