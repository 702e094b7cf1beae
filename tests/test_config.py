"""Config: the fields a person sets, the Experimental group, and configs saved before it."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from prefrl_nb import Config, Experimental, Workbench
from prefrl_nb.config import EXPERIMENTAL_FIELDS, flat, migrated

SAVED = Path(__file__).parent / "data" / "saved-2026-12-23"
"""A CartPole session saved on 2026-12-23, before ``Experimental`` existed (flat keys,
``reward_dropout``), by ``make_session.py`` beside it: 6 labels, a policy and a reward
model checkpoint."""


def field_docstrings(cls: type) -> dict[str, str]:
    """Each dataclass field's docstring (the string literal right after it)."""
    body = ast.parse(inspect.getsource(cls)).body[0]
    assert isinstance(body, ast.ClassDef)
    out: dict[str, str] = {}
    for node, after in zip(body.body, body.body[1:], strict=False):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)):
            out[node.target.id] = str(after.value.value)
    return out


@pytest.mark.parametrize("cls", [Config, Experimental])
def test_every_field_says_in_a_few_lines_what_it_does(cls: type) -> None:
    docs = field_docstrings(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    assert set(docs) == set(names), sorted(set(names) - set(docs))
    long = {n: d.count("\n") + 1 for n, d in docs.items() if d.count("\n") + 1 > 3}
    assert not long, long
    # Numbers and their evidence belong in the docs, not in the fields' docstrings.
    quoting = [n for n, d in docs.items() if "seeds" in d or "docs/benchmarks" in d]
    assert not quoting, quoting


def test_experimental_options_live_in_their_own_group() -> None:
    names = {f.name for f in dataclasses.fields(Config)}
    assert not names & EXPERIMENTAL_FIELDS
    assert "reward_dropout" not in names  # never set anywhere: removed
    cfg = Config(experimental=Experimental(lockstep_fit_lag=3))
    assert cfg.experimental.lockstep_fit_lag == 3
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.experimental.lockstep_fit_lag = 1  # type: ignore[misc]


def test_a_config_round_trips_through_its_saved_form() -> None:
    cfg = Config(env_id="Hopper-v5", seed=4, clip_size=(96, 64),
                 experimental=Experimental(explore_steps=1_000, normalize_on="labels"))
    saved = cfg.to_dict()
    assert saved["experimental"]["explore_steps"] == 1_000
    assert Config.from_dict(saved) == cfg
    assert flat(saved)["normalize_on"] == "labels" and "experimental" not in flat(saved)


def test_old_flat_keys_are_read_into_the_group() -> None:
    old = {k: v for k, v in Config().to_dict().items() if k != "experimental"}
    old.update(explore_steps=2_000, reward_l2_max=0.5, reward_dropout=0.0)
    cfg = Config.from_dict(old)
    assert (cfg.experimental.explore_steps, cfg.experimental.reward_l2_max) == (2_000, 0.5)
    assert migrated(old)["experimental"]["explore_steps"] == 2_000
    with pytest.raises(ValueError, match="reward_dropout"):
        Config.from_dict({**old, "reward_dropout": 0.1})
    # Overrides on open may name an experimental field as well.
    assert Config.from_dict(old, lockstep_fit_lag=2).experimental.lockstep_fit_lag == 2


def test_flat_keyword_arguments_still_work_with_a_warning() -> None:
    with pytest.warns(DeprecationWarning, match=r"Experimental\(lockstep_fit_lag=3\)"):
        cfg = Config(lockstep_fit_lag=3, experimental=Experimental(explore_steps=10))
    assert cfg.experimental == Experimental(explore_steps=10, lockstep_fit_lag=3)
    with pytest.warns(DeprecationWarning):
        assert dataclasses.replace(cfg, lockstep_fit_lag=1).experimental.explore_steps == 10


def test_rules_joining_config_and_experimental_fields() -> None:
    with pytest.raises(ValueError, match="no larger than agent_absorbing_floor"):
        Config(agent_absorbing_floor=2.0,
               experimental=Experimental(agent_absorbing_ceiling=3.0))
    with pytest.raises(ValueError, match=r"experimental must be an Experimental\(...\)"):
        Config(experimental=42)  # type: ignore[arg-type]


def test_a_session_saved_before_the_group_opens_and_goes_on(tmp_path: Path) -> None:
    for item in SAVED.iterdir():
        if item.is_dir():
            shutil.copytree(item, tmp_path / item.name)
        elif item.suffix == ".sqlite":
            shutil.copy(item, tmp_path / item.name)
    path = tmp_path / "session-2026-12-23.sqlite"
    with Workbench.open(path, total_timesteps=2_048, label_budget=8) as wb:
        exp = wb.config.experimental
        assert (exp.reward_l2_max, exp.normalize_on, exp.lockstep_fit_lag) == (0.5, "labels", 1)
        assert wb.config.reward_hidden_sizes == (8,) and wb.num_labels() == 6
        assert wb.reward_model is not None  # the saved reward model loaded
        before = wb.evaluate(episodes=2)
        assert before is not None and before > 0
        wb.start()
        from prefrl_nb.teachers import PerfectTeacher

        wb.teach(PerfectTeacher())
        assert wb.wait(finished=True, timeout=300), wb.status()
        wb.stop()
        assert wb.num_labels() == 8 and wb.status().timesteps >= 2_048
        assert wb.status().error is None


def test_making_and_reading_a_config_imports_neither_torch_nor_sb3() -> None:
    code = ("import sys; from prefrl_nb import Config, Experimental; "
            "c = Config(env_id='Hopper-v5', experimental=Experimental(explore_steps=10)); "
            "Config.from_dict(c.to_dict()); "
            "bad = [m for m in ('torch', 'stable_baselines3') if m in sys.modules]; "
            "print(bad); sys.exit(bool(bad))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stdout + result.stderr


def test_the_config_names_keep_their_import_path() -> None:
    import prefrl_nb.config as config
    from prefrl_nb.config.experimental import Experimental as moved

    assert config.Experimental is moved is Experimental
    assert config.Config is Config
    for name in ("ALGORITHMS", "OFF_POLICY", "AUTO_TEACHER_ENV", "QuerySelection",
                 "Termination", "EXPERIMENTAL_FIELDS", "flat", "migrated"):
        assert hasattr(config, name), name


def test_a_number_of_the_wrong_kind_is_refused_by_name_and_whole_floats_are_taken() -> None:
    import numpy as np

    with pytest.raises(TypeError, match=r"total_timesteps must be a whole number, got '1000'"):
        Config(env_id="CartPole-v1", total_timesteps="1000")
    with pytest.raises(ValueError, match="label_budget must be a whole number, got 10.5"):
        Config(env_id="CartPole-v1", label_budget=10.5)
    with pytest.raises(TypeError, match="label_budget .* got True"):
        Config(env_id="CartPole-v1", label_budget=True)
    with pytest.raises(TypeError, match="overlap must be a number, got '0.1'"):
        Config(env_id="CartPole-v1", overlap="0.1")
    cfg = Config(env_id="CartPole-v1", total_timesteps=1e6,
                 label_budget=np.int64(40), seed=2**60 + 1, eval_every=None)
    assert (cfg.total_timesteps, cfg.label_budget, cfg.seed) == (1_000_000, 40, 2**60 + 1)
    assert type(cfg.total_timesteps) is int and type(cfg.label_budget) is int
    assert cfg.eval_every is None
