"""bench.reproduce: a tiny grid end to end, skipping done rows, the report's ratios, bad input."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path
from typing import Any

import pytest

from bench.grid import make_row
from bench.report import BEGIN, END, summarize, table, write_report
from bench.reproduce import REPO, main
from bench.results import row_lock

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


def test_a_row_held_by_another_invocation_or_failing_writes_no_line(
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
    # the row's process fails after it started.
    assert main(smoke(tmp_path, "--set", "segment_length=600")) == 1
    captured = capsys.readouterr()
    assert "FAILED" in captured.err and "segment_length 600" in captured.err
    assert len(last_json(captured.out)["failed"]) == 1
    assert not results.exists() or results.read_text() == ""


@pytest.mark.parametrize(("extra", "message"), [
    (["--env", "NoSuchEnv-v0"], "unknown env 'NoSuchEnv-v0'"),
    (["--variants", "prefrl", "bogus"], "unknown variant 'bogus'"),
    (["--variants", "no-early-termination"], "applies to Hopper"),
    (["--set", "no_such_field=1"], "Config has no such field"),
    (["--set", "n_members=0"], "n_members must be at least 1"),
    (["--labels", "0"], "label budget must be at least 1"),
])
def test_bad_input_is_refused_before_anything_runs(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str,
) -> None:
    args = smoke(tmp_path)
    if extra[0] in args:  # replace that option's value
        i = args.index(extra[0])
        args[i:i + 2] = extra
    else:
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
    assert "| CartPole-v1 | 50k | 100 | prefrl | 3 | 323 ± 125 | 200 | 0.85 ± 0.07 (n=2) " \
           "| 0.75 (n=1) | 0.90 (n=1) | 60 s | 700 MiB |" in text
    assert "| CartPole-v1 | 20k | — | ppo-default | 1 | 10.0 | 10.0 | — | — | — |" in text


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
    assert text.count(BEGIN) == 1 and "| 0.85 ± 0.07 (n=2) |" in text
    assert "![quick](results/quick.png)" in text
    png = results / "quick.png"
    assert str(png) in written and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    write_report(results, docs)  # a second report leaves the file as it was
    assert docs.read_text() == text
