"""Settings chosen by the task (``prefrl_nb.task_defaults``): taken where the person set
none of their fields, kept by saved configs, and given to the real agent."""

from __future__ import annotations

import dataclasses
from typing import Any

import gymnasium as gym
import pytest

from bench.grid import Row, build_row_config, method_differences, runs_default
from prefrl_nb.config import Config
from prefrl_nb.rl.hyperparameters import zoo_agent
from prefrl_nb.task_defaults import TASK_DEFAULTS, family, rules_taken

ZOO = zoo_agent("HalfCheetah-v5")


def plain(**fields: Any) -> dict[str, Any]:
    """A config's fields with no rule taken, as a dict to compare."""
    return Config(task_defaults=False, **fields).to_dict()


def test_halfcheetahs_agent_is_the_zoos_on_standardized_observations_unless_one_is_set() -> None:
    config = Config(env_id="HalfCheetah-v5")
    assert config.algorithm_kwargs == ZOO["algorithm_kwargs"] and config.algorithm_kwargs
    assert config.normalize_observations is True
    assert [r.name for r in rules_taken(config)] == ["zoo-agent"]
    # Set either field and the rule stays out: the person's agent is as given.
    assert Config(env_id="HalfCheetah-v5", normalize_observations=False).algorithm_kwargs == {}
    mine = Config(env_id="HalfCheetah-v5", algorithm_kwargs={"n_steps": 256})
    assert mine.algorithm_kwargs == {"n_steps": 256} and not mine.normalize_observations
    assert rules_taken(mine) == []
    # Off for every task, and for agents the rule is not about.
    assert Config(env_id="HalfCheetah-v5", task_defaults=False).to_dict() == {
        **plain(env_id="HalfCheetah-v5")}
    assert Config(env_id="HalfCheetah-v5", algorithm="sac").algorithm_kwargs == {}
    # A task the rules do not name has every default as it is.
    for env_id in ("Hopper-v5", "Walker2d-v5", "CartPole-v1", "Pendulum-v1"):
        assert Config(env_id=env_id).to_dict() == {**plain(env_id=env_id),
                                                   "task_defaults": True}
    assert family("ALE/Pong-v5") == "Pong" and family("HalfCheetah-v5") == "HalfCheetah"


def test_reachers_reward_model_standardizes_its_inputs_unless_the_group_is_set() -> None:
    from prefrl_nb.config import Experimental

    config = Config(env_id="Reacher-v5")
    assert config.experimental == Experimental(reward_input_norm=True)
    assert [r.name for r in rules_taken(config)] == ["reward-input-norm"]
    # The person's own experimental options are taken as given, the rule stays out.
    mine = Config(env_id="Reacher-v5", experimental=Experimental(explore_steps=100))
    assert not mine.experimental.reward_input_norm and rules_taken(mine) == []
    # Measured with PPO only; off with task_defaults=False; other tasks never take it.
    assert not Config(env_id="Reacher-v5", algorithm="sac").experimental.reward_input_norm
    assert Config(env_id="Reacher-v5", task_defaults=False).experimental == Experimental()
    assert Config(env_id="Walker2d-v5").experimental == Experimental()
    # The grid's default row on Reacher is the input-norm variant's method, and a row of
    # the default from before the rule is an older method, named by what differed.
    prefrl, _ = build_row_config(Row("Reacher-v5", 300_000, 700, 20, "prefrl"), {})
    option, _ = build_row_config(Row("Reacher-v5", 300_000, 700, 20, "input-norm"), {})
    assert prefrl == option
    before = {"env": "Reacher-v5", "steps": 300_000, "labels": 700, "seed": 20,
              "variant": "prefrl", "config": Config(env_id="Reacher-v5", seed=20,
                                                    total_timesteps=300_000,
                                                    task_defaults=False).to_dict()}
    assert method_differences(before).get("reward_input_norm") is False
    row = {**before, "variant": "input-norm", "config": option.to_dict()}
    assert method_differences(row) == {} and runs_default(row)


def test_hoppers_agent_explores_first_in_sessions_as_long_as_those_measured() -> None:
    from prefrl_nb.config import Experimental

    config = Config(env_id="Hopper-v5", total_timesteps=300_000)
    assert config.experimental == Experimental(explore_steps=30_000, lockstep_fit_lag=3)
    assert [r.name for r in rules_taken(config)] == ["explore-first"]
    # Shorter sessions (tests, notebooks, the lockstep fingerprint) keep every task's
    # defaults: the rule was measured at 300k steps, where 30k is a tenth of the run.
    assert Config(env_id="Hopper-v5", total_timesteps=299_999).experimental == Experimental()
    assert Config(env_id="Hopper-v5", total_timesteps=1_000_000).experimental.explore_steps
    # The person's own group, another agent, the rule off, another task: not taken.
    mine = Config(env_id="Hopper-v5", total_timesteps=300_000,
                  experimental=Experimental(reward_input_norm=True))
    assert mine.experimental.explore_steps == 0 and rules_taken(mine) == []
    for other in (dict(algorithm="sac"), dict(task_defaults=False),
                  dict(env_id="Walker2d-v5")):
        fields = {"env_id": "Hopper-v5", **other}
        assert Config(total_timesteps=300_000, **fields).experimental == Experimental()
    # The grid's default Hopper row is the explore-30k-lag-3 variant's method; its
    # baselines on the true reward explore nothing; a default row from before the rule is
    # an older method, named by what differed.
    prefrl, _ = build_row_config(Row("Hopper-v5", 300_000, 700, 25, "prefrl"), {})
    option, _ = build_row_config(Row("Hopper-v5", 300_000, 700, 25, "explore-30k-lag-3"), {})
    assert prefrl == option
    base, _ = build_row_config(Row("Hopper-v5", 300_000, 0, 25, "ppo-default"), {})
    assert base.experimental == Experimental()
    before = {"env": "Hopper-v5", "steps": 300_000, "labels": 700, "seed": 25,
              "variant": "prefrl", "config": Config(env_id="Hopper-v5", seed=25,
                                                    total_timesteps=300_000,
                                                    task_defaults=False).to_dict()}
    differences = method_differences(before)
    assert (differences["explore_steps"], differences["lockstep_fit_lag"]) == (0, 0)
    assert not runs_default(before)
    assert runs_default({**before, "variant": "explore-30k-lag-3", "config": option.to_dict()})
    # A row saved before these options existed ran without them, not with today's rule:
    # the default's row is an older method, and fit-lag-3's (lag, no exploring) no default.
    older = {k: v for k, v in before["config"].items() if k != "experimental"}
    assert method_differences({**before, "config": older}) == differences
    lagged = {**older, "lockstep_fit_lag": 3}
    assert not runs_default({**before, "variant": "fit-lag-3", "config": lagged})


def test_a_saved_config_keeps_what_it_ran_with() -> None:
    config = Config(env_id="HalfCheetah-v5", seed=3)
    assert Config.from_dict(config.to_dict()) == config
    assert dataclasses.replace(config, seed=4).algorithm_kwargs == ZOO["algorithm_kwargs"]
    # A session saved before the rule (or with it off) resumes with SB3's agent.
    older = {k: v for k, v in plain(env_id="HalfCheetah-v5").items() if k != "task_defaults"}
    resumed = Config.from_dict(older)
    assert resumed.algorithm_kwargs == {} and not resumed.normalize_observations
    assert rules_taken(resumed) == []


def test_no_two_rules_of_one_task_set_one_field_and_each_names_its_evidence() -> None:
    for fam in {f for rule in TASK_DEFAULTS for f in rule.families}:
        fields = [f for rule in TASK_DEFAULTS if fam in rule.families for f in rule.fields]
        assert len(fields) == len(set(fields)), fam
    names = {f.name for f in dataclasses.fields(Config)}
    for rule in TASK_DEFAULTS:
        assert set(rule.fields) <= names and rule.evidence and rule.what
        for fam in rule.families:
            assert set(rule.settings(f"{fam}-v5")) == set(rule.fields)
            # A config of the rule's own task and shortest session takes it and is valid.
            config = Config(env_id=f"{fam}-v5", algorithm=rule.algorithms[0],
                            total_timesteps=max(rule.min_steps, 50_000))
            assert rule in rules_taken(config)


def test_the_agent_a_halfcheetah_session_builds_has_the_zoos_settings() -> None:
    from stable_baselines3.common.vec_env import DummyVecEnv

    from prefrl_nb.rl.agent import build_agent

    venv = DummyVecEnv([lambda: gym.make("HalfCheetah-v5")])
    try:
        model: Any = build_agent(Config(env_id="HalfCheetah-v5", device="cpu"), venv)
        assert (model.n_steps, model.batch_size, model.n_epochs) == (512, 64, 20)
        assert model.gamma == pytest.approx(0.98)
        assert model.policy.net_arch == {"pi": [256, 256], "vf": [256, 256]}
        plain_model: Any = build_agent(Config(env_id="HalfCheetah-v5", device="cpu",
                                              task_defaults=False), venv)
        assert plain_model.n_steps == 2048 and plain_model.n_epochs == 10
    finally:
        venv.close()


def test_the_grids_default_on_halfcheetah_is_the_rule_and_its_baselines_stay_sb3s() -> None:
    row = Row(env="HalfCheetah-v5", steps=300_000, labels=700, seed=20, variant="prefrl")
    train, _ = build_row_config(row, {})
    assert train.algorithm_kwargs == ZOO["algorithm_kwargs"] and train.normalize_observations
    base, _ = build_row_config(dataclasses.replace(row, labels=0, variant="ppo-default"), {})
    assert base.algorithm_kwargs == {} and not base.normalize_observations
    # A row of the option that is now the default counts as the default; a row of the
    # default before it, as an older method named by what differed.
    zoo_norm, _ = build_row_config(dataclasses.replace(row, variant="agent-zoo-norm"), {})
    saved = {"env": row.env, "steps": row.steps, "labels": row.labels, "seed": row.seed,
             "variant": "agent-zoo-norm", "config": zoo_norm.to_dict()}
    assert method_differences(saved) == {} and runs_default(saved)
    before = {**saved, "variant": "prefrl",
              "config": {k: v for k, v in plain(env_id=row.env, total_timesteps=row.steps,
                                                seed=row.seed, label_budget=row.labels,
                                                lockstep=True, render_clips=False).items()
                         if k not in ("normalize_observations", "task_defaults")}}
    assert set(method_differences(before)) == {"algorithm_kwargs", "normalize_observations"}
