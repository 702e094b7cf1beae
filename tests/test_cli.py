"""prefrl_nb.cli: the teacher a command line names, and a benchmark's session that stalls
is given up."""

from __future__ import annotations

import doctest
from pathlib import Path

import pytest

from prefrl_nb import Config, cli
from prefrl_nb.cli import main, parse_args, run_session, teacher_from_args, teacher_spec
from prefrl_nb.teachers.spec import teacher_from_spec
from prefrl_nb.workbench import WorkbenchError
from tests.postgres_for_tests import Server
from tests.test_workbench import line_config


def test_a_session_with_no_labeller_is_given_up_after_the_stall_bound(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    """No teacher answers, so RL never starts: with a bound the run ends, saying where."""
    with pytest.raises(WorkbenchError, match=r"no progress for 1 s .* 0 labels; error: None"):
        run_session(line_config(child_processes=False), None, tmp_path / "out",
                    progress=False, stall_timeout=1.0)
    assert "less than one rollout" not in capsys.readouterr().err  # 6,000 steps of 256
    # A budget below one rollout (256 steps here) is said in the command line's words.
    with pytest.raises(WorkbenchError, match="no progress"):
        run_session(line_config(child_processes=False, total_timesteps=100), None,
                    tmp_path / "short", progress=False, stall_timeout=1.0)
    err = capsys.readouterr().err
    assert ("note: --timesteps 100 is less than one rollout of PPO (256 steps), which is "
            "trained whole: the agent will take 256 steps") in err
    assert "UserWarning" not in err


def args(*teacher: str) -> list[str]:
    return ["run", "CartPole-v1", "--out", "unused", "--seed", "7", *teacher]


def test_the_teacher_option_takes_the_spec_grammar_and_its_older_form() -> None:
    assert teacher_spec("perfect") == "perfect"
    assert teacher_spec("mistake", ["eps=0.1"]) == "mistake:eps=0.1"
    assert teacher_spec("myopic:gamma=0.9", ["seed=3"]) == "myopic:gamma=0.9,seed=3"
    assert teacher_spec("skip:", [" threshold=2 ", ""]) == "skip:threshold=2"
    spec = teacher_from_args(parse_args(args("--teacher", "mistake:eps=0.1")))
    old = teacher_from_args(parse_args(args("--teacher", "mistake", "--teacher-param", "eps=0.1")))
    want = teacher_from_spec("mistake:eps=0.1")
    for t in (spec, old):
        assert (type(t), t.labeller, t.eps, t.seed) == (type(want), want.labeller, 0.1, 7)
    default = teacher_from_args(parse_args(args()))
    assert default.labeller == "teacher:perfect" and default.seed == 7  # seeded by --seed
    own_seed = teacher_from_args(parse_args(
        args("--teacher", "boltzmann", "--teacher-param", "beta=2", "--teacher-param", "seed=3")))
    assert own_seed.labeller == "teacher:boltzmann(beta=2)" and own_seed.seed == 3
    assert doctest.testmod(cli).failed == 0


@pytest.mark.parametrize(("teacher", "says"), [
    (["--teacher", "mistak:eps=0.1"], "unknown teacher kind 'mistak' (did you mean 'mistake'?)"),
    (["--teacher", "mistake", "--teacher-param", "eps"],
     "parameter 'eps' should look like name=value, e.g. 'mistake:eps=0.1'"),
    (["--teacher", "mistake"], "teacher kind 'mistake' needs eps (for example 'mistake:eps=0.1')"),
    (["--teacher", "perfect", "--teacher-param", "eps=0.1"], "got unknown parameter(s) eps"),
])
def test_a_bad_teacher_is_an_error_that_says_what_to_write(
    teacher: list[str], says: str, tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    out = tmp_path / "out"
    assert main(["run", "CartPole-v1", "--out", str(out), *teacher]) == 2
    err = capsys.readouterr().err
    assert err.startswith("prefrl-nb: error: teacher spec ") and says in err, err
    assert not out.exists()  # nothing was started


def test_tensorboard_gets_a_run_for_the_session_and_one_for_its_baseline(
    tmp_path: Path,
) -> None:
    from tests.test_tensorboard import scalars

    out, tb = tmp_path / "cartpole-7", tmp_path / "tb"
    assert main(["run", "CartPole-v1", "--timesteps", "2500", "--labels", "12", "--seed", "7",
                 "--out", str(out), "--baseline", "--tensorboard", str(tb),
                 "--no-progress"]) == 0
    session, baseline = scalars(tb / "cartpole-7" / "session"), scalars(tb / "cartpole-7" /
                                                                       "baseline")
    assert session["session/labels"][-1][1] == 12
    assert "train/value_loss" in session and "fit/val_accuracy" in session
    # The true-reward agent's run: SB3's scalars and the same evaluation tag.
    assert "train/value_loss" in baseline and "rollout/ep_rew_mean" in baseline
    assert [t for t, _ in baseline["eval/true_return"]] == sorted(
        t for t, _ in baseline["eval/true_return"])
    assert len(baseline["eval/true_return"]) >= 1


def test_db_puts_the_session_on_a_postgresql_server(
    postgres: Server, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from prefrl_nb.data.store import PreferenceDB
    from prefrl_nb.teachers import PerfectTeacher
    from tests.test_shared_session import TINY

    monkeypatch.chdir(tmp_path)
    url = postgres.url("clirun")
    config = Config(**{**TINY, "total_timesteps": 512, "label_budget": 6})  # type: ignore[arg-type]
    run_session(config, PerfectTeacher(), tmp_path / "out", db=url, progress=False,
                eval_episodes=1)
    with PreferenceDB(url, create=False) as db:
        assert db.num_comparisons() == 6 and db.get_config() is not None
    assert (tmp_path / "out" / "metrics.json").is_file()
    assert (tmp_path / "clirun.ckpt" / "policy_latest.zip").is_file()
    # What --db gives: a URL that leads nowhere is one line, without the password.
    assert parse_args(["run", "CartPole-v1", "--out", "o", "--db", url]).db == url
    wrong = "postgresql://prefrl:secret@127.0.0.1:1/postgres?session=x"
    assert main(["run", "CartPole-v1", "--out", str(tmp_path / "o2"), "--db", wrong]) == 2
    err = capsys.readouterr().err
    assert "cannot reach the PostgreSQL server" in err and "secret" not in err


def test_the_command_line_says_what_the_task_chose_and_can_turn_it_off() -> None:
    run = ["run", "HalfCheetah-v5", "--out", "unused"]
    config = cli.config_from_args(parse_args(run))
    assert config.normalize_observations and config.algorithm_kwargs["n_steps"] == 512
    (line,) = cli.task_default_lines(config)
    assert line.startswith("HalfCheetah-v5: rl-baselines3-zoo's tuned PPO") and \
        "--no-task-defaults" in line
    plain = cli.config_from_args(parse_args([*run, "--no-task-defaults"]))
    assert not plain.normalize_observations and plain.algorithm_kwargs == {}
    assert cli.task_default_lines(plain) == []
    assert cli.task_default_lines(cli.config_from_args(parse_args(args()))) == []


def test_the_ratio_to_the_baseline_is_given_only_where_it_means_a_share_of_it() -> None:
    assert cli._ratio(900.0, 1_000.0) == pytest.approx(0.9)
    # Pendulum's returns are negative: -1,351 / -1,130 would read 1.2, better than the
    # baseline, for a session that did worse.
    assert cli._ratio(-1_351.0, -1_130.0) is None
    assert cli._ratio(5.0, 0.0) is None and cli._ratio(None, 3.0) is None
