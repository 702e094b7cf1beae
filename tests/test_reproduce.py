"""bench.reproduce: a tiny grid end to end, skipping done rows, the report's ratios, bad input,
and the imitation library's side of the grid (bench.vs_imitation, bench.imitation_worker)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from packaging.requirements import Requirement

from bench import vs_imitation
from bench.grid import (
    SAC_SETTINGS,
    GridError,
    auto_scales,
    build_row_config,
    done_keys,
    make_row,
    row_key,
    variant_named,
)
from bench.imitation_worker import plan_iterations
from bench.report import (
    BEGIN,
    END,
    aliases,
    commands,
    denominators,
    goals_table,
    labelled,
    off_policy_goals,
    panels,
    plot,
    summarize,
    table,
    versus_imitation,
    versus_table,
    write_report,
)
from bench.reproduce import REPO, main
from bench.results import row_lock
from prefrl_nb.config import Config

SMALL_PPO = {"n_steps": 256, "batch_size": 64, "n_epochs": 4}


def smoke(tmp_path: Path, *extra: str) -> list[str]:
    """One CartPole row at a budget that runs in seconds."""
    return [
        "run", "--name", "smoke", "--env", "CartPole-v1", "--steps", "2000", "--labels", "6",
        "--seeds", "0", "--eval-episodes", "2",
        "--set", f"algorithm_kwargs={json.dumps(SMALL_PPO)}", "--set", "eval_episodes=2",
        "--results-dir", str(tmp_path / "results"), "--work-dir", str(tmp_path / "work"), *extra,
    ]


def last_json(out: str) -> dict[str, Any]:
    return json.loads(out.strip().splitlines()[-1])


def test_a_row_is_recorded_in_full_and_a_second_invocation_skips_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    results = tmp_path / "results" / "smoke.jsonl"
    assert main(smoke(tmp_path)) == 0
    summary = last_json(capsys.readouterr().out)
    assert (summary["ran"], summary["skipped"], summary["failed"]) == (1, 0, [])
    lines = results.read_text().splitlines()
    assert len(lines) == 1
    row = json.loads(lines[0])
    assert (row["env"], row["steps"], row["labels"], row["seed"], row["variant"]) == (
        "CartPole-v1", 2000, 6, 0, "prefrl")
    assert row["config"]["lockstep"] is True
    assert row["config"]["algorithm_kwargs"] == SMALL_PPO
    assert row["config"]["label_budget"] == 6
    assert row["labels_used"] == 6
    assert row["timesteps"] >= 2000
    # CartPole's returns are episode lengths: at least 8 steps, at most 500.
    assert 8 <= row["final_return"] <= 500
    assert row["final_episodes"] == 2 and row["curve_on"] == "standard"
    steps = [t for t, _ in row["eval_curve"]]
    assert len(steps) >= 9 and steps == sorted(steps) and steps[-1] >= 1800
    assert all(8 <= r <= 500 for _, r in row["eval_curve"])
    assert 0 < row["train_seconds"] <= row["wall_seconds"]
    # The initial labels' fit and one per lockstep round that added labels.
    fits = row["fits"]
    assert 2 <= fits["count"] <= 21 and fits["epochs"] >= 10 * fits["count"]
    assert 0 < fits["seconds"] < row["train_seconds"]
    assert row["peak_rss_mib"] > 100 and row["fit_process_peak_rss_mib"] > 100
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "HEAD"], capture_output=True,
                          text=True, check=True).stdout.strip()
    assert row["commit"] == head and isinstance(row["dirty"], bool)
    assert row["machine"]["cores"] == os.cpu_count() and row["machine"]["cpu_model"]
    assert row["overrides"] == {"algorithm_kwargs": SMALL_PPO, "eval_episodes": 2}
    # The figures printed last come from the file.
    (figure,) = summary["figures"]
    assert figure["n"] == 1 and figure["mean"] == pytest.approx(row["final_return"], abs=0.01)

    assert main(smoke(tmp_path)) == 0
    again = last_json(capsys.readouterr().out)
    assert (again["ran"], again["skipped"]) == (0, 1)
    assert results.read_text().splitlines() == lines

    # Other overrides would give rows with the same key that are not comparable.
    assert main(smoke(tmp_path, "--set", "n_members=5")) == 2
    assert "holds rows made with" in capsys.readouterr().err


def test_a_row_held_by_another_invocation_writes_no_line_and_a_crash_writes_its_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    results = tmp_path / "results" / "smoke.jsonl"
    with row_lock(results, make_row("CartPole-v1", 2000, 6, 0, "prefrl")) as mine:
        assert mine
        assert main(smoke(tmp_path)) == 0
    out = capsys.readouterr().out
    assert "running in another invocation" in out
    assert last_json(out)["skipped"] == 1 and not results.exists()
    # The config is valid, but the session refuses a segment longer than an episode:
    # the row's process fails after it started, and its row says why.
    crash = ["--set", "segment_length=600"]
    assert main(smoke(tmp_path, *crash)) == 1
    captured = capsys.readouterr()
    assert "FAILED" in captured.err and "segment_length 600" in captured.err
    assert len(last_json(captured.out)["failed"]) == 1
    (row,) = [json.loads(x) for x in results.read_text().splitlines()]
    assert (row["env"], row["steps"], row["labels"], row["seed"], row["variant"]) == (
        "CartPole-v1", 2000, 6, 0, "prefrl")
    assert row["error"].startswith("ValueError: ") and "segment_length 600" in row["error"]
    assert "final_return" not in row and row["config"]["segment_length"] == 600
    assert row["overrides"]["segment_length"] == 600 and row["commit"] and row["machine"]
    assert Path(row["log"]).exists() and row["attempt"] == Path(row["log"]).parent.name
    # The crash is that seed's result: a second invocation skips it, --retry-crashed
    # runs it again beside it.
    assert main(smoke(tmp_path, *crash)) == 0
    assert last_json(capsys.readouterr().out)["skipped"] == 1
    assert main(smoke(tmp_path, *crash, "--retry-crashed")) == 1
    capsys.readouterr()
    assert [bool(json.loads(x).get("error")) for x in results.read_text().splitlines()] == [
        True, True]
    # The report counts both with their setting and lists them with their error.
    docs = tmp_path / "benchmarks.md"
    write_report(results.parent, docs)
    text = docs.read_text()
    assert "| `smoke` | — | 0 | 2 (seeds 0, 0) | — | — |" in text
    listed = text.split("#### Crashed runs")[1].split("####")[0]
    assert listed.count("- `smoke`: CartPole-v1 2k, 6 labels, seed 0, prefrl") == 2
    assert listed.count("ValueError: ") == 2


def test_a_row_whose_process_dies_without_a_word_gets_its_crash_written_by_the_runner(
    tmp_path: Path,
) -> None:
    from bench.reproduce import _finished, _Running

    results = tmp_path / "grid.jsonl"
    row = make_row("Hopper-v5", 300_000, 700, 20, "prefrl")
    out = tmp_path / "work" / f"{row.slug}-20261224-000000"
    out.mkdir(parents=True)
    log = out / "log.txt"
    spec = {"row": {}, "results": str(results), "final_episodes": 10, "overrides": {},
            "out": str(out), "jobs": 1}
    with open(log, "wb") as log_file:
        # A process killed from outside (as the kernel's OOM killer does) writes nothing.
        proc = subprocess.Popen([sys.executable, "-c", "import os, signal; print('progress: "
                                 "training', flush=True); os.kill(os.getpid(), signal.SIGKILL)"],
                                stdout=log_file, stderr=subprocess.STDOUT)
        proc.wait()
    counts: dict[str, Any] = {"ran": 0, "skipped": 0, "failed": []}
    _finished(_Running(row, proc, log, log_file, 1, spec), 1, results, counts)
    (line,) = [json.loads(x) for x in results.read_text().splitlines()]
    assert line["error"] == ("ChildProcessError: the row's process ended (killed by SIGKILL) "
                             "without writing its row; its log's last line: progress: training")
    assert (line["env"], line["seed"], line["labels"], line["variant"]) == (
        "Hopper-v5", 20, 700, "prefrl")
    assert line["config"]["env_id"] == "Hopper-v5" and line["attempt"] == out.name
    assert len(counts["failed"]) == 1
    # A process that wrote its own crash's line gets no second one.
    _finished(_Running(row, proc, log, log_file, 1, spec), 1, results, counts)
    assert len(results.read_text().splitlines()) == 1


def test_seeds_are_numbers_or_ranges(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from bench.reproduce import parse_seeds

    assert parse_seeds(["20-24", "22", "30"]) == [20, 21, 22, 23, 24, 30]
    with pytest.raises(GridError, match="a range runs upwards"):
        parse_seeds(["24-20"])
    args = smoke(tmp_path)
    i = args.index("--seeds")
    args[i + 1:i + 2] = ["20-21", "25"]
    assert main([*args, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert [x.split()[-2] for x in out.splitlines()] == ["20", "21", "25"]


@pytest.mark.parametrize(("extra", "message"), [
    (["--env", "NoSuchEnv-v0"], "unknown env 'NoSuchEnv-v0'"),
    (["--variants", "prefrl", "bogus"], "unknown variant 'bogus'"),
    (["--variants", "no-early-termination"], "applies to Hopper"),
    (["--set", "no_such_field=1"], "Config has no such field"),
    (["--set", "n_members=0"], "n_members must be at least 1"),
    (["--labels", "0"], "label budget must be at least 1"),
    (["--env", "InvertedPendulum-v5", "--variants", "imitation-basic-seals"],
     "applies to CartPole, Hopper"),
    (["--env", "LunarLander-v3", "--variants", "imitation-basic"],
     "imitation variants have no counterpart of LunarLander-v3"),
    (["--variants", "imitation-ensemble", "--set", "env_kwargs={\"sutton_barto_reward\": true}"],
     "--set env_kwargs and algorithm do not apply"),
])
def test_bad_input_is_refused_before_anything_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str,
) -> None:
    args = smoke(tmp_path)
    while extra and extra[0] in args and extra[0] != "--set":  # replace that option's value
        i = args.index(extra[0])
        args[i:i + 2] = extra[:2]
        extra = extra[2:]
    args += extra
    assert main(args) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "work").exists()


def synthetic(variant: str, seed: int, final: float, labels: int = 0,
              steps: int = 50_000) -> dict[str, Any]:
    return {"env": "CartPole-v1", "steps": steps, "labels": labels, "seed": seed,
            "variant": variant, "final_return": final,
            "eval_curve": [[25_000, final / 2], [steps, final]], "wall_seconds": 60.0,
            "peak_rss_mib": 400, "fit_process_peak_rss_mib": 300, "clip_process_peak_rss_mib": 0,
            "commit": "0123456789abcdef", "dirty": False, "started_at": "2026-12-14T10:00:00+00:00",
            "machine": {"cores": 2, "cpu_model": "Test CPU"}}


ROWS = [
    synthetic("prefrl", 0, 450.0, labels=100), synthetic("prefrl", 1, 320.0, labels=100),
    synthetic("prefrl", 2, 200.0, labels=100),
    synthetic("ppo-default", 0, 500.0), synthetic("ppo-default", 1, 400.0),
    # Seed 5 has no session row: a ratio must never pair it with another seed.
    synthetic("ppo-default", 5, 1000.0),
    synthetic("ppo-tuned", 0, 600.0),
    # Same env and seed but other steps: not a baseline of the 50k rows.
    synthetic("ppo-default", 2, 10.0, steps=20_000),
    synthetic("ppo-tuned-1M", 0, 500.0, steps=1_000_000),
]


def test_the_report_takes_ratios_against_same_seed_baselines() -> None:
    settings = {(s.variant, s.steps): s for s in summarize(ROWS)}
    s = settings[("prefrl", 50_000)]
    assert s.seeds == (0, 1, 2)
    # Returns 450, 320, 200: mean 323.33, sample sd 125.03.
    assert s.final.mean == pytest.approx(323.333, abs=1e-3)
    assert s.final.sd == pytest.approx(125.033, abs=1e-3)
    assert (s.final.min, s.final.n) == (200.0, 3)
    # Against ppo-default: seed 0 450/500 = 0.9, seed 1 320/400 = 0.8, seed 2 has none.
    default = s.ratios["ppo-default"]
    assert default is not None and default.n == 2
    assert default.mean == pytest.approx(0.85) and default.sd == pytest.approx(0.0707107)
    tuned = s.ratios["ppo-tuned"]
    assert tuned is not None and (tuned.n, tuned.mean, tuned.sd) == (1, 0.75, None)
    converged = s.ratios["ppo-tuned-1M"]  # 450 / 500, matched by env and seed
    assert converged is not None and converged.mean == pytest.approx(0.9)
    # A baseline gets no ratio to itself, and the tuned one none to a missing default.
    assert settings[("ppo-default", 50_000)].ratios["ppo-default"] is None
    assert settings[("ppo-tuned", 50_000)].ratios["ppo-default"] is not None
    text = table(summarize(ROWS))
    # Second half: each curve's points from 25k steps on (final / 2 and final), 0.75 of it.
    assert "| CartPole-v1 | 50k | 100 | prefrl | 3 | 323 ± 125 | 200 | 242 ± 94 | 1.00 ± 0.00 " \
           "| 0.85 ± 0.07, lowest 0.80 (n=2) | 0.75 (n=1) | 0.90 (n=1) | — | — | 60 s | 700 MiB |" \
           in text
    assert "| CartPole-v1 | 20k | — | ppo-default | 1 | 10.0 | 10.0 | 7.5 | 1.00 | — | — | — | — " \
        "| — |" in text


def test_the_report_says_how_much_of_its_best_a_run_kept() -> None:
    fell = synthetic("prefrl", 0, 200.0, labels=50)
    fell["eval_curve"] = [[10_000, 100.0], [30_000, 500.0], [50_000, 250.0]]
    kept = synthetic("prefrl", 1, 300.0, labels=50)  # its curve ends at its best
    never = synthetic("prefrl", 2, 5.0, labels=50)
    never["eval_curve"] = [[50_000, -3.0]]  # no positive best: no ratio
    elsewhere = synthetic("prefrl", 3, 10.0, labels=50)
    elsewhere["curve_on"] = "training env"  # not the task the final return is on
    s = summarize([fell, kept, never, elsewhere])[0]
    assert s.kept is not None and s.kept.n == 2
    assert s.kept.mean == pytest.approx((200 / 500 + 1.0) / 2) and s.kept.min == 0.4
    assert s.figures()["kept"] == pytest.approx(0.7)


def test_the_report_gives_each_runs_mean_evaluation_over_its_second_half() -> None:
    swung = synthetic("prefrl", 0, 100.0, labels=50)  # the final evaluation fell at the end
    swung["eval_curve"] = [[10_000, 50.0], [25_000, 400.0], [40_000, 500.0], [50_000, 100.0]]
    steady = synthetic("prefrl", 1, 300.0, labels=50)
    steady["eval_curve"] = [[10_000, 900.0], [30_000, 300.0], [50_000, 300.0]]
    bare = synthetic("prefrl", 2, 200.0, labels=50)
    bare["eval_curve"] = [[10_000, 150.0]]  # nothing in its second half: left out
    elsewhere = synthetic("prefrl", 3, 10.0, labels=50)
    elsewhere["curve_on"] = "training env"  # not the task the final return is on
    s = summarize([swung, steady, bare, elsewhere])[0]
    assert s.second_half is not None and s.second_half.n == 2
    assert s.second_half.mean == pytest.approx((1000 / 3 + 300) / 2)
    assert s.second_half.min == pytest.approx(300.0)
    assert s.figures()["second_half"] == pytest.approx(316.67)
    assert "| 4 | 152 ± 125 | 10.0 | 317 ± 24 (n=2) |" in table([s])


def test_a_ratio_column_takes_the_stronger_of_its_baselines_by_mean_over_seeds() -> None:
    rows = [
        synthetic("prefrl", 0, 450.0, labels=100), synthetic("prefrl", 1, 300.0, labels=100),
        # The zoo's settings: mean 550; the paper's: mean 700 (stronger, though lower on
        # seed 1): every seed of prefrl is divided by the paper's run of that seed.
        synthetic("ppo-tuned", 0, 600.0), synthetic("ppo-tuned", 1, 500.0),
        synthetic("ppo-paper", 0, 900.0), synthetic("ppo-paper", 1, 500.0),
        # Converged: only the zoo's has a run here, so it is the one.
        synthetic("ppo-tuned-1M", 0, 1000.0, steps=1_000_000),
    ]
    settings = {(s.variant, s.steps): s for s in summarize(rows)}
    ours = settings[("prefrl", 50_000)]
    assert ours.against == {"ppo-default": None, "ppo-tuned": "ppo-paper",
                            "ppo-tuned-1M": "ppo-tuned-1M", "sac-true": None,
                            "sac-true-1M": None}
    tuned = ours.ratios["ppo-tuned"]
    assert tuned is not None and tuned.mean == pytest.approx((0.5 + 0.6) / 2)
    # The weaker baseline is compared with the stronger; the stronger with none.
    zoo = settings[("ppo-tuned", 50_000)].ratios["ppo-tuned"]
    assert zoo is not None and zoo.mean == pytest.approx((600 / 900 + 1.0) / 2)
    assert settings[("ppo-paper", 50_000)].ratios["ppo-tuned"] is None
    assert denominators(summarize(rows)) == [
        "- ÷ PPO tuned on CartPole-v1: against **ppo-paper**, the stronger of "
        "ppo-tuned 550 (n=2), ppo-paper 700 (n=2).",
        "- ÷ PPO tuned-1M on CartPole-v1: against **ppo-tuned-1M**, the only one run: "
        "ppo-tuned-1M 1,000 (n=1)."]


def test_the_report_replaces_only_its_own_section(tmp_path: Path) -> None:
    results = tmp_path / "docs" / "results"
    results.mkdir(parents=True)
    (results / "quick.jsonl").write_text("".join(json.dumps(r) + "\n" for r in ROWS))
    docs = tmp_path / "docs" / "benchmarks.md"
    docs.write_text(f"# Benchmarks\n\nHand-written.\n\n{BEGIN}\nold table\n{END}\n\n## Later\n")
    written = write_report(results, docs)["written"]
    text = docs.read_text()
    assert text.startswith("# Benchmarks\n\nHand-written.\n\n")
    assert text.endswith("## Later\n") and "old table" not in text
    assert text.count(BEGIN) == 1 and "### Summary" in text
    # The file's own table, its commands and its figure are on the page of the results
    # folder, generated whole; benchmarks.md links to them.
    page = results / "README.md"
    detail = page.read_text()
    assert str(page) in written and detail.startswith(
        "<!-- Generated by `python -m bench.reproduce report`")
    assert "| 0.85 ± 0.07, lowest 0.80 (n=2) |" in detail
    assert "| 0.85 ± 0.07, lowest 0.80 (n=2) |" not in text
    assert "### quick" in detail and "![quick](quick.png)" in detail
    assert "python -m bench.reproduce run --name quick " in detail
    assert "[benchmarks.md](../benchmarks.md)" in detail
    assert ("- [`quick`](results/README.md#quick): table and commands; "
            "[figure](results/quick.png)") in text
    png = results / "quick.png"
    assert str(png) in written and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    write_report(results, docs)  # a second report leaves both files as they were
    assert docs.read_text() == text and page.read_text() == detail


def test_the_report_puts_the_summary_in_benchmarks_md_and_every_table_on_the_results_page(
    tmp_path: Path,
) -> None:
    results = tmp_path / "docs" / "results"
    results.mkdir(parents=True)
    (results / "quick.jsonl").write_text("".join(json.dumps(r) + "\n" for r in ROWS))
    (results / "clips.jsonl").write_text(json.dumps(
        {"env": "Hopper-v5", "frames": 60, "pair_median_s": 0.21, "date": "2026-12-20"}) + "\n")
    docs = tmp_path / "docs" / "benchmarks.md"
    docs.write_text(f"# Benchmarks\n\n{BEGIN}\n{END}\n")
    write_report(results, docs)
    text, detail = docs.read_text(), (results / "README.md").read_text()
    section = text.split(BEGIN)[1].split(END)[0]
    # benchmarks.md: the summary's three tables, and links, but no file's own section.
    for heading in ("#### The default method", "#### Options and other methods",
                    "#### Baselines on the true reward"):
        assert heading in section and heading not in detail
    assert "`quick`" in section.split("### File by file")[0]  # the summary's file column
    assert "### quick" not in section and "Its rows, run again" not in section
    assert "| 0.21 |" not in section and "(results/README.md#other-benchmarks)" in section
    # The results page: the grid file's table and commands, the other benchmark's table.
    assert detail.index("## The grid, file by file") < detail.index("### quick") \
        < detail.index("Its rows, run again") < detail.index("## Other benchmarks") \
        < detail.index("### clips")
    assert "| 2026-12-20 | ? | ? | Hopper-v5 | 60 |" in detail and "| 0.21 |" in detail
    assert "### Summary" not in detail


def test_the_summary_gives_every_seed_of_a_setting_apart_by_machine_and_counts_crashes(
    tmp_path: Path,
) -> None:
    def on(machine: str, row: dict[str, Any]) -> dict[str, Any]:
        return {**row, "machine": {"cores": 2, "cpu_model": machine}}

    crash = {"env": "CartPole-v1", "steps": 50_000, "labels": 100, "seed": 3,
             "variant": "prefrl", "error": "RuntimeError: the fit process died",
             "machine": {"cores": 2, "cpu_model": "Test CPU"}}
    grid = [
        # Returns 100, 200, 600: mean 300, sample sd 264.6, lowest 100, n 3; seed 3 crashed.
        synthetic("prefrl", 0, 100.0, labels=100), synthetic("prefrl", 1, 200.0, labels=100),
        synthetic("prefrl", 2, 600.0, labels=100), crash,
        # The same seed on another CPU is a setting of its own, not a fourth seed.
        on("Other CPU", synthetic("prefrl", 0, 450.0, labels=100)),
        synthetic("random-queries", 0, 300.0, labels=100),
        *[synthetic("ppo-default", seed, 200.0) for seed in range(4)],
    ]
    # PPO for 1M steps, in another file: the converged reference, matched by env and seed.
    converged = [synthetic("ppo-paper-1M", seed, 1000.0, steps=1_000_000) for seed in (0, 1)]
    results = tmp_path / "docs" / "results"
    results.mkdir(parents=True)
    for name, rows in (("grid", grid), ("long", converged)):
        (results / f"{name}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    docs = tmp_path / "docs" / "benchmarks.md"
    docs.write_text("# Benchmarks\n\nHand-written.\n")
    write_report(results, docs)
    text = docs.read_text()
    assert text.startswith("# Benchmarks\n\nHand-written.\n\n" + BEGIN)
    default = text.split("#### The default method")[1].split("####")[0]
    # ÷ PPO at the same steps: 100/200, 200/200, 600/200 = 0.5, 1, 3; ÷ converged PPO:
    # seeds 0 and 1 only, 0.1 and 0.2, from the other file.
    assert ("| CartPole-v1 | 50k | 100 | Test CPU | `grid` | 0–2 | 3 | 1 (seed 3) "
            "| 300 ± 265 | 100 | 1.50 ± 1.32, lowest 0.50 vs ppo-default "
            "| 0.15 ± 0.07, lowest 0.10, 2 of 3 seeds vs ppo-paper-1M in `long` |") in default
    assert ("| CartPole-v1 | 50k | 100 | Other CPU | `grid` | 0 | 1 | 0 | 450 | 450 "
            "| 2.25 vs ppo-default † | 0.45 vs ppo-paper-1M in `long` † |") in default
    assert "random-queries" not in default
    options = text.split("#### Options and other methods")[1].split("####")[0]
    assert ("| CartPole-v1 | 50k | 100 | random-queries | Test CPU | `grid` | 0 | 1 | 0 | 300 "
            "| 300 | 1.50 vs ppo-default | 0.30 vs ppo-paper-1M in `long` |") in options
    baselines = text.split("#### Baselines on the true reward")[1].split("###")[0]
    assert "| CartPole-v1 | 50k | ppo-default | Test CPU | `grid` | 0–3 | 4 | 0 | 200 ± 0 " \
        in baselines
    # The file's own table (on the results page) counts the crash with its setting, and
    # says where it ran.
    detail = (results / "README.md").read_text()
    assert "| prefrl | Test CPU | 3, crashed: 1 (seed 3) | 300 ± 265 | 100 |" in detail
    assert "10 runs (1 crashed)" in detail
    # Without converged rows for a task, the summary says so.
    assert "no converged rows yet" in summary_of([synthetic("prefrl", 0, 1.0, labels=5)])


def summary_of(rows: list[dict[str, Any]]) -> str:
    from bench.report import summary

    return summary([("one", rows)])


def test_the_report_gives_the_commands_that_run_a_files_rows_again() -> None:
    rows = [
        synthetic("prefrl", 0, 1.0, labels=100), synthetic("prefrl", 1, 1.0, labels=100),
        synthetic("prefrl", 0, 1.0, labels=50), synthetic("prefrl", 1, 1.0, labels=50),
        synthetic("random-queries", 0, 1.0, labels=100),
        synthetic("ppo-default", 0, 1.0), synthetic("ppo-default", 1, 1.0),
        {**synthetic("prefrl", 2, 1.0, labels=100), "variant": "prefrl [n_members=5]"},
    ]
    runs, older = commands("grid", rows)
    assert runs == [
        "python -m bench.reproduce run --name grid --env CartPole-v1 --steps 50000 "
        "--labels 50 100 --seeds 0 1 --variants prefrl ppo-default",
        "python -m bench.reproduce run --name grid --env CartPole-v1 --steps 50000 "
        "--labels 100 --seeds 0 --variants random-queries",
    ]
    assert older == 1


# --------------------------------------------------------------------------- imitation
# A real imitation-basic row's worker runs ~25 s even at 2,000 steps (imports, reward
# fits), and its virtual environment is made from the package index: the suite runs
# neither. What it checks instead: the runner's side with the worker's real output
# (tests/data, saved from a worker run: CartPole-v1, 2,000 steps, 12 comparisons,
# 10-step fragments), the commands that make the environment, the env ids, and the
# iteration plan against imitation's own loop.
WORKER_OUTPUT = Path(__file__).parent / "data" / "imitation_worker_output.txt"


def test_the_commands_that_make_imitations_venv_install_torch_first_and_pin_everything(
    tmp_path: Path,
) -> None:
    venv = tmp_path / "venv"
    make, torch, rest = vs_imitation.venv_commands(venv, "/usr/bin/python3.11")
    assert make == ["/usr/bin/python3.11", "-m", "venv", str(venv)]
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet"]
    # torch alone first: the others' open torch range would otherwise pull a CUDA build.
    assert torch == [*pip, "torch==2.13.0"]
    assert rest[:len(pip)] == pip
    names = set()
    for text in rest[len(pip):]:
        req = Requirement(text)
        (spec,) = req.specifier
        assert spec.operator == "==", text
        names.add(req.name)
    assert {"imitation", "seals", "gymnasium", "stable-baselines3", "numpy"} <= names
    assert "torch" not in names


def test_a_venv_made_from_the_same_requirements_is_reused_and_another_is_remade(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
) -> None:
    venv = tmp_path / "venv"
    ran: list[list[str]] = []

    def fake_run(command: list[str], **kwargs: Any) -> subprocess.CompletedProcess[str]:
        ran.append(command)
        if command[1:3] == ["-m", "venv"]:
            (venv / "bin").mkdir(parents=True)
            (venv / "bin" / "python").write_text("")
        return subprocess.CompletedProcess(command, 0, "", "")

    monkeypatch.setattr(vs_imitation.subprocess, "run", fake_run)
    (venv / "bin").mkdir(parents=True)
    (venv / "bin" / "python").write_text("")
    (venv / "prefrl-requirements.txt").write_text("imitation==0.4\n")  # made otherwise
    assert vs_imitation.ensure_venv(venv) == venv / "bin" / "python"
    assert ran == vs_imitation.venv_commands(venv, sys.executable)
    ran.clear()
    assert vs_imitation.ensure_venv(venv) == venv / "bin" / "python"
    assert ran == []


def test_imitations_tasks_are_the_v4_and_seals_counterparts() -> None:
    envs = vs_imitation.imitation_envs("Hopper-v5", fixed_horizon=False)
    assert (envs.train, envs.score, envs.score_kwargs) == ("Hopper-v4", "Hopper-v4", {})
    assert envs.note == "Hopper-v5 trained and scored as Hopper-v4"
    envs = vs_imitation.imitation_envs("Hopper-v5", fixed_horizon=True)
    # seals observes the x position: the standard task is scored with it observed too.
    assert (envs.train, envs.score) == ("seals/Hopper-v1", "Hopper-v4")
    assert envs.score_kwargs == {"exclude_current_positions_from_observation": False}
    envs = vs_imitation.imitation_envs("CartPole-v1", fixed_horizon=False)
    assert (envs.train, envs.score, envs.note) == ("CartPole-v1", "CartPole-v1", "")
    assert vs_imitation.imitation_envs("CartPole-v1", fixed_horizon=True).train == (
        "seals/CartPole-v0")
    with pytest.raises(GridError, match="seals has no fixed-horizon version of Reacher-v5"):
        vs_imitation.imitation_envs("Reacher-v5", fixed_horizon=True)


def test_the_side_by_side_with_imitation_can_run_both_on_hopper_v4(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    # The same env version on both sides: imitation trains and scores Hopper-v4 as given.
    envs = vs_imitation.imitation_envs("Hopper-v4", fixed_horizon=False)
    assert (envs.train, envs.score, envs.note) == ("Hopper-v4", "Hopper-v4", "")
    # The fresh-seed grid's command for it (docs/benchmarks.md) is a valid grid.
    args = ["run", "--name", "fresh-imitation-hopper-v4", "--env", "Hopper-v4", "--steps",
            "300000", "--labels", "700", "--seeds", "20-24", "--set", "device=cpu", "--jobs",
            "1", "--variants", "prefrl", "imitation-basic", "imitation-ensemble",
            "ppo-default", "--results-dir", str(tmp_path), "--dry-run"]
    assert main(args) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 20 and out[0] == "to run Hopper-v4 300k 700 labels seed 20 prefrl"


@pytest.mark.parametrize(("steps", "n_steps", "rounds"), [
    (50_000, 2048, 20), (300_000, 2048, 20), (2000, 256, 20), (1000, 2048, 20),
    (1_000_000, 2048, 20), (4096, 2048, 1),
])
def test_imitations_iterations_train_the_rows_steps_rounded_up_to_a_rollout(
    steps: int, n_steps: int, rounds: int,
) -> None:
    iterations, share = plan_iterations(steps, n_steps, rounds)
    assert iterations >= 1 and share % n_steps == 0
    # imitation 1.0.1 trains the agent num_iterations + 1 times, `share` steps each.
    trained = (iterations + 1) * share
    assert trained >= steps
    assert trained - steps < max(share, 2 * n_steps), (iterations, share)


def test_plan_iterations_hand_worked() -> None:
    assert plan_iterations(50_000, 2048, 20) == (24, 2048)  # 25 rollouts, 51,200 steps
    assert plan_iterations(300_000, 2048, 20) == (20, 7 * 2048)  # 147 rollouts, 301,056


def _hopper_spec(tmp_path: Path, variant: str = "imitation-ensemble-seals") -> dict[str, Any]:
    row = make_row("Hopper-v5", 300_000, 700, 10, variant)
    train, _ = build_row_config(row, {"eval_episodes": 5})
    return vs_imitation.worker_spec(row, variant_named(variant), train, segment_length=60,
                                    final_episodes=10, out=tmp_path)


def test_the_worker_is_given_the_rows_budgets_and_the_configs_counterparts(
    tmp_path: Path,
) -> None:
    spec = _hopper_spec(tmp_path)
    assert (spec["total_timesteps"], spec["comparisons"], spec["seed"]) == (300_000, 700, 10)
    assert (spec["fragment_length"], spec["initial_comparison_frac"]) == (60, 0.25)
    assert (spec["setting"], spec["n_members"], spec["oversampling"]) == ("ensemble", 3, 10)
    assert (spec["rounds"], spec["eval_every"], spec["eval_episodes"]) == (20, 30_000, 5)
    assert (spec["train_env"], spec["eval_env"]) == ("seals/Hopper-v1", "Hopper-v4")
    assert spec["allow_variable_horizon"] is False  # seals' episodes all have 1,000 steps
    basic = _hopper_spec(tmp_path, "imitation-basic")
    assert basic["train_env"] == "Hopper-v4" and basic["allow_variable_horizon"] is True
    assert basic["setting"] == "basic"


def test_a_workers_real_output_becomes_a_row(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    """The runner's path from the worker's process to the row, with a stand-in worker that
    prints the output a real worker run printed (imitation's own lines included)."""
    stand_in = tmp_path / "worker.py"
    stand_in.write_text(
        "import os, sys\n"
        f"sys.stdout.write(open({str(WORKER_OUTPUT)!r}).read())\n"
        # What the runner gives the worker's environment, as one more line.
        "print('env:', os.environ.get('PYTHONPATH'), os.environ.get('TQDM_DISABLE'))\n"
        "print('progress: done', file=sys.stderr)\n"
    )
    spec = _hopper_spec(tmp_path, "imitation-basic")
    result = vs_imitation.run_worker(spec, python=Path(sys.executable), worker=stand_in)
    shown = capsys.readouterr().out
    # The worker's output reaches the row's log; it sees no checkout on its path.
    assert "Query schedule: [3, 2, 2, 1, 1, 1, 1, 1]" in shown and "progress: done" in shown
    assert "env: None 1" in shown
    row = vs_imitation.measured_fields(result, spec)
    # The saved run: 2,000 steps in PPO rollouts of 256 (8 of them), 12 comparisons.
    assert (row["timesteps"], row["labels_used"]) == (2048, 12)
    assert row["imitation"]["num_iterations"] + 1 == 8
    assert row["imitation"]["steps_per_iteration"] == 256
    assert [t for t, _ in row["eval_curve"]] == list(range(256, 2049, 256))
    assert all(8 <= r <= 500 for _, r in row["eval_curve"])
    assert 8 <= row["final_return"] <= 500 and 0 < row["train_seconds"]
    assert row["versions"]["imitation"] == "1.0.1"
    assert {"gymnasium", "stable-baselines3", "torch"} <= set(row["versions"])
    assert row["peak_rss_mib"] > 100 and row["fit_process_peak_rss_mib"] == 0
    assert row["imitation"]["env_note"] == "Hopper-v5 trained and scored as Hopper-v4"
    assert "log_dir" not in row["imitation"]


def test_a_failing_or_silent_worker_is_an_error(tmp_path: Path) -> None:
    failing = tmp_path / "failing.py"
    failing.write_text("raise ValueError('No trajectories are long enough')\n")
    spec = _hopper_spec(tmp_path)
    with pytest.raises(RuntimeError, match=r"exit code 1\): ValueError: No trajectories are "
                                           "long enough"):
        vs_imitation.run_worker(spec, python=Path(sys.executable), worker=failing)
    with pytest.raises(RuntimeError, match="no result line"):
        vs_imitation.parse_result("Query schedule: [3, 2]\n")
    partial = WORKER_OUTPUT.read_text().replace('"versions":', '"other":')
    with pytest.raises(RuntimeError, match="lacks versions"):
        vs_imitation.parse_result(partial)


def test_the_report_divides_prefrl_by_imitation_at_the_same_seed() -> None:
    def imitation_row(variant: str, seed: int, final: float, wall: float) -> dict[str, Any]:
        row = synthetic(variant, seed, final, labels=100)
        row["wall_seconds"] = wall
        row["imitation"] = {"env_note": ""}
        return row

    rows = [
        *ROWS,
        imitation_row("imitation-basic", 0, 300.0, 30.0),
        imitation_row("imitation-basic", 1, 400.0, 120.0),
        # Seed 7 has no prefrl row: no ratio may pair it with another seed.
        imitation_row("imitation-basic", 7, 1.0, 1.0),
        # Zero return: no return ratio, but a wall-time ratio.
        imitation_row("imitation-ensemble", 0, 0.0, 240.0),
        # A crash has no return to divide: it is counted beside the ratios.
        {**{k: v for k, v in synthetic("imitation-basic", 2, 0.0, labels=100).items()
            if k not in ("final_return", "eval_curve")},
         "error": "RuntimeError: the imitation worker failed (exit code 1): ValueError: No "
                  "trajectories are long enough for the desired fragment length of 60."},
    ]
    (basic, ensemble) = versus_imitation(rows)
    assert (basic.ours, basic.theirs, basic.seeds) == ("prefrl", "imitation-basic", (0, 1))
    # 450/300 = 1.5 and 320/400 = 0.8; wall 60/30 = 2 and 60/120 = 0.5.
    assert basic.return_ratio is not None and basic.return_ratio.mean == pytest.approx(1.15)
    assert basic.wall_ratio.mean == pytest.approx(1.25)
    assert (ensemble.seeds, ensemble.return_ratio) == ((0,), None)
    assert ensemble.wall_ratio.mean == pytest.approx(0.25)
    text = versus_table([basic, ensemble])
    assert "| CartPole-v1 | 50k | 100 | prefrl | imitation-basic | 2 | 385 ± 92 | 350 ± 71 " \
           "| 1.15 ± 0.49 | 1.25 ± 1.06 | the same | 0 / 1 (seed 2) |" in text
    assert "| prefrl | imitation-ensemble | 1 | 450 | 0.0 | — | 0.25 | the same | 0 / 0 |" \
        in text
    # The main table lists imitation rows too, with their ratio to PPO of the same seed.
    settings = {s.variant: s for s in summarize(rows)}
    ppo = settings["imitation-basic"].ratios["ppo-default"]
    assert ppo is not None and ppo.mean == pytest.approx((300 / 500 + 400 / 400) / 2)


def test_a_row_run_with_another_method_is_run_again_and_reported_apart() -> None:
    def saved(variant: str, seed: int, final: float, **config: Any) -> dict[str, Any]:
        row = make_row("CartPole-v1", 50_000, 100, seed, variant)
        train, _ = build_row_config(row, {})
        return {**synthetic(variant, seed, final, labels=row.labels), "overrides": {},
                "config": {**train.to_dict(), **config}}

    today = saved("prefrl", 0, 450.0)
    older = saved("prefrl", 1, 300.0, scale_agent_reward=not today["config"]["scale_agent_reward"])
    # A field an older row lacks ran with what it meant then, not with today's default.
    absent_row = saved("prefrl", 2, 200.0)
    del absent_row["config"]["scale_agent_reward"]
    # A baseline depends on neither: it still serves today's rows.
    baseline = saved("ppo-default", 1, 400.0, scale_agent_reward=True, n_members=1)
    rows = [today, older, absent_row, baseline]
    # Absent, the field means False (ABSENT_MEANS): an older method once the default is True.
    absent_is_older = today["config"]["scale_agent_reward"]
    assert done_keys(rows) == {row_key(r) for r in (today, baseline)} | (
        set() if absent_is_older else {row_key(absent_row)})
    names = [labelled(r)["variant"] for r in rows]
    older_name = f"prefrl [scale_agent_reward={json.dumps(older['config']['scale_agent_reward'])}]"
    assert names == ["prefrl", older_name, older_name if absent_is_older else "prefrl",
                     "ppo-default"]
    settings = {s.variant: s for s in summarize([labelled(r) for r in rows])}
    assert settings[older_name].seeds == ((1, 2) if absent_is_older else (1,))


def test_rows_that_ran_true_or_false_are_todays_auto_where_it_resolves_the_same() -> None:
    def saved(env: str, seed: int, **fields: Any) -> dict[str, Any]:
        row = make_row(env, 50_000, 100, seed, "prefrl")
        train, _ = build_row_config(row, {})
        config = {**train.to_dict(), "scale_agent_reward": fields["scale_agent_reward"]}
        extra = {k: v for k, v in fields.items()
                 if k in ("agent_reward_scaled", "lowest_absorbing_value")}
        return {**synthetic("prefrl", seed, 100.0, labels=100), "env": env, "overrides": {},
                "config": config, **extra}

    assert auto_scales(build_row_config(make_row("CartPole-v1", 1, 1, 0, "prefrl"), {})[0])
    assert not auto_scales(build_row_config(make_row("Pendulum-v1", 1, 1, 0, "prefrl"), {})[0])
    assert not auto_scales(Config(env_id="CartPole-v1", termination="env"))
    # CartPole fails within a first rollout, Pendulum never does: "auto" meant True on the
    # one and False on the other.
    same = [saved("CartPole-v1", 0, scale_agent_reward=True),
            saved("Pendulum-v1", 0, scale_agent_reward=False)]
    other = [saved("CartPole-v1", 2, scale_agent_reward=False),
             saved("Pendulum-v1", 1, scale_agent_reward=True),
             # What the row recorded of its failures wins over the probe: no failure
             # brought the absorbing value, so "auto" would not have scaled; the row's own
             # "scaled" only repeats what True or False did.
             saved("CartPole-v1", 3, scale_agent_reward=True, lowest_absorbing_value=None),
             saved("Pendulum-v1", 2, scale_agent_reward=True, agent_reward_scaled=True)]
    assert done_keys(same + other) == {row_key(r) for r in same}
    # The variants that set the field ran today's default where "auto" resolves the same:
    # they are reported as prefrl rows.
    scaled = {**saved("CartPole-v1", 4, scale_agent_reward=True), "variant": "scale-reward"}
    unscaled = {**saved("Pendulum-v1", 4, scale_agent_reward=False), "variant": "unscaled"}
    apart = {**saved("Pendulum-v1", 5, scale_agent_reward=True), "variant": "scale-reward"}
    assert [(labelled(r)["variant"], labelled(r).get("ran_as")) for r in (scaled, unscaled, apart)
            ] == [("prefrl", "scale-reward"), ("prefrl", "unscaled"), ("scale-reward", None)]
    # So the runner counts them as done for prefrl too, and does not run those seeds again.
    as_prefrl = {row_key({**r, "variant": "prefrl"}) for r in (scaled, unscaled)}
    assert done_keys([scaled, unscaled, apart]) == (
        {row_key(r) for r in (scaled, unscaled, apart)} | as_prefrl)
    assert [labelled(r)["variant"] for r in other] == [
        "prefrl [scale_agent_reward=false]", "prefrl [scale_agent_reward=true]",
        "prefrl [scale_agent_reward=true]", "prefrl [scale_agent_reward=true]"]


def test_a_row_without_todays_absorbing_floor_is_todays_method_where_the_floor_never_bound(
) -> None:
    def saved(seed: int, floor: float | None, variant: str = "prefrl", **extra: Any
              ) -> dict[str, Any]:
        train, _ = build_row_config(make_row("CartPole-v1", 50_000, 100, seed, "prefrl"), {})
        config = {**train.to_dict(), "agent_absorbing_floor": floor}
        return {**synthetic(variant, seed, 100.0, labels=100), "overrides": {},
                "config": config, **extra}

    floor = Config().agent_absorbing_floor
    assert floor is not None
    today = saved(0, floor, lowest_absorbing_value=-40.0)
    bound = saved(1, None, lowest_absorbing_value=-floor - 1)   # the floor would have bound
    above = saved(2, None, lowest_absorbing_value=-floor + 1)   # never below it
    no_failure = saved(3, None, lowest_absorbing_value=None)
    # Before rows recorded the lowest value: "auto" that never scaled saw no failure.
    old_failed = saved(4, None, agent_reward_scaled=True)
    old_never = saved(5, None, agent_reward_scaled=False)
    absent = saved(6, floor, agent_reward_scaled=True)
    del absent["config"]["agent_absorbing_floor"]  # before the field existed: None
    rows = [today, bound, above, no_failure, old_failed, old_never, absent]
    assert done_keys(rows) == {row_key(r) for r in (today, above, no_failure, old_never)}
    assert labelled(bound)["variant"] == "prefrl [agent_absorbing_floor=null]"
    # The variant that sets today's floor runs today's default: its rows count as prefrl;
    # the variant without a floor is today's method of its own where the floor bound.
    floored = saved(7, floor, variant="absorbing-floor", lowest_absorbing_value=-50.0)
    unfloored = saved(8, None, variant="no-absorbing-floor", lowest_absorbing_value=-50.0)
    assert [labelled(r)["variant"] for r in (floored, unfloored)] == [
        "prefrl", "no-absorbing-floor"]
    assert done_keys([floored, unfloored]) == {
        row_key(floored), row_key({**floored, "variant": "prefrl"}), row_key(unfloored)}
    # An older row of a variant whose own change is the default's on its task (scale-reward
    # where "auto" scales) is an older prefrl row, beside the prefrl rows of then.
    scaled = saved(9, None, variant="scale-reward", agent_reward_scaled=True)
    scaled["config"]["scale_agent_reward"] = True
    assert labelled(scaled)["variant"] == "prefrl [agent_absorbing_floor=null]"
    assert aliases([labelled(scaled)]) == [
        "- prefrl [agent_absorbing_floor=null] on CartPole-v1 50k, 100 labels: seed 9 ran as "
        "`scale-reward`, the default method there then."]
    # With nothing recorded, a task that never fails in a first random rollout (Pendulum)
    # had no failure for a floor to bound.
    pendulum = {**saved(10, None), "env": "Pendulum-v1"}
    pendulum["config"] = {**pendulum["config"], "env_id": "Pendulum-v1",
                          "scale_agent_reward": False}
    assert done_keys([pendulum]) == {row_key(pendulum)}


def test_a_row_whose_default_segment_length_differs_from_todays_is_an_older_method() -> None:
    def saved(seed: int, **extra: Any) -> dict[str, Any]:
        train, _ = build_row_config(make_row("Reacher-v5", 50_000, 100, seed, "prefrl"), {})
        return {**synthetic("prefrl", seed, -20.0, labels=100), "env": "Reacher-v5",
                "overrides": {}, "config": train.to_dict(), **extra}

    today = saved(10, segment_length_used=25)
    older = saved(11, segment_length_used=50)
    unrecorded = saved(12)  # before rows recorded it: today's rule
    assert done_keys([today, older, unrecorded]) == {row_key(today), row_key(unrecorded)}
    assert labelled(older)["variant"] == "prefrl [segment_length=50]"


def test_agent_zoo_gives_the_session_the_zoos_agent_without_its_vecnormalize() -> None:
    from bench.grid import validate
    from prefrl_nb.rl.hyperparameters import TUNED_PPO

    train, _ = build_row_config(make_row("HalfCheetah-v5", 300_000, 700, 10, "agent-zoo"), {})
    zoo = TUNED_PPO["HalfCheetah"]
    assert train.algorithm_kwargs == {k: v for k, v in zoo.items()
                                      if k not in ("n_envs", "normalize")}
    assert train.lockstep and train.label_budget == 700
    # --set algorithm_kwargs adds to the zoo's (and wins where both set one).
    train, _ = build_row_config(make_row("HalfCheetah-v5", 300_000, 700, 10, "agent-zoo"),
                                {"algorithm_kwargs": {"n_epochs": 3}})
    assert train.algorithm_kwargs["n_epochs"] == 3 and train.algorithm_kwargs["gamma"] == 0.98
    with pytest.raises(GridError, match="agent-zoo.*no tuned PPO hyperparameters"):
        validate([make_row("Pendulum-v1", 1_000, 10, 0, "agent-zoo")], {})


def test_the_figure_has_a_panel_per_label_budget_with_the_baselines_in_each() -> None:
    rows = [
        synthetic("prefrl", 0, 450.0, labels=100), synthetic("prefrl", 0, 480.0, labels=50),
        synthetic("explore", 0, 470.0, labels=50), synthetic("ppo-default", 0, 500.0),
        synthetic("ppo-tuned-1M", 0, 500.0, steps=1_000_000),  # a level line, not a panel
        synthetic("ppo-default", 0, 20.0, steps=20_000),  # a task with baselines only
    ]
    shown = {key: [s.variant for s in group] for key, group in panels(summarize(rows)).items()}
    assert shown == {
        ("CartPole-v1", 20_000, 0): ["ppo-default"],
        # In the table's order (summarize's), the baseline in both panels.
        ("CartPole-v1", 50_000, 50): ["prefrl", "ppo-default", "explore"],
        ("CartPole-v1", 50_000, 100): ["prefrl", "ppo-default"],
    }


def test_the_report_draws_its_figure(tmp_path: Path) -> None:
    path = tmp_path / "fig.png"
    assert plot(summarize(ROWS), path, "test") and path.stat().st_size > 1000
    assert not plot(summarize([synthetic("ppo-tuned-1M", 0, 1.0, steps=1_000_000)]),
                    tmp_path / "none.png", "nothing")


def test_a_random_policy_row_trains_nothing_and_is_scored_on_the_standard_task(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    args = ["run", "--name", "floor", "--env", "Reacher-v5", "--steps", "300000", "--seeds",
            "20", "--variants", "random-policy", "--eval-episodes", "2",
            "--results-dir", str(tmp_path / "results"), "--work-dir", str(tmp_path / "work")]
    assert main(args) == 0
    capsys.readouterr()
    (row,) = [json.loads(x) for x in (tmp_path / "results" / "floor.jsonl").read_text()
              .splitlines()]
    assert (row["labels"], row["timesteps"], row["eval_curve"]) == (0, 0, [])
    # Random reaching: about −43 an episode (the distance term and the control cost).
    assert -80 < row["final_return"] < -20
    assert done_keys([row]) == {row_key(row)}


def test_the_sac_variants_run_sac_with_one_set_of_settings_and_sac_true_uses_no_labels() -> None:
    session, _ = build_row_config(make_row("Hopper-v5", 100_000, 700, 20, "sac"), {})
    true, _ = build_row_config(make_row("Hopper-v5", 100_000, 700, 20, "sac-true"), {})
    assert (session.algorithm, session.label_budget, session.lockstep) == ("sac", 700, True)
    assert session.algorithm_kwargs == true.algorithm_kwargs == SAC_SETTINGS
    assert true.algorithm == "sac" and variant_named("sac-true").is_baseline
    assert make_row("Hopper-v5", 100_000, 700, 20, "sac-true").labels == 0
    reference = make_row("Hopper-v5", 100_000, 700, 20, "sac-true-1M")
    assert (reference.steps, reference.labels) == (1_000_000, 0)
    # The PPO session beside them keeps the default algorithm.
    ppo, _ = build_row_config(make_row("Hopper-v5", 100_000, 700, 20, "prefrl"), {})
    assert ppo.algorithm == "ppo"


def test_off_policy_sessions_are_held_to_their_goals_against_sac_true_and_the_ppo_session(
) -> None:
    rows = [
        # 100 labels: 900/1000, 400/1000 (a seed below 0.5), 950/1000: mean 0.75, missed.
        synthetic("sac", 0, 900.0, labels=100), synthetic("sac", 1, 400.0, labels=100),
        synthetic("sac", 2, 950.0, labels=100),
        # 700 labels: 950/1000, 920/1000: mean 0.935, met.
        synthetic("sac", 0, 950.0, labels=700), synthetic("sac", 1, 920.0, labels=700),
        *[synthetic("sac-true", seed, 1000.0) for seed in (0, 1, 2)],
        # The PPO session at 100 labels: seeds 0 and 1 only (mean 600 against SAC's 650).
        synthetic("prefrl", 0, 500.0, labels=100), synthetic("prefrl", 1, 700.0, labels=100),
        synthetic("prefrl", 0, 990.0, labels=700), synthetic("prefrl", 1, 990.0, labels=700),
    ]
    # What the 700-label sessions cost the agent: 50,000 steps in 125 s and 100 s against
    # sac-true's 100 s (seed 2 has no session at 700 labels): 0.8 and 1.0, mean 0.9.
    for row in rows:
        if row["labels"] in (0, 700) and row["variant"].startswith("sac"):
            seconds = 125.0 if row["labels"] == 700 and row["seed"] == 0 else 100.0
            row.update(timesteps=50_000, train_seconds=seconds)
    goals = {g.labels: g for g in off_policy_goals(rows)}
    low, high = goals[100], goals[700]
    assert low.speed_ratio is None and low.speed_met is None
    assert high.speed_ratio is not None and high.speed_ratio.mean == pytest.approx(0.9)
    assert high.speed_ratio.min == pytest.approx(0.8) and high.speed_met is True
    assert high.figures()["speed_ratio_min"] == 0.8
    assert low.ratio is not None and low.ratio.mean == pytest.approx(0.75)
    assert low.ratio.min == pytest.approx(0.4) and low.ratio_met is False
    assert low.on_policy_finals is not None and low.on_policy_finals.mean == 600.0
    assert low.own_on_shared is not None and low.own_on_shared.mean == 650.0
    assert low.beats_on_policy is True
    assert high.ratio is not None and high.ratio.mean == pytest.approx(0.935)
    assert high.ratio_met is True and high.beats_on_policy is False
    assert high.figures()["ratio_sac-true"] == 0.935
    one = off_policy_goals([synthetic("sac", 0, 500.0, labels=100),
                            synthetic("sac-true", 0, 1000.0)])[0].figures()
    assert (one["n"], one["sd"], one["ratio_sac-true"], one["beats_on_policy"]) == (
        1, None, 0.5, None)
    text = goals_table(list(goals.values()))
    assert "| 100 | sac | 3 | 750 ± 304 | 400 | 0.75 ± 0.30, lowest 0.40 vs sac-true " \
           "| ≥ 0.8, no seed < 0.5 | **missed** | prefrl 600 ± 141 (n=2; this one 650 ± 354) " \
           "| met |" in text
    assert "| 700 | sac | 2 | 935 ± 21 | 920 | 0.94 ± 0.02, lowest 0.92 vs sac-true | ≥ 0.9 " \
           "| met | prefrl 990 ± 0 (n=2; this one 935 ± 21) | **missed** | 0.900 ± 0.141, lowest " \
           "0.800 | met |" in text
    assert text.splitlines()[2].endswith("| met | — | — |")
    # A true-reward agent that learned less than the PPO session: a ratio to it is not a
    # verdict on the labels.
    weak = off_policy_goals([synthetic("sac", 0, 300.0, labels=700),
                             synthetic("sac-true", 0, 240.0),
                             synthetic("prefrl", 0, 1500.0, labels=700)])[0]
    assert weak.ratio is not None and weak.ratio.mean == pytest.approx(1.25)
    assert not weak.denominator_learned and weak.ratio_met is None
    assert "not judged: sac-true reached 240, below the on-policy session" in goals_table([weak])
